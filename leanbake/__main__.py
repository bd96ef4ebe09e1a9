"""``python -m leanbake`` and the ``leanbake`` command.

SIGINT and SIGTERM are handled from the first instant: while the command
line is still being imported (about a second), an interrupt prints the one
line every interrupt prints and exits 130 (nothing has been written yet).
The commands then install handlers that unwind their work (see
:func:`leanbake.cli.util.user_errors`).

Before numpy is imported, the command keeps numpy's OpenBLAS from starting
helper threads (:func:`leanbake.workers.no_blas_threads`).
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
    from leanbake.workers import no_blas_threads  # does not import numpy

    no_blas_threads()
    from leanbake.cli import main
    main()


if __name__ == "__main__":
    run()
