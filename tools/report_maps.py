"""The extra maps of docs/evaluation.md, as 16-bit PNG height maps in a directory.

    python tools/report_maps.py OUTDIR

Deterministic (fixed seeds of ``numpy.random.default_rng``); every map tiles.

* ``wave.png`` (256 x 256): h = 0.5 + 0.3 sin(2 pi x / 16) + 0.004 noise; use height scale 4.
* ``gravel.png`` (512 x 512): isotropic gravel of 2,600 rounded stones (spherical-cap
  profile h = top sqrt(1 - r^2/R^2), radius R 6-12 texels, so the flanks are steep),
  max-combined; use height scale 4.  A few steep flank texels dominate the second
  moment M: the map on which LEAN falls behind the isotropic methods.
* ``gravel_caps.png`` (512 x 512): the same stones with a paraboloid profile
  h = top (1 - r^2/R^2), whose flanks are gentle; use height scale 4.
* ``spike.png`` (256 x 256) and ``spike128.png`` (128 x 128): flat, one texel at 1; use
  height scale 100.

Then, e.g. ``leanbake report OUTDIR/wave.png --height-scale 4 -s 1000``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio


def write_height(path: Path, h: np.ndarray) -> None:
    """Write ``h`` (H, W) in [0, 1] as a 1-channel 16-bit linear PNG."""
    q = np.ascontiguousarray(np.rint(np.clip(h, 0, 1) * 65535).astype(np.uint16)[..., None])
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(q.shape[1], q.shape[0], 1, oiio.UINT16)
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    if out is None or not out.open(str(path), spec) or not out.write_image(q):
        raise SystemExit(f"{path}: cannot write: {oiio.geterror()}")
    out.close()


def wave(n: int = 256) -> np.ndarray:
    """The anisotropic wave field, (n, n) heights in [0.196, 0.804]."""
    x = np.arange(n)[None, :] * np.ones((n, 1))
    return 0.5 + 0.3 * np.sin(2 * np.pi * x / 16) + 0.004 * np.random.default_rng(0).random((n, n))


def gravel(n: int = 512, stones: int = 2600, seed: int = 42, profile: str = "round") -> np.ndarray:
    """Random stones, max-combined on a torus, normalized to [0, 1].

    ``profile``: ``round`` (spherical cap top sqrt(1 - r^2/R^2): steep flanks) or
    ``caps`` (paraboloid top (1 - r^2/R^2): gentle flanks).  The stones (centre,
    radius 6-12 texels, top 0.5-1) are the same for both profiles.
    """
    r = np.random.default_rng(seed)
    h = np.zeros((n, n))
    for _ in range(stones):
        cx, cy, rad, top = r.random() * n, r.random() * n, 6 + 6 * r.random(), 0.5 + 0.5 * r.random()
        k = int(np.ceil(rad))
        ys = np.arange(int(cy) - k, int(cy) + k + 2)
        xs = np.arange(int(cx) - k, int(cx) + k + 2)
        dy, dx = ys[:, None] - cy, xs[None, :] - cx
        q = 1 - (dx * dx + dy * dy) / rad ** 2
        cap = top * (np.sqrt(np.clip(q, 0, None)) if profile == "round" else q)
        iy, ix = np.ix_(ys % n, xs % n)
        h[iy, ix] = np.maximum(h[iy, ix], cap)
    return (h - h.min()) / (h.max() - h.min())


def spike(n: int = 256) -> np.ndarray:
    """A flat map with one texel at 1."""
    h = np.zeros((n, n))
    h[n // 2, n // 2] = 1.0
    return h


MAPS = {"wave": wave, "gravel": gravel, "gravel_caps": lambda: gravel(profile="caps"), "spike": spike,
        "spike128": lambda: spike(128)}


def main(outdir: str) -> None:
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    for name, fn in MAPS.items():
        write_height(out / f"{name}.png", fn())
        print(out / f"{name}.png")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
