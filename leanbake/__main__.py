"""``python -m leanbake`` and the ``leanbake`` command.

The interrupt signals (SIGINT, SIGTERM, SIGHUP: :data:`leanbake.errors.INTERRUPT_SIGNALS`,
less any the caller started it with ignored, as ``nohup`` does SIGHUP) are handled from this
module's first instant (the interpreter's own start-up, some 20 ms,
comes before it): while the command line is still being imported, an interrupt prints the
one line every interrupt prints and exits 130 (nothing has been written yet).  The commands
then install handlers that unwind their work (see :func:`leanbake.cli.util.user_errors`).

A standard descriptor closed by the caller (``2>&-``) is opened on ``/dev/null`` first
(:func:`open_closed_std_fds`); a closed stdout refuses the report, which fails the command.

Before numpy is imported, the command keeps numpy's OpenBLAS from starting
helper threads (:func:`leanbake.workers.no_blas_threads`).

When the command is done, the process exits without the interpreter's
teardown of every module (:func:`exit_without_teardown`).
"""

import errno
import io
import os
import signal

from leanbake.errors import INTERRUPTED, StdoutClosed, handled_interrupts

_INTERRUPTED_LINE = f"leanbake: {INTERRUPTED}\n".encode()


def _interrupted_early(signum, frame):
    try:
        os.write(2, _INTERRUPTED_LINE)
    except OSError:  # a terminal that hung up
        pass
    os._exit(130)


class ClosedStdout(io.TextIOBase):
    """``sys.stdout`` when the caller closed descriptor 1: every write raises :class:`StdoutClosed`.

    A command's report (its JSON result, a plan, a check's findings) is what stdout is for, so
    losing it is a failure, as writing to a closed descriptor is for any Unix tool (one line,
    exit 1), not a silent success.  A command that prints nothing there still succeeds.
    """

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        """Refuse ``text``: raises :class:`~leanbake.errors.StdoutClosed` (EBADF)."""
        raise StdoutClosed(errno.EBADF, "standard output is closed")


def open_closed_std_fds() -> None:
    """Open ``/dev/null`` on each of descriptors 0, 1 and 2 that the caller closed (``2>&-``).

    Otherwise the first file leanbake opens would take the number, a library's message to
    "stderr" would be written into it, and Python's ``sys.stderr`` would be None (every
    progress line an error).  A run with stderr closed thus runs and prints nothing there;
    with stdout closed, ``sys.stdout`` is a :class:`ClosedStdout`, which refuses the report.

    Returns
    -------
    None
    """
    import sys

    for fd, name, mode in ((0, "stdin", "r"), (1, "stdout", "w"), (2, "stderr", "w")):
        try:
            os.fstat(fd)
            continue
        except OSError:
            pass
        null = os.open(os.devnull, os.O_RDWR)  # the lowest free number: fd, as those below are open
        if null != fd:
            os.dup2(null, fd)
            os.close(null)
        if fd == 1:
            sys.stdout = ClosedStdout()
        elif getattr(sys, name) is None:
            setattr(sys, name, open(fd, mode, closefd=False))


def exit_without_teardown(done: SystemExit) -> None:
    """End the process with ``done``'s status, skipping the interpreter's teardown.

    A normal exit waits for other non-daemon threads, runs the ``atexit``
    handlers, flushes stdout and stderr, and then frees every object of every
    module (numpy's, OpenImageIO's, click's): the last step is 40–45 ms of a
    command's run and leaves nothing behind that the kernel does not reclaim
    at once.  This does the first three, in that order, and ends the process.

    The normal exit is taken instead (``done`` is raised again) when it would
    do something more: a non-daemon thread other than this one is alive, the
    status is a message rather than a number, or flushing stdout or stderr
    fails (a closed pipe is then reported as Python always reports it).

    Parameters
    ----------
    done : SystemExit
        How the command ended: its ``code`` is None (0) or an exit status.

    Returns
    -------
    None
        Only when it raises ``done``; otherwise the process has ended.
    """
    import atexit
    import sys
    import threading

    run_handlers = getattr(atexit, "_run_exitfuncs", None)  # what the interpreter's exit calls
    me = threading.current_thread()
    waiting = any(t is not me and not t.daemon and t.is_alive() for t in threading.enumerate())
    if run_handlers is None or waiting or not (done.code is None or isinstance(done.code, int)):
        raise done
    run_handlers()  # runs each once: the normal exit, if taken below, finds none left
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):
        raise done from None
    os._exit(done.code or 0)


def run() -> None:
    """Entry point: handle interrupts, then run the click command line.

    Returns
    -------
    None
        Exits the process with the command's status.
    """
    for sig in handled_interrupts():  # one ignored by the caller (nohup) stays ignored
        signal.signal(sig, _interrupted_early)
    open_closed_std_fds()
    from leanbake.workers import no_blas_threads  # does not import numpy

    no_blas_threads()
    from leanbake.cli import main
    try:
        main()
    except SystemExit as done:
        exit_without_teardown(done)


if __name__ == "__main__":
    run()
