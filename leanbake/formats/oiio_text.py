"""Text across the boundary with OpenImageIO's Python binding: file names in, error messages out.

The binding takes file names only as ``str`` it can encode as UTF-8 (not
``bytes``), and decodes its error messages as UTF-8.  A file name that is not
valid UTF-8 (on POSIX, a ``str`` holding surrogate escapes, as Python decodes
such names) and a hostile file that puts other bytes into an error message
would each end in a ``TypeError`` or ``UnicodeDecodeError`` from the binding.
Every call that hands OpenImageIO a path goes through :func:`oiio_path`, and
every error read back through :func:`oiio_error`, so both become one line.
"""

from __future__ import annotations

import os

import OpenImageIO as oiio

from leanbake.errors import BadInput

#: What :func:`oiio_error` returns for a message the binding cannot decode.
UNREADABLE_MESSAGE = "unreadable error message (not UTF-8)"


def oiio_path(path, error: type[Exception] = BadInput) -> str:
    """``path`` as the ``str`` OpenImageIO's binding accepts; ``error`` in one line if it has none.

    Parameters
    ----------
    path : str or Path
        The file to open or create.
    error : type
        The exception to raise for a name that is not valid UTF-8
        (:class:`~leanbake.errors.BadInput` for inputs,
        :class:`~leanbake.errors.OutputError` for outputs).

    Returns
    -------
    str
        ``str(path)``, unchanged; or, when that is not UTF-8, the same file's resolved name
        (``os.path.realpath``, as the kernel resolves ``..`` and symlinks) if that one is: a
        source named through a directory whose name is not UTF-8 (``OUT\\xff/exr/../../a.png``,
        a mixture's layer read from its manifest) is opened like any other.

    Raises
    ------
    error
        ``PATH: file name is not valid UTF-8; OpenImageIO cannot open it``, the
        name's undecodable bytes shown as ``\\xNN``, when neither name is UTF-8.
    """
    text = str(path)
    if _utf8(text):
        return text
    real = os.path.realpath(text)  # only here: the common name costs no lookups
    if _utf8(real):
        return real
    shown = os.fsencode(text).decode("utf-8", "backslashreplace")
    raise error(f"{shown}: file name is not valid UTF-8; OpenImageIO cannot open it")


def _utf8(name: str) -> bool:
    """Whether ``name`` (a ``str`` path, surrogate-escaped where its bytes are not UTF-8) is UTF-8."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def oiio_error(obj=None, default: str = "unknown error") -> str:
    """The last OpenImageIO error (of ``obj``, or the global one) as one line; never raises.

    Reading the error clears it, so this also serves to discard an expected one.

    Parameters
    ----------
    obj : object, optional
        An OpenImageIO ImageInput or ImageOutput; None for the global error.
    default : str
        What to return when there is no error ("" to test whether there is one).

    Returns
    -------
    str
        The message's last non-blank line; ``default`` when there is none;
        :data:`UNREADABLE_MESSAGE` when the binding cannot decode it.
    """
    try:
        msg = obj.geterror() if obj is not None else oiio.geterror()
    except (UnicodeDecodeError, TypeError, ValueError):
        return UNREADABLE_MESSAGE
    lines = [x.strip() for x in str(msg).splitlines() if x.strip()]
    return lines[-1] if lines else default
