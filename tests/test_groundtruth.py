"""Ground truth: footprints consistent with the mip chain, the mixture by brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from leanbake.evaluation import evaluate
from leanbake.evaluation import groundtruth
from leanbake.core import maths
from leanbake.evaluation import shading


@pytest.mark.parametrize("size,mip_filter,edge", [((16, 16), "box", "wrap"), ((37, 22), "box", "clamp"),
                                                  ((20, 13), "tent", "wrap"), ((9, 30), "tent", "clamp")])
def test_footprint_weights_reproduce_the_mip_chain(size, mip_filter, edge, rng):
    w, h = size
    b = rng.normal(0, 0.4, (h, w, 2))
    samples = groundtruth.select_texels(w, h, max_texels=16)
    weights = groundtruth.footprints(w, h, samples, mip_filter=mip_filter, edge=edge)
    chain = maths.mip_chain(maths.base_moments(b), mip_filter=mip_filter, edge=edge)
    for smp, wts, lv in zip(samples, weights, chain):
        r, c = smp.grid()
        np.testing.assert_allclose(groundtruth.footprint_moments(b, smp, wts), lv[r, c], atol=1e-12)
        assert np.all(wts[0] >= 0) and np.all(wts[1] >= 0)
        np.testing.assert_allclose(wts[0].sum(1), 1)
        np.testing.assert_allclose(wts[1].sum(1), 1)


def test_box_footprint_is_exactly_the_covered_texels():
    samples = groundtruth.select_texels(16, 16, max_texels=4)
    wr, wc = groundtruth.footprints(16, 16, samples)[2]      # level 2: 4x4 texels each
    assert len(samples[2].rows) > 1
    for i, row in zip(samples[2].rows, wr):
        want = np.zeros(16)
        want[4 * i:4 * i + 4] = 0.25
        np.testing.assert_allclose(row, want)


def test_texel_selection_is_deterministic_within_budget_and_grows():
    a = groundtruth.select_texels(512, 256, max_texels=100, footprint_budget=5000)
    b = groundtruth.select_texels(512, 256, max_texels=100, footprint_budget=5000)
    for x, y in zip(a, b):
        assert np.array_equal(x.flat(), y.flat())
        assert 1 <= x.texels <= 100
        assert x.texels <= 2 or x.texels * x.footprint <= 5000
        assert len(set(x.flat())) == x.texels          # without replacement
        assert len(set(x.rows)) == len(x.rows)
    grown = groundtruth.select_texels(512, 256, counts=[2 * x.texels for x in a], previous=a)
    for x, g in zip(a, grown):
        assert g.texels == min(2 * x.texels, x.population)
        assert np.array_equal(g.flat()[:x.texels], x.flat())   # earlier texels kept, in order
        assert len(set(g.flat())) == g.texels
        r, c = g.grid()
        assert np.all((r < g.height) & (c < g.width))


def test_texel_selection_is_uniform():
    # every texel of a 16 x 16 level equally likely: over many seeds the counts are flat
    hits = np.zeros(256)
    for seed in range(400):
        smp = groundtruth.select_texels(16, 16, max_texels=16, seed=seed)[0]
        hits[smp.flat()] += 1
    expected = 400 * 16 / 256
    chi2 = np.sum((hits - expected) ** 2 / expected)
    assert chi2 < 255 + 4 * np.sqrt(2 * 255)                # chi-square, 255 dof, ~4 sigma


@pytest.mark.parametrize("s", [64.0, 1e3, 1e6])
def test_mixture_matches_brute_force(s, rng):
    # brute force: log sum_i w_i D_i(h) with D_i from the general shader, via mpmath-free logsumexp
    T, K, F = 3, 7, 50
    b = rng.normal(0, 0.3, (T, F, 2))
    w = rng.random((T, F))
    w[:, -5:] = 0.0          # padding
    w /= w.sum(1, keepdims=True)
    x = b[:, :K] + rng.normal(0, 1 / math.sqrt(s), (T, K, 2))
    h = shading.direction_of(x)
    comp = shading.log_ndf(h[:, :, None], b[:, None], np.zeros(3), s)   # (T, K, F)
    with np.errstate(divide="ignore"):
        lw = np.log(w)[:, None, :]
    m = np.max(comp + lw, axis=-1, keepdims=True)
    want = (m + np.log(np.sum(np.exp(comp + lw - m), axis=-1, keepdims=True)))[..., 0]
    for budget in (1 << 22, 16):    # chunked streaming gives the same answer
        got = groundtruth.mixture_log_ndf(x, b, w, s, budget=budget)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_level0_truth_is_the_base_lobe(rng):
    b = rng.normal(0, 0.3, (8, 8, 2))
    ev = evaluate.evaluate_surface(evaluate.Surface("r", b), [1e3, 1e5], evaluate.BakeOptions(),
                                   encodings=["exr-float"], max_texels=64)
    for si in range(2):
        assert ev.floor[si]["lobe_levels"][0] < 1e-6      # one base texel = one Beckmann lobe
        assert np.all(np.isfinite(ev.levels[0].den[si])) and np.all(ev.levels[0].den[si] > 0)
    plain0 = next(r for r in ev.results if r["technique"] == "plain")["lobe_levels"][0]
    assert plain0 < 1e-2                            # plain = exact at level 0, up to float32


def test_lobe_error_estimate_and_its_variance():
    # groups with a constant ratio: the estimate is that ratio, with no variance
    den = np.array([[1.0, 2.0, 3.0, 4.0]])
    est, var = evaluate.lobe_texel_estimates(0.25 * den, den)
    assert est[0] == pytest.approx(0.25) and var[0] == pytest.approx(0.0, abs=1e-15)
    # many groups of a noisy ratio: unbiased for the ratio of the means, and the
    # jackknife variance matches the spread of independent repeats
    r = np.random.default_rng(3)
    est = []
    for _ in range(400):
        d = r.exponential(1.0, (1, 8))
        n = 0.5 * d * r.exponential(1.0, (1, 8))
        e, v = evaluate.lobe_texel_estimates(n, d)
        est.append((e[0], v[0]))
    est = np.array(est)
    assert np.mean(est[:, 0]) == pytest.approx(0.5, abs=0.03)
    assert np.mean(est[:, 1]) == pytest.approx(np.var(est[:, 0]), rel=0.35)


def test_t_quantiles():
    for dof, t in ((1, 12.706), (3, 3.182), (5, 2.571), (10, 2.228), (30, 2.042), (1e9, 1.960)):
        assert evaluate.t95(dof) == pytest.approx(t, rel=3e-3)


def test_evaluation_points_cover_ellipse_and_modes(rng):
    z = groundtruth.stratified_disc(np.random.default_rng(0), (2000,), 8)
    r = np.hypot(z[..., 0], z[..., 1])
    assert r.max() <= groundtruth.RADIUS
    # uniform by area: half the points inside radius R / sqrt(2), and stratified: exactly one
    # point per equal-area annulus and per sector in every set
    assert np.mean(r < groundtruth.RADIUS / math.sqrt(2)) == pytest.approx(0.5, abs=0.01)
    ring = np.floor((r / groundtruth.RADIUS) ** 2 * 8).astype(int)
    sector = np.floor(np.mod(np.arctan2(z[..., 1], z[..., 0]), 2 * math.pi) / (2 * math.pi) * 8).astype(int)
    assert np.all(np.sort(ring, axis=1) == np.arange(8)) and np.all(np.sort(sector, axis=1) == np.arange(8))
    b = rng.normal(0, 0.3, (16, 16, 2))
    samples = groundtruth.select_texels(16, 16, max_texels=4)
    wts = groundtruth.footprints(16, 16, samples)
    q = (np.arange(6) + rng.random((samples[3].texels, 6))) / 6
    modes = groundtruth.mode_slopes(b, samples[3], wts[3], q)
    rr, cc = samples[3].grid()
    for t, (i, j) in enumerate(zip(rr, cc)):
        patch = b[8 * i:8 * i + 8, 8 * j:8 * j + 8].reshape(-1, 2)
        for m in modes[t]:
            assert np.min(np.abs(patch - m).sum(1)) == 0     # every mode point is a base slope


def test_decoded_texels_equal_the_full_encoding(rng):
    from leanbake.core.encoding import ENCODINGS, encode_levels
    b = rng.normal(0, 0.5, (24, 40, 2))
    levels = maths.mip_chain(maths.base_moments(b)[..., 3:7])
    samples = groundtruth.select_texels(40, 24, max_texels=9)
    for name in ("half", "float", "unorm16", "snorm16"):
        full = encode_levels(levels, ENCODINGS[name]).decoded
        got = evaluate.decoded_texels(levels, ENCODINGS[name], samples)
        for smp, lv, g in zip(samples, full, got):
            r, c = smp.grid()
            np.testing.assert_array_equal(g, lv[r, c])


def _weighted_draws(s=1000.0, groups=4000):
    """The 2 x 2 level of a 16 x 16 map of gentle slopes with one steep texel (slope 6, weight
    1/64 in its 8 x 8 box footprint): the evaluation points of every texel, their weights and
    the texels' exact moments."""
    b = np.random.default_rng(7).normal(0, 0.2, (16, 16, 2))
    b[5, 6] = (6.0, 0.0)
    samples = groundtruth.select_texels(16, 16, max_texels=4)
    wts = groundtruth.footprints(16, 16, samples)
    smp = samples[3]
    assert smp.texels == 4 and smp.footprint == 64
    m = groundtruth.footprint_moments(b, smp, wts[3])
    B, sig = shading.lean_lobe(m[:, 3:5], m[:, 5:8])
    x, mode_w = groundtruth.evaluation_slopes(b, smp, wts[3], B, sig, s, groups, np.random.default_rng(3))
    T, J, k, _ = x.shape
    log_g = groundtruth.ground_truth(b, smp, wts[3], x.reshape(T, J * k, 2), s).reshape(T, J, k)
    pw = groundtruth.point_weights(x, log_g, B, sig, s, mode_w)
    rr, cc = smp.grid()
    patches = [b[8 * i:8 * i + 8, 8 * j:8 * j + 8].reshape(-1, 2) for i, j in zip(rr, cc)]
    return x, pw, B, shading.total_covariance(sig, s), patches


