"""``leanbake report``: error against cost for every technique and encoding.

:func:`run` evaluates surfaces (see :mod:`leanbake.evaluation.evaluate`) and returns a
JSON-ready document; :func:`markdown`, :func:`write_csv` and
:func:`write_plots` render it.  Metric definitions: :mod:`leanbake.evaluation.metrics`
and :mod:`leanbake.evaluation.confidence`.
Every error figure ``X`` comes with ``X_ci95``, the half-width of its 95%
confidence interval from the random sampling of texels and half-vectors.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from leanbake import __version__
from leanbake.errors import BadInput
from leanbake.fileio import OutputSet
from leanbake.evaluation import (confidence, costs, evaluate, gputime, precision_check, sampling, techniques,
                                 timing)
from leanbake.evaluation.evaluate import REPORT_FORMATS
from leanbake.formats import registry

METRICS = {
    "lobe": "relative L2 error ||D - G|| / ||G|| of the specular lobe D (1/sr, with the 1/h.z^4 "
            "Jacobian) against the ground truth G, with the measure 2/3 uniform by area over the 3-sigma "
            "ellipse of the footprint's exact slope distribution and 1/3 the footprint's base-texel slopes "
            "by filter weight; estimated from importance-weighted half-vectors drawn at random per texel in "
            "groups of 12 (8 for the ellipse: 6 uniform, stratified in r^2 and angle, 2 near base slopes; "
            "4 base slopes: 2 by filter weight among the texels with (1 + |b|^2)^4 at most its weighted mean, "
            "2 by weight x (1 + |b|^2)^4 among the others; importance weights keep the sums unbiased); "
            "per texel a jackknife over the groups; lobe_rmse = RMS over the texels of a level (drawn at "
            "random), lobe_worst = the largest",
    "mean": "first-moment error: Mahalanobis distance of the lobe centre from the footprint's exact mean "
            "slope, in units of the true lobe's standard deviation (true S = Sigma + I/s); RMS per level",
    "cov": "second-moment error: ||S' - S||_F / ||S||_F, technique's shading covariance S' vs the "
           "exact S = Sigma + I/s; RMS per level",
    "overall": "mean over mip levels 1..last of the per-level value",
    "coarse": f"mean over levels whose texels cover >= {confidence.COARSE_FOOTPRINT} base texels (16x16)",
    "floor": "lobe error of the exactly moment-matched single Gaussian (float64 LEAN): the error every "
             "single-lobe method shares against the multi-lobe ground truth",
    "ci95": "half-width of the 95% confidence interval of a figure, from the sampling of texels (finite "
            "population) and of half-vectors (between-group jackknife), delta method through the RMS",
    "shade_ms_per_mp": "reference numpy shader: stored texels -> decode -> lobe -> log D, ms per 10^6 "
                       "(texel, h) pairs: median of `repeats` runs after a warm-up, with q1, q3 and IQR",
    "gpu_ms_per_mp": "the technique's real fragment shader (the costed GLSL 450; LEAN: the generated one) "
                     "drawn over a viewport on the EGL device, timed with GL timer queries: ms per 10^6 "
                     "shaded pixels, median of the timed draws after a warm-up, with q1, q3 and IQR "
                     "(gpu_timing says on which renderer, how, or why not)",
    "fetches": "texture samples per pixel in the technique's compiled shader (SPIR-V)",
    "bytes_fetched": "bytes read per pixel: fetches x 4 channels x bytes per channel x 8 (trilinear), uncached",
    "alu": "ALU instructions per pixel of the technique's optimized SPIR-V (glslangValidator, spirv-opt -O, "
           "spirv-dis; memory, control flow and moves not counted; a vector instruction counts once)",
    "bytes_per_texel": "texture memory per base texel incl. the mip chain: textures x 4 channels x "
                       "bytes per channel x (chain texels / base texels)",
}


#: Encodings of the level-0 check of the per-texel precision criterion.
PRECISION_CHECK = ("half", "unorm16")


def run(surfaces: list[techniques.Surface], shininess: list[float], options, *,
        points: int = sampling.DEFAULT_POINTS, max_texels: int = 256,
        footprint_budget: int = 1 << 18, shade_pixels: int = 1 << 18,
        repeats: int = timing.SHADE_REPEATS, ci_target: float = sampling.CI_TARGET,
        max_points: int = sampling.DEFAULT_MAX_POINTS, max_rounds: int = sampling.DEFAULT_MAX_ROUNDS,
        encodings: list[str] | None = None, costs_needed: bool = True, gpu_timing: str = "auto",
        gpu_viewport: tuple[int, int] = gputime.VIEWPORT, gpu_repeats: int = gputime.MIN_REPEATS,
        progress=None) -> dict:
    """Evaluate every surface at every shininess; returns the report document.

    ``warnings`` in the document: one line per coarse figure that missed
    ``ci_target`` at the caps (the CLI prints them).

    Parameters
    ----------
    surfaces : list of Surface
        What to evaluate.
    shininess : list of float
        Blinn-Phong exponents.
    options : BakeOptions
        Edge mode and mip filter.
    points, max_texels, footprint_budget, ci_target, max_points, max_rounds
        As for :func:`leanbake.evaluation.evaluate.evaluate_surface`.
    shade_pixels, repeats
        As ``pixels`` and ``repeats`` of :func:`leanbake.evaluation.timing.shading_time`.
    encodings : list of str, optional
        Pixel-format keys (default :data:`~leanbake.evaluation.evaluate.REPORT_FORMATS`).
    costs_needed : bool
        Fail when the shader-cost tools are missing (else costs are left out).
    gpu_timing : str
        ``auto``, ``on`` or ``off`` (:func:`leanbake.evaluation.gputime.open_device`).
    gpu_viewport : tuple of int
        (width, height) pixels of each timed GPU draw.
    gpu_repeats : int
        Timed GPU draws per technique and encoding (at least
        :data:`~leanbake.evaluation.gputime.MIN_REPEATS`).
    progress : callable, optional
        Called with progress lines.

    Returns
    -------
    dict
        The report document (``report.json``).
    """
    encodings = encodings or list(REPORT_FORMATS)
    if gpu_repeats < gputime.MIN_REPEATS:
        raise BadInput(f"--gpu-repeats {gpu_repeats}: at least {gputime.MIN_REPEATS} (median and IQR)")
    if min(gpu_viewport) < 1 or max(gpu_viewport) > 16384:
        raise BadInput(f"--gpu-size {gpu_viewport[0]}x{gpu_viewport[1]}: each side must be 1..16384 pixels")
    timing.check_shade_options(shade_pixels, repeats)
    for surface in surfaces:  # every surface before any work: none is refused after another's evaluation
        sampling.check_plan(surface, len(shininess), points=points, max_points=max_points,
                            max_texels=max_texels, footprint_budget=footprint_budget)
    evaluations, shade, pixel, gpu = [], {}, {}, {}
    missing = costs.missing_tools() if costs_needed else []
    gpu_record, ctx = gputime.open_device(gpu_timing)
    if gpu_record["timed"]:
        gpu_record.update(viewport=list(gpu_viewport), repeats=gpu_repeats, warmup=gputime.WARMUP)
    try:
        for surface in surfaces:
            ev = evaluate.evaluate_surface(surface, shininess, options, encodings=encodings, points=points,
                                           max_texels=max_texels, footprint_budget=footprint_budget,
                                           ci_target=ci_target, max_points=max_points, max_rounds=max_rounds,
                                           progress=progress)
            for tech in techniques.techniques_for(surface):
                for enc_key in encodings:
                    enc = registry.by_key(enc_key).encoding
                    if (tech.name, enc) not in shade:
                        if progress:
                            progress.step(f"shading time: {tech.name}, {enc}")
                        shade[(tech.name, enc)] = timing.shading_time(tech, ev, shade_pixels, enc, repeats)
                        pixel[(tech.name, enc)] = (costs.pixel_costs(tech.name, enc)
                                                   if costs_needed and not missing else None)
                        if ctx is not None:
                            if progress:
                                progress.step(f"GPU time: {tech.name}, {enc}")
                            gpu[(tech.name, enc)] = gputime.gpu_time(
                                ctx, gpu_record["method"], tech, surface, enc, viewport=gpu_viewport,
                                repeats=gpu_repeats)
            if surface.layers is None:
                if progress:
                    progress.step(f"{surface.name}: level-0 check of the per-texel precision criterion")
                ev.precision_check = [precision_check.quantization_check(surface, options, enc)
                                      for enc in PRECISION_CHECK]
            evaluations.append(ev)
            if progress:
                progress.advance()
    finally:
        if ctx is not None:
            ctx.release()
    out_surfaces = []
    warnings = [f"no shader costs: {', '.join(missing)} not found (Debian packages glslang-tools, "
                "spirv-tools)"] if missing else []
    for ev in evaluations:
        w, h = ev.surface.size
        for r in ev.results:
            enc = registry.by_key(r["encoding"]).encoding
            t = shade[(r["technique"], enc)]
            r["shade_ms_per_mp"] = t["median"]
            r["shade_time"] = t
            r["pixel_costs"] = pixel[(r["technique"], enc)]
            g = gpu.get((r["technique"], enc))
            r["gpu_ms_per_mp"] = None if g is None else g["median"]
            r["gpu_time"] = g
        conv = ev.convergence
        for u in conv["unconverged"]:
            warnings.append(f"{u['figure']} = {u['value']:.3g} ± {u['ci95']:.2g}: ci95 above "
                            f"{100 * conv['ci_target']:g}% at the cap (--max-points {max_points}, "
                            f"--max-rounds {max_rounds}, {sampling.TEXEL_GROWTH}x the initial texels)")
        out_surfaces.append({
            "name": ev.surface.name, "width": w, "height": h, "layered": ev.surface.layers is not None,
            "weights": list(ev.surface.layers[2:]) if ev.surface.layers else None,
            "levels": [{"level": smp.level, "width": smp.width, "height": smp.height,
                        "footprint": smp.footprint, "texels_sampled": smp.texels,
                        "half_vectors_per_texel": k}
                       for smp, k in zip(ev.samples, conv["half_vectors_per_texel"])],
            "convergence": conv,
            "precision_check": ev.precision_check,
            "floor": ev.floor,
            "results": ev.results,
            "timings_s": ev.timings,
        })
    return {"tool": {"name": "leanbake", "version": __version__}, "metrics": METRICS,
            "settings": {"shininess": list(map(float, shininess)), "half_vectors_per_texel": points,
                         "max_points": max_points, "max_rounds": max_rounds, "ci_target": ci_target,
                         "max_texels_per_level": max_texels, "footprint_budget": footprint_budget,
                         "shade_pixels": shade_pixels, "shade_repeats": repeats, "encodings": encodings,
                         "mip_filter": options.mip_filter, "edge": options.edge},
            "gpu_timing": gpu_record,
            "warnings": warnings,
            "surfaces": out_surfaces}


def _f(x, digits=3) -> str:
    if x is None:
        return "-"
    if x == 0:
        return "0"
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) < 10 ** -digits:
        return f"{x:.2g}"
    return f"{x:.{digits}f}"


def _pm_or_dash(value, ci) -> str:
    """:func:`pm`, or ``-`` where there is no value (no texel in the group)."""
    return "-" if value is None else pm(value, ci)


def pm(value, ci) -> str:
    """``value ± ci``, both rounded to the ci's first significant digit (two when it is a 1):
    0.62 ± 0.01, 2.07 ± 0.06, 0.946 ± 0.0012.

    Parameters
    ----------
    value : float or None
        The figure (None prints ``-``).
    ci : float or None
        Its ci95 half-width.

    Returns
    -------
    str
    """
    if value is None:
        return "-"
    if ci is None or not math.isfinite(ci):
        return _f(value)
    if ci <= 0:
        return f"{_f(value)} ± 0"
    e = int(math.floor(math.log10(ci)))
    digits = 2 if ci / 10.0 ** e < 2 else 1
    d = max(0, digits - 1 - e)
    if d > 5:   # tiny figures (quantization-level errors): scientific notation
        return f"{value:.2g} ± {ci:.1g}"
    return f"{value:.{d}f} ± {ci:.{d}f}"


def _coarse_or_overall(r: dict, key: str = "lobe"):
    v = r[f"{key}_coarse"]
    return (v, r[f"{key}_coarse_ci95"]) if v is not None else (r[f"{key}_overall"], r[f"{key}_overall_ci95"])


def _gpu_cell(r: dict) -> str:
    g = r.get("gpu_time")
    return "-" if g is None else f"{_f(g['median'], 2)} ({_f(g['iqr'], 2)})"


def gpu_sentence(rec: dict) -> str:
    """One sentence on the GPU timing of a report: where and how it was timed, or why not.

    Parameters
    ----------
    rec : dict
        The document's ``gpu_timing`` (:func:`leanbake.evaluation.gputime.open_device`).

    Returns
    -------
    str
    """
    if not rec:
        return "GPU time: not measured."
    if not rec.get("timed"):
        return f"GPU time: not measured (--gpu-timing {rec.get('mode')}): {rec.get('reason')}."
    w, h = rec["viewport"]
    how = "GL_TIME_ELAPSED queries" if rec["method"] == "time_elapsed" else "GL_TIMESTAMP query pairs"
    out = (f"GPU time: the real shaders on {rec['renderer']} ({rec['version']}), GL timer queries "
           f"({how}), {w}x{h} pixels per draw, median of {rec['repeats']} draws after {rec['warmup']} "
           "warm-up draws, ms per megapixel (IQR); per-encoding values in the order of the lobe columns.")
    if rec.get("note"):
        out += f" Note: {rec['note']}."
    return out


def markdown(doc: dict) -> str:
    """The report as Markdown tables: one per surface and shininess.

    Parameters
    ----------
    doc : dict
        A :func:`run` document.

    Returns
    -------
    str
        Markdown text.
    """
    encs = doc["settings"]["encodings"]
    gpu_rec = doc.get("gpu_timing") or {}
    timed = bool(gpu_rec.get("timed"))
    lines = []
    for srf in doc["surfaces"]:
        for fl in srf["floor"]:
            s = fl["shininess"]
            rows = [r for r in srf["results"] if r["shininess"] == s]
            title = f"### {srf['name']} ({srf['width']}x{srf['height']}), s = {s:g}"
            lines += [title, "",
                      "| technique | " + " | ".join(f"lobe coarse {registry.by_key(e).label}" for e in encs)
                      + " | lobe overall | worst texel (level: x,y) | mean err | cov err "
                      "| shade ms/MP (median, IQR) | " + ("GPU ms/MP (median, IQR) | " if timed else "")
                      + "fetches | bytes/pixel | ALU | bytes/texel |",
                      "|---|" + "---:|" * len(encs) + "---:|---|---:|---:|---:|" + ("---:|" if timed else "")
                      + "---:|---:|---:|---:|"]
            first = encs[0]
            for tech in dict.fromkeys(r["technique"] for r in rows):
                by_enc = {r["encoding"]: r for r in rows if r["technique"] == tech}
                r0 = by_enc[first]
                wst = r0["lobe_worst"]
                per_enc = lambda fn: "/".join(fn(by_enc[e]) for e in encs)
                pc = lambda r, k: "-" if r["pixel_costs"] is None else str(r["pixel_costs"][k])
                st = r0["shade_time"]
                lines.append(
                    f"| {r0['label']} | " + " | ".join(pm(*_coarse_or_overall(by_enc[e])) for e in encs)
                    + f" | {pm(r0['lobe_overall'], r0['lobe_overall_ci95'])}"
                    f" | {pm(wst['error'], wst['ci95'])} (L{wst['level']}: {wst['x']},{wst['y']})"
                    f" | {pm(r0['mean_overall'], r0['mean_overall_ci95'])}"
                    f" | {pm(r0['cov_overall'], r0['cov_overall_ci95'])}"
                    f" | {_f(st['median'], 2)} ({_f(st['iqr'], 2)})"
                    + (f" | {per_enc(_gpu_cell)}" if timed else "")
                    + f" | {pc(r0, 'fetches')} | {per_enc(lambda r: pc(r, 'bytes'))}"
                    f" | {per_enc(lambda r: pc(r, 'alu'))}"
                    f" | {per_enc(lambda r: _f(r['bytes_per_texel'], 2))} |")
            conv = srf["convergence"]
            lines += ["", f"Single-Gaussian floor (exact moments): coarse {pm(fl['lobe_coarse'], fl['lobe_coarse_ci95'])}, "
                      f"overall {pm(fl['lobe_overall'], fl['lobe_overall_ci95'])}; per level "
                      + ", ".join(pm(v, c) for v, c in zip(fl["lobe_levels"], fl["lobe_levels_ci95"])) + ".",
                      f"Sampling: texels per level {conv['texels_sampled']}, half-vectors per texel "
                      f"{conv['half_vectors_per_texel']}, {conv['rounds']} round(s); "
                      + ("every coarse figure's ci95 is within "
                         f"{100 * conv['ci_target']:g}% of its value." if conv["converged"] else
                         f"{len(conv['unconverged'])} coarse figure(s) missed the {100 * conv['ci_target']:g}% "
                         "target at the cap (see the warnings)."),
                      f"Per-level lobe error ({registry.by_key(first).label}), levels 0..{len(srf['levels']) - 1}:", ""]
            for tech in dict.fromkeys(r["technique"] for r in rows):
                r0 = next(r for r in rows if r["technique"] == tech and r["encoding"] == first)
                lines.append(f"- {r0['label']}: " + ", ".join(
                    pm(v, c) for v, c in zip(r0["lobe_levels"], r0["lobe_levels_ci95"])))
            lines.append("")
    lines.append("Columns: lobe = relative L2 error of the lobe vs the supersampled truth (coarse levels: "
                 f"footprint >= {confidence.COARSE_FOOTPRINT} base texels), ± the 95% confidence half-width; "
                 "mean/cov = first/second-moment errors; shade = reference numpy shader on this machine "
                 f"(median of {doc['settings']['shade_repeats']} runs, IQR); fetches, bytes/pixel and ALU "
                 "= per-pixel costs of the compiled SPIR-V shader; per-encoding columns in the order of "
                 "the lobe columns. Definitions: `leanbake report --json` → metrics.")
    lines.append("")
    lines.append(gpu_sentence(gpu_rec))
    for srf in doc["surfaces"]:
        if not srf.get("precision_check"):
            continue
        lines += ["", f"### {srf['name']}: level 0 against the per-texel precision criterion (LEAN)", "",
                  "| encoding | global (Olano) | texel min | p001 | check at s = | s | texels flagged "
                  "| lobe RMS flagged | lobe RMS unflagged | max flagged | max unflagged | error share flagged |",
                  "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
        for pc in srf["precision_check"]:
            t = pc["texel_safe_shininess"]
            for c in pc["checks"]:
                lines.append(f"| {pc['encoding']} | {_f(pc['global'])} | {_f(t['min'])} | {_f(t['p001'])} "
                             f"| {c['what']} | {_f(c['shininess'])} | {100 * c['flagged_fraction']:.3g}% "
                             f"| {_pm_or_dash(c['lobe_rms_flagged'], c['lobe_rms_flagged_ci95'])} "
                             f"| {_pm_or_dash(c['lobe_rms_unflagged'], c['lobe_rms_unflagged_ci95'])} "
                             f"| {_f(c['lobe_max_flagged'])} | {_f(c['lobe_max_unflagged'])} "
                             f"| {100 * c['error_share_flagged']:.3g}% |")
    for w in doc.get("warnings", []):
        lines.append(f"\nWarning: {w}")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["surface", "shininess", "technique", "encoding", "level", "lobe_rmse", "lobe_rmse_ci95",
              "lobe_worst", "lobe_worst_ci95", "worst_x", "worst_y", "mean_rms", "mean_rms_ci95", "cov_rms",
              "cov_rms_ci95", "texels_sampled", "half_vectors_per_texel", "shade_ms_per_mp",
              "shade_iqr", "fetches", "bytes_fetched", "alu", "bytes_per_texel", "gpu_ms_per_mp", "gpu_iqr",
              "gpu_renderer"]


def write_csv(doc: dict, path) -> None:
    """One row per (surface, shininess, technique, encoding, level); level 'overall' and 'coarse' rows too.

    Parameters
    ----------
    doc : dict
        A :func:`run` document.
    path : str or Path
        The CSV to write.

    Returns
    -------
    None
    """
    g = lambda v: "" if v is None else f"{v:.6g}"
    gpu_rec = doc.get("gpu_timing") or {}
    renderer = gpu_rec.get("renderer") if gpu_rec.get("timed") else ""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for srf in doc["surfaces"]:
            conv = srf["convergence"]
            for r in srf["results"]:
                common = [r["surface"], r["shininess"], r["technique"], r["encoding"]]
                pc = r["pixel_costs"] or {}
                costs_ = [f"{r['shade_ms_per_mp']:.4g}", f"{r['shade_time']['iqr']:.4g}", pc.get("fetches", ""),
                          pc.get("bytes", ""), pc.get("alu", ""), f"{r['bytes_per_texel']:.4g}"]
                gt = r.get("gpu_time")
                costs_ += (["", "", ""] if gt is None else
                           [f"{gt['median']:.4g}", f"{gt['iqr']:.4g}", renderer])
                for L, wst in enumerate(r["lobe_worst_levels"]):
                    w.writerow(common + [L] + [g(r[k][L]) for k in ("lobe_levels", "lobe_levels_ci95")]
                               + [g(wst["error"]), g(wst["ci95"]), wst["x"], wst["y"]]
                               + [g(r[k][L]) for k in ("mean_levels", "mean_levels_ci95", "cov_levels",
                                                       "cov_levels_ci95")]
                               + [conv["texels_sampled"][L], conv["half_vectors_per_texel"][L]] + costs_)
                for key in ("overall", "coarse"):
                    if r[f"lobe_{key}"] is None:
                        continue
                    w.writerow(common + [key, g(r[f"lobe_{key}"]), g(r[f"lobe_{key}_ci95"]), "", "", "", ""]
                               + [g(r[f"{m}_{key}{c}"]) for m in ("mean", "cov") for c in ("", "_ci95")]
                               + ["", ""] + costs_)


def _panels(doc):
    return [(srf, fl["shininess"]) for srf in doc["surfaces"] for fl in srf["floor"]]


COST_AXES = [("time", lambda r: r["shade_ms_per_mp"], "reference shader ms / megapixel (median)"),
             ("bytes", lambda r: (r["pixel_costs"] or {}).get("bytes"), "bytes fetched / pixel"),
             ("alu", lambda r: (r["pixel_costs"] or {}).get("alu"), "ALU instructions / pixel (SPIR-V)")]
#: Cost kinds whose markers separate the encodings (labelled per encoding in the plot).
PER_ENCODING_COSTS = ("bytes", "GPU time")


def cost_axes(doc: dict) -> list[tuple]:
    """The plot's cost kinds: :data:`COST_AXES`, plus GPU time when the report has GPU timings.

    Parameters
    ----------
    doc : dict
        A :func:`run` document.

    Returns
    -------
    list of tuple
        (kind, cost of a result or None, axis label).
    """
    rec = doc.get("gpu_timing") or {}
    if not rec.get("timed"):
        return list(COST_AXES)
    device = rec["renderer"].split(" (")[0]
    return list(COST_AXES) + [("GPU time", lambda r: r.get("gpu_ms_per_mp"),
                               f"GPU ms / megapixel on {device} (median, GL timer queries)")]


def write_plots(doc: dict, outdir, out: OutputSet) -> list[str]:
    """error_vs_cost.png (one row per surface and shininess, one column per cost kind of
    :func:`cost_axes`: GPU time too when timed) and error_vs_level.png in ``outdir``, staged in ``out``.

    Parameters
    ----------
    doc : dict
        A :func:`run` document.
    outdir : str or Path
        The directory.
    out : OutputSet
        Where the PNGs are staged; they replace earlier ones when it commits.

    Returns
    -------
    list of str
        The PNG paths.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(doc)
    techs = list(dict.fromkeys(r["technique"] for srf in doc["surfaces"] for r in srf["results"]))
    colors = {t: plt.cm.tab10(i % 10) for i, t in enumerate(techs)}
    markers = dict(zip(REPORT_FORMATS, "osD^"))
    paths = []

    axes_kinds = cost_axes(doc)
    fig, axes = plt.subplots(len(panels), len(axes_kinds), figsize=(5.0 * len(axes_kinds), 3.8 * len(panels)),
                             squeeze=False)
    for row, (srf, s) in zip(axes, panels):
        for ax, (kind, cost, label) in zip(row, axes_kinds):
            for r in srf["results"]:
                x = cost(r) if r["shininess"] == s else None
                if x is None:
                    continue
                y, ci = _coarse_or_overall(r)
                ax.errorbar(x, max(y, 1e-6), yerr=ci, color=colors[r["technique"]],
                            marker=markers[r["encoding"]], ms=6, alpha=0.8, ls="", capsize=2)
                if r["encoding"] == doc["settings"]["encodings"][0] or kind in PER_ENCODING_COSTS:
                    ax.annotate(f"{r['technique']} {registry.by_key(r['encoding']).label}"
                                if kind in PER_ENCODING_COSTS
                                else r["technique"], (x, max(y, 1e-6)), fontsize=6,
                                xytext=(3, 3), textcoords="offset points")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{srf['name']}, s = {s:g}: error vs {kind}", fontsize=9)
            ax.set_xlabel(label)
            ax.set_ylabel("lobe rel. L2 error, coarse levels (±ci95)")
            ax.grid(True, which="both", alpha=0.3)
    handles = [plt.Line2D([], [], color=colors[t], marker="o", ls="", label=t) for t in techs]
    handles += [plt.Line2D([], [], color="k", marker=m, ls="", label=registry.by_key(e).label)
                for e, m in markers.items() if e in doc["settings"]["encodings"]]
    fig.legend(handles=handles, loc="lower center", ncol=min(7, len(handles)), fontsize=8,
               title="marker colour = technique, marker shape = encoding; error bars = ci95 of the error",
               title_fontsize=8)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    p = Path(outdir) / "error_vs_cost.png"
    out.write_with(p, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    plt.close(fig)
    paths.append(str(p))

    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    first = doc["settings"]["encodings"][0]
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    for ax, (srf, s) in zip(axes.flat, panels):
        for r in srf["results"]:
            if r["shininess"] == s and r["encoding"] == first:
                ax.errorbar(range(len(r["lobe_levels"])), np.maximum(r["lobe_levels"], 1e-6),
                            yerr=r["lobe_levels_ci95"], marker="o", ms=3, capsize=2,
                            color=colors[r["technique"]], label=r["technique"])
        fl = next(f for f in srf["floor"] if f["shininess"] == s)
        ax.plot(range(len(fl["lobe_levels"])), np.maximum(fl["lobe_levels"], 1e-6), "k--", lw=1,
                label="single-Gaussian floor")
        ax.set_yscale("log")
        ax.set_title(f"{srf['name']}, s = {s:g} ({registry.by_key(first).label})", fontsize=9)
        ax.set_xlabel("mip level")
        ax.set_ylabel("lobe rel. L2 error (RMS over texels, ±ci95)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    p = Path(outdir) / "error_vs_level.png"
    out.write_with(p, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    paths.append(str(p))
    return paths


def write_outputs(doc: dict, outdir) -> list[str]:
    """report.json, report.csv, report.md and the two plots in ``outdir``, staged and renamed
    together (:class:`leanbake.fileio.OutputSet`): a failure or an interrupt leaves the earlier
    ones as they were, and a target that is a FIFO, a directory or a symlink is never written
    through.

    Parameters
    ----------
    doc : dict
        A :func:`run` document.
    outdir : str or Path
        Created if missing.

    Returns
    -------
    list of str
        The paths written.
    """
    outdir = Path(outdir)
    with OutputSet() as out:
        out.write_text(outdir / "report.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
        out.write_with(outdir / "report.csv", lambda tmp: write_csv(doc, tmp))
        out.write_text(outdir / "report.md", markdown(doc))
        plots = write_plots(doc, outdir, out)
    return [str(outdir / "report.json"), str(outdir / "report.csv"), str(outdir / "report.md"), *plots]
