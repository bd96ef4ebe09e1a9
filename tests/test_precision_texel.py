"""The per-texel precision criterion, against a re-derivation from the written files.

Definition (docs/numerics.md "Per-texel criterion"): per texel of every level,
dSigma = Sigma_decoded - Sigma_exact (Sigma = M - B B^T), dB = B_decoded - B_exact,
lam = max(0, lambda_min(Sigma_exact)); artifact-free at s when
||dSigma||_2 <= tau (lam + 1/s) and |dB|^2 <= tau^2 (lam + 1/s), so
s_max = 1 / max(||dSigma||_2 / tau - lam, |dB|^2 / tau^2 - lam), unbounded when both <= 0.

The reference here takes the exact moments from tests/leanref.py (plain numpy box
averages of the slopes), the decoded ones from the written EXR and DDS files (read
with OpenImageIO and by DDS offsets, decoded from the manifest alone), and the
matrix norms from numpy's eigvalsh; nothing of leanbake's precision code.

A default bake counts the criterion in the banded float32 pipeline: its figures
agree with the re-derivation within the pipeline's proven bound W
(``banded.texel_error_bound``, used here as the tolerance only), its quantiles
also within the histogram's resolution, never above the truth.  A bake that
takes the in-memory float64 path (here ``--dds-format auto``) agrees to 1e-6.
"""

from __future__ import annotations

import json
import math

import numpy as np
import OpenEXR
import pytest

import leanref
from conftest import height_png, run_cli


def spectral(m3):
    """Spectral norm of symmetric 2x2 [[xx, xy], [xy, yy]] given as (..., 3)."""
    mats = np.stack([np.stack([m3[..., 0], m3[..., 1]], -1), np.stack([m3[..., 1], m3[..., 2]], -1)], -2)
    return np.abs(np.linalg.eigvalsh(mats)).max(-1)


def ref_smax(exact, decoded, tau=1.0):
    """s_max per texel (inf: unbounded) from (..., 8) arrays in leanref.SEMANTICS order."""
    d_sigma = spectral(leanref.sigma(decoded) - leanref.sigma(exact))
    lam = np.maximum(leanref.min_eigenvalue(leanref.sigma(exact)), 0.0)
    db2 = np.sum((decoded[..., 3:5] - exact[..., 3:5]) ** 2, -1)
    worst = np.maximum(d_sigma / tau - lam, db2 / tau ** 2 - lam)
    with np.errstate(divide="ignore"):
        return np.where(worst > 0, 1.0 / worst, np.inf)


def ref_quantiles(levels):
    flat = np.sort(np.concatenate([lv.ravel() for lv in levels]))
    n = len(flat)
    pick = {"min": 0, "p001": int(math.floor(0.001 * n)), "p01": int(math.floor(0.01 * n)),
            "p50": int(math.floor(0.5 * n))}
    return {k: (None if not np.isfinite(flat[i]) else flat[i]) for k, i in pick.items()}


def gravel(n=64, seed=3):
    """Isotropic random bumps in [0, 1] (exactly representable in 16 bits)."""
    r = np.random.default_rng(seed)
    f = np.fft.fftfreq(n) * n
    fx, fy = np.meshgrid(f, f)
    amp = np.exp(-0.5 * ((np.hypot(fx, fy) - 6) / 2) ** 2)
    h = np.real(np.fft.ifft2(amp * (r.normal(size=(n, n)) + 1j * r.normal(size=(n, n)))))
    h = (h - h.min()) / (h.max() - h.min())
    return np.rint(h * 65535) / 65535


def _baked(tmp_path_factory, dds_format):
    tmp = tmp_path_factory.mktemp("texel")
    h = gravel()
    src = height_png(tmp / "gravel.png", h)
    out = tmp / "out"
    run_cli("bake", src, "-o", out, "--height-scale", "4", "--format", "exr,dds", "--exr-type", "half",
            "--dds-format", dds_format, "--precision-map", out / "smax.exr", "--precision-map-levels", "-q",
            check=True)
    manifest = out / "gravel.lean.json"
    exact = leanref.ref_levels(leanref.ref_moments(leanref.ref_slopes(h, 4.0)))
    decoded = leanref.decode_manifest(manifest)
    ref = {c: [ref_smax(e, d) for e, d in zip(exact, decoded[c]["levels"])] for c in decoded}
    doc = json.loads(manifest.read_text())
    if dds_format == "auto":          # the in-memory float64 path: exact to rounding
        tol = {c: 0.0 for c in decoded}
    else:                             # the banded float32 pipeline: its proven bound, in 1/s
        from leanbake.core import banded, inputs, pipeline
        from leanbake.core.encoding import ENCODINGS
        from leanbake.options import BakeOptions
        options = BakeOptions(height_scale=4.0, formats=("exr", "dds"))
        bands = banded.ImageBands(inputs.read_image(src), "height", options)
        stats = banded.plan(bands, options, [ENCODINGS["half"], ENCODINGS["unorm16"]])
        tol = {c: banded.texel_error_bound(stats, ENCODINGS[decoded[c]["encoding"]], options) for c in decoded}
    return {"doc": doc, "exact": exact, "ref": ref, "out": out, "src": src, "tol": tol,
            "banded": dds_format != "auto"}


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A default (banded) bake: EXR half + DDS unorm16, with the precision map's mip chain."""
    return _baked(tmp_path_factory, "unorm16")


