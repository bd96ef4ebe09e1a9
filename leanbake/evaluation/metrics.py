"""The error metrics of a technique's lobe against the ground truth, per texel.

Metrics (all dimensionless; see docs/evaluation.md)
---------------------------------------------------
Per texel t, over the random half-vector groups of :mod:`leanbake.evaluation.groundtruth`,
technique lobe D and truth G:

* ``lobe``: relative L2 error ``||D - G|| / ||G||`` (what a point light
  sees), a jackknife over the groups (:func:`group_sums`,
  :func:`lobe_texel_estimates`).  Per level: the RMS over the level's
  texels (estimated from a random sample), the worst sampled texel.
* ``mean``: error of the first moment, the Mahalanobis distance
  ``sqrt(dB^T S^-1 dB)`` of the lobe centre from the footprint's mean slope,
  in units of the true lobe's standard deviation (S = Sigma + I/s true).
* ``cov``: error of the second moment, ``||S' - S||_F / ||S||_F`` with S'
  the technique's shading covariance.

The level, overall and coarse figures built from these, with their ci95,
are in :mod:`leanbake.evaluation.confidence`.
"""

from __future__ import annotations

import math

import numpy as np

from leanbake.evaluation import shading


def moment_errors(center, sigma, B, sigma_true, s) -> tuple[np.ndarray, np.ndarray]:
    """(mean error, covariance error) per texel; see the module docstring.

    Parameters
    ----------
    center, sigma : ndarray
        (T, 2) and (T, 3): a technique's lobe.
    B, sigma_true : ndarray
        (T, 2) and (T, 3): the exact footprint moments.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    mean_error : ndarray
        (T,) Mahalanobis distance of the centres under S = Sigma_true + I/s.
    cov_error : ndarray
        (T,) relative Frobenius error of Sigma + I/s.
    """
    S = shading.total_covariance(sigma_true, s)
    S2 = shading.total_covariance(sigma, s)
    d = center - B
    det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
    maha = (S[:, 2] * d[:, 0] ** 2 - 2 * S[:, 1] * d[:, 0] * d[:, 1] + S[:, 0] * d[:, 1] ** 2) / det
    diff = S2 - S
    fro = lambda a: np.sqrt(a[:, 0] ** 2 + 2 * a[:, 1] ** 2 + a[:, 2] ** 2)
    return np.sqrt(np.maximum(maha, 0.0)), fro(diff) / fro(S)



def lobe_texel_estimates(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jackknife estimate and variance of each texel's squared lobe error.

    ``num``, ``den``: (T, J) per-group sums of (D - G)^2 and G^2 over the
    group's half-vectors (J >= 2 independent groups).  The ratio
    ``sum num / sum den`` is biased by O(1/points); the leave-one-group-out
    jackknife removes that term.  Returns (estimate (T,), variance (T,)).

    Parameters
    ----------
    num, den : ndarray
        (T, J) per-group sums.

    Returns
    -------
    estimate, variance : ndarray
        (T,) each, dimensionless.
    """
    J = num.shape[1]
    N, D = num.sum(1), den.sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        R = N / D
        loo = (N[:, None] - num) / (D[:, None] - den)
    loo = np.where(np.isfinite(loo), loo, R[:, None])
    mean = loo.mean(1)
    est = J * R - (J - 1) * mean
    var = (J - 1) / J * np.sum((loo - mean[:, None]) ** 2, axis=1)
    return est, var


def group_sums(log_d: np.ndarray, log_g: np.ndarray, s: float,
               weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-group weighted sums of (D - G)^2 and G^2, (T, J) each, from log values (T, J, k).

    Both lobes are at most (s / 2 pi) (1 + |ht|^2)^2 (the covariance is at least
    I/s), so scaling by s / 2 pi keeps every term finite without underflow
    where it matters.

    Parameters
    ----------
    log_d, log_g : ndarray
        (T, J, k) log of the technique's lobe D and of the truth G (log 1/sr)
        at k half-vectors of each of J groups of T texels.
    s : float
        Blinn-Phong exponent.
    weight : ndarray, optional
        (T, J, k) importance weights of the half-vectors
        (:func:`leanbake.evaluation.groundtruth.evaluation_slopes`); 1 when None.

    Returns
    -------
    num, den : ndarray
        (T, J) each: sum of weight (D - G)^2 and of weight G^2 over each group,
        in units of (s / 2 pi)^2 sr^-2 (the scale cancels in num / den).
    """
    ref = math.log(s / (2 * math.pi))
    g = np.exp(log_g - ref)
    d = np.exp(np.minimum(log_d - ref, 300.0))
    num, den = (d - g) ** 2, g * g
    if weight is not None:
        num, den = num * weight, den * weight
    return np.sum(num, axis=-1), np.sum(den, axis=-1)
