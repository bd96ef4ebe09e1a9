"""The report's error figures are converged and their ci95 is honest.

Two checks against references that do not use leanbake's estimator:

* a two-slope sawtooth, whose every coarse footprint is exactly two lobes
  (weights 3/4 and 1/4): the exact lobe error of each technique is computed
  here by quadrature (polar Gauss-Legendre over the 3-sigma ellipse, exact
  point masses at the two modes);
* the anisotropic wave field h = 0.5 + 0.3 sin(2 pi x / 16) + 0.004 noise
  (height scale 4, s = 1000; 128 x 128 here, the 256 x 256 field's coarse
  footprints are the same waves and their reference takes minutes): a Monte
  Carlo estimate re-derived here from the metric's definition, with 10x the
  half-vectors per texel the report ended with, at every texel of the
  coarse levels; its own ci95 adds in quadrature to the report's.

The metric (leanbake.evaluation.evaluate): per texel
e^2 = int (D - G)^2 dmu / int G^2 dmu, with mu = 2/3 uniform over the ellipse
B + A z, |z| <= 3, A A^T = Sigma + I/s, plus 1/3 the footprint's base slopes
by filter weight; per level the RMS over texels; coarse = mean over levels
with footprint >= 256.  Slopes and moments here come from tests/leanref.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import leanref
from leanbake.options import BakeOptions
from leanbake.evaluation import evaluate

S = 1000.0
RADIUS = 3.0


# --------------------------------------------------------------------------
# The metric, re-derived
# --------------------------------------------------------------------------

def unit_normals(b):
    n = np.concatenate([b, np.ones(b.shape[:-1] + (1,))], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def technique_lobe(name, patch, store=np.float64):
    """(centre (2,), Sigma (2, 2)) of a technique for one footprint's base slopes (F, 2)."""
    if name == "lean":
        B = patch.mean(0).astype(store).astype(np.float64)
        M = (patch[:, :, None] * patch[:, None, :]).mean(0).astype(store).astype(np.float64)
        sig = M - np.outer(B, B)
        lam, vec = np.linalg.eigh(sig)
        return B, (vec * np.maximum(lam, 0)) @ vec.T
    N = unit_normals(patch).mean(0).astype(store).astype(np.float64)
    r = np.linalg.norm(N)
    n = N / r
    var = 0.0 if name == "plain" else (1 - r) / r
    return n[:2] / n[2], var * np.eye(2)


def log_gauss(x, c, cov):
    """log of the 2-D normal density N(x; c, cov) times the Jacobian (1 + |x|^2)^2."""
    inv = np.linalg.inv(cov)
    d = x - c
    q = np.einsum("...i,ij,...j->...", d, inv, d)
    r2 = np.sum(x * x, -1)
    return -0.5 * q - math.log(2 * math.pi) - 0.5 * math.log(np.linalg.det(cov)) + 2 * np.log1p(r2)


def log_truth(x, patch, w):
    """log G(x): the weighted mixture of base lobes N(x; b_i, I/s) (1 + |x|^2)^2, x (..., 2)."""
    d2 = np.sum((x[..., None, :] - patch) ** 2, -1)            # (..., F)
    lg = np.log(w) - 0.5 * S * d2
    m = lg.max(-1)
    return m + np.log(np.exp(lg - m[..., None]).sum(-1)) + math.log(S / (2 * math.pi)) \
        + 2 * np.log1p(np.sum(x * x, -1))


def ellipse_frame(patch, w):
    B = w @ patch
    cov = (patch - B).T @ ((patch - B) * w[:, None]) + np.eye(2) / S
    lam, vec = np.linalg.eigh(cov)
    return B, (vec * np.sqrt(lam)) @ vec.T, cov


# --------------------------------------------------------------------------
# Sawtooth: the exact value by quadrature
# --------------------------------------------------------------------------

B1, B2, RUN = 0.1, -0.3, 12          # 12 texels at slope 0.1, 4 at -0.3: period 16, mean 0


def sawtooth(n=128):
    x = np.arange(n) % 16
    b = np.zeros((n, n, 2))
    b[..., 0] = np.where(x < RUN, B1, B2)[None, :]
    return b


