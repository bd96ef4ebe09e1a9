"""`leanbake mix` and `leanbake combine`: bump layers.

Both take the shared bake options (``--format``, ``--normal-y``, ``--edge`` ...)
for the outputs and the defaults of every layer, plus per-layer overrides
``--kind-a``, ``--height-scale-a``, ``--input-normal-y-a`` (and ``-b``).
"""

from __future__ import annotations


import click

from leanbake.layers import mixture as layers_mod
from leanbake.core import precision
from leanbake.options import LAYER_FIELDS, OPTION_FIELDS
from leanbake.formats import manifest
from leanbake.cli.util import (INPUT_FILE, click_type, option_flag, option_help, bake_options, build_record_option,
                               check_name_option, command_lock, emit_json, json_option, no_lock_option,
                               parse_floats, quiet_option, resolve_options, user_errors)
from leanbake.errors import BadInput
from leanbake.progress import Progress

LAYER_LETTERS = ("a", "b")


def layer_options(fn):
    """Add ``--NAME-a`` / ``--NAME-b`` for every per-layer override and ``--name-a/-b``.

    Parameters
    ----------
    fn : callable
        The click command function.

    Returns
    -------
    callable
        ``fn`` with the options attached.
    """
    for letter in reversed(LAYER_LETTERS):
        fn = click.option(f"--name-{letter}", f"layer_name_{letter}",
                          help=f"Base name of layer {letter.upper()}'s LEAN pair [its file name].")(fn)
        for field in reversed(LAYER_FIELDS):
            flag = option_flag(field)
            fn = click.option(f"{flag}-{letter}", f"layer_{field}_{letter}", type=click_type(OPTION_FIELDS[field]),
                              help=f"Layer {letter.upper()}: {option_help(field)} (overrides {flag}).")(fn)
    return fn


def build_layers(paths, kwargs: dict) -> tuple[list[layers_mod.Layer], object, dict]:
    """Layers for ``paths`` with per-layer overrides popped from ``kwargs``.

    Returns (layers, shared options, preset extras).  Overrides for a third
    or later layer do not exist; they use the shared options.

    Parameters
    ----------
    paths : list of str
        Images or ``.lean.json`` manifests.
    kwargs : dict
        The command's keyword arguments; the layer and bake options are removed.

    Returns
    -------
    layers : list of Layer
    options : BakeOptions
        The shared options.
    extra : dict
        The preset's extra keys.
    """
    per_layer = []
    for letter in LAYER_LETTERS:
        over = {field: kwargs.pop(f"layer_{field}_{letter}") for field in LAYER_FIELDS}
        name = kwargs.pop(f"layer_name_{letter}")
        per_layer.append(({k: v for k, v in over.items() if v is not None}, name))
    options, extra = resolve_options(kwargs)
    out = []
    for i, path in enumerate(paths):
        over, name = per_layer[i] if i < len(per_layer) else ({}, None)
        if over and str(path).endswith(".lean.json"):
            raise BadInput(f"{path}: a manifest layer keeps the options it was baked with; "
                           f"drop the --*-{LAYER_LETTERS[i]} options")
        out.append(layers_mod.Layer(str(path), options.replace(**over), name))
    return out, options, extra


def check_names(name: str | None, kwargs: dict) -> None:
    """Exit 2 in one line unless --name and every --name-LETTER is a plain base name.

    Parameters
    ----------
    name : str or None
        The ``--name`` value.
    kwargs : dict
        The command's keyword arguments (read, not changed).

    Returns
    -------
    None
    """
    check_name_option("--name", name)
    for letter in LAYER_LETTERS:
        check_name_option(f"--name-{letter}", kwargs.get(f"layer_name_{letter}"))


def parse_weights(text: str, count: int | None = None) -> list[float]:
    """The ``--weights`` numbers, ``count`` of them when given; BadInput otherwise.

    Parameters
    ----------
    text : str
        Comma-separated finite numbers.
    count : int, optional
        How many are required.

    Returns
    -------
    list of float
    """
    weights = parse_floats(text, "--weights")
    if count is not None and len(weights) != count:
        raise BadInput(f"--weights {text!r}: {len(weights)} weights for {count} layers")
    return weights


def format_report(rep: dict) -> str:
    """The approximation-error table of :func:`leanbake.layers.mixture.approximation_error`.

    Parameters
    ----------
    rep : dict
        Its result.

    Returns
    -------
    str
        Lines of text; sigma_rel and peak_rel in percent.
    """
    t, u = rep["weights"]
    lines = [f"run-time approximation C ~ Bf Bg^T at weights t={t:g}, u={u:g}, shininess s={rep['shininess']:g}",
             f"metric: {rep['metric']}",
             f"{'level':>5} {'size':>11} {'sigma_rel':>10} {'peak_rel':>10} {'not PD':>7}"]
    for lv in rep["levels"]:
        size = f"{lv['width']}x{lv['height']}"
        lines.append(f"{lv['level']:>5} {size:>11} {100 * lv['sigma_rel']:>9.3f}% "
                     f"{100 * lv['peak_rel']:>9.3f}% {lv['not_pd_texels']:>7}")
    lines.append(f"largest: sigma_rel {100 * rep['max_sigma_rel']:.3f}%, peak_rel {100 * rep['max_peak_rel']:.3f}%")
    return "\n".join(lines)


