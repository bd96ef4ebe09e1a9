"""Level, overall and coarse figures with their 95% confidence half-widths (``ci95``).

A level's figure is the RMS of a per-texel error (:mod:`leanbake.evaluation.metrics`)
over the level's texels, estimated from a random sample of texels, each with
a random sample of half-vectors (:func:`level_figure`).  Summaries:
``overall`` = mean over levels 1..last of the per-level RMS; ``coarse`` = the
same over levels whose footprint is at least :data:`COARSE_FOOTPRINT` base
texels (:func:`summarize_figures`).  Every figure has a ``_ci95``: the 95%
confidence half-width from the sampling of texels and half-vectors, with
Student's t at the Welch-Satterthwaite degrees of freedom (:func:`t95`,
:func:`combine`).
"""

from __future__ import annotations

import math

import numpy as np

#: A level is "coarse" when each of its texels covers at least this many base texels (16 x 16).
COARSE_FOOTPRINT = 256
Z95 = 1.959963984540054


def level_figure(values: np.ndarray, variances: np.ndarray, population: int,
                 groups_per_texel: int = 2) -> dict:
    """RMS over a level from per-texel squared values, with its sampling variance.

    ``values``: (T,) unbiased estimates of a per-texel squared error at T
    texels drawn without replacement from ``population``; ``variances``:
    (T,) the variance of each estimate (0 when exact).  The level's mean
    square Y is estimated by the sample mean, whose variance is
    ``((1 - f) S^2 + m) / T`` with f = T / population, S^2 the spread of the
    true values over texels (sample variance minus m) and m the mean
    estimate variance.  The RMS sqrt(Y) gets the delta-method variance
    V / (4 Y).  Returns value, var, its texel and half-vector parts, and the
    degrees of freedom of var (``groups_per_texel``: J of the estimates).

    Parameters
    ----------
    values : ndarray
        (T,) per-texel squared-error estimates.
    variances : ndarray
        (T,) their variances.
    population : int
        Texels of the level.
    groups_per_texel : int
        J of the estimates.

    Returns
    -------
    dict
        ``value`` (the RMS), ``var``, ``var_texels``, ``var_points``, ``dof``.
    """
    T = len(values)
    f = T / population
    Y = float(np.mean(values))
    m = float(np.mean(variances))
    s2 = float(np.var(values, ddof=1)) if T > 1 else 0.0
    v_tex = (1 - f) * max(s2 - m, 0.0) / T
    v_pts = m / T
    rms = math.sqrt(max(Y, 0.0))
    scale = 1.0 / (4.0 * Y) if Y > 0 else 0.0
    var = (v_tex + v_pts) * scale if Y > 0 else math.sqrt(v_tex + v_pts)
    # degrees of freedom of the variance estimate (Welch-Satterthwaite over the two parts)
    groups = max(int(np.asarray(groups_per_texel)), 2)
    nu_t, nu_p = max(T - 1, 1), max(T * (groups - 1), 1)
    denom = v_tex ** 2 / nu_t + v_pts ** 2 / nu_p
    dof = (v_tex + v_pts) ** 2 / denom if denom > 0 else float(nu_p)
    return {"value": rms, "var": var, "var_texels": v_tex * scale, "var_points": v_pts * scale,
            "dof": dof}


def t95(dof: float) -> float:
    """Two-sided 95% quantile of Student's t with ``dof`` degrees of freedom (Cornish-Fisher
    expansion in 1/dof; within 0.3% of the exact value for dof >= 3, 1.96 for dof -> inf).

    Parameters
    ----------
    dof : float
        Degrees of freedom (values below 1 count as 1; inf allowed).

    Returns
    -------
    float
    """
    if not math.isfinite(dof):
        return Z95
    nu = max(dof, 1.0)
    if nu < 3:   # the expansion is poor here: exact values at 1 and 2, linear between
        return float(np.interp(nu, [1.0, 2.0, 3.0], [12.706, 4.303, 3.182]))
    z = Z95
    g1 = (z ** 3 + z) / 4
    g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96
    g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384
    g4 = (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z) / 92160
    return z + g1 / nu + g2 / nu ** 2 + g3 / nu ** 3 + g4 / nu ** 4


def combine(levels: list[dict]) -> tuple[float, float, float]:
    """(mean value, its ci95, dof) of the mean of independent level figures.

    Parameters
    ----------
    levels : list of dict
        :func:`level_figure` results.

    Returns
    -------
    tuple of float
        (mean, ci95 half-width, Welch-Satterthwaite dof).
    """
    n = len(levels)
    value = float(np.mean([lv["value"] for lv in levels]))
    var = sum(lv["var"] for lv in levels) / n ** 2
    denom = sum((lv["var"] / n ** 2) ** 2 / lv["dof"] for lv in levels)
    dof = var ** 2 / denom if denom > 0 else math.inf
    return value, t95(dof) * math.sqrt(max(var, 0.0)), dof


def ci95(level: dict) -> float:
    """The 95% confidence half-width of one level figure.

    Parameters
    ----------
    level : dict
        A :func:`level_figure` result.

    Returns
    -------
    float
        ``t95(dof) * sqrt(var)``.
    """
    return t95(level["dof"]) * math.sqrt(max(level["var"], 0.0))


def summarize_figures(levels: list[dict], samples, key: str) -> dict:
    """Per-level figures and their ci95; ``overall`` and ``coarse`` means (module doc).

    ``levels``: one :func:`level_figure` per level.  Levels are sampled
    independently, so the variance of a mean of n levels is sum(var) / n^2.

    Parameters
    ----------
    levels : list of dict
        One :func:`level_figure` per level.
    samples : list of LevelSample
        The levels' samples (level and footprint).
    key : str
        Prefix of the result's keys.

    Returns
    -------
    dict
        ``KEY_levels``, ``KEY_levels_ci95``, ``KEY_overall[_ci95]`` and
        ``KEY_coarse[_ci95]`` (None without coarse levels).
    """
    out = {f"{key}_levels": [lv["value"] for lv in levels],
           f"{key}_levels_ci95": [ci95(lv) for lv in levels]}
    for name, pick in (("overall", lambda smp: smp.level >= 1),
                       ("coarse", lambda smp: smp.footprint >= COARSE_FOOTPRINT)):
        sel = [lv for lv, smp in zip(levels, samples) if pick(smp)]
        if name == "overall" and not sel:
            sel = levels[:1]
        if sel:
            out[f"{key}_{name}"], out[f"{key}_{name}_ci95"], _ = combine(sel)
        else:
            out[f"{key}_{name}"] = out[f"{key}_{name}_ci95"] = None
    return out


def coarse_levels(samples) -> list[int]:
    """The levels whose footprint is at least :data:`COARSE_FOOTPRINT` base texels.

    Parameters
    ----------
    samples : list of LevelSample
        One per level.

    Returns
    -------
    list of int
    """
    return [smp.level for smp in samples if smp.footprint >= COARSE_FOOTPRINT]