@pytest.fixture(scope="module")
def baked_in_memory(tmp_path_factory):
    """The same through the in-memory float64 path (``--dds-format auto``: DDS float16)."""
    return _baked(tmp_path_factory, "auto")


RES = 2.0 ** -10   # the banded quantiles' histogram resolution (banded.HIST_BITS)


@pytest.mark.parametrize("which", ["baked", "baked_in_memory"])
def test_manifest_figures_match_the_re_derivation(request, which):
    baked = request.getfixturevalue(which)
    doc, ref = baked["doc"], baked["ref"]
    for container in ("exr", "dds"):
        rec = doc["precision"][container]
        assert rec["tau"] == 1.0
        want = ref_quantiles(ref[container])
        w = baked["tol"][container]
        for key in ("min", "p001", "p01", "p50"):
            got = rec["texel_safe_shininess"][key]
            if not baked["banded"]:
                assert got == pytest.approx(want[key], rel=1e-6), (container, key)
            elif key == "min":            # exact minimum of the float32 pipeline's values: within W
                assert abs(1 / got - 1 / want[key]) <= w * (1 + 1e-6), (container, key, got, want[key], w)
            else:                         # never above the truth (beyond W), at most RES below
                assert 1 / got >= 1 / want[key] - w * (1 + 1e-6), (container, key, got, want[key])
                assert 1 / got <= (1 / want[key] + w) * (1 + RES) * (1 + 1e-6), (container, key, got, want[key])
        # ordered, and the quantile really bounds the share of texels below it
        t = rec["texel_safe_shininess"]
        assert t["min"] <= t["p001"] <= t["p01"] <= t["p50"]
        flat = np.concatenate([lv.ravel() for lv in ref[container]])
        # (1e-9: the re-derivation's rounding; W: the banded pipeline's values against float64)
        below = lambda s: np.mean(flat < s * (1 - 1e-9) / (1 + w * s))
        assert below(t["p001"]) <= 0.001 and below(t["p01"]) <= 0.01


def _map_close(got, want, w):
    """s_max pixels: in 1/s within W (0 for the in-memory path) plus float32 storage (rel 1e-6)."""
    finite = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), finite)
    g, t = 1 / got[finite], 1 / want[finite]
    assert np.all(np.abs(g - t) <= w * (1 + 1e-6) + 1e-6 * t), np.max(np.abs(g - t) - w)


@pytest.mark.parametrize("which", ["baked", "baked_in_memory"])
def test_precision_map_is_level0_s_max_safe_in_every_container(request, which):
    baked = request.getfixturevalue(which)
    ref, w = baked["ref"], max(baked["tol"].values())
    f = OpenEXR.File(str(baked["out"] / "smax.exr"))                   # second, independent reader
    want0 = np.minimum(ref["exr"][0], ref["dds"][0])
    got0 = np.array(f.parts[0].channels["Y"].pixels, dtype=np.float64)
    assert got0.shape == want0.shape
    _map_close(got0, want0, w)
    levels = leanref.read_exr_levels_oiio(baked["out"] / "smax.exr")   # the optional mip chain
    assert len(levels) == len(ref["exr"])
    for got, a, b in zip(levels, ref["exr"], ref["dds"]):
        _map_close(got[..., 0].astype(np.float64), np.minimum(a, b), w)


def test_level0_has_no_covariance_so_only_one_over_s_protects_it(baked):
    exact, ref = baked["exact"], baked["ref"]
    assert np.max(np.abs(leanref.sigma(exact[0]))) < 1e-12          # one slope per texel: Sigma = 0
    assert np.min(leanref.min_eigenvalue(leanref.sigma(exact[2]))) > 0
    n0, n = exact[0].shape[0] * exact[0].shape[1], sum(lv.shape[0] * lv.shape[1] for lv in exact)
    assert n0 / n == pytest.approx(0.75, abs=0.001)                   # level 0: 3/4 of all texels
    # the low quantiles are set by level-0 texels
    flat = np.concatenate([lv.ravel() for lv in ref["exr"]])
    level = np.concatenate([np.full(lv.size, L) for L, lv in enumerate(ref["exr"])])
    lowest = np.argsort(flat)[:int(0.01 * len(flat)) + 1]
    assert np.all(level[lowest] == 0)


