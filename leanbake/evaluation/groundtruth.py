"""Supersampled ground truth: the mixture of base-level lobes under each texel.

For a texel at mip level L the truth is the weighted mean of the level-0
Beckmann lobes it covers: each base texel i contributes a slope-space
Gaussian of variance 1/s (isotropic) centred at its own slope ``b_i``, with
the weight ``w_i`` that the bake's mip filter gives it::

    G(h) = sum_i w_i  N(ht; b_i, I/s) / h.z^4          [1/sr]

The weights are exactly the ones :func:`leanbake.core.maths.mip_chain` applies:
they are obtained by pushing unit impulses through it (separably, one axis at
a time), so for the box filter and power-of-two sizes they are the exact-area
box footprint, and for any size or filter they are consistent with the
baked moments (``sum_i w_i b_i`` is the level-L B, and so on).

Evaluation points: per texel a fixed set of K half-vectors, in two parts
that depend only on the source, never on a technique:

* ``K - K//3`` *ellipse points* ``ht_k = B + A z_k``: ``B`` and
  ``A A^T = Sigma + I/s`` are the texel's exact (float64) footprint mean and
  covariance, ``z_k`` a Fibonacci (sunflower) set uniform by area in the disc
  of radius :data:`RADIUS`: where a single-lobe fit puts its energy;
* ``K//3`` *mode points*: the slopes of base texels of the footprint, picked
  by stratified sampling of the cumulative filter weight: where the truth
  has its peaks (at high s a footprint of a few texels is a set of glints
  that ellipse points alone would miss).

Texels are subsampled deterministically (seeded, jittered rows and columns,
which do not alias with periodic content) under a per-level texel budget and
a budget of base texels covered, see :func:`select_texels`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from leanbake.core import maths
from leanbake.evaluation import shading

RADIUS = 3.0
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def unit_points(k: int, radius: float = RADIUS) -> np.ndarray:
    """(k, 2) sunflower points, uniform by area in the disc of ``radius``."""
    i = np.arange(k) + 0.5
    r = radius * np.sqrt(i / k)
    a = i * GOLDEN_ANGLE
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


def sqrt_cov(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots (..., 2, 2) of PSD covariances (..., 3)."""
    lam1, lam2, phi = maths.eigen2(cov)
    root = maths.from_eigen2(np.sqrt(np.maximum(lam1, 0.0)), np.sqrt(np.maximum(lam2, 0.0)), phi)
    out = np.empty(cov.shape[:-1] + (2, 2))
    out[..., 0, 0] = root[..., 0]
    out[..., 0, 1] = out[..., 1, 0] = root[..., 1]
    out[..., 1, 1] = root[..., 2]
    return out


def ellipse_slopes(B: np.ndarray, sigma: np.ndarray, s: float, k: int) -> np.ndarray:
    """(T, k, 2) ellipse points per texel from exact footprint moments.

    ``B``: (T, 2); ``sigma``: (T, 3) surface covariance (1/s is added here).
    """
    A = sqrt_cov(shading.total_covariance(sigma, s))
    z = unit_points(k)
    return B[:, None, :] + np.einsum("tij,kj->tki", A, z)


def mode_slopes(b0: np.ndarray, sample: "LevelSample", weights, k: int) -> np.ndarray:
    """(T, k, 2) mode points: base slopes at the quantiles (j + 0.5)/k of each
    texel's cumulative footprint weight (row-major over the footprint)."""
    ridx, rval, cidx, cval, r, c = _texel_support(sample, weights)
    q = (np.arange(k) + 0.5) / k
    out = np.empty((len(r), k, 2))
    for t, (i, j) in enumerate(zip(r, c)):
        w = (rval[i][:, None] * cval[j][None, :]).ravel()
        cum = np.cumsum(w)
        pick = np.minimum(np.searchsorted(cum, q * cum[-1]), len(w) - 1)
        fr, fc = np.divmod(pick, cidx.shape[1])
        out[t] = b0[ridx[i][fr], cidx[j][fc]]
    return out


