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

Evaluation points: per texel, independent random *groups* of
:data:`GROUP_POINTS` importance-weighted half-vectors for a measure mu that
depends only on the source, never on a technique (and so do the proposals
they are drawn from; :func:`point_weights`):

* two thirds *ellipse points* ``ht = B + A z``: ``B`` and
  ``A A^T = Sigma + I/s`` are the texel's exact (float64) footprint mean and
  covariance, ``z`` uniform by area in the disc of radius :data:`RADIUS`:
  where a single-lobe fit puts its energy.  They are drawn from a defensive
  mixture too: :data:`GROUP_PEAK` of them near base slopes, ``b_t + N(0, I/s)``
  with t by weight (density q(ht) = sum_t w_t N(ht; b_t, I/s) = G h.z^4, the
  truth's own sum), the rest uniform, stratified in both r^2 and angle (a
  Latin hypercube of the two); each gets the balance-heuristic weight of
  :func:`ellipse_point_weights` (0 outside the ellipse).  So a truth whose
  peaks are far narrower than the ellipse (a wide Sigma from a few steep
  texels) is not missed;
* one third *mode points*: slopes of base texels of the footprint, where the
  truth has its peaks (at high s a footprint of a few texels is a set of
  glints that ellipse points alone would miss).  The measure gives base
  texel t the mass w_t (its filter weight), but the points are not drawn by
  weight alone (:func:`mode_points`): the footprint is split by
  c_t = :func:`contribution_bound` ``(1 + |b_t|^2)^4`` at its weighted mean
  Z = sum_t w_t c_t; :data:`GROUP_MODE_WEIGHT` points are drawn by weight
  among the texels with c_t <= Z, the rest by w_t c_t among those above,
  each part by jittered stratified sampling of its cumulative mass, with
  the importance weights that keep the sums unbiased for the measure.  So a
  base texel of tiny weight whose lobe is huge (a grazing slope: 1/h.z^4 =
  (1 + |b|^2)^2) is drawn in proportion to what it can contribute, not to
  its weight.

Every group of every texel is drawn afresh (seeded by level, round and
block, so a run is reproducible), so errors average out over texels and
groups, and the spread between groups measures the sampling error.

Texels are drawn uniformly at random without replacement (seeded) under a
per-level texel budget and a budget of base texels covered, see
:func:`select_texels`; later rounds add texels, keeping the earlier ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from leanbake.core import maths
from leanbake.evaluation import shading

RADIUS = 3.0
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
#: Half-vectors per group: :data:`GROUP_ELLIPSE` ellipse points, then mode points.
GROUP_POINTS = 12
GROUP_ELLIPSE = 8
#: Of the GROUP_ELLIPSE ellipse-measure points, these are drawn near base slopes (the rest uniform).
GROUP_PEAK = 2
#: Mode points per group drawn by filter weight in the low part of the footprint; the other
#: GROUP_POINTS - GROUP_ELLIPSE - GROUP_MODE_WEIGHT by weight x :func:`contribution_bound` in
#: the high part (:func:`mode_points`).
GROUP_MODE_WEIGHT = 2


def sqrt_cov(cov: np.ndarray) -> np.ndarray:
    """Symmetric square roots (..., 2, 2) of PSD covariances (..., 3).

    Parameters
    ----------
    cov : ndarray
        (..., 3) covariances (S.xx, S.xy, S.yy); negative eigenvalues count as 0.

    Returns
    -------
    ndarray
        (..., 2, 2) float64 symmetric A with A A = cov (slope units).
    """
    lam1, lam2, phi = maths.eigen2(cov)
    root = maths.from_eigen2(np.sqrt(np.maximum(lam1, 0.0)), np.sqrt(np.maximum(lam2, 0.0)), phi)
    out = np.empty(cov.shape[:-1] + (2, 2))
    out[..., 0, 0] = root[..., 0]
    out[..., 0, 1] = out[..., 1, 0] = root[..., 1]
    out[..., 1, 1] = root[..., 2]
    return out


