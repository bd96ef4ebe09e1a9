"""Sampling texels and half-vectors in rounds until the coarse figures converge.

Per level, texels are drawn at random (seeded) and each gets its own
stratified random half-vectors in groups of
:data:`leanbake.evaluation.groundtruth.GROUP_POINTS`
(:func:`leanbake.evaluation.groundtruth.evaluation_slopes`).  An
:class:`Accumulator` keeps, per level, the per-texel, per-group sums of the
importance-weighted lobe error (:func:`leanbake.evaluation.metrics.group_sums`) of the
single-Gaussian floor and of every (shininess, technique, encoding), and the
per-texel moment errors.  :func:`converge` runs the first round and then
grows the levels behind every coarse figure whose ci95 misses the target
(:func:`unconverged`, :func:`grow`) until it is met or a cap is hit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from leanbake.core import maths, pipeline
from leanbake.core.encoding import ENCODINGS
from leanbake.evaluation import groundtruth, limits, shading
from leanbake.evaluation.confidence import COARSE_FOOTPRINT, combine, coarse_levels, level_figure, t95
from leanbake.evaluation.metrics import group_sums, lobe_texel_estimates, moment_errors
from leanbake.evaluation.techniques import Surface, technique_lobe, techniques_for
from leanbake.formats import registry

DEFAULT_POINTS = 48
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
#: Peak bytes per evaluated (texel, half-vector, shininess) of a surface's evaluation: its
#: slope, direction, log G and weight held until the round's techniques are shaded, the
#: per-group sums of every (technique, encoding), and the temporaries of the block being
#: drawn.  Measured (peak RSS less the run's baseline, 32x32 map, up to 7e6 points): 77-113 B
#: for a single map, 130 B for a layered one; rounded up for the temporaries of big blocks.
POINT_BYTES = 160


def initial_plan(width: int, height: int, *, points: int, max_points: int, max_texels: int,
                 footprint_budget: int) -> tuple[list[int], list[int]]:
    """Texels and groups per level of the first round of :func:`converge`.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    points, max_points, max_texels, footprint_budget : int
        As for :func:`converge`.

    Returns
    -------
    texels, groups : list of int
        Per level: texels drawn and groups of GROUP_POINTS half-vectors per texel.
    """
    texels = groundtruth.initial_texels(width, height, max_texels=max_texels, footprint_budget=footprint_budget)
    g0 = max(2, -(-points // groundtruth.GROUP_POINTS))
    # levels of few texels get more groups, so that their ci95 rests on MIN_DOF degrees of freedom
    groups = [max(g0, min(max(2, max_points // groundtruth.GROUP_POINTS), 1 + -(-MIN_DOF // n)))
              for n in texels]
    return texels, groups


def pairs_of(texels: list[int], groups: list[int]) -> int:
    """(texel, half-vector) pairs of a sample of ``texels[L]`` texels of ``groups[L]`` groups per level."""
    return groundtruth.GROUP_POINTS * sum(t * g for t, g in zip(texels, groups))


def evaluation_bytes(texels: list[int], groups: list[int], shininess: int) -> int:
    """Estimated peak bytes of an evaluation that has ``texels[L]`` texels of ``groups[L]`` groups.

    Parameters
    ----------
    texels, groups : list of int
        Per level.
    shininess : int
        Exponents evaluated.

    Returns
    -------
    int
        :data:`POINT_BYTES` per (texel, half-vector, shininess).
    """
    return POINT_BYTES * shininess * pairs_of(texels, groups)


def check_plan(surface: Surface, shininess: int, *, points: int, max_points: int, max_texels: int,
               footprint_budget: int) -> None:
    """Refuse, before any work, a first round that would not fit in :data:`limits.MEMORY_BUDGET`.

    Parameters
    ----------
    surface : Surface
        The surface (its size).
    shininess : int
        Exponents evaluated.
    points, max_points, max_texels, footprint_budget : int
        As for :func:`converge`.

    Returns
    -------
    None
        BadInput naming the options.
    """
    w, h = surface.size
    texels, groups = initial_plan(w, h, points=points, max_points=max_points, max_texels=max_texels,
                                  footprint_budget=footprint_budget)
    pairs = pairs_of(texels, groups)
    limits.check_memory(evaluation_bytes(texels, groups, shininess),
                        f"--points {points} (--max-texels {max_texels}, --footprint-budget {footprint_budget}) "
                        f"on {surface.name} ({w}x{h}): {pairs} (texel, half-vector) pairs x {shininess} "
                        f"shininess",
                        f"lower --points, --max-texels or --footprint-budget (docs/evaluation.md, \"Limits\")")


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


def _stack(old, new, axis):
    return new if old is None else np.concatenate([old, new], axis=axis)


class Accumulator:
    """Runs the rounds of one surface's evaluation (see :func:`converge`).

    Parameters
    ----------
    surface : Surface
        The surface, (H, W, 2) texel-space slopes.
    shininess : list of float
        Blinn-Phong exponents.
    options : BakeOptions
        Edge mode and mip filter (roughness not baked).
    encodings : list of str
        Pixel-format keys.
    seed : int
        Random seed.
    progress : Progress or None
        Its ``step`` gets progress lines.
    """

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
                    x, mode_w = groundtruth.evaluation_slopes(self.surface.b, lv.sample, lv.weights, B, sig, s,
                                                          j1 - j0, rng, tex)
                    T, J, k, _ = x.shape
                    h = shading.direction_of(x)
                    log_g = groundtruth.ground_truth(self.surface.b, lv.sample, lv.weights,
                                                     x.reshape(T, J * k, 2), s, texels=tex).reshape(T, J, k)
                    log_f = shading.log_ndf(h, B[:, None, None], sig[:, None, None], s)
                    pw = groundtruth.point_weights(x, log_g, B, sig, s, mode_w)
                    fl, den = group_sums(log_f, log_g, s, pw)
                    work[(L, bi, si)] = (h, log_g, pw)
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
                            h, log_g, pw = work[(L, bi, si)]
                            log_d = shading.log_ndf(h, center[:, None, None], sigma[:, None, None], s)
                            self._put(lv.num, key, group_sums(log_d, log_g, s, pw)[0], bi, blocks[L])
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


def figure_name(surface: Surface, s: float, key, metric: str) -> str:
    """The name of a coarse figure in warnings: ``SURFACE s=S TECHNIQUE ENCODING METRIC_coarse``.

    Parameters
    ----------
    surface : Surface
        The surface.
    s : float
        Blinn-Phong exponent.
    key : tuple or None
        (si, technique, encoding key), or None for the single-Gaussian floor.
    metric : str
        ``lobe``, ``mean`` or ``cov``.

    Returns
    -------
    str
    """
    what = "single-Gaussian floor" if key is None else f"{key[1]} {registry.by_key(key[2]).label}"
    return f"{surface.name} s={s:g} {what} {metric}_coarse"


def unconverged(acc: Accumulator, figs: dict, target: float) -> list[dict]:
    """Coarse figures whose ci95 exceeds ``target`` x value (and :data:`CI_FLOOR`).

    Parameters
    ----------
    acc : Accumulator
        The evaluation so far.
    figs : dict
        :meth:`Accumulator.all_figures`.
    target : float
        Relative ci95 target.

    Returns
    -------
    list of dict
        Per failing figure: ``figure`` (name), ``value``, ``ci95``, ``levels``
        (its coarse :func:`level_figure` records) and ``target_var`` (the
        variance that would meet the target).
    """
    coarse = set(coarse_levels(acc.samples()))
    bad = []
    for (si, key), f in figs.items():
        for metric in ("lobe",) if key is None else ("lobe", "mean", "cov"):
            sel = [lv for lv, smp in zip(f[metric], acc.samples()) if smp.level in coarse]
            if not sel:
                continue
            value, ci, dof = combine(sel)
            if ci > max(target * value, CI_FLOOR):
                bad.append({"figure": figure_name(acc.surface, acc.shininess[si], key, metric),
                            "value": value, "ci95": ci, "levels": sel, "target_var": (
                                max(target * value, CI_FLOOR) / t95(dof)) ** 2})
    return bad


def grow(acc: Accumulator, bad: list[dict], max_points: int, texel_cap: list[int]) -> tuple[list, list, list]:
    """Next (texels, groups) per level for the failing figures, and the caps that were hit.

    A coarse level whose share of a failing figure's variance is above its
    fair share doubles whichever of its texel count or half-vector count
    dominates that share (the other one when the first is capped).  Neither
    grows past :data:`leanbake.evaluation.limits.MEMORY_BUDGET`
    (:func:`evaluation_bytes` of the grown evaluation): that is a cap too.

    Parameters
    ----------
    acc : Accumulator
        The evaluation so far.
    bad : list of dict
        :func:`unconverged`.
    max_points : int
        Most half-vectors per texel.
    texel_cap : list of int
        Most texels per level.

    Returns
    -------
    texels, groups : list of int
        Per level, the texels and groups of the next round.
    capped : list of int
        The levels that needed more and could not grow.
    """
    samples = acc.samples()
    coarse = [smp.level for smp in samples if smp.footprint >= COARSE_FOOTPRINT]
    texels = [smp.texels for smp in samples]
    groups = [lv.groups for lv in acc.levels]
    max_groups = max(2, max_points // groundtruth.GROUP_POINTS)
    hit = set()

    def fits(L, t, g):  # level L at t texels of g groups keeps the evaluation within the memory budget
        return evaluation_bytes(texels[:L] + [t] + texels[L + 1:], groups[:L] + [g] + groups[L + 1:],
                                len(acc.shininess)) <= limits.MEMORY_BUDGET
    for fig in bad:
        n = len(fig["levels"])
        for lv, L in zip(fig["levels"], coarse):
            if lv["var"] / n ** 2 <= fig["target_var"] / n:
                continue
            smp = samples[L]
            more_j = max(groups[L], min(max_groups, acc.levels[L].groups * 2))
            more_t = max(texels[L], min(smp.population, texel_cap[L], 2 * smp.texels))
            can_t = texels[L] < min(smp.population, texel_cap[L]) and fits(L, more_t, groups[L])
            can_j = groups[L] < max_groups and fits(L, texels[L], more_j) and \
                texels[L] * 2 * groups[L] * groundtruth.GROUP_POINTS * smp.footprint <= TRUTH_TERMS
            if lv["var_points"] >= lv["var_texels"] and can_j or (can_j and not can_t):
                groups[L] = more_j
            elif can_t:
                texels[L] = more_t
            else:
                hit.add(L)
    return texels, groups, sorted(hit)


def converge(surface: Surface, shininess: list[float], opt, encodings: list[str], *, points: int,
             max_texels: int, footprint_budget: int, ci_target: float, max_points: int, max_rounds: int,
             seed: int, progress=None) -> tuple[Accumulator, dict, list[dict], list[int]]:
    """The rounds of :func:`leanbake.evaluation.evaluate.evaluate_surface` (its docstring).

    Parameters
    ----------
    surface : Surface
        The surface.
    shininess : list of float
        Checked Blinn-Phong exponents.
    opt : BakeOptions
        Bake options without roughness.
    encodings : list of str
        Pixel-format keys.
    points, max_texels, footprint_budget, ci_target, max_points, max_rounds, seed
        As for :func:`leanbake.evaluation.evaluate.evaluate_surface`.
    progress : Progress, optional
        Gets progress lines.

    Returns
    -------
    acc : Accumulator
        The accumulated sums.
    figs : dict
        The last :meth:`Accumulator.all_figures`.
    bad : list of dict
        The figures still above the target (:func:`unconverged`).
    capped : list of int
        The levels that hit a cap in the last growth round.
    """
    w, h = surface.size
    check_plan(surface, len(shininess), points=points, max_points=max_points, max_texels=max_texels,
               footprint_budget=footprint_budget)
    acc = Accumulator(surface, shininess, opt, encodings, seed, progress)
    texels, groups = initial_plan(w, h, points=points, max_points=max_points, max_texels=max_texels,
                                  footprint_budget=footprint_budget)
    cap = [min(n * TEXEL_GROWTH, smp_pop) for n, smp_pop in
           zip(texels, (lw * lh for lw, lh in maths.level_sizes(w, h)))]
    acc.advance(texels, groups)
    figs = acc.all_figures()
    bad = unconverged(acc, figs, ci_target)
    capped: list[int] = []
    while bad and acc.round <= max_rounds:
        texels, groups, capped = grow(acc, bad, max_points, cap)
        if texels == [lv.sample.texels for lv in acc.levels] and groups == [lv.groups for lv in acc.levels]:
            break
        acc.advance(texels, groups)
        figs = acc.all_figures()
        bad = unconverged(acc, figs, ci_target)
    return acc, figs, bad, capped
