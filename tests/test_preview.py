"""`leanbake preview`: picture size, labels, and LEAN closer to the truth than plain."""

from __future__ import annotations

import json
import math

import numpy as np
import OpenImageIO as oiio

from conftest import height_png, run_cli
from leanbake.evaluation import evaluate
from leanbake.core import maths
from leanbake.evaluation import preview
from leanbake.options import BakeOptions


def _waves(path):
    y, x = np.mgrid[0:128, 0:128]
    h = 0.5 + 0.25 * np.sin(2 * np.pi * (5 * x + 2 * y) / 128) + 0.25 * np.sin(2 * np.pi * (3 * x - 7 * y) / 128)
    return height_png(path, h)


def test_preview_png_size_and_lean_beats_plain(tmp_path):
    src = _waves(tmp_path / "w.png")
    out = tmp_path / "p.png"
    p = run_cli("preview", src, "--height-scale", "6", "-s", "1000", "-o", out, "--width", "96",
                "--height", "64", "--supersample", "6", "--json", "-q")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    img = oiio.ImageInput.open(str(out))
    spec = img.spec()
    assert (spec.width, spec.height, spec.nchannels) == (4 * 96 + 3 * 2, 64 + preview.LABEL_HEIGHT, 3)
    pixels = img.read_image(oiio.UINT8)
    img.close()
    assert pixels[:preview.LABEL_HEIGHT].max() > 200      # labels are drawn
    err = doc["rmse_vs_truth"]
    assert err["lean"] < err["plain"], err


def test_lean_panel_closer_to_truth_than_plain_in_the_distance():
    # directly on the rendered radiance, for two maps
    for b in (maths.slopes_from_height(np.add.outer(np.zeros(64), 3 * np.sin(2 * np.pi * 4 * np.arange(64) / 64))),
              maths.slopes_from_height(np.random.default_rng(3).normal(0, 1, (64, 64)) * 0.3)):
        imgs = preview.render(evaluate.Surface("t", b), 1000.0, BakeOptions(), 80, 56, 6)
        far = slice(0, 28)
        t = imgs["truth"][far]
        assert t.max() > 0
        e = {k: np.sqrt(np.mean((imgs[k][far] - t) ** 2)) for k in ("plain", "lean")}
        assert e["lean"] < e["plain"], e


def test_trilinear_is_exact_on_linear_data():
    # a level chain of a linear ramp: bilinear/trilinear reproduce the ramp away from the wrap seam
    lv = [np.arange(16, dtype=float)[None, :, None].repeat(4, 0)]
    col = np.array([4.0, 5.5, 8.25])
    got = preview.trilinear(lv, col, np.full(3, 2.0), np.zeros(3))[:, 0]
    np.testing.assert_allclose(got, col - 0.5)


def test_preview_rejects_non_png(tmp_path):
    src = _waves(tmp_path / "w.png")
    p = run_cli("preview", src, "-o", tmp_path / "x.jpg", "-q")
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "PNG" in p.stderr


def test_panel_errors_remove_the_truths_own_noise_and_cover_the_exact_error():
    """A synthetic truth T (known) estimated from noisy sub-samples: the naive relative RMS error
    of a panel X is inflated by the noise; panel_errors' corrected figure lies within its ci95 of
    the exact sqrt(mean((X - T)^2) / mean(T^2)), and its ci95 shrinks with more sub-samples."""
    from leanbake.evaluation import preview as pv
    rng = np.random.default_rng(11)
    H, W = 60, 80
    T = 1.0 + np.sin(np.linspace(0, 6, W))[None, :] * np.ones((H, 1))
    X = T + 0.3 * np.cos(np.linspace(0, 9, H))[:, None]
    exact = math.sqrt(np.mean((X - T) ** 2) / np.mean(T ** 2))
    cis = []
    for count in (16, 256):
        samples = T + rng.normal(0.0, 3.0, (count, H, W))      # sub-sample noise sd 3 >> the signal
        sums = np.zeros((pv.TRUTH_SUBSETS, H, W))
        for k in range(count):
            sums[k % pv.TRUTH_SUBSETS] += samples[k]
        truth, var = pv.truth_from_subsets(sums, count)
        np.testing.assert_allclose(np.mean(var), 9.0 / count, rtol=0.05)
        naive = math.sqrt(np.mean((X - truth) ** 2) / np.mean(truth ** 2))
        fig = pv.panel_errors({"x": X, "truth": truth, "truth_var": var}, ["x"])["x"]
        assert abs(fig["value"] - exact) <= fig["ci95"], (count, fig, exact)
        assert naive - exact > 3 * fig["ci95"] or count == 256
        cis.append(fig["ci95"])
    assert cis[1] < 0.5 * cis[0]
