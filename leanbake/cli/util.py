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

from leanbake.core import bake as bake_mod
from leanbake.core import inputs
from leanbake.core import maths
from leanbake.scene import presets
from leanbake.errors import BadInput, LeanbakeError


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


def bake_options(fn):
    """The options shared by every command that bakes (bake, mix, combine)."""
    opts = [
        click.option("--preset", help="Preset name (default, unreal, unity, godot) or a .toml path."),
        click.option("--kind", type=click.Choice(inputs.KINDS),
                     help="Input kind [auto: 1 channel or grey RGB = height, else normal]."),
        click.option("--normal-y", type=click.Choice(maths.NORMAL_Y),
                     help="Tangent-space Y of inputs and outputs: gl = +Y up, dx = -Y [gl]."),
        click.option("--input-normal-y", type=click.Choice(maths.NORMAL_Y),
                     help="Y convention of input normal maps when it differs from --normal-y."),
        click.option("--height-scale", type=float, help="Texels per stored height unit [1]."),
        click.option("--slope-filter", type=click.Choice(maths.SLOPE_FILTERS),
                     help="Height-map derivative [central]."),
        click.option("--edge", type=click.Choice(maths.EDGE_MODES), help="Edge mode for slopes and mips [wrap]."),
        click.option("--mip-filter", type=click.Choice(maths.MIP_FILTERS), help="Non-negative mip filter [box]."),
        click.option("--bake-roughness", type=float, metavar="S",
                     help="Add 1/S to M.xx and M.yy (default: not baked)."),
        click.option("--exr-type", type=click.Choice(bake_mod.EXR_TYPES), help="EXR pixel type [half]."),
        click.option("--dds-format", type=click.Choice(tuple(bake_mod.DDS_FORMATS)),
                     help="DDS pixel format: DXGI 11, 13 or 10 [unorm16]."),
        click.option("--format", "formats", metavar="LIST", help="Containers to write: exr,dds [both]."),
        click.option("--max-clamped", type=float, metavar="FRACTION",
                     help="Fail when more texels than this are clamped to n.z = 0.01 [0.01]."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


def resolve_options(kwargs: dict) -> tuple[bake_mod.BakeOptions, dict]:
    """Pop the bake options out of a command's kwargs: defaults < preset < flags."""
    names = ["kind", "normal_y", "input_normal_y", "height_scale", "slope_filter", "edge", "mip_filter",
             "bake_roughness", "exr_type", "dds_format", "formats", "max_clamped"]
    preset = kwargs.pop("preset", None)
    given = {}
    for n in names:
        v = kwargs.pop(n, None)
        if v is not None:
            given[n] = v
    if "formats" in given:
        given["formats"] = tuple(f.strip() for f in given["formats"].split(",") if f.strip())
    return presets.resolve(preset or "default", given)
