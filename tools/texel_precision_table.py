"""The per-texel precision tables of docs/numerics.md and docs/evaluation.md.

    python tools/texel_precision_table.py [PATH:SCALE ...]
    python tools/texel_precision_table.py --check [--replicates R] [PATH:SCALE ...]

Maps: each sample asset at its suggested height scale, then any extra ``PATH:SCALE``.

Without ``--check`` (docs/numerics.md "Per-texel criterion"; also ``make stability``): for
EXR half, DDS unorm16 and EXR float, Olano's global max safe shininess 1/eps_V, and the
per-texel safe shininess s_max (tau = 1) over all texels of all levels: its minimum, 0.1%,
1% and 50% quantiles, and how much stricter the minimum is than the global figure.

With ``--check`` (docs/evaluation.md "Level 0 against the per-texel criterion"): the
report's level-0 check (:func:`leanbake.evaluation.evaluate.quantization_check`, the
LEAN pair in EXR half and DDS unorm16, s = texel min, 0.1% quantile, 2x global) run
``R`` times (default 5) with independent seeds, i.e. independent random texels and
half-vectors; each figure is the mean of the R runs +- its 95% confidence half-width
t_0.975(R - 1) sd / sqrt(R).  The flagged fraction is exact (over every level-0 texel).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from leanbake.core.pipeline import lean_roles, load_source
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.core.precision import format_shininess, lean_precision, texel_precision
from leanbake.evaluation import evaluate
from leanbake.evaluation.report import pm
from leanbake.options import BakeOptions

SAMPLES_DIR = Path(__file__).resolve().parent.parent / "sample_assets"
SAMPLES = [("rock_height.png", 8), ("pebbles_normal.png", 1), ("water_a_height.png", 16),
           ("water_b_height.png", 5)]
ENCODINGS_SHOWN = [("EXR half", "half"), ("DDS unorm16", "unorm16"), ("EXR float", "float")]
CHECK_ENCODINGS = ("half", "unorm16")
CHECK_FIGURES = ("lobe_rms_flagged", "lobe_rms_unflagged", "error_share_flagged")


def row(name: str, b: np.ndarray) -> list[str]:
    """Markdown rows (one per encoding) of the global and per-texel figures of slopes ``b`` (H, W, 2)."""
    roles = lean_roles(b, BakeOptions())
    b_max = float(np.abs(b).max())
    out = []
    for label, enc in ENCODINGS_SHOWN:
        coded = {r: encode_levels(levels, ENCODINGS[enc], keep_decoded=False) for r, levels in roles.items()}
        glob = lean_precision(b_max, coded)["max_safe_shininess"]
        t = texel_precision(roles, enc)[0]["texel_safe_shininess"]
        f = format_shininess
        ratio = f"{glob / t['min']:.2f}" if glob and t["min"] else "-"
        out.append(f"| {name} | {label} | {f(glob)} | {f(t['min'])} | {f(t['p001'])} | {f(t['p01'])} "
                   f"| {f(t['p50'])} | {ratio} |")
    return out


def mean_ci(values: list) -> tuple[float, float] | None:
    """Mean and 95% half-width over replicates; None when any replicate has no value."""
    if any(v is None for v in values):
        return None
    v = np.asarray(values, float)
    return float(v.mean()), evaluate.t95(len(v) - 1) * float(v.std(ddof=1)) / math.sqrt(len(v))


def fmt(mc: tuple[float, float] | None, percent: bool = False) -> str:
    """``m ± c`` by the report's one rounding rule (:func:`leanbake.evaluation.report.pm`)."""
    if mc is None:
        return "-"
    if percent:
        return pm(100 * mc[0], 100 * mc[1]).replace(" ± ", "% ± ") + "%"
    return pm(*mc)


def check_rows(name: str, b: np.ndarray, replicates: int) -> list[str]:
    """Markdown rows of the level-0 check of slopes ``b`` (H, W, 2), with ci95 over replicates."""
    out = []
    for enc in CHECK_ENCODINGS:
        runs = [evaluate.quantization_check(evaluate.Surface(name, b), BakeOptions(), enc, seed=k)
                for k in range(replicates)]
        r0 = runs[0]
        t = r0["texel_safe_shininess"]
        f = format_shininess
        for i, chk in enumerate(r0["checks"]):
            figs = {k: mean_ci([r["checks"][i][k] for r in runs]) for k in CHECK_FIGURES}
            out.append(f"| {name} | {enc} | {f(r0['global'])} | {f(t['min'])} | {f(t['p001'])} | {chk['what']} "
                       f"| {f(chk['shininess'])} | {100 * chk['flagged_fraction']:.3g}% "
                       f"| {fmt(figs['lobe_rms_flagged'])} | {fmt(figs['lobe_rms_unflagged'])} "
                       f"| {fmt(figs['error_share_flagged'], percent=True)} |")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("extra", nargs="*", metavar="PATH:SCALE", help="more height maps and their height scales")
    ap.add_argument("--check", action="store_true", help="the level-0 check against the lobe error, with ci95")
    ap.add_argument("--replicates", type=int, default=5, help="independent runs of the check (>= 2)")
    args = ap.parse_args(argv)
    if args.replicates < 2:
        ap.error("--replicates must be at least 2")
    if args.check:
        print(f"| map | encoding | global (Olano) | texel min | 0.1% | check at | s | level-0 texels flagged "
              f"| lobe RMS flagged | lobe RMS unflagged | error share flagged |")
        print("|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    else:
        print("| map | encoding | global (Olano) | texel min | 0.1% | 1% | median | global / min |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
    maps = [(str(SAMPLES_DIR / p), s) for p, s in SAMPLES]
    maps += [(a.rsplit(":", 1)[0], float(a.rsplit(":", 1)[1])) for a in args.extra]
    for path, scale in maps:
        src = load_source(path, BakeOptions(height_scale=scale), ".")
        name = f"`{Path(path).name}`" + (f" (scale {scale:g})" if "normal" not in path else "")
        rows = check_rows(name, src.slopes.b, args.replicates) if args.check else row(name, src.slopes.b)
        print("\n".join(rows), flush=True)


if __name__ == "__main__":
    main()