def evaluation_slopes(b0: np.ndarray, sample: "LevelSample", weights, B: np.ndarray,
                      sigma: np.ndarray, s: float, k: int) -> np.ndarray:
    """(T, k, 2) evaluation slopes of one level: ellipse points, then mode points."""
    km = k // 3
    return np.concatenate([ellipse_slopes(B, sigma, s, k - km), mode_slopes(b0, sample, weights, km)], axis=1)


# --------------------------------------------------------------------------
# Footprints
# --------------------------------------------------------------------------

def axis_weights(n: int, levels: int, rows: list[np.ndarray], *, mip_filter: str = "box",
                 edge: str = "wrap", chunk: int = 512) -> list[np.ndarray]:
    """Composed 1-D mip weights along one axis of length ``n``.

    ``rows[L]``: the level-L indices wanted.  Returns, per level, a
    (len(rows[L]), n) array: entry [i, j] is the weight of base index j in
    level-L index rows[L][i].  Built by running unit impulses through
    :func:`leanbake.core.maths.mip_chain` (``chunk`` impulses at a time); levels
    past the axis' own 1-texel level repeat it, as the 2-D chain does.
    """
    out = [np.zeros((len(r), n)) for r in rows]
    for j0 in range(0, n, chunk):
        j1 = min(n, j0 + chunk)
        eye = np.zeros((n, 1, j1 - j0))
        eye[np.arange(j0, j1), 0, np.arange(j1 - j0)] = 1.0
        chain = maths.mip_chain(eye, mip_filter=mip_filter, edge=edge)
        for L in range(levels):
            lv = chain[min(L, len(chain) - 1)]
            out[L][:, j0:j1] = lv[rows[L], 0, :]
    return out