def _close(sums, exact):
    """The mean over groups of (T, J) weighted sums is within 4 standard errors of ``exact`` (T,)."""
    mean, se = sums.mean(1), sums.std(1, ddof=1) / math.sqrt(sums.shape[1])
    assert np.all(np.abs(mean - exact) <= 4 * se + 1e-12), (mean, exact, se)


def test_weighted_mode_points_are_unbiased_and_draw_the_rare_steep_texel():
    x, pw, _, _, patches = _weighted_draws()
    ke, kw = groundtruth.GROUP_ELLIPSE, groundtruth.GROUP_MODE_WEIGHT
    km = groundtruth.GROUP_POINTS - ke
    xm, wm = x[:, :, ke:], pw[:, :, ke:]
    assert np.all(wm > 0) and np.all(wm <= km / kw + 1e-12)          # defensive: at most 4 / 2
    for f in (lambda v: np.ones(v.shape[:-1]), lambda v: np.sum(v * v, -1),
              lambda v: (1 + np.sum(v * v, -1)) ** 4):
        # the measure's mode part: mass 1/64 at each of the footprint's base slopes
        exact = np.array([km * np.mean(f(p)) for p in patches])
        _close(np.sum(wm * f(xm), -1), exact)
    # the texel whose footprint holds the steep texel draws it in nearly every bound-drawn point,
    # where drawing by weight alone would find it in 1/64 of the draws
    steep = [t for t, p in enumerate(patches) if np.any(p[:, 0] == 6.0)]
    assert len(steep) == 1
    hit = np.all(xm[steep[0], :, kw:] == (6.0, 0.0), axis=-1)
    assert hit.mean() > 0.9


