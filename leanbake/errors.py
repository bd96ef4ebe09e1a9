"""Error types.

Every error that a user can cause (bad input files, bad options, bad scene files,
unwritable outputs) is raised as :class:`LeanbakeError`.  The CLI prints its
message as one line on stderr and exits with status 1; anything else is a bug.
"""

import signal

#: The signals that interrupt a command, each ending it with one line and exit status 130
#: (SIGHUP: its terminal or ssh session went away).  Build workers ignore SIGINT and SIGHUP
#: (the parent owns the terminal) and are stopped with SIGTERM.
INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

#: Those of them the process was started with ignored (``nohup`` ignores SIGHUP; a shell's
#: background job, SIGINT): they stay ignored, as the caller asked.  Taken when this module is
#: first imported, which the command does before it installs any handler.
IGNORED_AT_START = frozenset(s for s in INTERRUPT_SIGNALS if signal.getsignal(s) == signal.SIG_IGN)

#: What an interrupted command says (after ``leanbake: ``), before it exits 130.
INTERRUPTED = "interrupted; earlier outputs are untouched"


def handled_interrupts() -> tuple:
    """The :data:`INTERRUPT_SIGNALS` a command handles: all but :data:`IGNORED_AT_START`.

    Returns
    -------
    tuple of signal.Signals
    """
    return tuple(s for s in INTERRUPT_SIGNALS if s not in IGNORED_AT_START)


class LeanbakeError(Exception):
    """A user-facing failure: one clear line naming the file and the problem.

    Parameters
    ----------
    message : str
        One line for stderr, naming the file and the problem.
    """


class BadInput(LeanbakeError):
    """An input file or option that cannot be baked.

    Parameters
    ----------
    message : str
        One line for stderr, naming the file and the problem.
    """


class OutputError(LeanbakeError):
    """An output that cannot be written.

    Parameters
    ----------
    message : str
        One line for stderr, naming the file and the problem.
    """


class StdoutClosed(OSError):
    """A write to a standard output the caller closed (``>&-``): the report is lost.

    Raised by the stand-in :class:`sys.stdout` of :func:`leanbake.__main__.open_closed_std_fds`;
    the command line turns it into one line on stderr and exit status 1, as for a closed pipe.
    """
