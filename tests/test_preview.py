"""`leanbake preview`: picture size, labels, and LEAN closer to the truth than plain."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import OpenImageIO as oiio
import pytest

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


def test_preview_never_replaces_its_input_or_precision_map(tmp_path):
    """``preview IN.png -o IN.png``, or ``-o`` its precision map (an EXR under a .png name): one
    line, exit 1, the file as it was; an input is never overwritten."""
    src = _waves(tmp_path / "in.png")
    pmap = tmp_path / "smax.exr"
    run_cli("bake", src, "-o", tmp_path / "out", "-q", "--precision-map", pmap, check=True)
    pmap = pmap.rename(tmp_path / "smax.png")
    for target in (src, pmap):
        before = target.read_bytes()
        p = run_cli("preview", src, "-o", target, "--precision-map", pmap, "--width", 16, "--height", 16,
                    "--supersample", 1, "-q")
        assert p.returncode == 1 and p.stderr.splitlines() == [
            f"leanbake: error: {target}: is an input of this run; an input is never overwritten"], p.stderr
        assert target.read_bytes() == before


def test_preview_refuses_its_input_as_output_before_rendering(tmp_path, monkeypatch):
    """The refusal comes before the render (a 4096-pixel panel would take minutes first)."""
    from leanbake.errors import OutputError
    from leanbake.evaluation import techniques

    src = _waves(tmp_path / "in.png")

    def render(*args, **kwargs):
        raise AssertionError("rendered before the output was checked")

    monkeypatch.setattr(preview, "render", render)
    surface = techniques.Surface("in", np.zeros((8, 8, 2)))
    with pytest.raises(OutputError, match="is an input of this run"):
        preview.preview(surface, 100.0, BakeOptions(), src, width=16, height=16, supersample=1, source=src)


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


def test_panel_errors_are_scale_free_and_none_for_an_unresolved_truth():
    """The relative error sqrt(mean((X - T)^2) / mean(T^2)) and its ci95 do not change when every
    radiance is scaled by c, down to c = 1e-150 (where mean(T^2)^2 and the radiance^4 variances underflow to 0).  A truth
    whose mean square is within its own noise has no relative error: a black truth, or one whose
    every lit pixel is lit by one sub-sample of four (its variance estimate is then exactly
    truth^2): value and ci95 are None."""
    rng = np.random.default_rng(5)
    H, W, count = 20, 30, 16
    T = 1.0 + rng.random((H, W))
    X = T + 0.2 * rng.standard_normal((H, W))
    samples = T + rng.normal(0.0, 0.5, (count, H, W))
    sums = np.stack([samples[k::preview.TRUTH_SUBSETS].sum(0) for k in range(preview.TRUTH_SUBSETS)])
    figs = {}
    for c in (1.0, 1e-150):
        truth, var = preview.truth_from_subsets(sums * c, count)
        figs[c] = preview.panel_errors({"x": X * c, "truth": truth, "truth_var": var}, ["x"])["x"]
    assert figs[1.0]["value"] > 0
    for key in ("value", "ci95"):
        assert figs[1e-150][key] == pytest.approx(figs[1.0][key], rel=1e-9)

    glints = np.zeros((preview.TRUTH_SUBSETS, H, W))
    glints[rng.integers(0, preview.TRUTH_SUBSETS, (H, W)), np.arange(H)[:, None], np.arange(W)] = 5.0
    for sums in (np.zeros_like(glints), glints, glints * 1e-300):
        truth, var = preview.truth_from_subsets(sums, preview.TRUTH_SUBSETS)
        fig = preview.panel_errors({"x": X, "truth": truth, "truth_var": var}, ["x"])["x"]
        assert fig == {"value": None, "ci95": None}


def _random_heights(path):
    """64 x 64 16-bit random heights: at --height-scale 100 the truth's glints are one sub-sample each."""
    from conftest import write_image
    return write_image(path, (np.random.default_rng(0).random((64, 64)) * 65535).astype(np.uint16))


def test_preview_of_an_unresolved_truth_writes_null_figures_and_a_warning(tmp_path):
    src = _random_heights(tmp_path / "r.png")
    out = tmp_path / "p.png"
    p = run_cli("preview", src, "-o", out, "--json", "--width", "64", "--height", "32", "--supersample", "2",
                "--height-scale", "100")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert set(doc["rmse_vs_truth"].values()) == {None}
    assert any("not resolved" in w for w in doc["warnings"])
    lines = [json.loads(ln) for ln in p.stderr.splitlines()]   # --json: stderr is JSON lines only
    assert any("not resolved" in ln.get("warning", "") for ln in lines)
    assert any("plain n/a" in ln.get("message", "") for ln in lines)
    assert out.read_bytes().startswith(b"\x89PNG")


def test_a_failed_preview_keeps_the_earlier_png(tmp_path, monkeypatch):
    """The PNG is staged and renamed only once everything is computed: an error while computing
    the figures leaves the earlier preview as it was, and no temporary file."""
    src = _random_heights(tmp_path / "r.png")
    out = tmp_path / "p.png"
    out.write_bytes(b"earlier preview")
    surface = evaluate.Surface("r", maths.slopes_from_height(np.random.default_rng(0).random((16, 16))))

    def broken(images, keys):
        raise ZeroDivisionError("figures")
    monkeypatch.setattr(preview, "panel_errors", broken)
    with pytest.raises(ZeroDivisionError):
        preview.preview(surface, 100.0, BakeOptions(), out, width=16, height=16, supersample=1)
    assert out.read_bytes() == b"earlier preview"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "r.png"]


def test_preview_to_a_file_name_that_is_not_utf8(tmp_path):
    src = _random_heights(tmp_path / "r.png")
    name = os.fsdecode(b"p\xff.png")
    p = run_cli("preview", src, "-o", tmp_path / name, "-q", "--width", "32", "--height", "16",
                "--supersample", "1")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")
    assert [q.name for q in tmp_path.iterdir() if q.name.startswith(".")] == []


def test_png_encoder_reads_back_exactly_through_openimageio(tmp_path):
    """The preview's own PNG encoder, read by an independent reader (OpenImageIO's libpng):
    every pixel of an odd-sized random image, 8-bit RGB, marked sRGB."""
    from leanbake.formats import png

    pixels = np.random.default_rng(11).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    path = tmp_path / "t.png"
    path.write_bytes(png.encode_rgb8(pixels))
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    assert (spec.width, spec.height, spec.nchannels, spec.format) == (7, 5, 3, oiio.UINT8)
    back = inp.read_image(format=oiio.UINT8)
    inp.close()
    assert np.array_equal(back, pixels)
    assert "srgb" in str(spec.getattribute("oiio:ColorSpace")).lower()
