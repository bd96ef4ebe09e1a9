"""Every technique against the ground truth, at the same texels and half-vectors.

A *surface* is what is being shaded: one map's level-0 slopes, or two layers
f, g with weights t, u (slopes ``b = t bf + u bg``).  A *technique* bakes
its own textures from the surface (float64 mip chains, 4 channels per
texture), which are quantized with a real encoding
(:func:`leanbake.core.encoding.encode_levels`) and decoded; at every sampled
texel the decoded values are turned into a slope-space lobe (centre,
Sigma) and shaded with :func:`leanbake.evaluation.shading.log_ndf`.

Metrics (all dimensionless; see docs/evaluation.md)
---------------------------------------------------
Per texel t, over the random half-vector groups of :mod:`leanbake.evaluation.groundtruth`,
technique lobe D and truth G:

* ``lobe``: relative L2 error ``||D - G|| / ||G||`` (what a point light
  sees), a jackknife over the groups.  Per level: the RMS over the level's
  texels (estimated from a random sample), the worst sampled texel.
* ``mean``: error of the first moment, the Mahalanobis distance
  ``sqrt(dB^T S^-1 dB)`` of the lobe centre from the footprint's mean slope,
  in units of the true lobe's standard deviation (S = Sigma + I/s true).
* ``cov``: error of the second moment, ``||S' - S||_F / ||S||_F`` with S'
  the technique's shading covariance.
Summaries: ``overall`` = mean over levels 1..last of the per-level RMS;
``coarse`` = the same over levels whose footprint is at least
:data:`COARSE_FOOTPRINT` base texels.  ``floor`` = the lobe error of the
exactly moment-matched single Gaussian (float64 LEAN, no quantization): what
no single-lobe technique is guaranteed to beat.  Every figure has a ``_ci95``:
the 95% confidence half-width from the sampling of texels and half-vectors
(:func:`level_figure`, :func:`summarize_figures`); :func:`evaluate_surface`
grows the sample until the coarse figures reach a target.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from leanbake.core import pipeline
from leanbake.evaluation import groundtruth
from leanbake.layers import mixture as layers
from leanbake.core import maths, precision
from leanbake.evaluation import shading
from leanbake.core.pipeline import LEAN_LAYOUT
from leanbake.options import BakeOptions
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.errors import BadInput
from leanbake.formats import registry

#: The pixel formats a report evaluates unless told otherwise (registry keys).
REPORT_FORMATS = ("exr-half", "exr-float", "dds-unorm16", "dds-float16")
BYTES = {name: np.dtype(enc.dtype).itemsize for name, enc in ENCODINGS.items()}
#: A level is "coarse" when each of its texels covers at least this many base texels (16 x 16).
COARSE_FOOTPRINT = 256
DEFAULT_POINTS = 48


@dataclass
class Surface:
    """What is shaded.  ``b``: (H, W, 2) level-0 slopes of the (combined) surface.

    ``layers``: None, or (bf, bg, t, u) for a layered surface with b = t bf + u bg.

    Parameters
    ----------
    name : str
        For reports.
    b : ndarray
        (H, W, 2) float64 texel-space slopes.
    layers : tuple, optional
        (bf, bg, t, u): the layers' (H, W, 2) slopes and their weights.
    """
    name: str
    b: np.ndarray
    layers: tuple | None = None

    @property
    def size(self) -> tuple[int, int]:
        """The surface's size.

        Returns
        -------
        tuple of int
            (width, height) in texels.
        """
        h, w = self.b.shape[:2]
        return w, h


def layered(name: str, bf: np.ndarray, bg: np.ndarray, t: float, u: float) -> Surface:
    """The layered surface ``t bf + u bg`` (slopes clamped to ``MAX_SLOPE``).

    Parameters
    ----------
    name : str
        For reports.
    bf, bg : ndarray
        (H, W, 2) texel-space slopes of the layers (one size).
    t, u : float
        Layer weights.

    Returns
    -------
    Surface
        With ``layers`` = (bf, bg, t, u).
    """
    if bf.shape != bg.shape:
        raise BadInput(f"{name}: layers differ in size ({bf.shape[1]}x{bf.shape[0]} vs "
                       f"{bg.shape[1]}x{bg.shape[0]})")
    b, _ = maths.clamp_slopes(t * bf + u * bg)
    return Surface(name, b, (bf, bg, t, u))


# --------------------------------------------------------------------------
# Techniques
# --------------------------------------------------------------------------

Roles = dict[str, list[np.ndarray]]
Texels = dict[str, np.ndarray]     # role -> (T, 4) decoded values at the sampled texels


def _pad4(levels: list[np.ndarray]) -> list[np.ndarray]:
    """Pad (h, w, C<4) levels with zero channels to the 4 of an RGBA texture."""
    return [np.concatenate([lv, np.zeros(lv.shape[:2] + (4 - lv.shape[2],))], axis=-1)
            if lv.shape[2] < 4 else lv for lv in levels]


def _normal_chain(b, opt):
    return pipeline.lean_levels(b, opt, ("N.x", "N.y", "N.z"))


def _unit(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.linalg.norm(n, axis=-1)
    return n / np.maximum(r, 1e-300)[..., None], r


def bake_plain(surface: Surface, opt: BakeOptions) -> Roles:
    """The mipped normal map, renormalized per level (3 channels).

    Parameters
    ----------
    surface : Surface
        The surface.
    opt : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    dict
        Role -> float64 mip chain, (h, w, 4) per level.
    """
    return {"normal": _pad4([_unit(lv)[0] for lv in _normal_chain(surface.b, opt)])}


def bake_toksvig(surface: Surface, opt: BakeOptions) -> Roles:
    """The mipped normal map, not renormalized (|N| < 1 carries the variance).

    Parameters
    ----------
    surface : Surface
        The surface.
    opt : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    dict
        Role -> float64 mip chain, (h, w, 4) per level.
    """
    return {"normal": _pad4(_normal_chain(surface.b, opt))}


def bake_vmf(surface: Surface, opt: BakeOptions) -> Roles:
    """Renormalized normal + the vMF variance 1/kappa from |N| (Filament prefilter).

    Parameters
    ----------
    surface : Surface
        The surface.
    opt : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    dict
        Role -> float64 mip chain, (h, w, 4) per level.
    """
    out = []
    for lv in _normal_chain(surface.b, opt):
        n, r = _unit(lv)
        out.append(np.concatenate([n, shading.vmf_variance(r)[..., None]], axis=-1))
    return {"normal_rough": out}


def bake_clean(surface: Surface, opt: BakeOptions) -> Roles:
    """CLEAN: B.x, B.y and m2 = M.xx + M.yy (3 channels).

    Parameters
    ----------
    surface : Surface
        The surface.
    opt : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    dict
        Role -> float64 mip chain, (h, w, 4) per level.
    """
    chain = pipeline.lean_levels(surface.b, opt, ("B.x", "B.y", "M.xx", "M.yy"))
    return {"clean": _pad4([np.stack([lv[..., 0], lv[..., 1], lv[..., 2] + lv[..., 3]], axis=-1)
                            for lv in chain])}


def _lean_roles(b, opt, prefix: str = "") -> Roles:
    return {prefix + k: v for k, v in pipeline.lean_roles(b, opt).items()}


def bake_lean(surface: Surface, opt: BakeOptions) -> Roles:
    """The LEAN pair (lean1, lean2) of the surface; for layers, per-frame generation.

    Parameters
    ----------
    surface : Surface
        The surface.
    opt : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    dict
        Role -> float64 mip chain, (h, w, 4) per level.
    """
    return _lean_roles(surface.b, opt)


def bake_mixture(surface: Surface, opt: BakeOptions, exact: bool = True) -> Roles:
    """Both layers' LEAN pairs, plus the mixture (cross-term) texture when ``exact``.

    Parameters
    ----------
    surface : Surface
        A layered surface.
    opt : BakeOptions
        Mip filter and edge mode.
    exact : bool
        Add the ``mix`` role.

    Returns
    -------
    dict
        ``f.lean1``, ``f.lean2``, ``g.lean1``, ``g.lean2`` (and ``mix``) ->
        float64 mip chains, (h, w, 4) per level.
    """
    bf, bg, _, _ = surface.layers
    roles = {**_lean_roles(bf, opt, "f."), **_lean_roles(bg, opt, "g.")}
    if exact:
        roles["mix"] = layers.mixture_levels(bf, bg, opt)
    return roles


def _lean8(texels: Texels, prefix: str = "") -> np.ndarray:
    """(T, 8) LEAN values in CHANNELS order from decoded lean1/lean2 texels."""
    out = np.empty(texels[prefix + "lean1"].shape[:-1] + (8,))
    for role, sem in LEAN_LAYOUT.items():
        for k, name in enumerate(sem):
            out[..., maths.CHANNELS.index(name)] = texels[prefix + role][..., k]
    return out


def _lean_lobe_of(m8: np.ndarray):
    return shading.lean_lobe(m8[..., 3:5], m8[..., 5:8])


def lobe_plain(x: Texels, s):
    """The plain normal map's lobe: the renormalized normal's slope, no variance.

    Parameters
    ----------
    x : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    return shading.isotropic_lobe(_unit(x["normal"][..., :3])[0], 0.0)


