"""Every technique against the ground truth, at the same texels and half-vectors.

A *surface* is what is being shaded: one map's level-0 slopes, or two layers
f, g with weights t, u (slopes ``b = t bf + u bg``).  A *technique* bakes
its own textures from the surface (float64 mip chains, 4 channels per
texture), which are quantized with a real encoding
(:func:`leanbake.core.encoding.encode_levels`) and decoded; at every sampled
texel the decoded values are turned into a slope-space lobe (centre,
Sigma) and shaded with :func:`leanbake.evaluation.shading.log_ndf`.

Metrics (all dimensionless; see README "Reading the report")
------------------------------------------------------------
Per texel t, with the K evaluation half-vectors of :mod:`leanbake.evaluation.groundtruth`,
technique lobe D and truth G:

* ``lobe``: relative L2 error ``||D - G|| / ||G||`` over the K points
  (what a point light sees).  Per level: ``lobe_rmse`` = RMS over the sampled
  texels, ``lobe_worst`` = the largest, with its texel.
* ``mean``: error of the first moment, the Mahalanobis distance
  ``sqrt(dB^T S^-1 dB)`` of the lobe centre from the footprint's mean slope,
  in units of the true lobe's standard deviation (S = Sigma + I/s true).
* ``cov``: error of the second moment, ``||S' - S||_F / ||S||_F`` with S'
  the technique's shading covariance.
Summaries: ``overall`` = mean over levels 1..last of the per-level RMS;
``coarse`` = the same over levels whose footprint is at least
:data:`COARSE_FOOTPRINT` base texels.  ``floor`` = the lobe error of the
exactly moment-matched single Gaussian (float64 LEAN, no quantization): what
no single-lobe technique is guaranteed to beat.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from leanbake.core import bake as bake_mod
from leanbake.evaluation import groundtruth
from leanbake.layers import mixture as layers
from leanbake.core import maths, precision
from leanbake.evaluation import shading
from leanbake.core.bake import LEAN_LAYOUT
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
    """
    name: str
    b: np.ndarray
    layers: tuple | None = None

    @property
    def size(self) -> tuple[int, int]:
        h, w = self.b.shape[:2]
        return w, h


def layered(name: str, bf: np.ndarray, bg: np.ndarray, t: float, u: float) -> Surface:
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
    return bake_mod.lean_levels(b, opt, ("N.x", "N.y", "N.z"))


