"""``leanbake report``: error against run time for every technique and encoding.

:func:`run` evaluates surfaces (see :mod:`leanbake.evaluation.evaluate`) and returns a
JSON-ready document; :func:`markdown`, :func:`write_csv` and
:func:`write_plots` render it.  Metric definitions: :mod:`leanbake.evaluation.evaluate`.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from leanbake import __version__
from leanbake.evaluation import evaluate
from leanbake.evaluation.evaluate import REPORT_FORMATS
from leanbake.formats import registry

METRICS = {
    "lobe": "relative L2 error ||D - G|| / ||G|| of the specular lobe D (1/sr, with the 1/h.z^4 "
            "Jacobian) against the ground truth G over a fixed set of K half-vectors per texel "
            "(two thirds uniform by area over the 3-sigma ellipse of the footprint's exact slope distribution, one "
            "third at base-texel slopes of the footprint, picked by its filter weight); "
            "lobe_rmse = RMS over sampled texels of a level, lobe_worst = the largest",
    "mean": "first-moment error: Mahalanobis distance of the lobe centre from the footprint's exact mean "
            "slope, in units of the true lobe's standard deviation (true S = Sigma + I/s); RMS per level",
    "cov": "second-moment error: ||S' - S||_F / ||S||_F, technique's shading covariance S' vs the "
           "exact S = Sigma + I/s; RMS per level",
    "overall": "mean over mip levels 1..last of the per-level value",
    "coarse": f"mean over levels whose texels cover >= {evaluate.COARSE_FOOTPRINT} base texels (16x16)",
    "floor": "lobe error of the exactly moment-matched single Gaussian (float64 LEAN): the error every "
             "single-lobe method shares against the multi-lobe ground truth",
    "bake_ms": "time to build the technique's float64 mip chains and quantize them (in memory, this machine)",
    "shade_ms_per_mp": "reference numpy shader: decoded texels -> lobe -> log D, per 10^6 (texel, h) pairs",
    "bytes_per_texel": "texture memory per base texel incl. the mip chain: textures x 4 channels x "
                       "bytes per channel x (chain texels / base texels)",
}


def run(surfaces: list[evaluate.Surface], shininess: list[float], options, *,
        points: int = evaluate.DEFAULT_POINTS, max_texels: int = 256,
        footprint_budget: int = 1 << 18, shade_pixels: int = 1 << 20,
        encodings: list[str] | None = None, progress=None) -> dict:
    """Evaluate every surface at every shininess; returns the report document."""
    encodings = encodings or list(REPORT_FORMATS)
    evaluations, shade = [], {}
    for surface in surfaces:
        ev = evaluate.evaluate_surface(surface, shininess, options, encodings=encodings, points=points,
                                       max_texels=max_texels, footprint_budget=footprint_budget,
                                       progress=progress)
        for tech in evaluate.techniques_for(surface):
            if tech.name not in shade:
                if progress:
                    progress.step(f"shading time: {tech.name}")
                shade[tech.name] = evaluate.shading_time(tech, ev, shade_pixels) * 1e3
        evaluations.append(ev)
        if progress:
            progress.advance()
    out_surfaces = []
    for ev in evaluations:
        w, h = ev.surface.size
        for r in ev.results:
            r["shade_ms_per_mp"] = shade[r["technique"]]
        out_surfaces.append({
            "name": ev.surface.name, "width": w, "height": h, "layered": ev.surface.layers is not None,
            "weights": list(ev.surface.layers[2:]) if ev.surface.layers else None,
            "levels": [{"level": smp.level, "width": smp.width, "height": smp.height,
                        "footprint": smp.footprint, "texels_sampled": smp.texels} for smp in ev.samples],
            "floor": [{"shininess": tr.s,
                       **evaluate.summarize(tr.floor, ev.samples, "lobe")} for tr in ev.truths],
            "results": ev.results,
            "timings_s": ev.timings,
        })
    return {"tool": {"name": "leanbake", "version": __version__}, "metrics": METRICS,
            "settings": {"shininess": list(map(float, shininess)), "half_vectors_per_texel": points,
                         "max_texels_per_level": max_texels, "footprint_budget": footprint_budget,
                         "shade_pixels": shade_pixels, "encodings": encodings,
                         "mip_filter": options.mip_filter, "edge": options.edge},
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


def _coarse_or_overall(r: dict, key: str = "lobe"):
    v = r[f"{key}_coarse"]
    return v if v is not None else r[f"{key}_overall"]


def markdown(doc: dict) -> str:
    """The report as Markdown tables: one per surface and shininess."""
    encs = doc["settings"]["encodings"]
    lines = []
    for srf in doc["surfaces"]:
        for fl in srf["floor"]:
            s = fl["shininess"]
            rows = [r for r in srf["results"] if r["shininess"] == s]
            title = f"### {srf['name']} ({srf['width']}x{srf['height']}), s = {s:g}"
            lines += [title, "",
                      "| technique | " + " | ".join(f"lobe coarse {registry.by_key(e).label}" for e in encs)
                      + " | lobe overall | worst texel (level: x,y) | mean err | cov err "
                      "| bake ms | shade ms/MP | bytes/texel |",
                      "|---|" + "---:|" * len(encs) + "---:|---|---:|---:|---:|---:|---:|"]
            first = encs[0]
            for tech in dict.fromkeys(r["technique"] for r in rows):
                by_enc = {r["encoding"]: r for r in rows if r["technique"] == tech}
                r0 = by_enc[first]
                wst = r0["lobe_worst"]
                bpt = "/".join(_f(by_enc[e]["bytes_per_texel"], 2) for e in encs)
                lines.append(
                    f"| {r0['label']} | " + " | ".join(_f(_coarse_or_overall(by_enc[e])) for e in encs)
                    + f" | {_f(r0['lobe_overall'])} | {_f(wst['error'])} (L{wst['level']}: {wst['x']},{wst['y']})"
                    f" | {_f(r0['mean_overall'])} | {_f(r0['cov_overall'])} | {_f(r0['bake_ms'], 2)}"
                    f" | {_f(r0['shade_ms_per_mp'], 2)} | {bpt} |")
            lines += ["", f"Single-Gaussian floor (exact moments): coarse {_f(fl['lobe_coarse'])}, "
                      f"overall {_f(fl['lobe_overall'])}; per level "
                      + ", ".join(_f(v) for v in fl["lobe_levels"]) + ".",
                      f"Per-level lobe error ({registry.by_key(first).label}), levels 0..{len(srf['levels']) - 1}:", ""]
            for tech in dict.fromkeys(r["technique"] for r in rows):
                r0 = next(r for r in rows if r["technique"] == tech and r["encoding"] == first)
                lines.append(f"- {r0['label']}: " + ", ".join(_f(v) for v in r0["lobe_levels"]))
            lines.append("")
    lines.append("Columns: lobe = relative L2 error of the lobe vs the supersampled truth (coarse levels: "
                 f"footprint >= {evaluate.COARSE_FOOTPRINT} base texels); mean/cov = first/second-moment "
                 "errors; bytes/texel per encoding in the order of the lobe columns. "
                 "Definitions: `leanbake report --json` → metrics.")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["surface", "shininess", "technique", "encoding", "level", "lobe_rmse", "lobe_worst",
              "worst_x", "worst_y", "mean_rms", "cov_rms", "bake_ms", "shade_ms_per_mp", "bytes_per_texel"]


def write_csv(doc: dict, path) -> None:
    """One row per (surface, shininess, technique, encoding, level); level 'overall' and 'coarse' rows too."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for srf in doc["surfaces"]:
            for r in srf["results"]:
                common = [r["surface"], r["shininess"], r["technique"], r["encoding"]]
                costs = [f"{r['bake_ms']:.4g}", f"{r['shade_ms_per_mp']:.4g}", f"{r['bytes_per_texel']:.4g}"]
                for L, (e, wst, m, c) in enumerate(zip(r["lobe_levels"], r["lobe_worst_levels"],
                                                       r["mean_levels"], r["cov_levels"])):
                    w.writerow(common + [L, f"{e:.6g}", f"{wst['error']:.6g}", wst["x"], wst["y"],
                                         f"{m:.6g}", f"{c:.6g}"] + costs)
                for key in ("overall", "coarse"):
                    if r[f"lobe_{key}"] is None:
                        continue
                    w.writerow(common + [key, f"{r[f'lobe_{key}']:.6g}", "", "", "",
                                         f"{r[f'mean_{key}']:.6g}", f"{r[f'cov_{key}']:.6g}"] + costs)