def _pick(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` distinct sorted indices of ``range(n)`` (all of them when k >= n)."""
    if k >= n:
        return np.arange(n)
    return np.sort(rng.choice(n, size=k, replace=False))


@dataclass
class LevelSample:
    """The texels evaluated at one level: the grid rows x cols (level-L indices)."""
    level: int
    width: int
    height: int
    rows: np.ndarray
    cols: np.ndarray
    footprint: float            # base texels per level-L texel, (W H) / (w h)

    @property
    def texels(self) -> int:
        return len(self.rows) * len(self.cols)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Row and column index (T,) of every sampled texel, row-major."""
        r, c = np.meshgrid(self.rows, self.cols, indexing="ij")
        return r.ravel(), c.ravel()


def select_texels(width: int, height: int, *, max_texels: int = 256,
                  footprint_budget: int = 1 << 18, seed: int = 0) -> list[LevelSample]:
    """Deterministic texel subsample of every level of a ``width`` x ``height`` chain.

    Per level at most ``max_texels`` texels and at most ``footprint_budget``
    base texels covered in total (at least one texel).  Rows and columns are
    drawn without replacement by a generator seeded with ``seed`` and the level.
    """
    out = []
    for L, (w, h) in enumerate(maths.level_sizes(width, height)):
        foot = (width * height) / (w * h)
        n = int(min(w * h, max_texels, max(1, footprint_budget // max(1, int(foot)))))
        rng = np.random.default_rng([seed, L])
        kr = int(min(h, max(1, round(math.sqrt(n * h / w)))))
        kc = int(min(w, max(1, n // kr)))
        out.append(LevelSample(L, w, h, _pick(h, kr, rng), _pick(w, kc, rng), foot))
    return out


def footprints(width: int, height: int, samples: list[LevelSample], *, mip_filter: str = "box",
               edge: str = "wrap") -> list[tuple[np.ndarray, np.ndarray]]:
    """Per level, the (row weights, column weights) of the sampled rows and columns."""
    levels = len(samples)
    wr = axis_weights(height, levels, [s.rows for s in samples], mip_filter=mip_filter, edge=edge)
    wc = axis_weights(width, levels, [s.cols for s in samples], mip_filter=mip_filter, edge=edge)
    return list(zip(wr, wc))


def _texel_support(sample: LevelSample, weights):
    """Row and column supports (:func:`_support`) of a level's weights, and the row and
    column index into them of every sampled texel, row-major: (ridx, rval, cidx, cval, r, c)."""
    ridx, rval = _support(weights[0])
    cidx, cval = _support(weights[1])
    r, c = np.meshgrid(np.arange(len(sample.rows)), np.arange(len(sample.cols)), indexing="ij")
    return ridx, rval, cidx, cval, r.ravel(), c.ravel()


def _support(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Padded nonzero indices and weights of each row of (k, n) ``w``: (k, F) each."""
    nz = w > 0
    f = int(nz.sum(axis=1).max())
    idx = np.zeros((w.shape[0], f), dtype=np.int64)
    val = np.zeros((w.shape[0], f))
    for i in range(w.shape[0]):
        j = np.flatnonzero(nz[i])
        idx[i, :len(j)] = j
        val[i, :len(j)] = w[i, j]
    return idx, val


# --------------------------------------------------------------------------
# The mixture
# --------------------------------------------------------------------------

def mixture_log_ndf(x: np.ndarray, b: np.ndarray, weight: np.ndarray, s: float, *,
                    budget: int = 1 << 22) -> np.ndarray:
    """log G at slopes ``x`` (T, K, 2) of the mixtures given by base slopes and weights.

    ``b``: (T, F, 2) base slopes of each texel's footprint; ``weight``: (T, F)
    non-negative (zero for padding), summing to 1 per texel.  Each component
    is the isotropic lobe N(ht; b_i, I/s) / h.z^4, so this equals
    ``log sum_i w_i exp(shading.log_ndf(h, b_i, 0, s))`` with h the direction
    of x.  Streaming log-sum-exp over footprint chunks, ``budget`` elements
    of (T, K, F) at a time: stable at any s.
    """
    T, K, _ = x.shape
    F = b.shape[1]
    with np.errstate(divide="ignore"):
        logw = np.log(weight)
    m = np.full((T, K), -np.inf)
    acc = np.zeros((T, K))
    step = max(1, budget // max(1, T * K))
    for f0 in range(0, F, step):
        bb = b[:, None, f0:f0 + step, :]
        d2 = (x[:, :, None, 0] - bb[..., 0]) ** 2 + (x[:, :, None, 1] - bb[..., 1]) ** 2
        lg = logw[:, None, f0:f0 + step] - 0.5 * s * d2
        new = np.maximum(m, lg.max(axis=-1))
        with np.errstate(invalid="ignore"):
            scale = np.where(np.isfinite(m), np.exp(m - new), 0.0)
        acc = acc * scale + np.exp(lg - new[..., None]).sum(axis=-1)
        m = new
    r2 = x[..., 0] ** 2 + x[..., 1] ** 2
    return m + np.log(acc) + math.log(s / (2 * math.pi)) + 2.0 * np.log1p(r2)


def ground_truth(b0: np.ndarray, sample: LevelSample, weights: tuple[np.ndarray, np.ndarray],
                 x: np.ndarray, s: float, *, budget: int = 1 << 22) -> np.ndarray:
    """log G (T, K) at the sampled texels of one level, at slopes ``x`` (T, K, 2).

    ``b0``: (H, W, 2) level-0 slopes; ``weights``: this level's (row, column)
    weights from :func:`footprints`.  Texels are processed in batches so that
    no more than ``budget`` (texel, point, base texel) terms exist at once.
    """
    ridx, rval, cidx, cval, r, c = _texel_support(sample, weights)
    F = ridx.shape[1] * cidx.shape[1]
    K = x.shape[1]
    batch = max(1, budget // max(1, K * F))
    out = np.empty(x.shape[:2])
    for t0 in range(0, len(r), batch):
        tr, tc = r[t0:t0 + batch], c[t0:t0 + batch]
        fb = b0[ridx[tr][:, :, None], cidx[tc][:, None, :]].reshape(len(tr), F, 2)
        fw = (rval[tr][:, :, None] * cval[tc][:, None, :]).reshape(len(tr), F)
        out[t0:t0 + batch] = mixture_log_ndf(x[t0:t0 + batch], fb, fw, s, budget=budget)
    return out


def footprint_moments(b0: np.ndarray, weights: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Exact LEAN moments (T, 8) of the sampled texels from the footprint weights.

    Independent of the mip chain's own arithmetic; equal to it up to rounding.
    """
    m = maths.base_moments(b0)
    rows = np.einsum("rh,hwc->rwc", weights[0], m)
    grid = np.einsum("cw,rwk->rck", weights[1], rows)
    return grid.reshape(-1, m.shape[-1])
