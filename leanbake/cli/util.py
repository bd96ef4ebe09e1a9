"""Shared pieces of the command line: error handling, common options, JSON output.

Every command module (``cli``, ``cli_layers``, ``cli_scene``, ``cli_report``)
uses these so that all commands behave alike: one-line errors with exit
status 1, ``--quiet`` and ``--json``, and the same bake options.
"""

from __future__ import annotations

import functools
import json
import math
import signal
import sys

import click

from leanbake.scene import presets
from leanbake.errors import BadInput, LeanbakeError
from leanbake.options import OPTION_FIELDS, BakeOptions


def parse_floats(text: str, what: str, example: str = "0.7,0.3") -> list[float]:
    """Finite numbers separated by commas (empty items ignored), or BadInput naming ``what``."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"{what} {text!r}: expected numbers separated by commas, e.g. {example}") from None
    if not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{what} {text!r}: values must be finite")
    return vals


def emit_json(doc) -> None:
    click.echo(json.dumps(doc, indent=2, allow_nan=False))


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


def user_errors(fn):
    """Turn user-facing failures into one stderr line and exit status 1."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        signal.signal(signal.SIGTERM, _on_sigterm)
        try:
            return fn(*args, **kwargs)
        except LeanbakeError as e:
            fail(str(e), kwargs.get("as_json", False))
        except OSError as e:
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            fail(f"{where}{e.strerror or e}", kwargs.get("as_json", False))
        except KeyboardInterrupt:
            click.echo("leanbake: interrupted; earlier outputs are untouched", err=True)
            sys.exit(130)
    return wrapper


def fail(message: str, as_json: bool = False, code: int = 1):
    message = " ".join(message.split())  # always one line
    if as_json:
        emit_json({"ok": False, "error": message})
    click.echo(f"leanbake: error: {message}", err=True)
    sys.exit(code)


quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress on stderr.")
json_option = click.option("--json", "as_json", is_flag=True, help="Machine-readable result on stdout.")


def option_flag(name: str) -> str:
    """The command-line flag of a bake option: ``--height-scale``, ``--format``."""
    return OPTION_FIELDS[name].metadata["flag"] or "--" + name.replace("_", "-")


def click_type(f):
    meta = f.metadata
    if meta["choices"] is not None and f.name != "formats":
        return click.Choice(meta["choices"])
    return float if isinstance(f.default, float) or f.name == "bake_roughness" else str


def option_help(name: str) -> str:
    """A bake option's help text with its default in brackets."""
    f = OPTION_FIELDS[name]
    default = f.default
    shown = ",".join(default) if isinstance(default, tuple) else ("none" if default is None else f"{default:g}"
                                                                  if isinstance(default, float) else default)
    return f"{f.metadata['help']} [{shown}]"


def bake_options(fn):
    """The options shared by every command that bakes (bake, mix, combine, report, preview).

    One flag per :class:`~leanbake.options.BakeOptions` field, with the
    field's help, choices and default; plus ``--preset``.
    """
    for name, f in reversed(OPTION_FIELDS.items()):
        fn = click.option(option_flag(name), name, type=click_type(f), metavar=f.metadata["metavar"],
                          help=option_help(name))(fn)
    return click.option("--preset", help=f"Preset name ({', '.join(presets.available())}) "
                                         "or a .toml path [default].")(fn)


def resolve_options(kwargs: dict) -> tuple[BakeOptions, dict]:
    """Pop the bake options out of a command's kwargs: defaults < preset < flags."""
    preset = kwargs.pop("preset", None)
    given = {}
    for n in OPTION_FIELDS:
        v = kwargs.pop(n, None)
        if v is not None:
            given[n] = v
    if "formats" in given:
        given["formats"] = tuple(f.strip() for f in given["formats"].split(",") if f.strip())
    return presets.resolve(preset or "default", given)
