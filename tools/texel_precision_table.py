"""The per-texel precision table of docs/numerics.md "Per-texel criterion".

Run ``make stability`` (or ``python tools/texel_precision_table.py`` from the repository root).
For each sample asset at its suggested height scale, and for any extra
``PATH:SCALE`` arguments, and each of EXR half, DDS unorm16 and EXR float: Olano's
global max safe shininess 1/eps_V, and the per-texel safe shininess s_max
(tau = 1) over all texels of all levels: its minimum, 0.1%, 1% and 50%
quantiles, and how much stricter the minimum is than the global figure.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from leanbake.core.pipeline import lean_roles, load_source
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.core.precision import format_shininess, lean_precision, texel_precision
from leanbake.options import BakeOptions

SAMPLES_DIR = Path(__file__).resolve().parent.parent / "sample_assets"
SAMPLES = [("rock_height.png", 8), ("pebbles_normal.png", 1), ("water_a_height.png", 16),
           ("water_b_height.png", 5)]
ENCODINGS_SHOWN = [("EXR half", "half"), ("DDS unorm16", "unorm16"), ("EXR float", "float")]


def row(name: str, b: np.ndarray) -> list[str]:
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


def main(extra: list[str]) -> None:
    print("| map | encoding | global (Olano) | texel min | 0.1% | 1% | median | global / min |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    maps = [(str(SAMPLES_DIR / p), s) for p, s in SAMPLES]
    maps += [(a.rsplit(":", 1)[0], float(a.rsplit(":", 1)[1])) for a in extra]
    for path, scale in maps:
        src = load_source(path, BakeOptions(height_scale=scale), ".")
        name = f"`{Path(path).name}`" + (f" (scale {scale:g})" if "normal" not in path else "")
        print("\n".join(row(name, src.slopes.b)))


if __name__ == "__main__":
    main(sys.argv[1:])