def test_per_texel_minimum_is_stricter_than_olanos_global_figure(baked):
    for container in ("exr", "dds"):
        rec = baked["doc"]["precision"][container]
        ratio = rec["max_safe_shininess"] / rec["texel_safe_shininess"]["min"]
        assert 1.0 < ratio < 3.0, (container, ratio)


def _bake(baked, tmp_path, *args):
    return run_cli("bake", baked["src"], "-o", tmp_path / "o", "--height-scale", "4", "--format", "exr",
                   "--exr-type", "half", *args)


def test_bake_checks_the_chosen_precision_mode(baked, tmp_path):
    rec = baked["doc"]["precision"]["exr"]
    t, glob = rec["texel_safe_shininess"], rec["max_safe_shininess"]
    between = math.sqrt(t["min"] * glob)            # above the per-texel minimum, below Olano's figure
    assert _bake(baked, tmp_path, "--shininess", f"{between:.6g}", "-q").returncode == 0    # global default
    p = _bake(baked, tmp_path, "--shininess", f"{between:.6g}", "--precision", "texel", "-q")
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "per-texel safe limit" in p.stderr, p.stderr
    s = 0.999 * t["p001"]
    p = _bake(baked, tmp_path, "--shininess", f"{s:.6g}", "--precision", "texel:p001")
    assert p.returncode == 0, p.stderr
    assert "at most 0.1% of texels may show quantization artifacts" in p.stderr
    m = json.loads((tmp_path / "o" / "gravel.lean.json").read_text())
    assert m["shininess"]["precision"] == "texel:p001" and m["shininess"]["unsafe"] == []
    p = _bake(baked, tmp_path, "--shininess", f"{1.01 * t['p001']:.6g}", "--precision", "texel:p001", "-q")
    assert p.returncode == 1 and "at most 0.1% of texels" in p.stderr and p.stderr.count("\n") == 1


@pytest.mark.parametrize("args,code", [(["--precision", "texel:p7"], 2), (["--precision", "local"], 2),
                                       (["--tau", "0"], 1), (["--tau", "nan"], 1),
                                       (["--precision-map", "x.png"], 1)])
def test_bad_precision_options_are_one_line(baked, tmp_path, args, code):
    p = _bake(baked, tmp_path, "--shininess", "100", "-q", *args)
    assert p.returncode == code, p.stderr
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("leanbake: error:") and "Traceback" not in p.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_info_shows_global_and_per_texel_figures(baked):
    p = run_cli("info", baked["out"] / "gravel.lean.json", check=True)
    assert "(global, Olano)" in p.stdout and "per-texel safe shininess (tau 1): min" in p.stdout


def test_preview_overlays_the_map(baked, tmp_path):
    t = baked["doc"]["precision"]["exr"]["texel_safe_shininess"]
    p = run_cli("preview", baked["src"], "--height-scale", "4", "-s", f"{t['p01']:.6g}", "-o", tmp_path / "p.png",
                "--precision-map", baked["out"] / "smax.exr", "--width", "64", "--height", "40",
                "--supersample", "1", "--json", "-q")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["flagged_pixels"] > 0
    bad = run_cli("preview", baked["src"], "-o", tmp_path / "q.png", "--precision-map", baked["src"], "-q")
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1


def test_level0_check_puts_the_lobe_error_on_flagged_texels_with_honest_ci95():
    """The report's level-0 check: texels the criterion flags carry the larger lobe error, beyond
    both ci95; and the ci95 is honest: over 8 independent runs, the spread of each figure agrees
    with its reported ci95 / 1.96 (sd ratio inside the chi-square(7) 99.8% range, 0.42 .. 1.86)."""
    from leanbake.evaluation import evaluate
    from leanbake.options import BakeOptions
    b = leanref.ref_slopes(np.random.default_rng(3).random((64, 64)), 4.0)
    surface = evaluate.Surface("noise", b)
    runs = [evaluate.quantization_check(surface, BakeOptions(), "half", groups=4, seed=k) for k in range(8)]
    checked = 0
    for i, c in enumerate(runs[0]["checks"]):
        for key in ("lobe_rms_flagged", "lobe_rms_unflagged"):
            if c[key] is None:
                continue
            values = np.array([r["checks"][i][key] for r in runs])
            sigma = np.mean([r["checks"][i][key + "_ci95"] for r in runs]) / 1.96
            assert 0 < sigma < 0.02 * c[key]
            assert 0.42 < values.std(ddof=1) / sigma < 1.86, (c["what"], key, values.std(ddof=1), sigma)
            checked += 1
        if c["what"] != "texel min":   # nothing is flagged at the minimum, by construction
            assert c["flagged_fraction"] > 0
            assert (c["lobe_rms_flagged"] - c["lobe_rms_flagged_ci95"]
                    > 2 * (c["lobe_rms_unflagged"] + c["lobe_rms_unflagged_ci95"]))
    assert checked == 5