def stratified_disc(rng: np.random.Generator, shape: tuple, k: int, radius: float = RADIUS) -> np.ndarray:
    """(*shape, k, 2) points uniform by area in the disc of ``radius``, stratified.

    Each set of k points is a Latin hypercube in (r^2, angle): one point in
    each of k equal-area annuli and one in each of k equal sectors, matched
    by a random permutation, jittered uniformly inside its cell.  Independent
    for every index of ``shape``.

    Parameters
    ----------
    rng : numpy.random.Generator
        The random source.
    shape : tuple of int
        Leading shape.
    k : int
        Points per set.
    radius : float
        Disc radius (default :data:`RADIUS`).

    Returns
    -------
    ndarray
        (*shape, k, 2) float64 points.
    """
    u = rng.random(shape + (k, 2))
    perm = np.argsort(rng.random(shape + (k,)), axis=-1)
    r2 = (perm + u[..., 0]) / k
    ang = 2.0 * math.pi * (np.arange(k) + u[..., 1]) / k
    r = radius * np.sqrt(r2)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1)


def ellipse_slopes(B: np.ndarray, sigma: np.ndarray, s: float, z: np.ndarray) -> np.ndarray:
    """Ellipse points (T, ..., 2) per texel from exact footprint moments.

    ``B``: (T, 2); ``sigma``: (T, 3) surface covariance (1/s is added here);
    ``z``: (T, ..., 2) points of the unit disc scaled to :data:`RADIUS`.

    Parameters
    ----------
    B : ndarray
        (T, 2) mean slopes.
    sigma : ndarray
        (T, 3) surface covariances without 1/s.
    s : float
        Blinn-Phong exponent.
    z : ndarray
        (T, ..., 2) disc points (:func:`stratified_disc`).

    Returns
    -------
    ndarray
        (T, ..., 2) slopes ``B + sqrt(Sigma + I/s) z``.
    """
    A = sqrt_cov(shading.total_covariance(sigma, s))
    zz = z.reshape(len(B), -1, 2)
    return (B[:, None, :] + np.einsum("tij,tkj->tki", A, zz)).reshape(z.shape)


def contribution_bound(b: np.ndarray) -> np.ndarray:
    """c = (1 + |b|^2)^4: the bound, in units of (s / 2 pi)^2, of the lobe error's
    integrands at slope ``b``.

    Every lobe the report compares, the truth G (a mixture of N(ht; b_i, I/s)
    / h.z^4 with weights summing to 1) and any technique's D (covariance at
    least I/s), is at most (s / 2 pi) / h.z^4 = (s / 2 pi) (1 + |ht|^2)^2 at
    slope ht.  So G^2 and (D - G)^2 at a mode point ht = b_t are at most
    (s / 2 pi)^2 c_t, and base texel t's share of the mode part of
    int G^2 dmu (and of int (D - G)^2 dmu) is at most w_t c_t (s / 2 pi)^2.

    Parameters
    ----------
    b : ndarray
        (..., 2) slopes.

    Returns
    -------
    ndarray
        (...) float64, >= 1, dimensionless.
    """
    return (1.0 + b[..., 0] ** 2 + b[..., 1] ** 2) ** 4


def mode_slopes(b0: np.ndarray, sample: "LevelSample", weights, q: np.ndarray,
                texels: np.ndarray | None = None) -> np.ndarray:
    """Base slopes (T', ..., 2) at quantiles ``q`` of each texel's cumulative footprint
    weight (row-major over the footprint).

    ``q``: (T', ...) in [0, 1); ``texels``: (T',) indices into the sample's
    texels (all of them in order when None).

    Parameters
    ----------
    b0 : ndarray
        (H, W, 2) level-0 slopes.
    sample : LevelSample
        The level's sampled texels.
    weights : tuple of ndarray
        The level's (row, column) weights from :func:`footprints`.
    q : ndarray
        (T', ...) quantiles in [0, 1).
    texels : ndarray, optional
        (T',) indices into the sample's texels.

    Returns
    -------
    ndarray
        (T', ..., 2) base slopes.
    """
    ridx, rval, cidx, cval, r, c = _texel_support(sample, weights)
    if texels is not None:
        r, c = r[texels], c[texels]
    out = np.empty(q.shape + (2,))
    for t, (i, j) in enumerate(zip(r, c)):
        w = (rval[i][:, None] * cval[j][None, :]).ravel()
        cum = np.cumsum(w)
        pick = np.minimum(np.searchsorted(cum, q[t] * cum[-1], side="right"), len(w) - 1)
        fr, fc = np.divmod(pick, cidx.shape[1])
        out[t] = b0[ridx[i][fr], cidx[j][fc]]
    return out


