"""Every technique against the ground truth, at the same texels and half-vectors.

A *surface* is what is being shaded: one map's level-0 slopes, or two layers
f, g with weights t, u (slopes ``b = t bf + u bg``).  A *technique* bakes
its own textures from the surface (float64 mip chains, 4 channels per
texture), which are quantized with a real encoding
(:func:`leanbake.core.encoding.encode_levels`) and decoded; at every sampled
texel the decoded values are turned into a slope-space lobe (centre,
Sigma) and shaded with :func:`leanbake.evaluation.shading.log_ndf`.

:func:`evaluate_surface` is the entry point; it returns an
:class:`Evaluation`.  The parts, one concern each:

* :mod:`leanbake.evaluation.techniques`: :class:`Surface` and the techniques
  (bake, lobe);
* :mod:`leanbake.evaluation.metrics`: the per-texel error metrics (lobe,
  mean, cov; all dimensionless, see docs/evaluation.md);
* :mod:`leanbake.evaluation.confidence`: level, ``overall`` and ``coarse``
  figures with their ``_ci95``;
* :mod:`leanbake.evaluation.sampling`: random texels and half-vectors in
  rounds until the coarse figures reach a target;
* :mod:`leanbake.evaluation.records`: the report's records of a surface;
  ``floor`` = the lobe error of the exactly moment-matched single Gaussian
  (float64 LEAN, no quantization): what no single-lobe technique is
  guaranteed to beat;
* :mod:`leanbake.evaluation.timing`: the reference shaders' run time;
* :mod:`leanbake.evaluation.precision_check`: level 0 against the per-texel
  precision criterion.

The public names of these modules stay importable from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from leanbake.core import precision
from leanbake.errors import BadInput
from leanbake.evaluation import groundtruth, records, sampling
from leanbake.evaluation.confidence import (COARSE_FOOTPRINT, Z95, ci95, coarse_levels, combine,
                                            level_figure, summarize_figures, t95)
from leanbake.evaluation.metrics import group_sums, lobe_texel_estimates, moment_errors
from leanbake.evaluation.precision_check import quantization_check
from leanbake.evaluation.records import BYTES, chain_factor
from leanbake.evaluation.sampling import (CI_FLOOR, CI_TARGET, DEFAULT_MAX_POINTS, DEFAULT_MAX_ROUNDS,
                                          DEFAULT_POINTS, MIN_DOF, TEXEL_GROWTH, TRUTH_TERMS, LevelState,
                                          decoded_texels)
from leanbake.evaluation.techniques import (BY_NAME, TECHNIQUES, Roles, Surface, Technique, Texels,
                                            bake_clean, bake_lean, bake_mixture, bake_plain, bake_toksvig,
                                            bake_vmf, layered, lobe_clean, lobe_lean, lobe_plain, lobe_toksvig,
                                            lobe_vmf, technique_lobe, techniques_for)
from leanbake.evaluation.timing import SHADE_REPEATS, median_iqr, shading_time
from leanbake.options import BakeOptions

__all__ = [
    # this module
    "REPORT_FORMATS", "Evaluation", "evaluate_surface",
    # re-exported from the modules of the split (their homes are named in the module doc)
    "COARSE_FOOTPRINT", "Z95", "ci95", "coarse_levels", "combine", "level_figure", "summarize_figures", "t95",
    "group_sums", "lobe_texel_estimates", "moment_errors", "quantization_check", "BYTES", "chain_factor",
    "CI_FLOOR", "CI_TARGET", "DEFAULT_MAX_POINTS", "DEFAULT_MAX_ROUNDS", "DEFAULT_POINTS", "MIN_DOF",
    "TEXEL_GROWTH", "TRUTH_TERMS", "LevelState", "decoded_texels", "BY_NAME", "TECHNIQUES", "Roles", "Surface",
    "Technique", "Texels", "bake_clean", "bake_lean", "bake_mixture", "bake_plain", "bake_toksvig", "bake_vmf",
    "layered", "lobe_clean", "lobe_lean", "lobe_plain", "lobe_toksvig", "lobe_vmf", "technique_lobe",
    "techniques_for", "SHADE_REPEATS", "median_iqr", "shading_time", "BakeOptions",
]

#: The pixel formats a report evaluates unless told otherwise (registry keys).
REPORT_FORMATS = ("exr-half", "exr-float", "dds-unorm16", "dds-float16")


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
    the initial texels, TRUTH_TERMS ground-truth terms per level and the memory
    budget (:data:`leanbake.evaluation.limits.MEMORY_BUDGET`).  A first round
    that would not fit in that budget is refused before any work
    (:func:`leanbake.evaluation.sampling.check_plan`).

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
    acc, figs, bad, capped = sampling.converge(
        surface, shininess, opt, encodings, points=points, max_texels=max_texels,
        footprint_budget=footprint_budget, ci_target=ci_target, max_points=max_points, max_rounds=max_rounds,
        seed=seed, progress=progress)
    ev = Evaluation(surface, list(shininess), acc.levels, timings=acc.timings)
    ev.floor = records.floor_records(shininess, figs, ev.samples)
    ev.results = records.result_records(surface, shininess, encodings, figs, ev.samples, acc.textures)
    ev.convergence = records.convergence_record(acc, ci_target, bad, capped)
    return ev
