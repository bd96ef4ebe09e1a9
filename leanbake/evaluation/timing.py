"""Run time of the reference (numpy) shaders: medians and interquartile ranges after a warm-up.

:func:`shading_time` times each technique's numpy reference shader on this
machine; :func:`median_iqr` is the summary every timing of the report uses
(also the GL timer queries of :mod:`leanbake.evaluation.gputime`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from leanbake.core import precision
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.errors import BadInput
from leanbake.evaluation import limits, shading
from leanbake.evaluation.techniques import Surface, Technique, technique_lobe
from leanbake.options import BakeOptions

if TYPE_CHECKING:
    from leanbake.evaluation.evaluate import Evaluation

SHADE_REPEATS = 7


def median_iqr(times, repeats: int) -> dict:
    """Median, quartiles and interquartile range of timed repeats (warm-up already dropped).

    Parameters
    ----------
    times : sequence of float
        One time per timed repeat, in any unit.
    repeats : int
        How many repeats were timed (recorded).

    Returns
    -------
    dict
        ``median``, ``q1``, ``q3``, ``iqr`` (the unit of ``times``) and ``repeats``.
    """
    q1, med, q3 = np.percentile(times, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "iqr": float(q3 - q1),
            "repeats": repeats}


#: Peak bytes per timed (texel, half-vector) pair of :func:`shading_time`: the stored texels
#: of every role, the half-vectors and the decode, lobe and log D temporaries.  Measured (peak
#: RSS less the run's baseline at 2^22 pairs): 350 B; rounded up.
SHADE_PIXEL_BYTES = 400
#: Timed shading runs x pairs per run (``(repeats + 1) * pixels``) of one technique and
#: encoding, at most: at about 0.5 us a pair here, some 30 s per technique and encoding, a few
#: minutes for a report's 15-24 of them (the defaults: 8 x 2^18, 3% of it).
SHADE_WORK = 1 << 26


def check_shade_options(pixels: int, repeats: int) -> None:
    """Refuse, before any work, timing options past :data:`SHADE_WORK` or the memory budget.

    Parameters
    ----------
    pixels : int
        (texel, half-vector) pairs per timed run (``--shade-pixels``).
    repeats : int
        Timed runs after the warm-up (``--repeats``).

    Returns
    -------
    None
        BadInput naming the option and the limit.
    """
    limits.check_memory(pixels * SHADE_PIXEL_BYTES, f"--shade-pixels {pixels}: timed (texel, half-vector) pairs",
                        "lower --shade-pixels")
    if (repeats + 1) * pixels > SHADE_WORK:
        raise BadInput(f"--repeats {repeats} with --shade-pixels {pixels}: {repeats + 1} runs x {pixels} pairs "
                       f"is more than the limit of {SHADE_WORK} timed pairs per technique and encoding; "
                       "lower --repeats or --shade-pixels")


#: Timed shaders sample textures baked from a crop of at most this many texels square.
CROP = 256


def crop_surface(surface: Surface, size: int = CROP) -> Surface:
    """The top-left ``size`` x ``size`` crop of ``surface`` (and of its layers).

    A shader's cost does not depend on the texture size, so timed shaders
    sample textures baked from a crop.

    Parameters
    ----------
    surface : Surface
        The surface, (H, W, 2) slopes.
    size : int
        Largest crop side, texels.

    Returns
    -------
    Surface
        Same name and layer weights, (min(H, size), min(W, size), 2) slopes.
    """
    crop = lambda a: a[:size, :size]
    return Surface(surface.name, crop(surface.b),
                   None if surface.layers is None else (crop(surface.layers[0]), crop(surface.layers[1]),
                                                        *surface.layers[2:]))


def shading_time(tech: Technique, ev: Evaluation, pixels: int = 1 << 18, encoding: str = "half",
                 repeats: int = SHADE_REPEATS, seed: int = 5) -> dict:
    """Milliseconds per megapixel of the reference shader for ``tech``: median and IQR.

    Times decode (stored texels -> values), decode-to-lobe and
    :func:`leanbake.evaluation.shading.log_ndf` at ``pixels`` (texel,
    half-vector) pairs drawn from level-1 texels of a 256 x 256 crop (level 0
    of a 1 x 1 map, which has no level 1), once to warm up and then ``repeats`` times.  Returns {"median", "q1", "q3",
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
    surface = crop_surface(ev.surface)
    roles = tech.bake(surface, opt)
    rng = np.random.default_rng(seed)
    enc = ENCODINGS[encoding]
    stored, ranges = {}, {}
    for role, levels in roles.items():
        coded = encode_levels(levels, enc, keep_decoded=False)
        lv = coded.stored[min(1, len(coded.stored) - 1)]   # level 1; a 1x1 map's only level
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
    return median_iqr(times[1:], repeats)