def _panels(doc):
    return [(srf, fl["shininess"]) for srf in doc["surfaces"] for fl in srf["floor"]]


def write_plots(doc: dict, outdir) -> list[str]:
    """error_vs_time.png and error_vs_level.png in ``outdir``; returns their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(doc)
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    techs = list(dict.fromkeys(r["technique"] for srf in doc["surfaces"] for r in srf["results"]))
    colors = {t: plt.cm.tab10(i % 10) for i, t in enumerate(techs)}
    markers = dict(zip(REPORT_FORMATS, "osD^"))
    paths = []

    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    for ax, (srf, s) in zip(axes.flat, panels):
        for r in srf["results"]:
            if r["shininess"] != s:
                continue
            ax.scatter(r["shade_ms_per_mp"], max(_coarse_or_overall(r), 1e-6), color=colors[r["technique"]],
                       marker=markers[r["encoding"]], s=36, alpha=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{srf['name']}, s = {s:g}", fontsize=9)
        ax.set_xlabel("reference shading ms / megapixel")
        ax.set_ylabel("lobe rel. L2 error (coarse levels)")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colors[t], marker="o", ls="", label=t) for t in techs]
    handles += [plt.Line2D([], [], color="k", marker=m, ls="", label=registry.by_key(e).label)
                for e, m in markers.items() if e in doc["settings"]["encodings"]]
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)), fontsize=8)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    p = Path(outdir) / "error_vs_time.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(str(p))

    first = doc["settings"]["encodings"][0]
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    for ax, (srf, s) in zip(axes.flat, panels):
        for r in srf["results"]:
            if r["shininess"] == s and r["encoding"] == first:
                ax.plot(range(len(r["lobe_levels"])), np.maximum(r["lobe_levels"], 1e-6), marker="o", ms=3,
                        color=colors[r["technique"]], label=r["technique"])
        fl = next(f for f in srf["floor"] if f["shininess"] == s)
        ax.plot(range(len(fl["lobe_levels"])), np.maximum(fl["lobe_levels"], 1e-6), "k--", lw=1,
                label="single-Gaussian floor")
        ax.set_yscale("log")
        ax.set_title(f"{srf['name']}, s = {s:g} ({registry.by_key(first).label})", fontsize=9)
        ax.set_xlabel("mip level")
        ax.set_ylabel("lobe rel. L2 error (RMS over texels)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    p = Path(outdir) / "error_vs_level.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(str(p))
    return paths


def write_outputs(doc: dict, outdir) -> list[str]:
    """report.json, report.csv, report.md and the two plots in ``outdir``."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "report.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    write_csv(doc, outdir / "report.csv")
    (outdir / "report.md").write_text(markdown(doc), encoding="utf-8")
    return [str(outdir / "report.json"), str(outdir / "report.csv"), str(outdir / "report.md"),
            *write_plots(doc, outdir)]