def lobe_toksvig(x: Texels, s):
    """Toksvig's lobe: the normal's slope, variance (1 - |N|) / |N|.

    Parameters
    ----------
    x : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    n, r = _unit(x["normal"][..., :3])
    return shading.isotropic_lobe(n, shading.toksvig_variance(r, s))


def lobe_vmf(x: Texels, s):
    """The vMF lobe: the normal's slope, the stored variance 1/kappa.

    Parameters
    ----------
    x : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    n, _ = _unit(x["normal_rough"][..., :3])
    return shading.isotropic_lobe(n, np.maximum(x["normal_rough"][..., 3], 0.0))


def lobe_clean(x: Texels, s):
    """The CLEAN lobe: centre B, isotropic variance (m2 - |B|^2) / 2.

    Parameters
    ----------
    x : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    return shading.clean_lobe(x["clean"][..., :2], x["clean"][..., 2])


def lobe_lean(x: Texels, s):
    """The LEAN lobe: centre B, Sigma = M - B B^T.

    Parameters
    ----------
    x : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    return _lean_lobe_of(_lean8(x))


def _mixture_lobe(x: Texels, t: float, u: float, exact: bool):
    lf, lg = _lean8(x, "f."), _lean8(x, "g.")
    cross = x["mix"] if exact else layers.approximate_cross(lf, lg)
    return _lean_lobe_of(layers.recombine(lf, lg, cross, t, u))


