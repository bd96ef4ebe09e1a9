"""Error types.

Every error that a user can cause (bad input files, bad options, bad scene files,
unwritable outputs) is raised as :class:`LeanbakeError`.  The CLI prints its
message as one line on stderr and exits with status 1; anything else is a bug.
"""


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