def _unit(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.linalg.norm(n, axis=-1)
    return n / np.maximum(r, 1e-300)[..., None], r


def bake_plain(surface: Surface, opt: BakeOptions) -> Roles:
    """The mipped normal map, renormalized per level (3 channels)."""
    return {"normal": _pad4([_unit(lv)[0] for lv in _normal_chain(surface.b, opt)])}


def bake_toksvig(surface: Surface, opt: BakeOptions) -> Roles:
    """The mipped normal map, not renormalized (|N| < 1 carries the variance)."""
    return {"normal": _pad4(_normal_chain(surface.b, opt))}


def bake_vmf(surface: Surface, opt: BakeOptions) -> Roles:
    """Renormalized normal + the vMF variance 1/kappa from |N| (Filament prefilter)."""
    out = []
    for lv in _normal_chain(surface.b, opt):
        n, r = _unit(lv)
        out.append(np.concatenate([n, shading.vmf_variance(r)[..., None]], axis=-1))
    return {"normal_rough": out}


def bake_clean(surface: Surface, opt: BakeOptions) -> Roles:
    """CLEAN: B.x, B.y and m2 = M.xx + M.yy (3 channels)."""
    chain = bake_mod.lean_levels(surface.b, opt, ("B.x", "B.y", "M.xx", "M.yy"))
    return {"clean": _pad4([np.stack([lv[..., 0], lv[..., 1], lv[..., 2] + lv[..., 3]], axis=-1)
                            for lv in chain])}


def _lean_roles(b, opt, prefix: str = "") -> Roles:
    return {prefix + k: v for k, v in bake_mod.lean_roles(b, opt).items()}


def bake_lean(surface: Surface, opt: BakeOptions) -> Roles:
    """The LEAN pair (lean1, lean2) of the surface; for layers, per-frame generation."""
    return _lean_roles(surface.b, opt)


def bake_mixture(surface: Surface, opt: BakeOptions, exact: bool = True) -> Roles:
    """Both layers' LEAN pairs, plus the mixture (cross-term) texture when ``exact``."""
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
    return shading.isotropic_lobe(_unit(x["normal"][..., :3])[0], 0.0)


def lobe_toksvig(x: Texels, s):
    n, r = _unit(x["normal"][..., :3])
    return shading.isotropic_lobe(n, shading.toksvig_variance(r, s))


def lobe_vmf(x: Texels, s):
    n, _ = _unit(x["normal_rough"][..., :3])
    return shading.isotropic_lobe(n, np.maximum(x["normal_rough"][..., 3], 0.0))


def lobe_clean(x: Texels, s):
    return shading.clean_lobe(x["clean"][..., :2], x["clean"][..., 2])


def lobe_lean(x: Texels, s):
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
    return [t for t in TECHNIQUES if (t.layered if surface.layers else t.single)]


def technique_lobe(tech: Technique, texels: Texels, s, surface: Surface):
    if tech.name.startswith("mixture"):
        return tech.lobe(texels, s, surface)
    return tech.lobe(texels, s)


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------

def lobe_errors(log_d: np.ndarray, log_g: np.ndarray) -> np.ndarray:
    """Per-texel relative L2 error ``||D - G|| / ||G||`` over the last axis.

    Both in log space, (T, K); rescaled by each texel's max log G so that
    neither underflows.
    """
    m = log_g.max(axis=-1, keepdims=True)
    g = np.exp(log_g - m)
    d = np.exp(np.minimum(log_d - m, 700.0))
    return np.sqrt(np.sum((d - g) ** 2, axis=-1) / np.sum(g * g, axis=-1))


def moment_errors(center, sigma, B, sigma_true, s) -> tuple[np.ndarray, np.ndarray]:
    """(mean error, covariance error) per texel; see the module docstring."""
    S = shading.total_covariance(sigma_true, s)
    S2 = shading.total_covariance(sigma, s)
    d = center - B
    det = S[:, 0] * S[:, 2] - S[:, 1] ** 2
    maha = (S[:, 2] * d[:, 0] ** 2 - 2 * S[:, 1] * d[:, 0] * d[:, 1] + S[:, 0] * d[:, 1] ** 2) / det
    diff = S2 - S
    fro = lambda a: np.sqrt(a[:, 0] ** 2 + 2 * a[:, 1] ** 2 + a[:, 2] ** 2)
    return np.sqrt(np.maximum(maha, 0.0)), fro(diff) / fro(S)


# --------------------------------------------------------------------------
# The evaluation of one surface
# --------------------------------------------------------------------------

@dataclass
class Truth:
    """Evaluation points and ground truth of one surface at one shininess, per level."""
    s: float
    x: list[np.ndarray]         # (T, K, 2) slopes
    h: list[np.ndarray]         # (T, K, 3) half-vectors
    log_g: list[np.ndarray]     # (T, K)
    B: list[np.ndarray]         # (T, 2) exact footprint mean slope
    sigma: list[np.ndarray]     # (T, 3) exact footprint covariance
    floor: list[np.ndarray]     # (T,) lobe error of the exact moment-matched Gaussian


@dataclass
class Evaluation:
    """Everything measured on one surface."""
    surface: Surface
    samples: list[groundtruth.LevelSample]
    truths: list[Truth]
    results: list[dict] = field(default_factory=list)   # one per (s, technique, encoding)
    timings: dict = field(default_factory=dict)


def _at_texels(levels: list[np.ndarray], samples) -> list[np.ndarray]:
    return [lv[r, c] for lv, (r, c) in zip(levels, (smp.grid() for smp in samples))]


def decoded_texels(levels: list[np.ndarray], encoding, samples) -> list[np.ndarray]:
    """What a sampler returns at the sampled texels of a quantized chain, per level (T, C).

    The same as ``encode_levels(levels, encoding).decoded`` at those texels: the
    encoding's range is chosen from the whole chain, then only the sampled
    texels are quantized and decoded (much cheaper for big maps).
    """
    scale, offset = encoding.choose_range(levels)
    return [encoding.decode(encoding.quantize(v, scale, offset), scale, offset)
            for v in _at_texels(levels, samples)]


def build_truth(surface: Surface, samples, weights, exact_levels, s: float, points: int) -> Truth:
    """Ground truth, evaluation points and the floor at every sampled level."""
    tr = Truth(s, [], [], [], [], [], [])
    for smp, w, m8 in zip(samples, weights, exact_levels):
        B, sig = shading.lean_lobe(m8[:, 3:5], m8[:, 5:8])
        x = groundtruth.evaluation_slopes(surface.b, smp, w, B, sig, s, points)
        h = shading.direction_of(x)
        log_g = groundtruth.ground_truth(surface.b, smp, w, x, s)
        floor = lobe_errors(shading.log_ndf(h, B[:, None], sig[:, None], s), log_g)
        for lst, v in zip((tr.x, tr.h, tr.log_g, tr.B, tr.sigma, tr.floor), (x, h, log_g, B, sig, floor)):
            lst.append(v)
    return tr


def summarize(values: list[np.ndarray], samples, key: str) -> dict:
    """Per-level RMS of per-texel values and the overall/coarse means (see module doc)."""
    per = [float(np.sqrt(np.mean(v ** 2))) for v in values]
    fine = [p for p, smp in zip(per, samples) if smp.level >= 1]
    coarse = [p for p, smp in zip(per, samples) if smp.footprint >= COARSE_FOOTPRINT]
    return {f"{key}_levels": per,
            f"{key}_overall": float(np.mean(fine)) if fine else per[0],
            f"{key}_coarse": float(np.mean(coarse)) if coarse else None}


def chain_factor(samples) -> float:
    """Texels of the whole chain per base texel (about 4/3)."""
    base = samples[0].width * samples[0].height
    return sum(smp.width * smp.height for smp in samples) / base


def evaluate_surface(surface: Surface, shininess: list[float], options: BakeOptions, *,
                     encodings: list[str] | None = None, points: int = DEFAULT_POINTS,
                     max_texels: int = 256, footprint_budget: int = 1 << 18,
                     progress=None) -> Evaluation:
    """Bake, quantize and shade every technique on ``surface``; compare with the truth.

    ``options``: the bake options (edge, mip filter); roughness is never baked.
    Returns an :class:`Evaluation` whose ``results`` hold one dict per
    (shininess, technique, encoding) with the metrics and costs.
    """
    say = progress.step if progress else (lambda _t: None)
    opt = options.replace(bake_roughness=None)
    encodings = encodings or list(REPORT_FORMATS)
    w, h = surface.size
    samples = groundtruth.select_texels(w, h, max_texels=max_texels, footprint_budget=footprint_budget)
    t0 = time.perf_counter()
    weights = groundtruth.footprints(w, h, samples, mip_filter=opt.mip_filter, edge=opt.edge)
    exact = _at_texels(bake_mod.lean_levels(surface.b, opt), samples)
    timings = {"footprints_s": time.perf_counter() - t0, "truth_s": 0.0, "bake_s": 0.0,
               "encode_s": 0.0, "shade_s": 0.0}
    truths = []
    for s in shininess:
        say(f"{surface.name}: ground truth at s = {s:g}")
        t0 = time.perf_counter()
        truths.append(build_truth(surface, samples, weights, exact, s, points))
        timings["truth_s"] += time.perf_counter() - t0
    ev = Evaluation(surface, samples, truths, timings=timings)
    factor = chain_factor(samples)
    for tech in techniques_for(surface):
        say(f"{surface.name}: {tech.name}")
        t0 = time.perf_counter()
        roles = tech.bake(surface, opt)
        bake_s = time.perf_counter() - t0
        timings["bake_s"] += bake_s
        coded_cache: dict[str, tuple[Texels, float]] = {}
        for enc_key in encodings:
            enc_name = registry.by_key(enc_key).encoding
            if enc_name not in coded_cache:
                t0 = time.perf_counter()
                texels = {role: decoded_texels(levels, ENCODINGS[enc_name], samples)
                          for role, levels in roles.items()}
                coded_cache[enc_name] = (texels, time.perf_counter() - t0)
                timings["encode_s"] += coded_cache[enc_name][1]
            texels, enc_s = coded_cache[enc_name]
            for tr in truths:
                t0 = time.perf_counter()
                lobe_e, mean_e, cov_e, worst = [], [], [], []
                for L, smp in enumerate(samples):
                    center, sigma = technique_lobe(tech, {k: v[L] for k, v in texels.items()}, tr.s, surface)
                    log_d = shading.log_ndf(tr.h[L], center[:, None], sigma[:, None], tr.s)
                    e = lobe_errors(log_d, tr.log_g[L])
                    me, ce = moment_errors(center, sigma, tr.B[L], tr.sigma[L], tr.s)
                    lobe_e.append(e)
                    mean_e.append(me)
                    cov_e.append(ce)
                    k = int(np.argmax(e))
                    r, c = smp.grid()
                    worst.append({"error": float(e[k]), "x": int(c[k]), "y": int(r[k])})
                timings["shade_s"] += time.perf_counter() - t0
                res = {"surface": surface.name, "shininess": tr.s, "technique": tech.name,
                       "label": tech.label, "encoding": enc_key,
                       "bake_ms": 1e3 * (bake_s + enc_s),
                       "bytes_per_texel": len(roles) * 4 * BYTES[enc_name] * factor,
                       "textures": len(roles)}
                res.update(summarize(lobe_e, samples, "lobe"))
                res["lobe_worst_levels"] = worst
                wl = max(range(len(worst)), key=lambda i: worst[i]["error"] if samples[i].level >= 1 else -1)
                res["lobe_worst"] = {"level": wl, **worst[wl]}
                res.update(summarize(mean_e, samples, "mean"))
                res.update(summarize(cov_e, samples, "cov"))
                ev.results.append(res)
        del roles
    return ev


# --------------------------------------------------------------------------
# Shading cost
# --------------------------------------------------------------------------

def shading_time(tech: Technique, ev: Evaluation, pixels: int = 1 << 20, encoding: str = "half",
                 seed: int = 5) -> float:
    """Seconds per megapixel of the reference shader for ``tech``.

    Times decode-to-lobe plus :func:`leanbake.evaluation.shading.log_ndf` at ``pixels``
    (texel, half-vector) pairs drawn from level-1 texels of a 256 x 256 crop.
    """
    opt = BakeOptions()
    # the cost does not depend on the texture size: bake a crop of at most 256 x 256
    crop = lambda a: a[:256, :256]
    full = ev.surface
    surface = Surface(full.name, crop(full.b),
                      None if full.layers is None else (crop(full.layers[0]), crop(full.layers[1]),
                                                        *full.layers[2:]))
    roles = tech.bake(surface, opt)
    rng = np.random.default_rng(seed)
    texels = {}
    for role, levels in roles.items():
        lv = encode_levels(levels, ENCODINGS[encoding]).decoded[1]
        flat = lv.reshape(-1, lv.shape[-1])
        texels[role] = flat[rng.integers(0, len(flat), pixels)]
    hv = shading.normalize(np.concatenate([rng.normal(0, 0.2, (pixels, 2)), np.ones((pixels, 1))], axis=1))
    s = precision.DEFAULT_SHININESS
    t0 = time.perf_counter()
    center, sigma = technique_lobe(tech, texels, s, surface)
    shading.log_ndf(hv, center, sigma, s)
    return (time.perf_counter() - t0) * 1e6 / pixels