@dataclass(frozen=True)
class Technique:
    """One way of shading a filtered texel.

    ``bake(surface, options) -> {role: float64 levels (h, w, 4)}``;
    ``lobe(texels, s) -> (center (T, 2), sigma (T, 3))`` from decoded texels.
    ``layered``: applies to layered surfaces only; ``single``: to single maps.

    Parameters
    ----------
    name : str
        Short name (``lean``, ``toksvig`` ...).
    label : str
        Name in reports.
    bake : callable
        ``bake(surface, options)`` -> role -> levels.
    lobe : callable
        ``lobe(texels, s)`` (mixtures: ``lobe(texels, s, surface)``) -> (center, sigma).
    single, layered : bool
        Whether it applies to single maps and to layered surfaces.
    """
    name: str
    label: str
    bake: Callable
    lobe: Callable
    single: bool = True
    layered: bool = True


def _layer_lobe(exact: bool):
    def lobe(x: Texels, s, surface: Surface):
        _, _, t, u = surface.layers
        return _mixture_lobe(x, t, u, exact)
    return lobe


TECHNIQUES = [
    Technique("plain", "plain normal (Blinn-Phong)", bake_plain, lobe_plain),
    Technique("toksvig", "Toksvig", bake_toksvig, lobe_toksvig),
    Technique("vmf", "vMF roughness (Filament)", bake_vmf, lobe_vmf),
    Technique("clean", "CLEAN", bake_clean, lobe_clean),
    Technique("lean", "LEAN", bake_lean, lobe_lean, layered=False),
    Technique("per-frame", "LEAN per-frame generation", bake_lean, lobe_lean, single=False),
    Technique("mixture-exact", "LEAN mixture exact", lambda s, o: bake_mixture(s, o, True),
              _layer_lobe(True), single=False),
    Technique("mixture-approx", "LEAN mixture approximate", lambda s, o: bake_mixture(s, o, False),
              _layer_lobe(False), single=False),
]
BY_NAME = {t.name: t for t in TECHNIQUES}


def techniques_for(surface: Surface) -> list[Technique]:
    """The techniques that apply to ``surface`` (layered or single).

    Parameters
    ----------
    surface : Surface
        The surface.

    Returns
    -------
    list of Technique
    """
    return [t for t in TECHNIQUES if (t.layered if surface.layers else t.single)]


def technique_lobe(tech: Technique, texels: Texels, s, surface: Surface):
    """``tech``'s lobe of decoded texels (mixtures also get the surface's weights).

    Parameters
    ----------
    tech : Technique
        The technique.
    texels : dict
        Role -> (T, 4) decoded texel values.
    s : float
        Blinn-Phong exponent.
    surface : Surface
        The surface.

    Returns
    -------
    center : ndarray
        (T, 2) lobe centre, slopes.
    sigma : ndarray
        (T, 3) covariance without 1/s.
    """
    if tech.name.startswith("mixture"):
        return tech.lobe(texels, s, surface)
    return tech.lobe(texels, s)


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------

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


# --------------------------------------------------------------------------
# Estimates with confidence intervals
# --------------------------------------------------------------------------

Z95 = 1.959963984540054
#: Default relative target for the ci95 of every coarse figure, and the absolute
#: floor under which a figure counts as converged whatever its relative ci95.
CI_TARGET = 0.03
CI_FLOOR = 1e-4
DEFAULT_MAX_POINTS = 1536
DEFAULT_MAX_ROUNDS = 6
#: Texels per level may grow to this many times the initial draw.
TEXEL_GROWTH = 16
#: Degrees of freedom a level's half-vector variance rests on at least (groups x texels).
MIN_DOF = 24
#: Ground-truth terms (texel x half-vector x base texel) per level and shininess, at most.
TRUTH_TERMS = 1 << 28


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


# --------------------------------------------------------------------------
# The evaluation of one surface
# --------------------------------------------------------------------------

@dataclass
class LevelState:
    """What is accumulated at one level: the texel sample and per-texel, per-group sums.

    Arrays are (T, J): T sampled texels, J groups of GROUP_POINTS half-vectors.
    ``den[si]`` = sum G^2; ``floor[si]`` = sum (D - G)^2 of the exact
    moment-matched Gaussian; ``num[(si, tech, enc)]`` = sum (D - G)^2 of a
    technique; ``moments[(si, tech, enc)]`` = (mean error, cov error) per texel (T,).

    Parameters
    ----------
    sample : LevelSample
        The level's texels.
    weights : tuple of ndarray
        Its (row, column) footprint weights.
    exact : ndarray
        (T, 8) exact LEAN moments of the texels.
    groups : int
        J.
    den, floor, num, moments, worst : dict
        The accumulators described above.
    """
    sample: groundtruth.LevelSample
    weights: tuple
    exact: np.ndarray
    groups: int = 0
    den: dict = field(default_factory=dict)
    floor: dict = field(default_factory=dict)
    num: dict = field(default_factory=dict)
    moments: dict = field(default_factory=dict)
    worst: dict = field(default_factory=dict)


