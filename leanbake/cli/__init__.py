"""The ``leanbake`` command line: a thin click layer over the library.

Exit codes: 0 success; 1 bad input or failed bake (one line on stderr, no
traceback); 2 usage error (one line: click's errors are reformatted by :class:`OneLineErrors`);
69 the Dask cluster is unavailable (``build --scheduler``); 75 the output directory is locked and the command must not wait (build
``--no-wait``); 130 interrupted (SIGINT, SIGTERM or SIGHUP).  See ``docs/safety.md``.

Commands live here (bake, info) and in the modules named by :data:`LAZY_COMMANDS`, the one
list of them; a module is imported only when one of its commands runs (or help lists them),
so ``bake`` does not pay for the others' imports.
"""

from __future__ import annotations

import contextlib
import math
import sys
from pathlib import Path

import click

from leanbake import __version__, fileio
from leanbake.core import pipeline, precision
from leanbake.formats import info as info_mod, manifest
from leanbake.cli.util import (INPUT_FILE, bake_options, build_record_option, check_name_option, command_lock,
                               emit_json, fail, json_option, lost_report, no_lock_option, quiet_option, resolve_options,
                               usage_fail, user_errors)
from leanbake.errors import BadInput, LeanbakeError
from leanbake.progress import Progress


#: Command name -> the module (``leanbake.cli.<module>``) defining it, as a click command of
#: that name (the function named so, dashes as underscores).
LAZY_COMMANDS = {"mix": "layers", "combine": "layers", "plan": "scene", "build": "scene", "check": "scene",
                 "report": "report", "preview": "report", "shader": "shaders"}


class OneLineErrors(click.Group):
    """The command group, printing click's usage errors as one line (exit 2) instead of three, and
    importing the modules of :data:`LAZY_COMMANDS` only when their commands are asked for."""

    def list_commands(self, ctx):
        """Every command name, sorted (the lazy ones included, not imported)."""
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        """The command ``name``, importing its module first if it is a lazy one (None: no such command)."""
        if name in LAZY_COMMANDS and name not in self.commands:
            import importlib

            module = importlib.import_module(f"leanbake.cli.{LAZY_COMMANDS[name]}")
            self.add_command(getattr(module, name.replace("-", "_")), name)
        return super().get_command(ctx, name)

    def make_context(self, *args, **kwargs):
        """The group's context; its ``--help`` or ``--version`` refused by stdout is one line (:func:`reports_lost`)."""
        with reports_lost():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx):
        """Run the command; a subcommand's ``--help`` refused by stdout is one line (:func:`reports_lost`)."""
        with reports_lost():
            return super().invoke(ctx)

    def main(self, *args, **kwargs):
        """Run the command line; a :class:`click.UsageError` becomes ``leanbake: error: ...``.

        Returns
        -------
        NoReturn
            Exits with the command's status (2 for a usage error).
        """
        try:
            kwargs.pop("standalone_mode", None)
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click.exceptions.NoArgsIsHelpError as e:  # bare ``leanbake``: the help, as click shows it
            e.show()
            sys.exit(e.exit_code)
        except click.UsageError as e:
            usage_fail(e)
        except click.ClickException as e:
            fail(e.format_message(), code=e.exit_code)
        except click.exceptions.Abort:
            fail("aborted", code=130)
        sys.exit(rv if isinstance(rv, int) else 0)


@contextlib.contextmanager
def reports_lost():
    """Turn a write that stdout or stderr refused (:func:`~leanbake.cli.util.lost_report`) into its one line, exit 1.

    Click's own handling of a closed pipe exits 1 without a word; this runs inside it.

    Yields
    ------
    None
    """
    try:
        yield
    except OSError as e:
        lost = lost_report(e)
        if lost is None:
            raise
        fail(lost)


@click.group(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="leanbake")
def main():
    """Bake mipmapped 16-bit LEAN-mapping textures from height and normal maps."""


@main.command()
@click.argument("inputs", nargs=-1, required=True, type=INPUT_FILE)
@click.option("-o", "--outdir", required=True, type=click.Path(file_okay=False), help="Output directory.")
@click.option("--name", help="Output base name (one input only) [the input's file name].")
@bake_options
@click.option("--shininess", type=float, metavar="S",
              help="Shading exponent the map is for: fail if a written encoding cannot hold it "
                   "(max safe shininess, see the manifest's precision) [the preset's, else none].")
@click.option("--allow-unsafe", is_flag=True, help="With --shininess: warn instead of failing.")
@click.option("--precision", "precision_mode", default="global", show_default=True, metavar="MODE",
              help="What --shininess is checked against: global (Olano's eps_V), texel (the per-texel "
                   "minimum) or texel:p001 / texel:p01 / texel:p50 (a quantile over texels: at most "
                   "0.1% / 1% / 50% of texels may show quantization artifacts).")
@click.option("--tau", type=float, default=1.0, show_default=True,
              help="Tolerance of the per-texel criterion (manifest precision.<container>.tau).")
