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