@dataclass
class Evaluation:
    """Everything measured on one surface.

    ``levels``: the per-level accumulators; ``floor``: per shininess the
    :func:`summarize_figures` of the single-Gaussian floor; ``results``: one
    dict per (shininess, technique, encoding); ``convergence``: rounds,
    points and texels per level, the figures that missed the target;
    ``precision_check``: the report's :func:`quantization_check` records.

    Parameters
    ----------
    surface : Surface
        The surface.
    shininess : list of float
        Blinn-Phong exponents evaluated.
    levels : list of LevelState
        Per level.
    floor, results : list of dict
        As above.
    timings : dict
        Seconds per phase.
    convergence : dict
        As above.
    precision_check : list, optional
        :func:`quantization_check` records.
    """
    surface: Surface
    shininess: list[float]
    levels: list[LevelState]
    floor: list[dict] = field(default_factory=list)
    results: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    convergence: dict = field(default_factory=dict)
    precision_check: list | None = None

    @property
    def samples(self) -> list[groundtruth.LevelSample]:
        """The texel sample of every level.

        Returns
        -------
        list of LevelSample
        """
        return [lv.sample for lv in self.levels]


def _at_texels(levels: list[np.ndarray], samples) -> list[np.ndarray]:
    return [lv[r, c] for lv, (r, c) in zip(levels, (smp.grid() for smp in samples))]


def decoded_texels(levels: list[np.ndarray], encoding, samples) -> list[np.ndarray]:
    """What a sampler returns at the sampled texels of a quantized chain, per level (T, C).

    The same as ``encode_levels(levels, encoding).decoded`` at those texels: the
    encoding's range is chosen from the whole chain, then only the sampled
    texels are quantized and decoded (much cheaper for big maps).

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) float64 mip chain.
    encoding : Encoding
        The storage encoding.
    samples : list of LevelSample
        One per level.

    Returns
    -------
    list of ndarray
        (T, C) float64 per level.
    """
    scale, offset = encoding.choose_range(levels)
    return [encoding.decode(encoding.quantize(v, scale, offset), scale, offset)
            for v in _at_texels(levels, samples)]


