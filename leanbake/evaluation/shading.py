"""Reference shading: the LEAN specular lobe and the baselines, in numpy.

Conventions
-----------
* Tangent space: z is the geometric (un-bumped) surface normal; x and y are
  the texture's tangent axes in the convention of the bake (``normal_y``).
* A *slope* is ``b = (n.x / n.z, n.y / n.z)`` of a microfacet normal ``n``,
  dimensionless (height per texel), as in :mod:`leanbake.core.maths`.
* Direction vectors ``l`` (to the light), ``v`` (to the viewer) and ``h``
  (half-vector) have shape ``(..., 3)``.  They need not be unit length:
  every function normalizes them.
* A lobe is a Gaussian in slope space, given by its centre ``center``
  (``(..., 2)``) and the *surface* covariance ``sigma`` (``(..., 3)`` =
  S.xx, S.xy, S.yy); the Blinn-Phong exponent ``s`` adds ``I / s``
  (Blinn-Phong with exponent s tends to Beckmann with slope variance 1/s).

The lobe (Olano & Baker, with the erratum's normalization), steps 1-7::

    ht  = (h.x / h.z, h.y / h.z)
    S   = Sigma + I / s
    P   = exp(-(ht - B)^T S^-1 (ht - B) / 2) / (2 pi sqrt(det S))   [1/slope^2]
    D   = P / h.z^4                                                 [1/sr]

``D`` is a normal distribution function: ``integral D(m) m.z dw = 1`` over
the hemisphere (the 1/h.z^4 is the Jacobian from slope space).  The
specular BRDF is ``D F G / (4 l.z v.z)`` [1/sr].

Numerical stability
-------------------
Everything is evaluated in log space (:func:`log_ndf`).  ``Sigma`` is first
projected onto the positive semi-definite cone (its eigenvalues clamped at
0, the nearest PSD matrix in the Frobenius norm); that absorbs the slightly
negative determinants that quantization produces.  ``S`` is then inverted
through its eigen-decomposition (closed form for 2x2), so det(Sigma) = 0,
s up to 1e6 and more, and slopes up to :data:`leanbake.core.maths.MAX_SLOPE`
stay finite.  The quadratic form is computed as ``w^T S^-1 w / h.z^2`` with
``w = h.xy - B h.z`` (bounded), so ``h.z -> 0`` gives ``D -> 0`` rather
than inf/inf.  ``h.z <= 0`` gives ``D = 0`` (``log D = -inf``).
"""

from __future__ import annotations

import math

import numpy as np

from leanbake.core import maths

LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------
# Small vector helpers
# --------------------------------------------------------------------------

