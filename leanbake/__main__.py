"""``python -m leanbake`` and the ``leanbake`` command.

SIGINT and SIGTERM are handled from the first instant: while the command
line is still being imported (about a second), an interrupt prints the one
line every interrupt prints and exits 130 (nothing has been written yet).
The commands then install handlers that unwind their work (see
:func:`leanbake.cli.util.user_errors`).

leanbake runs its own threads and makes no BLAS calls, so the command
starts numpy's OpenBLAS with one thread (unless ``OPENBLAS_NUM_THREADS`` is
set): OpenBLAS's helper threads busy-wait after start-up, about 0.1 CPU
seconds a process taken from the bake's own threads (measured on 2 cores:
a 2048² bake 0.25 CPU s and 0.1-0.17 s of wall time less).  Worker processes
inherit the setting.
"""

import os
import signal


def _interrupted_early(signum, frame):
    os.write(2, b"leanbake: interrupted; earlier outputs are untouched\n")
    os._exit(130)


def run() -> None:
    """Entry point: handle interrupts, then run the click command line.

    Returns
    -------
    None
        Exits the process with the command's status.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupted_early)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported
    from leanbake.cli import main
    main()


if __name__ == "__main__":
    run()
