"""The extra maps of docs/evaluation.md, as 16-bit PNG height maps in a directory.

    python tools/report_maps.py OUTDIR

* ``wave.png`` (256 x 256): h = 0.5 + 0.3 sin(2 pi x / 16) + 0.004 noise; use height scale 4.
* ``gravel.png`` (512 x 512): 2,600 random paraboloid stones of radius 6-12 texels,
  max-combined, tiling; use height scale 4.
* ``spike.png`` (256 x 256): flat, one texel at 1; use height scale 100.

Then, e.g. ``leanbake report OUTDIR/wave.png --height-scale 4 -s 1000``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio


def write_height(path: Path, h: np.ndarray) -> None:
    q = np.ascontiguousarray(np.rint(np.clip(h, 0, 1) * 65535).astype(np.uint16)[..., None])
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(q.shape[1], q.shape[0], 1, oiio.UINT16)
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    if out is None or not out.open(str(path), spec) or not out.write_image(q):
        raise SystemExit(f"{path}: cannot write: {oiio.geterror()}")
    out.close()


def wave(n: int = 256) -> np.ndarray:
    x = np.arange(n)[None, :] * np.ones((n, 1))
    return 0.5 + 0.3 * np.sin(2 * np.pi * x / 16) + 0.004 * np.random.default_rng(0).random((n, n))


def gravel(n: int = 512, stones: int = 2600, seed: int = 42) -> np.ndarray:
    r = np.random.default_rng(seed)
    h = np.zeros((n, n))
    for _ in range(stones):
        cx, cy, rad, top = r.random() * n, r.random() * n, 6 + 6 * r.random(), 0.5 + 0.5 * r.random()
        k = int(np.ceil(rad))
        ys = np.arange(int(cy) - k, int(cy) + k + 2)
        xs = np.arange(int(cx) - k, int(cx) + k + 2)
        dy, dx = ys[:, None] - cy, xs[None, :] - cx
        cap = top * (1 - (dx * dx + dy * dy) / rad ** 2)
        iy, ix = np.ix_(ys % n, xs % n)
        h[iy, ix] = np.maximum(h[iy, ix], cap)
    return (h - h.min()) / (h.max() - h.min())


def spike(n: int = 256) -> np.ndarray:
    h = np.zeros((n, n))
    h[n // 2, n // 2] = 1.0
    return h


def main(outdir: str) -> None:
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    for name, fn in (("wave", wave), ("gravel", gravel), ("spike", spike)):
        write_height(out / f"{name}.png", fn())
        print(out / f"{name}.png")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