@click.option("--precision-map", type=click.Path(dir_okay=False), metavar="FILE.exr",
              help="Write s_max per texel of level 0 (safe in every written container; +inf: unbounded).")
@click.option("--precision-map-levels", is_flag=True, help="With --precision-map: every level, as a mip chain.")
@build_record_option
@no_lock_option
@quiet_option
@json_option
@user_errors
def bake(inputs, outdir, name, shininess, allow_unsafe, precision_mode, tau, precision_map,
         precision_map_levels, build_record, no_lock, quiet, as_json, **kwargs):
    """Bake each INPUT into OUTDIR as NAME.lean1/.lean2 (.exr, .dds) and NAME.lean.json."""
    if precision_mode not in precision.PRECISION_MODES:  # a usage error: exit 2, one line
        raise click.UsageError(f"--precision {precision_mode!r}: expected one of "
                               f"{', '.join(precision.PRECISION_MODES)}")
    if not (tau > 0 and math.isfinite(tau)):
        raise BadInput(f"--tau {tau:g}: must be a positive number")
    if precision_map:
        precision.check_precision_map_path(precision_map)
        if len(inputs) > 1:
            raise BadInput("--precision-map needs a single input")
    checks = {"precision_mode": precision_mode, "tau": tau, "precision_map": precision_map,
              "precision_map_levels": precision_map_levels}
    options, extra = resolve_options(kwargs)
    if shininess is None:
        shininess = extra.get("shininess")
    if name and len(inputs) > 1:
        raise click.UsageError("--name needs a single input")
    check_name_option("--name", name)
    if build_record is not None:
        if len(inputs) > 1:
            raise click.UsageError("--build-record needs a single input")
        build_record = manifest.parse_build_record(build_record)
    names = [name or pipeline.default_name(p) for p in inputs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise LeanbakeError(f"several inputs would write the same outputs: {', '.join(dupes)}; "
                            "bake them into different directories or use --name")
    for path in inputs:  # every input a regular file before the first is baked
        fileio.require_regular_file(path)
    progress = Progress(quiet=quiet, total=len(inputs), json_lines=as_json)
    with command_lock(outdir, no_lock):
        results = [_bake_one(path, n, outdir, options, progress, shininess, allow_unsafe, checks, build_record)
                   for path, n in zip(inputs, names)]
    progress.finish()
    if as_json:
        emit_json({"ok": True, "results": results})


def _bake_one(path, n, outdir, options, progress, shininess, allow_unsafe, checks: dict, build_record=None) -> dict:
    """Bake one input of ``leanbake bake``; returns its --json record.

    ``checks``: the precision keywords of :func:`leanbake.core.pipeline.bake`
    (``precision_mode``, ``tau``, ``precision_map``, ``precision_map_levels``).
    """
    doc = pipeline.bake(path, outdir, options, name=n, progress=progress, build=build_record,
                        shininess=shininess, allow_unsafe=allow_unsafe, **checks)
    progress.advance()
    shading = doc.get("shininess")
    if shading and shading["unsafe"]:  # a warning is shown even with --quiet
        progress.warning(f"{path}: " + (shading.get("message") or precision.shininess_message(
            shading["requested"], shading["max_safe"], shading["unsafe"])))
    elif shading and "message" in shading:
        progress.message(f"leanbake: {path}: {shading['message']}")
    clamped = doc["stats"]["clamped_texels"]
    note = f"; {clamped} steep texels clamped to n.z = 0.01" if clamped else ""
    progress.message(f"leanbake: {path} ({doc['source']['kind']}{note}) -> "
                     f"{', '.join(t['path'] for t in doc['textures'])}")
    return summary(outdir, doc)


def summary(outdir, doc: dict) -> dict:
    """The --json record of one bake.

    Parameters
    ----------
    outdir : str or Path
        The output directory.
    doc : dict
        The bake's manifest.

    Returns
    -------
    dict
        ``name``, ``kind``, ``source``, ``manifest``, ``textures``,
        ``clamped_texels``, ``precision`` (and ``shininess``).
    """
    return {
        "name": doc["name"], "kind": doc["source"]["kind"],
        "source": doc["source"]["path"],
        "manifest": str(pipeline.manifest_path(outdir, doc["name"])),
        "textures": [str(Path(outdir) / t["path"]) for t in doc["textures"]],
        "clamped_texels": doc["stats"]["clamped_texels"],
        "precision": doc["precision"],
        **({"shininess": doc["shininess"]} if "shininess" in doc else {}),
    }


@main.command()
@click.argument("file", type=INPUT_FILE)
@json_option
@user_errors
def info(file, as_json):
    """Show the header, levels and channels of a leanbake EXR, DDS or manifest."""
    doc = info_mod.describe_file(file)
    if as_json:
        emit_json(doc)
    else:
        click.echo(info_mod.format_text(doc))

