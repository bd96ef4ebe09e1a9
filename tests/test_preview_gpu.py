"""`leanbake preview --gpu`: the four panels shaded by the generated GLSL on EGL agree with numpy.

Tolerance: the GPU shades in float32 (llvmpipe filters in full float), the
numpy preview in float64 from the same half-float textures and the same
per-pixel geometry, so every panel agrees to a relative 1e-3 wherever the
numpy radiance exceeds 1e-3 of the panel's maximum (measured here: ~1e-4),
and the tone-mapped PNGs to within one 8-bit level.
"""

from __future__ import annotations

import json

import numpy as np
import OpenImageIO as oiio
import pytest

import gpu
from conftest import height_png, run_cli
from leanbake.core import maths
from leanbake.core.pipeline import BakeOptions
from leanbake.evaluation import evaluate, preview, preview_gpu

pytestmark = pytest.mark.gpu
TOLERANCE = 1e-3


def _waves(n=128):
    y, x = np.mgrid[0:n, 0:n]
    return 0.5 + 0.25 * np.sin(2 * np.pi * (5 * x + 2 * y) / n) + 0.25 * np.sin(2 * np.pi * (3 * x - 7 * y) / n)


def _render_gpu(*args):
    try:
        return preview_gpu.render(*args)
    except preview_gpu.GpuUnavailable as e:
        gpu.unavailable(str(e))


def test_gpu_panels_match_the_numpy_preview():
    surface = evaluate.Surface("waves", maths.slopes_from_height(_waves() * 6 - 3))
    args = (surface, 1000.0, BakeOptions(), 96, 64, 4)
    cpu, gpu_images = preview.render(*args), _render_gpu(*args)
    np.testing.assert_array_equal(cpu["ground"], gpu_images["ground"])
    for key, _ in preview.PANELS:
        ref, got = cpu[key], gpu_images[key]
        assert np.all(np.isfinite(got))
        big = ref > 1e-3 * ref.max()
        assert big.sum() > 100, key
        rel = np.max(np.abs(got[big] - ref[big]) / ref[big])
        gpu.MEASURED[f"preview --gpu panel {key}"] = {"ndf": rel, "specular": rel, "pixels": int(big.sum())}
        assert rel <= TOLERANCE, (key, rel)
        assert np.all(got[~big] <= 2e-3 * ref.max()), key  # dim pixels stay dim
    # the PNG's tone map (one white for both: the numpy truth's 99.5th percentile), in 8-bit levels
    truth = cpu["truth"]
    white = np.percentile(truth[truth > 0], 99.5)
    for key, _ in preview.PANELS:
        a, b = (np.rint(np.clip(img[key] / white, 0, 1) ** (1 / 2.2) * 255) for img in (cpu, gpu_images))
        assert np.max(np.abs(a - b)) <= 1, key


def test_preview_gpu_cli_writes_the_png(tmp_path):
    src = height_png(tmp_path / "w.png", _waves())
    out = tmp_path / "p.png"
    p = run_cli("preview", src, "--gpu", "--height-scale", "6", "-s", "1000", "-o", out, "--width", "64",
                "--height", "48", "--supersample", "2", "--json", "-q")
    if p.returncode != 0 and "no EGL" in p.stderr:
        gpu.unavailable(p.stderr.strip())
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["renderer"] == "gpu" and doc["rmse_vs_truth"]["lean"] < doc["rmse_vs_truth"]["plain"]
    img = oiio.ImageInput.open(str(out))
    assert (img.spec().width, img.spec().height) == (4 * 64 + 3 * 2, 48 + preview.LABEL_HEIGHT)
    img.close()