@click.command()
@click.argument("a", type=INPUT_FILE)
@click.argument("b", type=INPUT_FILE)
@click.option("-o", "--outdir", type=click.Path(file_okay=False),
              help="Output directory (optional with --report: then nothing is written).")
@click.option("--name", help="Base name of the mixture [A_B_mix].")
@click.option("--report", is_flag=True, help="Print the approximation error per mip level (stdout).")
@click.option("--weights", "report_weights", default="1,1", show_default=True, metavar="T,U",
              help="Layer weights at which --report measures the approximation error.")
@click.option("--shininess", type=float, default=precision.DEFAULT_SHININESS, show_default=True, metavar="S",
              help="Reference shininess of the error metric (S = Sigma + I/s).")
@layer_options
@bake_options
@build_record_option
@no_lock_option
@quiet_option
@json_option
@user_errors
def mix(a, b, outdir, name, report, report_weights, shininess, build_record, no_lock, quiet, as_json, **kwargs):
    """Bake the mixture texture NAME.mix (cross terms of layers A and B) into OUTDIR.

    A and B are height or normal maps of one size, or .lean.json manifests of
    earlier bakes.  Images are baked to their own LEAN pairs too, which the
    mixture manifest NAME.mix.json links by path and sha256.
    """
    check_names(name, kwargs)
    lay, options, _extra = build_layers([a, b], kwargs)
    weights = tuple(parse_weights(report_weights, 2))
    precision.check_shininess_value(shininess, "--shininess")
    if outdir is None:
        if not report:
            raise click.UsageError("give -o OUTDIR (or --report to measure without writing)")
        rep = layers_mod.report(lay, options, weights=weights, shininess=shininess)
        result = {"ok": True, "approximation": rep}
    else:
        progress = Progress(quiet=quiet, json_lines=as_json)
        build = None if build_record is None else manifest.parse_build_record(build_record)
        with command_lock(outdir, no_lock):
            doc = layers_mod.mix(lay, outdir, options, name=name, shininess=shininess,
                                 report_weights=weights, progress=progress, build=build)
        progress.finish()
        rep = doc["approximation"]
        mpath = layers_mod.mix_manifest_path(outdir, doc["name"])
        result = {"ok": True, "manifest": str(mpath), "layers": [ly.get("manifest", {}).get("path")
                                                                  for ly in doc["layers"]],
                  "textures": [t["path"] for t in doc["textures"]], "approximation": rep}
        progress.message(f"leanbake: mixture -> {mpath} ({', '.join(t['path'] for t in doc['textures'])})")
    if as_json:
        emit_json(result)
    elif report:
        click.echo(format_report(rep))


@click.command()
@click.argument("inputs", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--weights", required=True, metavar="T,U[,...]", help="One weight per layer, e.g. 0.7,0.3.")
@click.option("-o", "--outdir", required=True, type=click.Path(file_okay=False), help="Output directory.")
@click.option("--name", help="Base name of the combined LEAN pair [A_B_combined].")
@layer_options
@bake_options
@build_record_option
@no_lock_option
@quiet_option
@json_option
@user_errors
def combine(inputs, weights, outdir, name, build_record, no_lock, quiet, as_json, **kwargs):
    """Bake one LEAN pair of the layered surface T*A + U*B (+ ...) into OUTDIR.

    For height maps this is the height field T*f + U*g; for normal maps the
    slopes add, b = T*bf + U*bg.  The manifest records sources and weights.
    """
    if len(inputs) < 2:
        raise click.UsageError("combine needs at least two inputs")
    check_names(name, kwargs)
    lay, options, _extra = build_layers(inputs, kwargs)
    w = parse_weights(weights, len(inputs))
    progress = Progress(quiet=quiet, json_lines=as_json)
    build = None if build_record is None else manifest.parse_build_record(build_record)
    with command_lock(outdir, no_lock):
        doc = layers_mod.combine(lay, w, outdir, options, name=name, progress=progress, build=build)
    progress.finish()
    progress.message(f"leanbake: combined -> {', '.join(t['path'] for t in doc['textures'])}")
    if as_json:
        emit_json({"ok": True, "name": doc["name"], "textures": [t["path"] for t in doc["textures"]],
                   "weights": w, "precision": doc["precision"]})
