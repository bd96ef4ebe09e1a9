"""What is shaded (a :class:`Surface`) and the techniques that shade it.

A *surface* is one map's level-0 slopes, or two layers f, g with weights
t, u (slopes ``b = t bf + u bg``).  A *technique* bakes its own textures
from the surface (float64 mip chains, 4 channels per texture) and turns
decoded texels into a slope-space lobe (centre, Sigma without 1/s) for
:func:`leanbake.evaluation.shading.log_ndf`.  Techniques: plain normal map,
Toksvig, vMF roughness (Filament), CLEAN, LEAN; for layered surfaces LEAN
per-frame generation and the exact and approximate LEAN mixtures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from leanbake.core import maths, pipeline
from leanbake.core.pipeline import LEAN_LAYOUT
from leanbake.errors import BadInput
from leanbake.evaluation import shading
from leanbake.layers import mixture as layers
from leanbake.options import BakeOptions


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

