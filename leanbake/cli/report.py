"""`leanbake report` and `leanbake preview`: error against run time."""

from __future__ import annotations

from pathlib import Path

import click

from leanbake.core import pipeline, precision
from leanbake.cli.util import (INPUT_FILE, bake_options, emit_json, json_option, parse_floats, quiet_option,
                               resolve_options, user_errors)
from leanbake.errors import BadInput
from leanbake.progress import Progress

#: The exponents a report evaluates when none are given: the default and a sharp one.
REPORT_SHININESS = (precision.DEFAULT_SHININESS, 10 * precision.DEFAULT_SHININESS)


def _shininess(values, extra: dict) -> list[float]:
    vals = list(values) or ([extra["shininess"]] if "shininess" in extra else list(REPORT_SHININESS))
    return [precision.check_shininess_value(s, "--shininess") for s in vals]


def _floats(text: str, what: str, count: int) -> list[float]:
    vals = parse_floats(text, what, ",".join(["1"] * count))
    if len(vals) != count:
        raise BadInput(f"{what} {text!r}: expected {count} values, got {len(vals)}")
    return vals


def _size(text: str, what: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.strip().isdigit() or not h.strip().isdigit():
        raise BadInput(f"{what} {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 1024x1024")
    return int(w), int(h)


def load_surfaces(inputs, options, height_scales: str | None, layer_pairs, layer_weights: str):
    """Surfaces for the report: one per input, plus one per ``--layer A B`` pair.

    Parameters
    ----------
    inputs : list of str
        Height or normal maps.
    options : BakeOptions
        Decode options.
    height_scales : str or None
        Comma-separated height scale per input.
    layer_pairs : list of (str, str)
        ``--layer`` pairs (inputs or other files).
    layer_weights : str
        ``t,u`` of the layered surfaces.

    Returns
    -------
    list of Surface
        (H, W, 2) texel-space slopes each.
    """
    from leanbake.evaluation import techniques

    scales = _floats(height_scales, "--height-scales", len(inputs)) if height_scales else None
    surfaces, by_key = [], {}
    for i, path in enumerate(inputs):
        opt = options.replace(height_scale=scales[i]) if scales else options
        src = pipeline.load_source(path, opt, ".")
        name = pipeline.default_name(path)
        surfaces.append(techniques.Surface(name, src.slopes.b))
        for key in (path, str(Path(path).resolve()), name):
            by_key.setdefault(key, surfaces[-1])
    t, u = _floats(layer_weights, "--layer-weights", 2)
    for a, b in layer_pairs:
        found = []
        for p in (a, b):
            s = by_key.get(p) or by_key.get(str(Path(p).resolve()))
            if s is None:
                raise BadInput(f"--layer {a} {b}: {p} is not one of the INPUTs")
            found.append(s)
        surfaces.append(techniques.layered(f"{found[0].name}+{found[1].name}", found[0].b, found[1].b, t, u))
    return surfaces


@click.command()
@click.argument("inputs", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--shininess", "-s", type=float, multiple=True,
              help="Blinn-Phong exponent(s) to evaluate; repeat for several [preset's, else 1000 and 10000].")
@click.option("-o", "--outdir", type=click.Path(file_okay=False),
              help="Write report.json, report.csv, report.md, error_vs_cost.png, error_vs_level.png here.")
@click.option("--height-scales", metavar="LIST", help="One height scale per INPUT (overrides --height-scale).")
@click.option("--layer", "layer_pairs", nargs=2, multiple=True, metavar="A B",
              help="Also evaluate the layered surface t*A + u*B (A, B among the INPUTs); repeatable.")
@click.option("--layer-weights", default="1,1", show_default=True, metavar="T,U", help="Layer weights t, u.")
@click.option("--points", type=int, default=48, show_default=True,
              help="Half-vectors per texel to start with (whole groups of 12, at least 2 groups).")
@click.option("--max-points", type=int, default=1536, show_default=True,
              help="Cap on half-vectors per texel while converging.")
@click.option("--ci-target", type=float, default=0.03, show_default=True,
              help="Grow the sample until every coarse figure's 95% confidence half-width is at most "
                   "this fraction of its value (or a cap is hit: a warning names the figure).")
@click.option("--max-rounds", type=int, default=6, show_default=True,
              help="Cap on growth rounds (each doubles texels or half-vectors of the levels behind "
                   "an unconverged figure).")
@click.option("--max-texels", type=int, default=256, show_default=True,
              help="Texels drawn per mip level to start with (random, seeded).")
@click.option("--footprint-budget", type=int, default=1 << 18, show_default=True,
              help="Base texels covered per level to start with (ground-truth work).")
@click.option("--shade-pixels", type=click.IntRange(min=1024), default=1 << 18, show_default=True,
              help="(texel, half-vector) pairs timed for the shading cost (memory and work limits: "
                   "docs/evaluation.md).")
@click.option("--repeats", type=int, default=7, show_default=True,
              help="Timed runs of each reference shader after a warm-up (median and IQR reported).")
@click.option("--gpu-timing", default="auto", show_default=True, metavar="[auto|on|off]",
              help="Time each technique's real shader with GL timer queries: auto = only on an EGL device "
                   "that is not a CPU rasterizer (llvmpipe...), else the report says why not; on = on any "
                   "EGL device (fails without one or without timer queries); off.")
@click.option("--gpu-size", default="1024x1024", show_default=True, metavar="WxH",
              help="Pixels shaded per timed GPU draw.")
@click.option("--gpu-repeats", type=int, default=7, show_default=True,
              help="Timed GPU draws per technique and encoding after a warm-up (at least 7).")
@bake_options
@quiet_option
@json_option
@user_errors
def report(inputs, shininess, outdir, height_scales, layer_pairs, layer_weights, points, max_points, ci_target,
           max_rounds, max_texels, footprint_budget, shade_pixels, repeats, gpu_timing, gpu_size, gpu_repeats,
           quiet, as_json, **kwargs):
    """Error of every technique and encoding against a supersampled ground truth.

    Techniques: plain normal map, Toksvig, vMF roughness, CLEAN, LEAN (and for
    --layer pairs: per-frame generation, mixture exact, mixture approximate).
    Encodings: EXR half, EXR float, DDS unorm16, DDS float16.  Every error
    figure carries its 95% confidence half-width.  The Markdown table goes to
    stdout (the JSON document with --json).  The container and pixel-format
    options of `bake` are ignored: every encoding is evaluated.  Figures that
    miss --ci-target at the caps are named in warnings on stderr (also with --quiet).
    """
    from leanbake.evaluation import gputime
    from leanbake.evaluation import report as report_mod

    if gpu_timing not in gputime.MODES:
        raise click.UsageError(f"--gpu-timing {gpu_timing!r}: expected one of {', '.join(gputime.MODES)}")
    viewport = _size(gpu_size, "--gpu-size")
    for value, name in ((points, "--points"), (max_points, "--max-points"), (max_texels, "--max-texels"),
                        (footprint_budget, "--footprint-budget"), (repeats, "--repeats")):
        if value <= 0:
            raise BadInput(f"{name} {value}: must be a positive integer")
    if max_rounds < 0:
        raise BadInput(f"--max-rounds {max_rounds}: must be 0 or more")
    if not (0 < ci_target < 1):
        raise BadInput(f"--ci-target {ci_target:g}: must be a fraction in (0, 1)")
    from leanbake.evaluation import timing
    timing.check_shade_options(shade_pixels, repeats)  # the sample's own limits need the maps' sizes: run()
    options, extra = resolve_options(kwargs)
    svals = _shininess(shininess, extra)
    surfaces = load_surfaces(inputs, options, height_scales, layer_pairs, layer_weights)
    progress = Progress(quiet=quiet, total=len(surfaces), json_lines=as_json)
    doc = report_mod.run(surfaces, svals, options, points=points, max_points=max_points, ci_target=ci_target,
                         max_rounds=max_rounds, max_texels=max_texels, footprint_budget=footprint_budget,
                         shade_pixels=shade_pixels, repeats=repeats, gpu_timing=gpu_timing,
                         gpu_viewport=viewport, gpu_repeats=gpu_repeats, progress=progress)
    progress.finish()
    for line in doc["warnings"]:  # shown even with --quiet
        progress.warning(line)
    if outdir:
        written = report_mod.write_outputs(doc, outdir)
        progress.message("leanbake: wrote " + ", ".join(written))
    if as_json:
        emit_json({"ok": True, **doc})
    else:
        click.echo(report_mod.markdown(doc), nl=False)


@click.command()
@click.argument("input_path", metavar="INPUT", type=INPUT_FILE)
@click.option("--shininess", "-s", type=float, help="Blinn-Phong exponent [preset's, else 1000].")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output PNG.")
@click.option("--width", type=click.IntRange(16, 4096), default=320, show_default=True, help="Panel width.")
@click.option("--height", type=click.IntRange(16, 4096), default=200, show_default=True, help="Panel height.")
@click.option("--supersample", type=click.IntRange(1, 64), default=8, show_default=True,
              help="Ground truth: n x n sub-samples per pixel.")
@click.option("--gpu", is_flag=True,
              help="Shade on the GPU (OpenGL on EGL) through the generated GLSL instead of numpy.")
@click.option("--precision-map", type=INPUT_FILE, metavar="FILE.exr",
              help="Overlay a `bake --precision-map` of INPUT: texels with s_max < s in red on the LEAN panel.")
@bake_options
@quiet_option
@json_option
@user_errors
def preview(input_path, shininess, output, width, height, supersample, gpu, precision_map, quiet,
            as_json, **kwargs):
    """Render a receding plane: plain normal map, Toksvig, LEAN and the ground truth side by side."""
    from leanbake.evaluation import techniques
    from leanbake.evaluation import preview as preview_mod

    preview_mod.check_size(width, height, supersample)
    options, extra = resolve_options(kwargs)
    s = _shininess([shininess] if shininess is not None else [], extra if "shininess" in extra
                   else {"shininess": precision.DEFAULT_SHININESS})[0]
    progress = Progress(quiet=quiet, json_lines=as_json)
    progress.step(f"reading {input_path}")
    src = pipeline.load_source(input_path, options, ".")
    surface = techniques.Surface(pipeline.default_name(input_path), src.slopes.b)
    progress.step(f"rendering {width}x{height} x 4 panels at s = {s:g}{' on the GPU' if gpu else ''}")
    result = preview_mod.preview(surface, s, options, output, width=width, height=height,
                                 supersample=supersample, gpu=gpu, precision_map=precision_map,
                                 source=input_path)
    progress.finish()
    for line in result["warnings"]:  # shown even with --quiet
        progress.warning(line)
    ci = result["rmse_vs_truth_ci95"]
    errs = ", ".join(f"{k} {preview_mod.describe_figure({'value': v, 'ci95': ci[k]})}"
                     for k, v in result["rmse_vs_truth"].items())
    progress.message(f"leanbake: wrote {output} (relative RMS error vs ground truth: {errs})")
    if as_json:
        emit_json({"ok": True, **result})
