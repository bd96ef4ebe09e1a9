"""The reference shader against closed forms and an mpmath reference."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest

from leanbake.evaluation import shading

mpmath.mp.dps = 60
SHININESS = [1, 64, 1e3, 1e4, 2e4, 1e5, 1e6]


def mp_log_ndf(h, center, sigma, s):
    """log D with the textbook adjugate inverse and determinant, in 60 digits.

    Sigma is projected onto the PSD cone with mpmath's own symmetric
    eigensolver when it is indefinite (the shader's documented behaviour).
    """
    hx, hy, hz = (mpmath.mpf(float(x)) for x in h)
    norm = mpmath.sqrt(hx * hx + hy * hy + hz * hz)
    hx, hy, hz = hx / norm, hy / norm, hz / norm
    a, b, c = (mpmath.mpf(float(x)) for x in sigma)
    ev, Q = mpmath.eigsy(mpmath.matrix([[a, b], [b, c]]))
    if min(ev) < 0:
        lam = [max(x, 0) for x in ev]
        P = Q * mpmath.diag(lam) * Q.T
        a, b, c = P[0, 0], P[0, 1], P[1, 1]
    a, c = a + 1 / mpmath.mpf(s), c + 1 / mpmath.mpf(s)
    det = a * c - b * b
    dx = hx / hz - mpmath.mpf(float(center[0]))
    dy = hy / hz - mpmath.mpf(float(center[1]))
    e = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return float(-e / 2 - mpmath.log(2 * mpmath.pi * mpmath.sqrt(det)) - 4 * mpmath.log(hz))


def check(h, center, sigma, s, rel=1e-9):
    got = float(shading.log_ndf(np.array(h, float), np.array(center, float), np.array(sigma, float), s))
    want = mp_log_ndf(h, center, sigma, s)
    assert math.isfinite(got)
    # log-space comparison: absolute error in log D = relative error in D.
    assert abs(got - want) <= rel * max(1.0, abs(want)), (got, want)


@pytest.mark.parametrize("s", SHININESS)
def test_matches_mpmath_across_shininess(s, rng):
    for _ in range(20):
        center = rng.normal(0, 0.5, 2)
        A = rng.normal(0, 0.3, (2, 2))
        S = A @ A.T
        sigma = (S[0, 0], S[0, 1], S[1, 1])
        # half-vectors within a few sigma of the lobe (D not astronomically small)
        spread = math.sqrt(np.trace(S) / 2 + 1 / s)
        ht = center + rng.normal(0, spread, 2)
        check((ht[0], ht[1], 1.0), center, sigma, s)


@pytest.mark.parametrize("s", SHININESS)
def test_singular_sigma(s):
    # flat map: Sigma = 0; one-direction bumps: rank 1 (det exactly 0)
    for sigma in [(0, 0, 0), (0.04, 0, 0), (0.09, 0.12, 0.16)]:
        for ht in [(0, 0), (1e-3, -2e-3), (0.1, 0.05)]:
            check((ht[0], ht[1], 1.0), (0.0, 0.0), sigma, s)


@pytest.mark.parametrize("s", [1e3, 1e4, 1e5])
def test_slightly_negative_determinant(s):
    # det(Sigma) < 0 by much less than 1/s, as after 16-bit quantization
    sigma = (0.09, 0.12 + 1e-7, 0.16)
    assert sigma[0] * sigma[2] - sigma[1] ** 2 < 0
    for ht in [(0.0, 0.0), (0.02, 0.01), (-0.01, 0.03)]:
        check((ht[0], ht[1], 1.0), (0.0, 0.0), sigma, s)
    # and an indefinite Sigma far beyond the bound: still finite, never above the PSD peak
    bad = np.array([0.01, 0.5, 0.01])
    v = shading.log_ndf(np.array([0.3, -0.3, 1.0]), np.zeros(2), bad, s)
    assert np.isfinite(v)


def test_psd_projection_is_nearest_and_idempotent(rng):
    for _ in range(50):
        m = rng.normal(0, 1, 3)
        p = shading.psd_project(m)
        ev = np.linalg.eigvalsh([[p[0], p[1]], [p[1], p[2]]])
        assert ev.min() >= -1e-12
        ev_in, Q = np.linalg.eigh([[m[0], m[1]], [m[1], m[2]]])
        want = Q @ np.diag(np.maximum(ev_in, 0)) @ Q.T
        np.testing.assert_allclose(p, [want[0, 0], want[0, 1], want[1, 1]], atol=1e-12)
        np.testing.assert_allclose(shading.psd_project(p), p, atol=1e-12)


def test_grazing_half_vector_goes_to_zero():
    # h.z -> 0: D -> 0 (exp wins over 1/h.z^4), never NaN, exactly 0 at h.z <= 0
    hz = np.array([1e-1, 1e-2, 1e-4, 1e-8, 1e-150, 1e-300, 5e-324, 0.0, -1e-3])
    h = np.stack([np.sqrt(1 - hz**2), np.zeros_like(hz), hz], axis=-1)
    for s in SHININESS:
        logd = shading.log_ndf(h, np.zeros(2), np.array([0.05, 0.0, 0.05]), s)
        assert not np.any(np.isnan(logd))
        fin = np.isfinite(logd)
        assert np.all(logd[~fin] == -np.inf)
        assert np.all(np.diff(logd[fin]) < 0)   # monotone toward the horizon
        assert np.all(np.diff(fin.astype(int)) <= 0)  # -inf only past the finite part
        assert logd[-2] == -np.inf and logd[-1] == -np.inf
        assert np.all(shading.ndf(h, np.zeros(2), np.array([0.05, 0.0, 0.05]), s)[3:] == 0)
    # moderate h.z against mpmath
    for z in [0.3, 0.1, 0.03]:
        check((math.sqrt(1 - z * z), 0.0, z), (0.5, 0.0), (0.4, 0.1, 0.3), 64, rel=1e-8)


@pytest.mark.parametrize("nz", [1e-2, 3e-3, 1e-3, 0.0])
def test_near_grazing_normals(nz):
    # A texel whose normal is near grazing: after the bake's clamp n.z >= NZ_MIN,
    # so |B| <= MAX_SLOPE ~ 100 and M ~ 1e4.  The shader stays finite and matches mpmath.
    from leanbake.core import maths
    n = np.array([math.sqrt(1 - nz * nz), 0.0, nz])
    b, _ = maths.clamp_slopes((n[:2] / max(nz, 1e-300))[None, None, :] if nz > 0
                              else np.array([[[1e300, 0.0]]]))
    bx = float(b[0, 0, 0])
    assert bx <= maths.MAX_SLOPE + 1e-9
    B = np.array([bx, 0.0])
    sigma = np.array([0.0, 0.0, 0.0])
    for s in SHININESS:
        hz = 1.0 / math.sqrt(1 + bx * bx)
        h = np.array([bx * hz, 0.0, hz])            # exactly at the lobe centre
        v = shading.log_ndf(h, B, sigma, s)
        assert np.isfinite(v)
        check(tuple(h), tuple(B), tuple(sigma), s, rel=1e-8)


def test_ndf_is_normalized_on_the_hemisphere():
    # integral of D(m) m.z dw = 1, checked by quadrature in (theta, phi).
    # This catches a missing or wrong 1/h.z^4 Jacobian.
    theta = (np.arange(4000) + 0.5) / 4000 * (math.pi / 2)
    phi = (np.arange(256) + 0.5) / 256 * 2 * math.pi
    T, P = np.meshgrid(theta, phi, indexing="ij")
    m = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)
    dw = np.sin(T) * (math.pi / 2 / 4000) * (2 * math.pi / 256)
    for center, sigma, s in [((0, 0), (0, 0, 0), 64), ((0.3, -0.2), (0.05, 0.02, 0.03), 100),
                             ((0.1, 0.0), (0.2, 0.0, 0.01), 1e3)]:
        d = shading.ndf(m, np.array(center, float), np.array(sigma, float), s)
        total = float(np.sum(d * m[..., 2] * dw))
        assert total == pytest.approx(1.0, abs=2e-3)


def test_blinn_phong_tends_to_beckmann():
    # (s+2)/(2pi) cos^s vs exp(-s t^2/2) s/(2pi)/cos^4: ratio -> 1 within 2/sqrt(s) of the axis
    previous = None
    for s in [1e2, 1e3, 1e4, 1e5]:
        t = np.linspace(0, 2 / math.sqrt(s), 21)
        h = np.stack([t, np.zeros_like(t), np.ones_like(t)], axis=-1)
        diff = np.max(np.abs(shading.log_blinn_phong(h, np.array([0, 0, 1.0]), s)
                             - shading.log_ndf(h, np.zeros(2), np.zeros(3), s)))
        assert diff < 10 / s
        if previous is not None:
            assert diff < previous
        previous = diff
    # closed-form: normalized Blinn-Phong integrates to 1 against m.z
    s = 50
    theta = (np.arange(20000) + 0.5) / 20000 * (math.pi / 2)
    integrand = (s + 2) / (2 * math.pi) * np.cos(theta) ** (s + 1) * np.sin(theta) * 2 * math.pi
    assert float(np.sum(integrand) * (math.pi / 2 / 20000)) == pytest.approx(1.0, rel=1e-6)


def test_erfc_approximation():
    x = np.linspace(-6, 6, 241)
    want = np.array([math.erfc(v) for v in x])
    np.testing.assert_allclose(shading.erfc(x), want, rtol=2e-7, atol=1e-300)


def test_smith_g1_isotropic_beckmann_closed_form():
    # B = 0, Sigma = 0: Lambda(a) = (erf(a) - 1)/2 + exp(-a^2)/(2 a sqrt(pi)), a = cot / (sqrt2 sigma)
    s = 20.0
    for theta in [0.2, 0.8, 1.2, 1.5]:
        w = np.array([math.sin(theta), 0.0, math.cos(theta)])
        a = (1 / math.tan(theta)) / math.sqrt(2 / s)
        lam = (math.erf(a) - 1) / 2 + math.exp(-a * a) / (2 * a * math.sqrt(math.pi))
        got = float(shading.smith_g1(w, np.zeros(2), np.zeros(3), s))
        assert got == pytest.approx(1 / (1 + lam), rel=1e-6)
    assert float(shading.smith_g1(np.array([0, 0, 1.0]), np.zeros(2), np.zeros(3), s)) == 1.0
    assert float(shading.smith_g1(np.array([1, 0, -0.1]), np.zeros(2), np.zeros(3), s)) == 0.0


def test_specular_brdf_and_fresnel():
    l = np.array([0.3, 0.1, 0.9])
    v = np.array([-0.2, 0.0, 1.0])
    center, sigma, s = np.array([0.05, 0.05]), np.array([0.01, 0.0, 0.02]), 100
    ln, vn = l / np.linalg.norm(l), v / np.linalg.norm(v)
    h = (ln + vn) / np.linalg.norm(ln + vn)
    d = float(shading.ndf(h, center, sigma, s))
    assert float(shading.specular(l, v, center, sigma, s)) == pytest.approx(d / (4 * ln[2] * vn[2]))
    f0 = 0.04
    f = f0 + (1 - f0) * (1 - float(ln @ h)) ** 5
    assert float(shading.specular(l, v, center, sigma, s, f0=f0)) == pytest.approx(f * d / (4 * ln[2] * vn[2]))
    assert float(shading.specular(np.array([0, 0, -1.0]), v, center, sigma, s)) == 0.0
    # a grazing light is partly masked: 0 < G < 1, and G = G1(l) G1(v)
    lg = np.array([0.995, 0.0, 0.1])
    plain = float(shading.specular(lg, v, center, sigma, s))
    g = float(shading.specular(lg, v, center, sigma, s, shadowing=True))
    g1 = float(shading.smith_g1(lg, center, sigma, s) * shading.smith_g1(v, center, sigma, s))
    assert 0 < g1 < 0.95
    assert g == pytest.approx(plain * g1)


def test_baseline_variances_closed_forms():
    s, r = 1000.0, np.array([1.0, 0.99, 0.9, 0.5])
    # Toksvig: 1/s' with s' = ft s equals 1/s + added variance
    ft = r / (r + s * (1 - r))
    np.testing.assert_allclose(1 / (ft * s), 1 / s + shading.toksvig_variance(r, s), rtol=1e-12)
    # vMF: 1/kappa with kappa = (3r - r^3) / (1 - r^2); r = 1 gives 0
    with np.errstate(divide="ignore"):
        kappa = (3 * r - r**3) / (1 - r**2)
    np.testing.assert_allclose(shading.vmf_variance(r), 1 / kappa, rtol=1e-12)
