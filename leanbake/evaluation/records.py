"""The report's records of one surface: figures with their ci95, per (shininess, technique, encoding).

Built from the last figures of :func:`leanbake.evaluation.sampling.converge`:
the single-Gaussian floor per shininess, one result dict per (shininess,
technique, encoding) with its lobe, mean and cov figures
(:func:`leanbake.evaluation.confidence.summarize_figures`), the worst texel
and the texture memory, and the convergence record.
"""

from __future__ import annotations

import numpy as np

from leanbake.core.encoding import ENCODINGS
from leanbake.evaluation import groundtruth
from leanbake.evaluation.confidence import summarize_figures
from leanbake.evaluation.techniques import Surface, techniques_for
from leanbake.formats import registry

#: Bytes per channel of every encoding.
BYTES = {name: np.dtype(enc.dtype).itemsize for name, enc in ENCODINGS.items()}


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


def floor_records(shininess: list[float], figs: dict, samples) -> list[dict]:
    """Per shininess, the :func:`summarize_figures` of the single-Gaussian floor's lobe error.

    Parameters
    ----------
    shininess : list of float
        Blinn-Phong exponents, in the order of ``figs``' indices.
    figs : dict
        :meth:`leanbake.evaluation.sampling.Accumulator.all_figures`.
    samples : list of LevelSample
        One per level.

    Returns
    -------
    list of dict
        ``shininess`` and the ``lobe_*`` figures with their ci95.
    """
    return [{"shininess": float(s), **summarize_figures(figs[(si, None)]["lobe"], samples, "lobe")}
            for si, s in enumerate(shininess)]


def result_records(surface: Surface, shininess: list[float], encodings: list[str], figs: dict, samples,
                   textures: dict[str, int]) -> list[dict]:
    """One dict per (shininess, technique, encoding): the figures, their ci95 and the texture memory.

    Parameters
    ----------
    surface : Surface
        The surface.
    shininess : list of float
        Blinn-Phong exponents, in the order of ``figs``' indices.
    encodings : list of str
        Pixel-format keys.
    figs : dict
        :meth:`leanbake.evaluation.sampling.Accumulator.all_figures`.
    samples : list of LevelSample
        One per level.
    textures : dict
        Technique name -> number of RGBA textures.

    Returns
    -------
    list of dict
        ``surface``, ``shininess``, ``technique``, ``label``, ``encoding``,
        ``bytes_per_texel`` (whole chain), ``textures``, the ``lobe_*``,
        ``mean_*`` and ``cov_*`` figures with their ci95,
        ``lobe_worst_levels`` and ``lobe_worst`` (levels >= 1).
    """
    results = []
    factor = chain_factor(samples)
    for si, s in enumerate(shininess):
        for tech in techniques_for(surface):
            roles = textures[tech.name]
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
                results.append(res)
    return results


def convergence_record(acc, ci_target: float, bad: list[dict], capped: list[int]) -> dict:
    """Rounds, half-vectors and texels per level, and the figures that missed the target.

    Parameters
    ----------
    acc : leanbake.evaluation.sampling.Accumulator
        The finished evaluation.
    ci_target : float
        The relative ci95 target.
    bad : list of dict
        :func:`leanbake.evaluation.sampling.unconverged` after the last round.
    capped : list of int
        The levels that hit a cap.

    Returns
    -------
    dict
        ``ci_target``, ``rounds``, ``half_vectors_per_texel``, ``texels_sampled``,
        ``converged``, ``unconverged`` (figure, value, ci95) and ``capped_levels``.
    """
    return {
        "ci_target": ci_target, "rounds": acc.round,
        "half_vectors_per_texel": [lv.groups * groundtruth.GROUP_POINTS for lv in acc.levels],
        "texels_sampled": [lv.sample.texels for lv in acc.levels],
        "converged": not bad,
        "unconverged": [{"figure": b["figure"], "value": b["value"], "ci95": b["ci95"]} for b in bad],
        "capped_levels": capped,
    }