def normalize(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` along the last axis; zero vectors stay zero.

    Parameters
    ----------
    v : array_like
        (..., n) vectors.

    Returns
    -------
    ndarray
        (..., n) float64 unit vectors (or zero).
    """
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def half_vector(l: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit half-vector ``normalize(normalize(l) + normalize(v))``, shape (..., 3).

    Parameters
    ----------
    l, v : ndarray
        (..., 3) directions to the light and the viewer, tangent space (any length).

    Returns
    -------
    ndarray
        (..., 3) float64 unit half-vectors.
    """
    return normalize(normalize(l) + normalize(v))


def direction_of(slope: np.ndarray) -> np.ndarray:
    """Unit direction ``normalize(b.x, b.y, 1)`` (..., 3) of slopes (..., 2).

    Parameters
    ----------
    slope : array_like
        (..., 2) slopes (height per texel).

    Returns
    -------
    ndarray
        (..., 3) float64 unit tangent-space directions, z > 0.
    """
    slope = np.asarray(slope, dtype=np.float64)
    return normalize(np.concatenate([slope, np.ones(slope.shape[:-1] + (1,))], axis=-1))


# --------------------------------------------------------------------------
# Covariances
# --------------------------------------------------------------------------

def psd_project(cov: np.ndarray) -> np.ndarray:
    """Nearest PSD matrix (Frobenius) of (..., 3) covariances: eigenvalues clamped at 0.

    Parameters
    ----------
    cov : ndarray
        (..., 3) symmetric matrices (S.xx, S.xy, S.yy), slope units squared.

    Returns
    -------
    ndarray
        (..., 3) float64 positive semi-definite covariances.
    """
    lam1, lam2, phi = maths.eigen2(cov)
    return maths.from_eigen2(np.maximum(lam1, 0.0), np.maximum(lam2, 0.0), phi)


def total_covariance(sigma: np.ndarray, s) -> np.ndarray:
    """``psd_project(sigma) + I / s``, (..., 3): the covariance a lobe is shaded with.

    Parameters
    ----------
    sigma : ndarray
        (..., 3) surface covariance (S.xx, S.xy, S.yy), without the 1/s.
    s : float or array_like
        Blinn-Phong exponent(s) > 0, broadcastable to (...).

    Returns
    -------
    ndarray
        (..., 3) float64, slope units squared.
    """
    out = psd_project(sigma)
    inv_s = 1.0 / np.asarray(s, dtype=np.float64)
    out[..., 0] += inv_s
    out[..., 2] += inv_s
    return out


# --------------------------------------------------------------------------
# The lobe
# --------------------------------------------------------------------------

def log_ndf(h: np.ndarray, center: np.ndarray, sigma: np.ndarray, s) -> np.ndarray:
    """log D(h) of the slope-space Gaussian lobe (B = ``center``, Sigma + I/s).

    ``h``: (..., 3) directions; ``center``: (..., 2) slopes; ``sigma``:
    (..., 3) surface covariance (S.xx, S.xy, S.yy) *without* the 1/s;
    ``s``: Blinn-Phong exponent(s) > 0, scalar or broadcastable to (...).
    All arguments broadcast.  Returns log of D in 1/sr; -inf where h.z <= 0.

    Parameters
    ----------
    h : ndarray
        (..., 3) tangent-space directions (normalized here).
    center : ndarray
        (..., 2) lobe centre B, slopes (height per texel).
    sigma : ndarray
        (..., 3) surface covariance without the 1/s (projected onto PSD here).
    s : float or array_like
        Blinn-Phong exponent(s) > 0.

    Returns
    -------
    ndarray
        (...) float64 log D, D in 1/sr; -inf where h.z <= 0.
    """
    h = normalize(h)
    center = np.asarray(center, dtype=np.float64)
    lam1, lam2, phi = maths.eigen2(sigma)
    inv_s = 1.0 / np.asarray(s, dtype=np.float64)
    mu1 = np.maximum(lam1, 0.0) + inv_s
    mu2 = np.maximum(lam2, 0.0) + inv_s
    hz = h[..., 2]
    wx = h[..., 0] - center[..., 0] * hz
    wy = h[..., 1] - center[..., 1] * hz
    c, sn = np.cos(phi), np.sin(phi)
    p1 = wx * c + wy * sn
    p2 = wy * c - wx * sn
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        q = p1 * p1 / mu1 + p2 * p2 / mu2
        e = q / (hz * hz)
        out = -0.5 * e - LOG_2PI - 0.5 * (np.log(mu1) + np.log(mu2)) - 4.0 * np.log(hz)
    return np.where(hz > 0, out, -np.inf)


def ndf(h, center, sigma, s) -> np.ndarray:
    """D(h) = exp(:func:`log_ndf`), in 1/sr (underflows to 0 far from the lobe).

    Parameters
    ----------
    h, center, sigma, s
        As for :func:`log_ndf`.

    Returns
    -------
    ndarray
        (...) float64 D in 1/sr, >= 0.
    """
    return np.exp(log_ndf(h, center, sigma, s))


def log_blinn_phong(h: np.ndarray, n: np.ndarray, s) -> np.ndarray:
    """log of the normalized Blinn-Phong NDF ``(s + 2) / (2 pi) max(0, n.h)^s`` [1/sr].

    ``n``: (..., 3) lobe axis (normalized here).  For n = z this integrates to
    1 against m.z over the hemisphere and tends to :func:`log_ndf` with
    Sigma = 0 as s grows.

    Parameters
    ----------
    h : ndarray
        (..., 3) directions (normalized here).
    n : ndarray
        (..., 3) lobe axis.
    s : float or array_like
        Blinn-Phong exponent(s).

    Returns
    -------
    ndarray
        (...) float64 log D, D in 1/sr; -inf where n.h <= 0.
    """
    s = np.asarray(s, dtype=np.float64)
    cos = np.sum(normalize(h) * normalize(n), axis=-1)
    with np.errstate(divide="ignore"):
        out = np.log((s + 2.0) / (2.0 * math.pi)) + s * np.log(np.maximum(cos, 0.0))
    return np.where(cos > 0, out, -np.inf)


# --------------------------------------------------------------------------
# Fresnel, shadowing, the BRDF
# --------------------------------------------------------------------------

def fresnel_schlick(cos_theta: np.ndarray, f0) -> np.ndarray:
    """Schlick's ``F0 + (1 - F0) (1 - cos)^5``; ``cos_theta`` = l.h (clamped to [0, 1]).

    Parameters
    ----------
    cos_theta : ndarray
        (...) cosine l.h.
    f0 : float or array_like
        Reflectance at normal incidence, in [0, 1].

    Returns
    -------
    ndarray
        (...) reflectance, dimensionless.
    """
    x = 1.0 - np.clip(cos_theta, 0.0, 1.0)
    return f0 + (1.0 - f0) * x**5


def erfc(x: np.ndarray) -> np.ndarray:
    """Complementary error function, vectorized (Numerical Recipes' erfcc,
    fractional error < 1.2e-7 everywhere).

    Parameters
    ----------
    x : array_like
        Any shape.

    Returns
    -------
    ndarray
        erfc(x), float64, same shape, in [0, 2].
    """
    x = np.asarray(x, dtype=np.float64)
    z = np.abs(x)
    t = 1.0 / (1.0 + 0.5 * z)
    poly = (-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (
        -0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (
            -0.82215223 + t * 0.17087277)))))))))
    r = t * np.exp(poly)
    return np.where(x >= 0, r, 2.0 - r)


def smith_g1(w: np.ndarray, center: np.ndarray, sigma: np.ndarray, s) -> np.ndarray:
    """Smith masking G1(w) = 1 / (1 + Lambda) for the Gaussian slope lobe.

    ``w``: (..., 3) light or view direction.  Smith's Lambda for a 1-D slope
    marginal along w's azimuth u: the facets' height gradient along u is
    ``q = -b.u``, Gaussian with mean ``m = -B.u`` and variance
    ``sg^2 = u^T (Sigma + I/s) u``; with ``c = cot(theta)``,
    ``Lambda = E[max(0, q - c)] / c = sg (phi(z) - z Q(z)) / c``, z = (c - m)/sg.
    For B = 0 this is the exact Beckmann-Smith Lambda.  Returns 0 for w.z <= 0.

    Parameters
    ----------
    w : ndarray
        (..., 3) light or view direction, tangent space (normalized here).
    center : ndarray
        (..., 2) lobe centre B, slopes.
    sigma : ndarray
        (..., 3) surface covariance without the 1/s.
    s : float or array_like
        Blinn-Phong exponent(s) > 0.

    Returns
    -------
    ndarray
        (...) G1 in [0, 1].
    """
    w = normalize(w)
    cov = total_covariance(sigma, s)
    sin_t = np.hypot(w[..., 0], w[..., 1])
    ux = np.where(sin_t > 0, w[..., 0] / np.where(sin_t > 0, sin_t, 1.0), 1.0)
    uy = np.where(sin_t > 0, w[..., 1] / np.where(sin_t > 0, sin_t, 1.0), 0.0)
    center = np.asarray(center, dtype=np.float64)
    m = -(center[..., 0] * ux + center[..., 1] * uy)
    sg = np.sqrt(cov[..., 0] * ux * ux + 2 * cov[..., 1] * ux * uy + cov[..., 2] * uy * uy)
    with np.errstate(divide="ignore", invalid="ignore"):
        cot = w[..., 2] / sin_t
        z = (cot - m) / sg
        tail = sg * (np.exp(-0.5 * z * z) / math.sqrt(2 * math.pi) - z * 0.5 * erfc(z / math.sqrt(2)))
        lam = np.where(sin_t > 0, np.maximum(tail, 0.0) / cot, 0.0)
    return np.where(w[..., 2] > 0, 1.0 / (1.0 + lam), 0.0)


def specular(l: np.ndarray, v: np.ndarray, center: np.ndarray, sigma: np.ndarray, s, *,
             f0=None, shadowing: bool = False) -> np.ndarray:
    """The LEAN specular BRDF ``D F G / (4 l.z v.z)`` in 1/sr, shape (...).

    ``f0``: Schlick reflectance at normal incidence, or None for F = 1.
    ``shadowing``: apply the separable Smith G = G1(l) G1(v) (:func:`smith_g1`),
    else G = 1.  Zero when l.z <= 0, v.z <= 0 or h.z <= 0.

    Parameters
    ----------
    l, v : ndarray
        (..., 3) directions to the light and the viewer, tangent space.
    center : ndarray
        (..., 2) lobe centre B, slopes.
    sigma : ndarray
        (..., 3) surface covariance without the 1/s.
    s : float or array_like
        Blinn-Phong exponent(s) > 0.
    f0 : float, optional
        Schlick reflectance at normal incidence.
    shadowing : bool
        Apply Smith shadowing-masking.

    Returns
    -------
    ndarray
        (...) float64 BRDF value in 1/sr.
    """
    l, v = normalize(l), normalize(v)
    h = half_vector(l, v)
    value = ndf(h, center, sigma, s)
    if f0 is not None:
        value = value * fresnel_schlick(np.sum(l * h, axis=-1), f0)
    if shadowing:
        value = value * smith_g1(l, center, sigma, s) * smith_g1(v, center, sigma, s)
    lz, vz = l[..., 2], v[..., 2]
    ok = (lz > 0) & (vz > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, value / (4.0 * np.where(ok, lz * vz, 1.0)), 0.0)


# --------------------------------------------------------------------------
# Techniques: texel data -> lobe (center, sigma)
# --------------------------------------------------------------------------
# Every technique is reduced to a slope-space Gaussian lobe so that one shader
# (log_ndf) evaluates them all and differences are differences in filtering.
# ``sigma`` returned here excludes 1/s, which log_ndf adds.

def lean_lobe(B: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LEAN: centre B (..., 2), Sigma = M - B B^T from M (..., 3) = (M.xx, M.xy, M.yy).

    Parameters
    ----------
    B : ndarray
        (..., 2) first moments (mean slope).
    M : ndarray
        (..., 3) second moments.

    Returns
    -------
    center : ndarray
        (..., 2) ``B``.
    sigma : ndarray
        (..., 3) covariance without 1/s, slope units squared.
    """
    return B, maths.covariance(B, M)


def clean_lobe(B: np.ndarray, m2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CLEAN (isotropic LEAN): centre B, Sigma = I (m2 - |B|^2) / 2, m2 = E[|b|^2] (...).

    Parameters
    ----------
    B : ndarray
        (..., 2) mean slope.
    m2 : ndarray
        (...) E[|b|^2], slope units squared.

    Returns
    -------
    center : ndarray
        (..., 2) ``B``.
    sigma : ndarray
        (..., 3) isotropic covariance without 1/s.
    """
    var = 0.5 * (m2 - B[..., 0] ** 2 - B[..., 1] ** 2)
    return B, np.stack([var, np.zeros_like(var), var], axis=-1)


def isotropic_lobe(n: np.ndarray, variance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A lobe centred at the slope of normal ``n`` (..., 3) with Sigma = I * variance (...).

    Parameters
    ----------
    n : ndarray
        (..., 3) (mipped) normals; n.z > 0 expected.
    variance : array_like
        (...) per-axis slope variance.

    Returns
    -------
    center : ndarray
        (..., 2) slope (n.x / n.z, n.y / n.z).
    sigma : ndarray
        (..., 3) isotropic covariance without 1/s.
    """
    nz = np.maximum(n[..., 2:3], 1e-300)
    var = np.asarray(variance, dtype=np.float64) * np.ones(n.shape[:-1])
    return n[..., :2] / nz, np.stack([var, np.zeros_like(var), var], axis=-1)


def toksvig_variance(r: np.ndarray, s) -> np.ndarray:
    """Extra slope variance of Toksvig's ``s' = ft s``, ``ft = r / (r + s (1 - r))``.

    ``1/s' = 1/s + (1 - r)/r`` exactly, so the added variance is ``(1 - r) / r``
    (independent of s), with r = |N| the length of the mipped normal.

    Parameters
    ----------
    r : ndarray
        (...) length of the mipped normal, clipped to [1e-12, 1].
    s : float or array_like
        Blinn-Phong exponent (not used: the result does not depend on it).

    Returns
    -------
    ndarray
        (...) per-axis slope variance, slope units squared.
    """
    r = np.clip(r, 1e-12, 1.0)
    return (1.0 - r) / r


def vmf_variance(r: np.ndarray) -> np.ndarray:
    """Extra slope variance of the vMF roughness prefilter (Filament, Karis 2018).

    ``kappa = (3 r - r^3) / (1 - r^2)`` from r = |N|; Filament sets
    ``alpha'^2 = alpha^2 + 2 / kappa`` and a Beckmann alpha has per-axis slope
    variance alpha^2 / 2, so the added variance is ``1 / kappa``.  Isotropic,
    and the mean slope is not shifted (the lobe stays on the renormalized N).

    Parameters
    ----------
    r : ndarray
        (...) length of the mipped normal, clipped to [1e-12, 1].

    Returns
    -------
    ndarray
        (...) per-axis slope variance 1 / kappa, slope units squared.
    """
    r = np.clip(r, 1e-12, 1.0)
    return (1.0 - r * r) / (3.0 * r - r**3)
