"""Measure what each encoding can hold: max safe shininess per encoding and map.

Run ``make stability`` (or ``python tools/stability_table.py`` from the repository root).  It prints
the Markdown table of README "Numerical stability": for each sample asset (at
its suggested height scale) and for synthetic periodic waves scaled to
max |B| = 0.1, 0.25, 0.5 and 1, the largest s whose 1/s exceeds the measured
stored-variance error eps_V = max(eps_M, 2 max|B| eps_B) of each encoding.

The limits are measured the way a bake measures them: through the banded
pipeline, each encoding in the working type a bake writing it would use
(float32 where proven precise enough, docs/numerics.md).  ``--reference``
prints the same table from the float64 whole-map pipeline instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import sys

from leanbake.core import banded, maths
from leanbake.core.pipeline import LEAN_LAYOUT, lean_levels, load_source
from leanbake.core.encoding import ENCODINGS
from leanbake.core.precision import format_shininess, safe_shininess, shininess_table
from leanbake.formats.registry import ENCODING_LABELS
from leanbake.options import BakeOptions

LABELS = list(ENCODING_LABELS)
SAMPLES_DIR = Path(__file__).resolve().parent.parent / "sample_assets"
SAMPLES = [("rock_height.png", 8), ("pebbles_normal.png", 1), ("water_a_height.png", 16),
           ("water_b_height.png", 5)]


def limits(b: np.ndarray, options: BakeOptions = BakeOptions()) -> dict:
    """Max safe shininess per encoding label for level-0 slopes ``b`` (H, W, 2), as a bake measures it."""
    bands = banded.SlopeBands(b)
    stats = banded.statistics(bands, options, np.float32)
    coded = banded.measure(bands, options, stats, [ENCODINGS[e] for e in ENCODING_LABELS.values()])
    return shininess_table(coded, stats.b_max)


def reference_limits(b: np.ndarray, options: BakeOptions = BakeOptions()) -> dict:
    """:func:`limits` from the float64 whole-map pipeline."""
    roles = {r: lean_levels(b, options, ch) for r, ch in LEAN_LAYOUT.items()}
    return safe_shininess(roles, float(np.abs(b).max()))


def synthetic_slopes(size: int = 256, seed: int = 4) -> np.ndarray:
    """Slopes of a periodic sum of 12 random waves (isotropic), (size, size, 2)."""
    rng = np.random.default_rng(seed)
    r, c = np.mgrid[0:size, 0:size] * (2 * np.pi / size)
    h = sum(rng.uniform(0.5, 1) * np.sin(kx * c + ky * r + rng.uniform(0, 6.3))
            for kx, ky in rng.integers(-12, 13, (12, 2)))
    return maths.slopes_from_height(h)


def main(argv: list[str] | None = None) -> None:
    measure = reference_limits if "--reference" in (sys.argv[1:] if argv is None else argv) else limits
    print("| map | max abs B | " + " | ".join(LABELS) + " |")
    print("|---|---|" + "---|" * len(LABELS))

    def row(name: str, b: np.ndarray) -> None:
        t = measure(b)
        print(f"| {name} | {np.abs(b).max():.3g} | " + " | ".join(format_shininess(t[k]) for k in LABELS) + " |")

    for path, scale in SAMPLES:
        src = load_source(str(SAMPLES_DIR / path), BakeOptions(height_scale=scale), ".")
        row(f"`{path}`" + (f" (scale {scale})" if "height" in path else ""), src.slopes.b)
    b0 = synthetic_slopes()
    for target in (0.1, 0.25, 0.5, 1.0):
        row(f"synthetic waves, max abs B = {target}", b0 * (target / np.abs(b0).max()))


if __name__ == "__main__":
    main()
