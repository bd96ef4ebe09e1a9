#!/usr/bin/env python3
"""Deterministic generator for the layer samples of the scene (``scene.toml``).

Run from anywhere:

    .venv/bin/python sample_assets/generate_layers.py

It writes, next to this file, an *uncorrelated* pair of tiling height maps
(512x512, uint16, 1 channel, linear):

    cloth_warp_height.png   ridges that vary along x (columns) only
    cloth_weft_height.png   ridges that vary along y (rows) only

Each is a sum of integer-frequency cosines (so it tiles) with a seeded
numpy Generator.  Because one layer depends on x only and the other on y
only, their slopes are uncorrelated inside every (separable, box or tent)
mip footprint: E[bf bg^T] = Bf Bg^T exactly, so the run-time approximation
of a mixture is exact and the planner leaves the mixture texture out.
Suggested height scale for both: ``CLOTH_SCALE`` (printed slope statistics
are at that scale).  The helpers (PNG writing and read-back checks, slope
statistics) are those of ``generate.py``.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import generate as g  # noqa: E402

CLOTH_SCALE = 6.0
SEEDS = {"cloth_warp_height.png": 5005, "cloth_weft_height.png": 6006}


def ridges(seed: int, axis: int, count: int = 6, kmin: int = 8, kmax: int = 48) -> np.ndarray:
    """Normalised [0, 1] sum of cosines along one axis (1: varies with column, 0: with row)."""
    rng = np.random.default_rng(seed)
    t = np.arange(g.N, dtype=np.float64)
    h = np.zeros(g.N)
    for k in rng.choice(np.arange(kmin, kmax + 1), size=count, replace=False):
        h += k ** -1.0 * rng.uniform(0.7, 1.3) * np.cos(2 * np.pi * k * t / g.N + rng.uniform(0, 2 * np.pi))
    h = g.normalise01(h)
    return np.tile(h[None, :], (g.N, 1)) if axis == 1 else np.tile(h[:, None], (1, g.N))


def main() -> int:
    for name, axis in (("cloth_warp_height.png", 1), ("cloth_weft_height.png", 0)):
        stored = g.save_height(name, ridges(SEEDS[name], axis))
        with np.errstate(divide="ignore"):  # one principal slope is 0: aniso = inf
            st = g.slope_stats(*g.slopes(stored * CLOTH_SCALE))
        g.check_slopes(name, st)
        size, digest = g.check_file(name)
        print(f"{name}: {size} bytes sha256={digest}\n    --height-scale {CLOTH_SCALE:g}: {g.fmt_stats(st)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