def exact_error(name, slopes, nr=160, nt=320):
    """The exact lobe error of technique ``name`` at a texel whose footprint is all of ``slopes``
    (..., 2), box-filtered: polar Gauss-Legendre over the ellipse disc, the footprint's distinct
    slopes as point masses with their weights."""
    flat = slopes.reshape(-1, 2)
    patch, inverse = np.unique(flat, axis=0, return_inverse=True)
    w = np.bincount(inverse.ravel(), minlength=len(patch)) / len(flat)
    B, A, _ = ellipse_frame(patch, w)
    c, cov = technique_lobe(name, flat)
    cov = cov + np.eye(2) / S
    # ellipse part: uniform over the disc |z| <= 3, polar Gauss-Legendre in r, uniform in angle
    g, gw = np.polynomial.legendre.leggauss(nr)
    r = 0.5 * RADIUS * (g + 1)
    wr = 0.5 * RADIUS * gw * r
    t = 2 * math.pi * np.arange(nt) / nt
    z = np.stack([r[:, None] * np.cos(t), r[:, None] * np.sin(t)], -1)
    x = B + z @ A.T
    area = math.pi * RADIUS ** 2
    wgt = wr[:, None] * (2 * math.pi / nt) / area
    G = np.exp(log_truth(x, patch, w) - math.log(S))
    D = np.exp(log_gauss(x, c, cov) - math.log(S))
    num_e, den_e = np.sum(wgt * (D - G) ** 2), np.sum(wgt * G * G)
    # mode part: point masses at the footprint's slopes with their weights
    G2 = np.exp(log_truth(patch, patch, w) - math.log(S))
    D2 = np.exp(log_gauss(patch, c, cov) - math.log(S))
    num_m, den_m = np.sum(w * (D2 - G2) ** 2), np.sum(w * G2 * G2)
    return math.sqrt((2 / 3 * num_e + 1 / 3 * num_m) / (2 / 3 * den_e + 1 / 3 * den_m))


def exact_sawtooth_error(name, nr=160, nt=320):
    return exact_error(name, sawtooth(16), nr, nt)

def test_sawtooth_quadrature_is_converged():
    for name in ("plain", "lean"):
        assert exact_sawtooth_error(name) == pytest.approx(exact_sawtooth_error(name, 320, 640), rel=1e-6)


def test_sawtooth_figures_lie_within_their_ci95_of_the_exact_error():
    ev = evaluate.evaluate_surface(evaluate.Surface("saw", sawtooth()), [S], BakeOptions(),
                                   encodings=["exr-float"])
    assert ev.convergence["converged"], ev.convergence["unconverged"]
    coarse = evaluate.coarse_levels(ev.samples)
    for name in ("plain", "toksvig", "lean"):
        exact = exact_sawtooth_error(name)
        r = next(r for r in ev.results if r["technique"] == name)
        assert abs(r["lobe_coarse"] - exact) <= r["lobe_coarse_ci95"], (name, r["lobe_coarse"], exact)
        assert r["lobe_coarse_ci95"] <= 0.03 * r["lobe_coarse"]
        # every coarse level on its own, too: 12 figures, each at 1.5 ci95 (2.9 sigma, p = 0.003)
        # so that the family of checks keeps about 95% confidence
        for L in coarse:
            assert abs(r["lobe_levels"][L] - exact) <= r["lobe_levels_ci95"][L] * 1.5, (name, L)
    # the single-Gaussian floor is float LEAN, and the two lobes are far from one Gaussian
    assert ev.floor[0]["lobe_coarse"] == pytest.approx(exact_sawtooth_error("lean"),
                                                       abs=ev.floor[0]["lobe_coarse_ci95"])
    assert exact_sawtooth_error("lean") > 0.3


# --------------------------------------------------------------------------
# The wave field: a 10x denser Monte Carlo reference
# --------------------------------------------------------------------------

def wave_slopes(n=128):
    x = np.arange(n)[None, :] * np.ones((n, 1))
    h = 0.5 + 0.3 * np.sin(2 * np.pi * x / 16) + 0.004 * np.random.default_rng(0).random((n, n))
    return leanref.ref_slopes(h, 4.0)