def test_weighted_ellipse_points_are_unbiased_for_the_uniform_ellipse():
    s = 1000.0
    x, pw, B, S, patches = _weighted_draws(s)
    ke, kp = groundtruth.GROUP_ELLIPSE, groundtruth.GROUP_PEAK
    xe, we = x[:, :, :ke], pw[:, :, :ke]
    assert np.all(we >= 0) and np.all(we <= ke / (ke - kp) + 1e-12)
    d = xe - B[:, None, None]
    det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
    maha = (S[:, None, None, 2] * d[..., 0] ** 2 - 2 * S[:, None, None, 1] * d[..., 0] * d[..., 1]
            + S[:, None, None, 0] * d[..., 1] ** 2) / det[:, None, None]
    area = math.pi * groundtruth.RADIUS ** 2 * np.sqrt(det)
    # uniform over the ellipse: total mass 1, E[maha] = RADIUS^2 / 2
    _close(np.sum(we, -1), np.full(4, float(ke)))
    _close(np.sum(we * maha, -1), np.full(4, ke * groundtruth.RADIUS ** 2 / 2))
    # a bump of the truth's width at a base slope well inside the ellipse: int f u = (2 pi / s) / |E|
    p = np.array([pt[np.argmin(np.sum((pt - c) ** 2, -1))] for pt, c in zip(patches, B)])
    bump = np.exp(-0.5 * s * np.sum((xe - p[:, None, None]) ** 2, -1))
    _close(np.sum(we * bump, -1), ke * (2 * math.pi / s) / area)
