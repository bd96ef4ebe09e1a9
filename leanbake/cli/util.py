"""Shared pieces of the command line: error handling, common options, JSON output.

Every command module (``leanbake.cli`` and its ``layers``, ``scene``, ``report``, ``shaders``)
uses these so that all commands behave alike: one-line errors with exit
status 1, ``--quiet`` and ``--json``, and the same bake options.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import signal
import sys
from pathlib import Path

import click

from leanbake.scene import presets
from leanbake import fileio
from leanbake.errors import INTERRUPT_SIGNALS, INTERRUPTED, BadInput, LeanbakeError, StdoutClosed, handled_interrupts
from leanbake.options import OPTION_FIELDS, BakeOptions

#: The click type of every parameter naming a file a command reads.  Click checks nothing
#: (its ``dir_okay=False`` would refuse a directory as a usage error, exit 2): the command
#: refuses a directory, FIFO or device itself (:func:`leanbake.fileio.require_regular_file`,
#: one line, exit 1), the same way for a file given on the command line and one a scene names.
INPUT_FILE = click.Path()


def parse_floats(text: str, what: str, example: str = "0.7,0.3") -> list[float]:
    """Finite numbers separated by commas (empty items ignored), or BadInput naming ``what``.

    Parameters
    ----------
    text : str
        E.g. ``0.7,0.3``.
    what : str
        The option, for the message.
    example : str
        An example for the message.

    Returns
    -------
    list of float
    """
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"{what} {text!r}: expected numbers separated by commas, e.g. {example}") from None
    if not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{what} {text!r}: values must be finite")
    return vals


def emit_json(doc) -> None:
    """Print ``doc`` on stdout as indented JSON (no NaN or infinity).

    Parameters
    ----------
    doc : object
        A JSON-serialisable value.

    Returns
    -------
    None
    """
    click.echo(json.dumps(doc, indent=2, allow_nan=False))


def _on_interrupt(signum, frame):
    raise KeyboardInterrupt


def lock_wait_message(lock) -> None:
    """Say (even with --quiet, so a wait never looks like a hang) that we wait for another writer.

    Parameters
    ----------
    lock : str or Path
        The lock file held by the other process.

    Returns
    -------
    None
    """
    click.echo(f"leanbake: waiting for another leanbake process writing {Path(lock).parent} "
               f"(it holds {lock}); Ctrl-C to give up", err=True)


no_lock_option = click.option(
    "--no-lock", is_flag=True,
    help="Do not take OUTDIR's lock. For the jobs of `leanbake plan --jobs`, which a farm runs at once "
         "into one directory, each writing files no other job writes.")


def command_lock(outdir, no_lock: bool = False):
    """OUTDIR's lock for one writing command (:func:`leanbake.fileio.output_lock`), or none (``--no-lock``).

    Parameters
    ----------
    outdir : str or Path
        The output directory.
    no_lock : bool
        Take no lock.

    Returns
    -------
    contextlib.AbstractContextManager
        Holds the lock while entered.
    """
    from leanbake import fileio
    return contextlib.nullcontext() if no_lock else fileio.output_lock(outdir, on_wait=lock_wait_message)


def _interrupted(as_json: bool):
    """Exit 130 after an interrupt: one line, and no later signal can change the exit."""
    for sig in INTERRUPT_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    # the line first, each stream on its own: a terminal that hung up (SIGHUP) or a closed
    # stdout cannot be written, and must not cost the other stream its line
    with contextlib.suppress(OSError, ValueError):
        click.echo(json.dumps({"error": INTERRUPTED}) if as_json else f"leanbake: {INTERRUPTED}", err=True)
        sys.stderr.flush()
    if as_json:
        with contextlib.suppress(OSError, ValueError):
            emit_json({"ok": False, "error": INTERRUPTED})
            sys.stdout.flush()
    os._exit(130)  # not sys.exit: interpreter shutdown must not wait on anything


def user_errors(fn=None, *, code: int = 1, internal: bool = False):
    """Turn user-facing failures into one stderr line and their exit status.

    Exit status: ``code`` (1) for a :class:`LeanbakeError` (or its
    ``exit_code``, e.g. 75 when the output directory is locked and the command
    must not wait), an OSError or a MemoryError (an allocation that failed), 130 for an interrupt (SIGINT, SIGTERM or SIGHUP).  ``internal=True``
    also turns an unexpected exception into one line with status ``code``, for
    commands (``check``) whose exit status must keep its documented meaning
    whatever happens.

    Parameters
    ----------
    fn : callable, optional
        The command function (None: used as ``@user_errors(code=...)``).
    code : int
        Exit status of a failure.
    internal : bool
        Also catch unexpected exceptions.

    Returns
    -------
    callable
        The wrapped command (or a decorator, without ``fn``).
    """
    if fn is None:
        return functools.partial(user_errors, code=code, internal=internal)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        for sig in handled_interrupts():  # unwind: staged files are removed
            signal.signal(sig, _on_interrupt)
        as_json = kwargs.get("as_json", False)
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            _interrupted(as_json)
        except LeanbakeError as e:
            fail(str(e), as_json, getattr(e, "exit_code", code))
        except OSError as e:
            lost = lost_report(e)
            if lost:  # stdout or stderr refused it: no JSON error is printed after it
                fail(lost, as_json, code, json_result=False)
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            fail(f"{where}{e.strerror or e}", as_json, code)
        except MemoryError as e:  # an allocation past the machine's memory (numpy names its size)
            fail(f"out of memory: {str(e) or 'an allocation failed'}", as_json, code)
        except click.UsageError as e:  # one line, exit 2; in JSON with --json
            usage_fail(e, as_json)
        except (click.exceptions.Exit, click.ClickException):
            raise
        except Exception as e:
            if not internal:
                raise
            fail(f"internal error: {type(e).__name__}: {e}", as_json, code)
    return wrapper


def lost_report(e: OSError) -> str | None:
    """The one line for a report that stdout or stderr refused, or None for any other OSError.

    Refused: stdout or stderr is a pipe whose reader has gone (:func:`std_pipe_closed`), or the
    caller closed stdout (``>&-``: :class:`~leanbake.errors.StdoutClosed`).

    Parameters
    ----------
    e : OSError
        The error a write (or anything else) raised.

    Returns
    -------
    str or None
    """
    whole = "the rest of the report was not printed (outputs are written only whole: each is complete or untouched)"
    if isinstance(e, StdoutClosed):
        return f"standard output is closed: {whole}"
    if isinstance(e, BrokenPipeError) and std_pipe_closed():  # whoever read them stopped
        return f"standard output or error is a closed pipe: {whole}"
    return None


def std_pipe_closed() -> bool:
    """Whether stdout or stderr is a pipe whose reader has gone (so a write fails with EPIPE).

    Asked of the descriptors themselves (``poll`` with no wait: the write end of a pipe
    without readers reports POLLERR), so a broken pipe elsewhere (a worker's connection)
    is not mistaken for them.

    Returns
    -------
    bool
    """
    import select

    poller = select.poll()
    for fd in (1, 2):
        poller.register(fd, select.POLLOUT)
    return any(events & select.POLLERR for _, events in poller.poll(0))


def error_line(message: str, as_json: bool = False) -> str:
    """The stderr line of a failure: ``leanbake: error: MESSAGE``, or ``{"error": MESSAGE}`` with ``--json``.

    Parameters
    ----------
    message : str
        One line (:func:`fail` collapses its whitespace).
    as_json : bool
        A JSON object, as every stderr line of a ``--json`` run is.

    Returns
    -------
    str
    """
    return json.dumps({"error": message}) if as_json else f"leanbake: error: {message}"


def fail(message: str, as_json: bool = False, code: int = 1, *, json_result: bool = True):
    """Print ``message`` as one stderr line (:func:`error_line`) and, with ``as_json``, a JSON error on stdout; exit.

    Parameters
    ----------
    message : str
        Whitespace is collapsed to one line.
    as_json : bool
        The stderr line as JSON, and ``{"ok": false, "error": ...}`` on stdout.
    code : int
        Exit status.
    json_result : bool
        With ``as_json``, print the JSON error on stdout (False: stdout is what failed).

    Returns
    -------
    NoReturn
        Raises SystemExit.
    """
    message = " ".join(message.split())  # always one line
    # the line first: stdout may be the stream that failed; a stream that cannot take its
    # line (a closed pipe) does not change the exit status
    with contextlib.suppress(OSError):
        click.echo(error_line(message, as_json), err=True)
    if as_json and json_result:
        with contextlib.suppress(OSError):
            emit_json({"ok": False, "error": message})
    sys.exit(code)


def usage_fail(e: click.UsageError, as_json: bool = False):
    """A usage error as one line (click's own UsageError prints three), exit status 2.

    Parameters
    ----------
    e : click.UsageError
        The problem, found while parsing the command line or in a command's body.
    as_json : bool
        ``--json`` was given (known only in a command's body): a JSON line and result, as :func:`fail`.

    Returns
    -------
    NoReturn
        Raises SystemExit(2).
    """
    ctx = e.ctx or click.get_current_context(silent=True)  # raised in a command's body: that command's
    where = ctx.command_path if ctx is not None else "leanbake"
    fail(f"{e.format_message()} (see {where} --help)", as_json, code=2)


def check_name_option(option: str, value: str | None) -> None:
    """Raise a :class:`click.UsageError` (exit 2, one line) unless an output base-name option is a plain base name.

    Parameters
    ----------
    option : str
        The flag, for the message.
    value : str or None
        Its value (None: not given, nothing checked).

    Returns
    -------
    None
    """
    if value is None:
        return
    why = fileio.base_name_problem(value)
    if why:
        raise click.UsageError(f"{option} {value!r} {why}")


quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress on stderr.")
build_record_option = click.option(
    "--build-record", metavar="key=SHA256,scene=S,material=M,target=T",
    help="Store this build record in the manifest, as a scene build does (`leanbake plan --jobs` writes it).")
json_option = click.option("--json", "as_json", is_flag=True,
                           help="Machine-readable result on stdout, progress as JSON lines on stderr.")


def option_flag(name: str) -> str:
    """The command-line flag of a bake option: ``--height-scale``, ``--format``.

    Parameters
    ----------
    name : str
        A :class:`~leanbake.options.BakeOptions` field.

    Returns
    -------
    str
    """
    return OPTION_FIELDS[name].metadata["flag"] or "--" + name.replace("_", "-")


def click_type(f):
    """The click parameter type of a :class:`~leanbake.options.BakeOptions` field.

    Parameters
    ----------
    f : dataclasses.Field
        The field.

    Returns
    -------
    click.Choice, type
        A choice of its values, ``float`` or ``str``.
    """
    meta = f.metadata
    if meta["choices"] is not None and f.name != "formats":
        return click.Choice(meta["choices"])
    return float if isinstance(f.default, float) or f.name == "bake_roughness" else str


def option_help(name: str) -> str:
    """A bake option's help text with its default in brackets.

    Parameters
    ----------
    name : str
        A :class:`~leanbake.options.BakeOptions` field.

    Returns
    -------
    str
    """
    f = OPTION_FIELDS[name]
    default = f.default
    shown = (",".join(default) or "none") if isinstance(default, tuple) else ("none" if default is None else f"{default:g}"
                                                                  if isinstance(default, float) else default)
    return f"{f.metadata['help']} [{shown}]"


def bake_options(fn):
    """The options shared by every command that bakes (bake, mix, combine, report, preview).

    One flag per :class:`~leanbake.options.BakeOptions` field, with the
    field's help, choices and default; plus ``--preset``.

    Parameters
    ----------
    fn : callable
        The click command function.

    Returns
    -------
    callable
        ``fn`` with the options attached.
    """
    for name, f in reversed(OPTION_FIELDS.items()):
        fn = click.option(option_flag(name), name, type=click_type(f), metavar=f.metadata["metavar"],
                          help=option_help(name))(fn)
    return click.option("--preset", help=f"Preset name ({', '.join(presets.available())}) "
                                         "or a .toml path [default].")(fn)


def options_argv(options: BakeOptions) -> list[str]:
    """Flags that make :func:`resolve_options` (with the default preset) give exactly ``options``.

    Fields that are None or empty (no input Y convention, no baked roughness,
    no shaders) are the defaults too, and are left out; floats are written
    with ``repr``, which reads back to the same double.

    Parameters
    ----------
    options : BakeOptions
        The options to reproduce.

    Returns
    -------
    list of str
        Flag and value pairs.
    """
    argv = []
    for name in OPTION_FIELDS:
        v = getattr(options, name)
        if v is None or v == ():
            continue
        text = ",".join(v) if isinstance(v, tuple) else repr(v) if isinstance(v, float) else str(v)
        argv += [option_flag(name), text]
    return argv


def resolve_options(kwargs: dict) -> tuple[BakeOptions, dict]:
    """Pop the bake options out of a command's kwargs: defaults < preset < flags.

    Parameters
    ----------
    kwargs : dict
        The command's keyword arguments; the bake options and ``preset`` are removed.

    Returns
    -------
    options : BakeOptions
    extra : dict
        The preset's extra keys (``shininess``).
    """
    preset = kwargs.pop("preset", None)
    given = {}
    for n in OPTION_FIELDS:
        v = kwargs.pop(n, None)
        if v is not None:
            given[n] = v
    for n, v in list(given.items()):  # list options (formats, shaders) are comma-separated on the command line
        if isinstance(OPTION_FIELDS[n].default, tuple) and isinstance(v, str):
            given[n] = tuple(x.strip() for x in v.split(",") if x.strip())
    return presets.resolve(preset or "default", given)