def reference_level(b, level, points, rng, names, variance=False):
    """RMS over every texel of a box level of the per-texel lobe error, ``points`` random
    half-vectors per texel (two thirds ellipse, one third base slopes); per technique.

    With ``variance``, per technique (RMS, its sampling variance): per texel the delta-method
    variance of the ratio of sums, sum over the two strata (ellipse, base slopes) of
    n_s var_s(num - R den) / (sum den)^2; per level the mean's variance / (4 mean)."""
    f = 2 ** level
    H, W, _ = b.shape
    acc = {n: [] for n in names}
    var = {n: [] for n in names}
    ke = 2 * points // 3
    km = points - ke
    for i in range(H // f):
        for j in range(W // f):
            patch = b[i * f:(i + 1) * f, j * f:(j + 1) * f].reshape(-1, 2)
            w = np.full(len(patch), 1.0 / len(patch))
            B, A, _ = ellipse_frame(patch, w)
            rad = RADIUS * np.sqrt(rng.random(ke))
            ang = 2 * math.pi * rng.random(ke)
            z = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
            x = np.concatenate([B + z @ A.T, patch[rng.integers(0, len(patch), km)]])
            lg = np.concatenate([log_truth(x[k:k + 64], patch, w) for k in range(0, len(x), 64)])
            G = np.exp(lg - math.log(S))
            for n in names:
                c, cov = technique_lobe(n, patch, np.float16)
                D = np.exp(log_gauss(x, c, cov + np.eye(2) / S) - math.log(S))
                num, den = (D - G) ** 2, G * G
                R = np.sum(num) / np.sum(den)
                acc[n].append(R)
                resid = num - R * den
                var[n].append((ke * np.var(resid[:ke], ddof=1) + km * np.var(resid[ke:], ddof=1))
                              / np.sum(den) ** 2)
    if not variance:
        return {n: math.sqrt(np.mean(v)) for n, v in acc.items()}
    return {n: (math.sqrt(np.mean(acc[n])), np.sum(var[n]) / len(var[n]) ** 2 / (4 * np.mean(acc[n])))
            for n in names}


def test_wave_field_figures_lie_within_their_ci95_of_a_10x_denser_reference():
    b = wave_slopes()
    names = ("plain", "toksvig", "lean")
    # 5%: the 128 x 128 field has a quarter of the 256 x 256 field's coarse texels
    ev = evaluate.evaluate_surface(evaluate.Surface("wave", b), [S], BakeOptions(), encodings=["exr-half"],
                                   ci_target=0.05)
    assert ev.convergence["converged"], ev.convergence["unconverged"]
    coarse = evaluate.coarse_levels(ev.samples)
    assert coarse == [4, 5, 6, 7]
    rng = np.random.default_rng(2024)
    ref = {n: [] for n in names}
    for L in coarse:
        points = 10 * ev.convergence["half_vectors_per_texel"][L]
        assert ev.samples[L].texels == ev.samples[L].population     # every texel: only h is sampled
        for n, v in reference_level(b, L, points, rng, names, variance=True).items():
            ref[n].append(v)
    for n in names:
        r = next(r for r in ev.results if r["technique"] == n)
        want = float(np.mean([v for v, _ in ref[n]]))
        # the reference is a Monte Carlo estimate too: its own ci95 (normal, thousands of points
        # per texel) adds in quadrature.  It matters since the weighted proposal: LEAN's ci95 here
        # is 0.0025, and three 10x references with different seeds spread over 0.6305-0.6332
        # (a 60x one: 0.6317)
        ref_ci = 1.96 * math.sqrt(sum(v for _, v in ref[n])) / len(ref[n])
        tol = math.hypot(r["lobe_coarse_ci95"], ref_ci)
        assert abs(r["lobe_coarse"] - want) <= tol, (n, r["lobe_coarse"], want, r["lobe_coarse_ci95"], ref_ci)
        assert ref_ci <= r["lobe_coarse_ci95"]      # still a denser reference than the estimate
        assert r["lobe_coarse_ci95"] <= 0.05 * r["lobe_coarse"]
    # the ordering the deterministic pattern got wrong: plain is far worse than Toksvig
    plain, toksvig, lean = (np.mean([v for v, _ in ref[n]]) for n in names)
    assert plain > 1.8 * toksvig and lean < 0.72 * toksvig


# --------------------------------------------------------------------------
# A single spike: the whole-map level, exactly
# --------------------------------------------------------------------------

def spike_slopes(n=256, scale=100.0):
    """A flat n x n map with one texel ``scale`` texels tall: its four neighbours get slope
    scale / 2, every other texel slope 0."""
    h = np.zeros((n, n))
    h[n // 2, n // 2] = 1.0
    return leanref.ref_slopes(h, scale)


def test_single_spike_collapses_the_whole_map_lobe():
    b = spike_slopes()
    flat = b.reshape(-1, 2)
    assert np.count_nonzero(np.any(flat != 0, -1)) == 4 and np.abs(flat).max() == 50.0
    lean, plain = exact_error("lean", b), exact_error("plain", b)
    assert lean == pytest.approx(exact_error("lean", b, 320, 640), rel=1e-6)
    # M.xx = M.yy = 2 * 50^2 / 256^2 = 0.076: LEAN's lobe is 77x wider than the flat texels' 1/s
    assert lean > 0.99
    # plain misses the four steep texels' grazing lobes, which 1/h.z^4 makes ~95x the flat peak
    assert 0.5 < plain < 0.7


def test_single_spike_whole_map_estimate_lies_within_its_ci95_of_the_exact_error():
    b = spike_slopes()
    ev = evaluate.evaluate_surface(evaluate.Surface("spike", b), [S], BakeOptions(), encodings=["exr-float"])
    for name in ("plain", "lean"):
        r = next(r for r in ev.results if r["technique"] == name)
        exact = exact_error(name, b)
        assert abs(r["lobe_levels"][-1] - exact) <= r["lobe_levels_ci95"][-1], (name, r["lobe_levels"][-1], exact)