def _group_sums(log_d: np.ndarray, log_g: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-group sums of (D - G)^2 and G^2, (T, J) each, from log values (T, J, k).

    Both lobes are at most (s / 2 pi) (1 + |ht|^2)^2 (the covariance is at least
    I/s), so scaling by s / 2 pi keeps every term finite without underflow
    where it matters.
    """
    ref = math.log(s / (2 * math.pi))
    g = np.exp(log_g - ref)
    d = np.exp(np.minimum(log_d - ref, 300.0))
    return np.sum((d - g) ** 2, axis=-1), np.sum(g * g, axis=-1)


def _stack(old, new, axis):
    return new if old is None else np.concatenate([old, new], axis=axis)


class _Accumulator:
    """Runs the rounds of one surface's evaluation (see :func:`evaluate_surface`)."""

    def __init__(self, surface, shininess, options, encodings, seed, progress):
        self.surface, self.shininess, self.opt = surface, list(shininess), options
        self.encodings, self.seed = encodings, seed
        self.say = progress.step if progress else (lambda _t: None)
        self.levels: list[LevelState] = []
        self.round = 0
        self.textures: dict[str, int] = {}
        self.timings = {"footprints_s": 0.0, "truth_s": 0.0, "bake_s": 0.0, "encode_s": 0.0, "shade_s": 0.0}

    def advance(self, texels: list[int], groups: list[int]) -> None:
        """Bring every level to ``texels[L]`` texels with ``groups[L]`` groups each."""
        w, h = self.surface.size
        t0 = time.perf_counter()
        old = self.samples() if self.levels else None
        samples = groundtruth.select_texels(w, h, counts=texels, previous=old, seed=self.seed)
        weights = groundtruth.footprints(w, h, samples, mip_filter=self.opt.mip_filter, edge=self.opt.edge)
        n_old = [lv.sample.texels for lv in self.levels] or [0] * len(samples)
        if any(smp.texels > n for smp, n in zip(samples, n_old)):
            exact = _at_texels(pipeline.lean_levels(self.surface.b, self.opt), samples)
        else:
            exact = [lv.exact for lv in self.levels]
        if not self.levels:
            self.levels = [LevelState(smp, wt, ex) for smp, wt, ex in zip(samples, weights, exact)]
        else:
            for lv, smp, wt, ex in zip(self.levels, samples, weights, exact):
                lv.sample, lv.weights, lv.exact = smp, wt, ex
        self.timings["footprints_s"] += time.perf_counter() - t0
        # blocks of new work per level: (texel indices, first group, last group)
        blocks = []
        for L, lv in enumerate(self.levels):
            jold, jnew = lv.groups, max(lv.groups, groups[L])
            b = []
            if jnew > jold and n_old[L]:
                b.append((np.arange(n_old[L]), jold, jnew))
            if lv.sample.texels > n_old[L]:
                b.append((np.arange(n_old[L], lv.sample.texels), 0, jnew))
            blocks.append(b)
        work = self._truth(blocks)
        self._techniques(blocks, work, n_old)
        for lv, g in zip(self.levels, groups):
            lv.groups = max(lv.groups, g)
        self.round += 1

    def samples(self):
        return [lv.sample for lv in self.levels]

    def _truth(self, blocks):
        """Evaluation points and ground truth of every new block; den and floor sums."""
        t0 = time.perf_counter()
        work = {}
        for L, lv in enumerate(self.levels):
            for bi, (tex, j0, j1) in enumerate(blocks[L]):
                B, sig = shading.lean_lobe(lv.exact[tex, 3:5], lv.exact[tex, 5:8])
                for si, s in enumerate(self.shininess):
                    self.say(f"{self.surface.name}: ground truth at s = {s:g}, level {L}")
                    rng = np.random.default_rng([self.seed, L, self.round, bi, si])
                    x = groundtruth.evaluation_slopes(self.surface.b, lv.sample, lv.weights, B, sig, s,
                                                      j1 - j0, rng, tex)
                    T, J, k, _ = x.shape
                    h = shading.direction_of(x)
                    log_g = groundtruth.ground_truth(self.surface.b, lv.sample, lv.weights,
                                                     x.reshape(T, J * k, 2), s, texels=tex).reshape(T, J, k)
                    log_f = shading.log_ndf(h, B[:, None, None], sig[:, None, None], s)
                    fl, den = _group_sums(log_f, log_g, s)
                    work[(L, bi, si)] = (h, log_g)
                    self._put(lv.den, si, den, bi, blocks[L])
                    self._put(lv.floor, si, fl, bi, blocks[L])
        self.timings["truth_s"] += time.perf_counter() - t0
        return work

    @staticmethod
    def _put(store: dict, key, value: np.ndarray, bi: int, blocks) -> None:
        """Append a block's (T', J') sums: new groups of old texels as columns, new texels as rows."""
        _, j0, _ = blocks[bi]   # j0 > 0: new groups of the old texels; else new texels
        store[key] = _stack(store.get(key), value, 1 if j0 > 0 else 0)

    def _techniques(self, blocks, work, n_old):
        for tech in techniques_for(self.surface):
            self.say(f"{self.surface.name}: {tech.name}")
            t0 = time.perf_counter()
            roles = tech.bake(self.surface, self.opt)
            self.timings["bake_s"] += time.perf_counter() - t0
            self.textures[tech.name] = len(roles)
            coded = {}
            for enc_key in self.encodings:
                enc_name = registry.by_key(enc_key).encoding
                if enc_name not in coded:
                    t0 = time.perf_counter()
                    coded[enc_name] = {role: decoded_texels(levels, ENCODINGS[enc_name], self.samples())
                                       for role, levels in roles.items()}
                    self.timings["encode_s"] += time.perf_counter() - t0
                texels = coded[enc_name]
                t0 = time.perf_counter()
                for L, lv in enumerate(self.levels):
                    at_level = {k: v[L] for k, v in texels.items()}
                    for si, s in enumerate(self.shininess):
                        key = (si, tech.name, enc_key)
                        for bi, (tex, _, _) in enumerate(blocks[L]):
                            center, sigma = technique_lobe(tech, {k: v[tex] for k, v in at_level.items()},
                                                           s, self.surface)
                            h, log_g = work[(L, bi, si)]
                            log_d = shading.log_ndf(h, center[:, None, None], sigma[:, None, None], s)
                            self._put(lv.num, key, _group_sums(log_d, log_g, s)[0], bi, blocks[L])
                        if lv.sample.texels > n_old[L]:
                            new = np.arange(n_old[L], lv.sample.texels)
                            center, sigma = technique_lobe(tech, {k: v[new] for k, v in at_level.items()},
                                                           s, self.surface)
                            B, sig = shading.lean_lobe(lv.exact[new, 3:5], lv.exact[new, 5:8])
                            me, ce = moment_errors(center, sigma, B, sig, s)
                            prev = lv.moments.get(key)
                            lv.moments[key] = (_stack(None if prev is None else prev[0], me, 0),
                                               _stack(None if prev is None else prev[1], ce, 0))
                self.timings["shade_s"] += time.perf_counter() - t0
            del roles

    # -- figures ------------------------------------------------------------

    def figures(self, si: int, key) -> dict:
        """Per-level :func:`level_figure` of lobe, mean and cov for one result key
        (None: the floor), plus the worst texel per level."""
        out = {"lobe": [], "mean": [], "cov": [], "worst": []}
        for lv in self.levels:
            num = lv.floor[si] if key is None else lv.num[key]
            est, var = lobe_texel_estimates(num, lv.den[si])
            out["lobe"].append(level_figure(est, var, lv.sample.population, num.shape[1]))
            e = np.sqrt(np.maximum(est, 0.0))
            k = int(np.argmax(e))
            r, c = lv.sample.grid()
            out["worst"].append({"error": float(e[k]), "ci95": float(
                                     t95(num.shape[1] - 1) * math.sqrt(var[k]) / (2 * e[k])) if e[k] > 0 else 0.0,
                                 "x": int(c[k]), "y": int(r[k])})
            if key is not None:
                me, ce = lv.moments[key]
                zero = np.zeros_like(me)
                out["mean"].append(level_figure(me ** 2, zero, lv.sample.population, num.shape[1]))
                out["cov"].append(level_figure(ce ** 2, zero, lv.sample.population, num.shape[1]))
        return out

    def all_figures(self):
        """{(si, key or None): figures} for every result and every floor."""
        keys = [(si, None) for si in range(len(self.shininess))]
        keys += [(si, (si, t.name, e)) for si in range(len(self.shininess))
                 for t in techniques_for(self.surface) for e in self.encodings]
        return {k: self.figures(*k) for k in keys}


def _figure_name(surface: Surface, s: float, key, metric: str) -> str:
    what = "single-Gaussian floor" if key is None else f"{key[1]} {registry.by_key(key[2]).label}"
    return f"{surface.name} s={s:g} {what} {metric}_coarse"


def _unconverged(acc: _Accumulator, figs: dict, target: float) -> list[dict]:
    """Coarse figures whose ci95 exceeds ``target`` x value (and :data:`CI_FLOOR`)."""
    coarse = set(coarse_levels(acc.samples()))
    bad = []
    for (si, key), f in figs.items():
        for metric in ("lobe",) if key is None else ("lobe", "mean", "cov"):
            sel = [lv for lv, smp in zip(f[metric], acc.samples()) if smp.level in coarse]
            if not sel:
                continue
            value, ci, dof = combine(sel)
            if ci > max(target * value, CI_FLOOR):
                bad.append({"figure": _figure_name(acc.surface, acc.shininess[si], key, metric),
                            "value": value, "ci95": ci, "levels": sel, "target_var": (
                                max(target * value, CI_FLOOR) / t95(dof)) ** 2})
    return bad


def _grow(acc: _Accumulator, bad: list[dict], max_points: int, texel_cap: list[int]) -> tuple[list, list, list]:
    """Next (texels, groups) per level for the failing figures, and the caps that were hit.

    A coarse level whose share of a failing figure's variance is above its
    fair share doubles whichever of its texel count or half-vector count
    dominates that share (the other one when the first is capped).
    """
    samples = acc.samples()
    coarse = [smp.level for smp in samples if smp.footprint >= COARSE_FOOTPRINT]
    texels = [smp.texels for smp in samples]
    groups = [lv.groups for lv in acc.levels]
    max_groups = max(2, max_points // groundtruth.GROUP_POINTS)
    hit = set()
    for fig in bad:
        n = len(fig["levels"])
        for lv, L in zip(fig["levels"], coarse):
            if lv["var"] / n ** 2 <= fig["target_var"] / n:
                continue
            smp = samples[L]
            can_t = texels[L] < min(smp.population, texel_cap[L])
            can_j = groups[L] < max_groups and \
                texels[L] * 2 * groups[L] * groundtruth.GROUP_POINTS * smp.footprint <= TRUTH_TERMS
            if lv["var_points"] >= lv["var_texels"] and can_j or (can_j and not can_t):
                groups[L] = max(groups[L], min(max_groups, acc.levels[L].groups * 2))
            elif can_t:
                texels[L] = max(texels[L], min(smp.population, texel_cap[L], 2 * smp.texels))
            else:
                hit.add(L)
    return texels, groups, sorted(hit)


def evaluate_surface(surface: Surface, shininess: list[float], options: BakeOptions, *,
                     encodings: list[str] | None = None, points: int = DEFAULT_POINTS,
                     max_texels: int = 256, footprint_budget: int = 1 << 18,
                     ci_target: float = CI_TARGET, max_points: int = DEFAULT_MAX_POINTS,
                     max_rounds: int = DEFAULT_MAX_ROUNDS, seed: int = 0,
                     progress=None) -> Evaluation:
    """Bake, quantize and shade every technique on ``surface``; compare with the truth.

    Converged estimates: texels are drawn at random per level (initially at
    most ``max_texels``, about ``footprint_budget`` base texels covered) and
    each gets ``points`` half-vectors (rounded up to whole groups of
    :data:`leanbake.groundtruth.GROUP_POINTS`, at least two groups), drawn at
    random per texel.  Then, for up to ``max_rounds`` rounds, the levels
    behind every coarse figure whose ci95 is above ``ci_target`` x its value
    double their texels or their half-vectors, whichever dominates the
    variance, up to ``max_points`` half-vectors per texel, TEXEL_GROWTH x
    the initial texels and TRUTH_TERMS ground-truth terms per level.

    ``options``: the bake options (edge, mip filter); roughness is never baked.
    Returns an :class:`Evaluation` whose ``results`` hold one dict per
    (shininess, technique, encoding) with the figures, their ci95 and costs;
    ``convergence`` lists the figures that missed the target at the cap.

    Parameters
    ----------
    surface : Surface
        The surface, (H, W, 2) texel-space slopes.
    shininess : list of float
        Blinn-Phong exponents.
    options : BakeOptions
        Edge mode and mip filter.
    encodings : list of str, optional
        Pixel-format keys (``exr-half`` ...; default :data:`REPORT_FORMATS`).
    points : int
        Initial half-vectors per texel.
    max_texels, footprint_budget : int
        Initial texel sample (:func:`leanbake.evaluation.groundtruth.initial_texels`).
    ci_target : float
        Relative ci95 target, in (0, 1).
    max_points : int
        Most half-vectors per texel.
    max_rounds : int
        Most refinement rounds.
    seed : int
        Random seed.
    progress : callable, optional
        Called with progress lines.

    Returns
    -------
    Evaluation
    """
    if not (0 < ci_target < 1):
        raise BadInput(f"ci target {ci_target:g}: must be a fraction in (0, 1)")
    if points <= 0 or max_points <= 0:
        raise BadInput(f"points = {points}, max points = {max_points}: must be positive")
    shininess = [precision.check_shininess_value(s) for s in shininess]
    opt = options.replace(bake_roughness=None)
    encodings = encodings or list(REPORT_FORMATS)
    w, h = surface.size
    acc = _Accumulator(surface, shininess, opt, encodings, seed, progress)
    texels = groundtruth.initial_texels(w, h, max_texels=max_texels, footprint_budget=footprint_budget)
    cap = [min(n * TEXEL_GROWTH, smp_pop) for n, smp_pop in
           zip(texels, (lw * lh for lw, lh in maths.level_sizes(w, h)))]
    g0 = max(2, -(-points // groundtruth.GROUP_POINTS))
    # levels of few texels get more groups, so that their ci95 rests on MIN_DOF degrees of freedom
    groups = [max(g0, min(max(2, max_points // groundtruth.GROUP_POINTS), 1 + -(-MIN_DOF // n)))
              for n in texels]
    acc.advance(texels, groups)
    figs = acc.all_figures()
    bad = _unconverged(acc, figs, ci_target)
    capped: list[int] = []
    while bad and acc.round <= max_rounds:
        texels, groups, capped = _grow(acc, bad, max_points, cap)
        if texels == [lv.sample.texels for lv in acc.levels] and groups == [lv.groups for lv in acc.levels]:
            break
        acc.advance(texels, groups)
        figs = acc.all_figures()
        bad = _unconverged(acc, figs, ci_target)
    ev = Evaluation(surface, list(shininess), acc.levels, timings=acc.timings)
    samples = ev.samples
    factor = chain_factor(samples)
    for si, s in enumerate(shininess):
        ev.floor.append({"shininess": float(s), **summarize_figures(figs[(si, None)]["lobe"], samples, "lobe")})
    for si, s in enumerate(shininess):
        for tech in techniques_for(surface):
            roles = acc.textures[tech.name]
            for enc_key in encodings:
                f = figs[(si, (si, tech.name, enc_key))]
                enc_name = registry.by_key(enc_key).encoding
                res = {"surface": surface.name, "shininess": float(s), "technique": tech.name,
                       "label": tech.label, "encoding": enc_key,
                       "bytes_per_texel": roles * 4 * BYTES[enc_name] * factor, "textures": roles}
                for metric in ("lobe", "mean", "cov"):
                    res.update(summarize_figures(f[metric], samples, metric))
                res["lobe_worst_levels"] = f["worst"]
                fine = [i for i in range(len(samples)) if samples[i].level >= 1] or [0]
                wl = max(fine, key=lambda i: f["worst"][i]["error"])
                res["lobe_worst"] = {"level": wl, **f["worst"][wl]}
                ev.results.append(res)
    ev.convergence = {
        "ci_target": ci_target, "rounds": acc.round,
        "half_vectors_per_texel": [lv.groups * groundtruth.GROUP_POINTS for lv in acc.levels],
        "texels_sampled": [lv.sample.texels for lv in acc.levels],
        "converged": not bad,
        "unconverged": [{"figure": b["figure"], "value": b["value"], "ci95": b["ci95"]} for b in bad],
        "capped_levels": capped,
    }
    return ev


def chain_factor(samples) -> float:
    """Texels of the whole chain per base texel (about 4/3).

    Parameters
    ----------
    samples : list of LevelSample
        One per level, level 0 first.

    Returns
    -------
    float
    """
    base = samples[0].width * samples[0].height
    return sum(smp.width * smp.height for smp in samples) / base


# --------------------------------------------------------------------------
# Shading cost
# --------------------------------------------------------------------------

SHADE_REPEATS = 7


def shading_time(tech: Technique, ev: Evaluation, pixels: int = 1 << 18, encoding: str = "half",
                 repeats: int = SHADE_REPEATS, seed: int = 5) -> dict:
    """Milliseconds per megapixel of the reference shader for ``tech``: median and IQR.

    Times decode (stored texels -> values), decode-to-lobe and
    :func:`leanbake.evaluation.shading.log_ndf` at ``pixels`` (texel,
    half-vector) pairs drawn from level-1 texels of a 256 x 256 crop, once to
    warm up and then ``repeats`` times.  Returns {"median", "q1", "q3",
    "iqr", "repeats"} in ms per 10^6 pixels: this machine, under its load.

    Parameters
    ----------
    tech : Technique
        The technique.
    ev : Evaluation
        Its surface is cropped and baked.
    pixels : int
        (texel, half-vector) pairs per repeat.
    encoding : str
        The storage encoding.
    repeats : int
        Timed repeats (>= 1).
    seed : int
        Random seed.

    Returns
    -------
    dict
        ``median``, ``q1``, ``q3``, ``iqr`` in ms per 10^6 pixels, and ``repeats``.
    """
    if repeats < 1:
        raise BadInput(f"repeats = {repeats}: must be at least 1")
    opt = BakeOptions()
    # the cost does not depend on the texture size: bake a crop of at most 256 x 256
    crop = lambda a: a[:256, :256]
    full = ev.surface
    surface = Surface(full.name, crop(full.b),
                      None if full.layers is None else (crop(full.layers[0]), crop(full.layers[1]),
                                                        *full.layers[2:]))
    roles = tech.bake(surface, opt)
    rng = np.random.default_rng(seed)
    enc = ENCODINGS[encoding]
    stored, ranges = {}, {}
    for role, levels in roles.items():
        coded = encode_levels(levels, enc, keep_decoded=False)
        lv = coded.stored[1]
        flat = lv.reshape(-1, lv.shape[-1])
        stored[role] = flat[rng.integers(0, len(flat), pixels)]
        ranges[role] = (coded.scale, coded.offset)
    hv = shading.normalize(np.concatenate([rng.normal(0, 0.2, (pixels, 2)), np.ones((pixels, 1))], axis=1))
    s = precision.DEFAULT_SHININESS
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        texels = {role: enc.decode(v, *ranges[role]) for role, v in stored.items()}
        center, sigma = technique_lobe(tech, texels, s, surface)
        shading.log_ndf(hv, center, sigma, s)
        times.append((time.perf_counter() - t0) * 1e9 / pixels)
    q1, med, q3 = np.percentile(times[1:], [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "iqr": float(q3 - q1),
            "repeats": repeats}


# --------------------------------------------------------------------------
# Level 0 against the per-texel precision criterion
# --------------------------------------------------------------------------

def quantization_check(surface: Surface, options: BakeOptions, encoding: str = "half",
                       tau: float = precision.DEFAULT_TAU, groups: int = 4, max_texels: int = 1 << 16,
                       seed: int = 0) -> dict:
    """Does the per-texel criterion flag the level-0 texels where quantization hurts the lobe?

    At level 0 the truth is the texel's own lobe N(b, I/s), so any LEAN lobe
    error there is quantization.  For s = the per-texel minimum, the 0.1%
    quantile and twice Olano's global figure (``encoding`` of the LEAN pair),
    the level-0 lobe error of the decoded LEAN texels is measured at up to
    ``max_texels`` random texels (``groups`` x 12 half-vectors each, as in
    :func:`evaluate_surface`) and split into the texels the criterion flags
    (s_max < s) and the others.

    Parameters
    ----------
    surface : Surface
        The surface.
    options : BakeOptions
        Edge mode and mip filter (roughness is never baked).
    encoding : str
        The LEAN pair's encoding.
    tau : float
        The per-texel criterion's tolerance.
    groups : int
        Groups of 12 half-vectors per texel.
    max_texels : int
        Most level-0 texels measured.
    seed : int
        Random seed.

    Returns
    -------
    dict
        ``texel_safe_shininess`` and ``global`` figures, and per s: the
        fraction of texels flagged, the RMS and largest lobe error of the
        flagged and of the unflagged texels, and the fraction of the total
        squared error that sits on flagged texels.
    """
    opt = options.replace(bake_roughness=None)
    roles = pipeline.lean_roles(surface.b, opt)
    rec, levels = precision.texel_precision(roles, encoding, tau)
    smax0 = levels[0].ravel()
    coded = {role: encode_levels(chain, ENCODINGS[encoding]) for role, chain in roles.items()}
    b_max = float(np.abs(surface.b).max())
    glob = precision.lean_precision(b_max, coded)["max_safe_shininess"]
    rng = np.random.default_rng([seed, 7])
    n = smax0.size
    pick = np.sort(rng.choice(n, min(n, max_texels), replace=False))
    b = surface.b.reshape(-1, 2)[pick]
    dec = {role: c.decoded[0].reshape(-1, 4)[pick] for role, c in coded.items()}
    center, sigma = lobe_lean(dec, None)
    out = {"encoding": encoding, "tau": tau, "texels": int(len(pick)), "global": glob,
           "texel_safe_shininess": rec["texel_safe_shininess"], "checks": []}
    targets = [("texel min", rec["texel_safe_shininess"]["min"]),
               ("texel p001", rec["texel_safe_shininess"]["p001"]),
               ("2x global", None if glob is None else 2 * glob)]
    for what, s in targets:
        if s is None:
            continue
        ke, km = groundtruth.GROUP_ELLIPSE, groundtruth.GROUP_POINTS - groundtruth.GROUP_ELLIPSE
        z = groundtruth.stratified_disc(rng, (len(b), groups), ke) / math.sqrt(s)
        x = np.concatenate([b[:, None, None, :] + z, np.broadcast_to(b[:, None, None, :], (len(b), groups, km, 2))],
                           axis=2)
        h = shading.direction_of(x)
        log_g = shading.log_ndf(h, b[:, None, None], np.zeros(3), s)
        log_d = shading.log_ndf(h, center[:, None, None], sigma[:, None, None], s)
        num, den = _group_sums(log_d, log_g, s)
        est, _ = lobe_texel_estimates(num, den)
        e = np.sqrt(np.maximum(est, 0.0))
        flagged = smax0[pick] < s
        rms = lambda v: float(np.sqrt(np.mean(v ** 2))) if v.size else None
        out["checks"].append({
            "what": what, "shininess": float(s), "flagged_fraction": float(np.mean(smax0 < s)),
            "lobe_rms_flagged": rms(e[flagged]), "lobe_rms_unflagged": rms(e[~flagged]),
            "lobe_max_flagged": float(e[flagged].max()) if flagged.any() else None,
            "lobe_max_unflagged": float(e[~flagged].max()) if (~flagged).any() else None,
            "error_share_flagged": float(np.sum(e[flagged] ** 2) / max(np.sum(e ** 2), 1e-300)),
        })
    return out