def mode_points(b0: np.ndarray, sample: "LevelSample", weights, q_low: np.ndarray,
                q_high: np.ndarray, texels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mode points of each texel, split by :func:`contribution_bound`, and their importance weights.

    The measure's mode part gives base texel t of the footprint the mass w_t
    (its filter weight).  Per texel, with c_t = :func:`contribution_bound`
    of b_t and Z = sum_t w_t c_t, the footprint is split into the *low* part
    (c_t <= Z) and the *high* part (c_t > Z, never all of it).  The
    n_l = ``q_low.shape[-1]`` points of a set are drawn by weight in the low
    part, the n_h = ``q_high.shape[-1]`` points by w_t c_t in the high part,
    each by jittered stratified sampling of the part's cumulative mass
    (quantiles ``q_low``, ``q_high``; footprint row-major).  With n = n_l + n_h,
    the weights are

    * low part: ``n W_l / n_l``, W_l = sum of w_t over the low part;
    * high part: ``(n / n_h) Z_h / c_t``, Z_h = sum of w_t c_t over the high part;

    so the weighted sum of f(b_t) over a set has expectation
    ``n sum_t w_t f(b_t)`` for any f, as n points drawn by weight alone
    would.  Both weights are at most n / n_l and n / n_h (in the high part
    c_t > Z >= Z_h), so the mixture is defensive.  Where the two parts
    coincide (every c_t equal: no high part), all n points are drawn by
    weight with weight 1.  Drawing the parts separately (stratified by the
    bound) rather than from one mixture of the two keeps the number of
    points that land on a rare, bright texel fixed: a point drawn by weight
    never lands there by chance, so the spread between groups does not
    hide a rare event.

    Parameters
    ----------
    b0 : ndarray
        (H, W, 2) level-0 slopes.
    sample : LevelSample
        The level's sampled texels.
    weights : tuple of ndarray
        The level's (row, column) weights from :func:`footprints`.
    q_low, q_high : ndarray
        (T', ..., n_l) and (T', ..., n_h) quantiles in [0, 1).
    texels : ndarray, optional
        (T',) indices into the sample's texels (None: all, in order).

    Returns
    -------
    slopes : ndarray
        (T', ..., n, 2) base slopes, the low part's first.
    point_weights : ndarray
        (T', ..., n) importance weights, dimensionless.
    """
    ridx, rval, cidx, cval, r, c = _texel_support(sample, weights)
    if texels is not None:
        r, c = r[texels], c[texels]
    nl, nh = q_low.shape[-1], q_high.shape[-1]
    n = nl + nh
    out = np.empty(q_low.shape[:-1] + (n, 2))
    pw = np.empty(q_low.shape[:-1] + (n,))

    def pick(cum, qq):
        return np.minimum(np.searchsorted(cum, qq * cum[-1], side="right"), len(cum) - 1)

    for t, (i, j) in enumerate(zip(r, c)):
        w = (rval[i][:, None] * cval[j][None, :]).ravel()
        slopes = b0[ridx[i][:, None], cidx[j][None, :]].reshape(-1, 2)
        bound = contribution_bound(slopes)
        wc = w * bound
        z = wc.sum()
        high = (bound > z * (1 + 1e-9)) & (w > 0)
        if not high.any():
            cum = np.cumsum(w)
            out[t] = slopes[pick(cum, np.concatenate([q_low[t], q_high[t]], axis=-1))]
            pw[t] = 1.0
            continue
        low = np.where(high, 0.0, w)
        out[t, ..., :nl, :] = slopes[pick(np.cumsum(low), q_low[t])]
        pw[t, ..., :nl] = n * low.sum() / nl
        hc = np.where(high, wc, 0.0)
        k = pick(np.cumsum(hc), q_high[t])
        out[t, ..., nl:, :] = slopes[k]
        pw[t, ..., nl:] = (n / nh) * hc.sum() / bound[k]
    return out, pw


def evaluation_slopes(b0: np.ndarray, sample: "LevelSample", weights, B: np.ndarray,
                      sigma: np.ndarray, s: float, groups: int, rng: np.random.Generator,
                      texels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T', groups, GROUP_POINTS, 2) random evaluation slopes of texels of one level.

    ``B``, ``sigma``: (T', ...) exact moments of those texels; ``texels``: their
    indices into the sample (None: all, in order).  Per group, the
    :data:`GROUP_ELLIPSE` points of the ellipse measure (first
    GROUP_ELLIPSE - :data:`GROUP_PEAK` stratified uniform points, then
    GROUP_PEAK base slopes stratified by weight plus N(0, I/s) offsets), then
    the mode points of :func:`mode_points` (:data:`GROUP_MODE_WEIGHT` in its
    low part).  The ellipse points' weights come from :func:`point_weights`
    once the truth at them is known.

    Parameters
    ----------
    b0 : ndarray
        (H, W, 2) level-0 slopes.
    sample : LevelSample
        The level's sampled texels.
    weights : tuple of ndarray
        The level's (row, column) footprint weights.
    B : ndarray
        (T', 2) exact mean slopes.
    sigma : ndarray
        (T', 3) exact covariances without 1/s.
    s : float
        Blinn-Phong exponent.
    groups : int
        Groups of points per texel.
    rng : numpy.random.Generator
        The random source.
    texels : ndarray, optional
        (T',) indices into the sample's texels.

    Returns
    -------
    slopes : ndarray
        (T', groups, GROUP_POINTS, 2) slopes.
    mode_weights : ndarray
        (T', groups, GROUP_POINTS - GROUP_ELLIPSE) importance weights of the mode points.
    """
    T = len(B)
    ku, kp, kw = GROUP_ELLIPSE - GROUP_PEAK, GROUP_PEAK, GROUP_MODE_WEIGHT
    kc = GROUP_POINTS - GROUP_ELLIPSE - kw
    disc = stratified_disc(rng, (T, groups), ku)
    qp = (np.arange(kp) + rng.random((T, groups, kp))) / kp
    qw = (np.arange(kw) + rng.random((T, groups, kw))) / kw
    qc = (np.arange(kc) + rng.random((T, groups, kc))) / kc
    peaks = mode_slopes(b0, sample, weights, qp, texels) + rng.standard_normal((T, groups, kp, 2)) / math.sqrt(s)
    modes, mode_weights = mode_points(b0, sample, weights, qw, qc, texels)
    return np.concatenate([ellipse_slopes(B, sigma, s, disc), peaks, modes], axis=2), mode_weights


def ellipse_point_weights(x: np.ndarray, log_g: np.ndarray, B: np.ndarray, sigma: np.ndarray,
                          s: float, uniform: int, peak: int) -> np.ndarray:
    """Importance weights (T, ...) of the ellipse-measure points ``x`` (T, ..., 2).

    The measure is uniform by area over the ellipse E: (ht - B)^T S^-1 (ht - B)
    <= RADIUS^2, S = Sigma + I/s, density u = 1 / |E| inside, |E| = pi RADIUS^2
    sqrt(det S).  Per set, ``uniform`` points are drawn from u and ``peak``
    from q(ht) = sum_t w_t N(ht; b_t, I/s) = G(ht) h.z^4, so every point,
    either part, gets the balance-heuristic weight
    ``n u / (n_u u + n_p q) = n / (n_u + n_p q |E|)`` inside E and 0 outside
    (n = uniform + peak): the weighted sum of f over a set has expectation
    n int_E f u, and the weights are at most n / n_u (defensive).

    Parameters
    ----------
    x : ndarray
        (T, ..., 2) slopes.
    log_g : ndarray
        (T, ...) log G at ``x`` (:func:`ground_truth`, G in 1/sr).
    B, sigma : ndarray
        (T, 2) and (T, 3) exact moments (Sigma without 1/s).
    s : float
        Blinn-Phong exponent.
    uniform, peak : int
        n_u and n_p.

    Returns
    -------
    ndarray
        (T, ...) float64 weights in [0, n / n_u].
    """
    S = shading.total_covariance(sigma, s)
    det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
    pad = (1,) * (x.ndim - 2)
    d = x - B.reshape((len(B),) + pad + (2,))
    sxx, sxy, syy, dt = (a.reshape((len(B),) + pad) for a in (S[:, 0], S[:, 1], S[:, 2], det))
    maha = (syy * d[..., 0] ** 2 - 2 * sxy * d[..., 0] * d[..., 1] + sxx * d[..., 1] ** 2) / dt
    log_q = log_g - 2.0 * np.log1p(x[..., 0] ** 2 + x[..., 1] ** 2)
    q_area = np.exp(log_q + math.log(math.pi * RADIUS ** 2) + 0.5 * np.log(dt))
    n = uniform + peak
    return np.where(maha <= RADIUS ** 2, n / (uniform + peak * q_area), 0.0)


def point_weights(x: np.ndarray, log_g: np.ndarray, B: np.ndarray, sigma: np.ndarray, s: float,
                  mode_weights: np.ndarray) -> np.ndarray:
    """Importance weights (T, J, GROUP_POINTS) of :func:`evaluation_slopes` points.

    A group's weighted sum of f over its points has expectation
    ``GROUP_POINTS int f dmu``, mu the measure of the module docstring, for
    any f: :func:`ellipse_point_weights` for the ellipse part, the weights of
    :func:`mode_points` for the mode part.

    Parameters
    ----------
    x : ndarray
        (T, J, GROUP_POINTS, 2) slopes from :func:`evaluation_slopes`.
    log_g : ndarray
        (T, J, GROUP_POINTS) log G at them.
    B, sigma : ndarray
        (T, 2) and (T, 3) exact moments.
    s : float
        Blinn-Phong exponent.
    mode_weights : ndarray
        (T, J, GROUP_POINTS - GROUP_ELLIPSE) from :func:`evaluation_slopes`.

    Returns
    -------
    ndarray
        (T, J, GROUP_POINTS) float64, dimensionless.
    """
    ke = GROUP_ELLIPSE
    return np.concatenate([
        ellipse_point_weights(x[:, :, :ke], log_g[:, :, :ke], B, sigma, s, ke - GROUP_PEAK, GROUP_PEAK),
        mode_weights], axis=2)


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

    Parameters
    ----------
    n : int
        Axis length at level 0.
    levels : int
        Levels wanted.
    rows : list of ndarray
        Per level, the indices wanted.
    mip_filter : {"box", "tent"}
        The chain's filter.
    edge : {"wrap", "clamp"}
        The chain's edge mode.
    chunk : int
        Impulses per pass.

    Returns
    -------
    list of ndarray
        Per level, (len(rows[L]), n) float64 weights, rows summing to 1.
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


def _extend(old: np.ndarray, n: int, population: int, rng: np.random.Generator) -> np.ndarray:
    """``old`` (distinct flat indices) followed by new distinct indices of
    ``range(population)``, uniformly at random, ``n`` in all (at most ``population``)."""
    n = min(n, population)
    need = n - len(old)
    if need <= 0:
        return old
    if n * 2 > population:
        rest = np.setdiff1d(np.arange(population), old)
        return np.concatenate([old, rng.permutation(rest)[:need]])
    out = old
    while len(out) < n:
        cand = rng.integers(0, population, 2 * (n - len(out)) + 16)
        _, first = np.unique(cand, return_index=True)
        cand = cand[np.sort(first)]
        cand = cand[~np.isin(cand, out)]
        out = np.concatenate([out, cand[:n - len(out)]])
    return out


@dataclass
class LevelSample:
    """The texels evaluated at one level (level-L indices).

    ``rows``, ``cols``: the distinct rows and columns used, sorted (the
    footprint weights are per row and per column); ``ri``, ``ci``: per
    sampled texel, its index into ``rows`` and ``cols``.  Texels are in the
    order they were drawn (later rounds append).

    Parameters
    ----------
    level : int
        Mip level.
    width, height : int
        The level's size in texels.
    rows, cols : ndarray
        Distinct sampled rows and columns, sorted.
    ri, ci : ndarray
        (T,) per texel, its index into ``rows`` and ``cols``.
    footprint : float
        Base texels per level-L texel, (W H) / (w h).
    """
    level: int
    width: int
    height: int
    rows: np.ndarray
    cols: np.ndarray
    ri: np.ndarray
    ci: np.ndarray
    footprint: float            # base texels per level-L texel, (W H) / (w h)

    @property
    def texels(self) -> int:
        """Texels sampled.

        Returns
        -------
        int
        """
        return len(self.ri)

    @property
    def population(self) -> int:
        """Texels of the level.

        Returns
        -------
        int
            width * height.
        """
        return self.width * self.height

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Row and column index (T,) of every sampled texel, in sample order.

        Returns
        -------
        rows, cols : ndarray
            (T,) level-L indices.
        """
        return self.rows[self.ri], self.cols[self.ci]

    def flat(self) -> np.ndarray:
        """Row-major flat index of every sampled texel, in sample order.

        Returns
        -------
        ndarray
            (T,) ``row * width + col``.
        """
        r, c = self.grid()
        return r * self.width + c


def initial_texels(width: int, height: int, *, max_texels: int = 256,
                   footprint_budget: int = 1 << 18) -> list[int]:
    """Texels to draw per level: at most ``max_texels`` and about ``footprint_budget`` base
    texels covered, at least 2 (all of a level of fewer).

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    max_texels : int
        Most texels per level.
    footprint_budget : int
        Base texels covered per level, roughly.

    Returns
    -------
    list of int
        Per level of the ROUND_DOWN chain.
    """
    out = []
    for w, h in maths.level_sizes(width, height):
        foot = (width * height) // (w * h)
        out.append(int(min(w * h, max(2, min(max_texels, footprint_budget // max(1, foot))))))
    return out


def select_texels(width: int, height: int, *, max_texels: int = 256,
                  footprint_budget: int = 1 << 18, seed: int = 0, counts: list[int] | None = None,
                  previous: list[LevelSample] | None = None) -> list[LevelSample]:
    """Random texel subsample of every level of a ``width`` x ``height`` chain.

    ``counts``: texels per level (default :func:`initial_texels`).  Texels
    are drawn uniformly without replacement by a generator seeded with
    ``seed``, the level and the number already drawn; ``previous`` samples
    are kept and extended, so a sample only ever grows.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    max_texels, footprint_budget : int
        As for :func:`initial_texels`.
    seed : int
        Random seed.
    counts : list of int, optional
        Texels per level.
    previous : list of LevelSample, optional
        Samples to extend.

    Returns
    -------
    list of LevelSample
        One per level.
    """
    counts = counts or initial_texels(width, height, max_texels=max_texels, footprint_budget=footprint_budget)
    out = []
    for L, (w, h) in enumerate(maths.level_sizes(width, height)):
        old = previous[L].flat() if previous else np.zeros(0, dtype=np.int64)
        rng = np.random.default_rng([seed, L, len(old)])
        flat = _extend(old.astype(np.int64), counts[L], w * h, rng)
        r, c = np.divmod(flat, w)
        rows, ri = np.unique(r, return_inverse=True)
        cols, ci = np.unique(c, return_inverse=True)
        out.append(LevelSample(L, w, h, rows, cols, ri.ravel(), ci.ravel(), (width * height) / (w * h)))
    return out


def footprints(width: int, height: int, samples: list[LevelSample], *, mip_filter: str = "box",
               edge: str = "wrap") -> list[tuple[np.ndarray, np.ndarray]]:
    """Per level, the (row weights, column weights) of the sampled rows and columns.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    samples : list of LevelSample
        One per level.
    mip_filter : {"box", "tent"}
        The chain's filter.
    edge : {"wrap", "clamp"}
        The chain's edge mode.

    Returns
    -------
    list of (ndarray, ndarray)
        Per level, (len(rows), H) and (len(cols), W) float64 weights.
    """
    levels = len(samples)
    wr = axis_weights(height, levels, [s.rows for s in samples], mip_filter=mip_filter, edge=edge)
    wc = axis_weights(width, levels, [s.cols for s in samples], mip_filter=mip_filter, edge=edge)
    return list(zip(wr, wc))


def _texel_support(sample: LevelSample, weights):
    """Row and column supports (:func:`_support`) of a level's weights, and the row and
    column index into them of every sampled texel: (ridx, rval, cidx, cval, r, c)."""
    ridx, rval = _support(weights[0])
    cidx, cval = _support(weights[1])
    return ridx, rval, cidx, cval, sample.ri, sample.ci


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

    Parameters
    ----------
    x : ndarray
        (T, K, 2) evaluation slopes.
    b : ndarray
        (T, F, 2) base slopes.
    weight : ndarray
        (T, F) footprint weights.
    s : float
        Blinn-Phong exponent.
    budget : int
        Elements of (T, K, F) at a time.

    Returns
    -------
    ndarray
        (T, K) float64 log G, G in 1/sr.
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
                 x: np.ndarray, s: float, *, texels: np.ndarray | None = None,
                 budget: int = 1 << 22) -> np.ndarray:
    """log G (T', K) at sampled texels of one level, at slopes ``x`` (T', K, 2).

    ``b0``: (H, W, 2) level-0 slopes; ``weights``: this level's (row, column)
    weights from :func:`footprints`; ``texels``: (T',) indices into the
    sample's texels (None: all, in order).  Texels are processed in batches so
    that no more than ``budget`` (texel, point, base texel) terms exist at once.

    Parameters
    ----------
    b0 : ndarray
        (H, W, 2) level-0 slopes.
    sample : LevelSample
        The level's sampled texels.
    weights : tuple of ndarray
        The level's (row, column) weights.
    x : ndarray
        (T', K, 2) evaluation slopes.
    s : float
        Blinn-Phong exponent.
    texels : ndarray, optional
        (T',) indices into the sample's texels.
    budget : int
        Terms at once.

    Returns
    -------
    ndarray
        (T', K) float64 log G, G in 1/sr.
    """
    ridx, rval, cidx, cval, r, c = _texel_support(sample, weights)
    if texels is not None:
        r, c = r[texels], c[texels]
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


def footprint_moments(b0: np.ndarray, sample: LevelSample,
                      weights: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Exact LEAN moments (T, 8) of the sampled texels from the footprint weights.

    Independent of the mip chain's own arithmetic; equal to it up to rounding.

    Parameters
    ----------
    b0 : ndarray
        (H, W, 2) level-0 slopes.
    sample : LevelSample
        The level's sampled texels.
    weights : tuple of ndarray
        The level's (row, column) weights.

    Returns
    -------
    ndarray
        (T, 8) float64 in :data:`leanbake.core.maths.CHANNELS` order.
    """
    m = maths.base_moments(b0)
    rows = np.einsum("rh,hwc->rwc", weights[0], m)
    grid = np.einsum("cw,rwk->rck", weights[1], rows)
    return grid[sample.ri, sample.ci]
