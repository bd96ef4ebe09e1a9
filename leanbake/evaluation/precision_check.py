"""Level 0 against the per-texel precision criterion: are the flagged texels where the lobe error is?"""

from __future__ import annotations

import math

import numpy as np

from leanbake.core import pipeline, precision
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.evaluation import confidence, groundtruth, shading
from leanbake.evaluation.metrics import group_sums, lobe_texel_estimates
from leanbake.evaluation.techniques import Surface, lobe_lean
from leanbake.options import BakeOptions


def quantization_check(surface: Surface, options: BakeOptions, encoding: str = "half",
                       tau: float = precision.DEFAULT_TAU, groups: int = 4, max_texels: int = 1 << 16,
                       seed: int = 0) -> dict:
    """Does the per-texel criterion flag the level-0 texels where quantization hurts the lobe?

    At level 0 the truth is the texel's own lobe N(b, I/s), so any LEAN lobe
    error there is quantization.  For s = the per-texel minimum, the 0.1%
    quantile and twice Olano's global figure (``encoding`` of the LEAN pair),
    the level-0 lobe error of the decoded LEAN texels is measured at up to
    ``max_texels`` random texels (``groups`` x 12 half-vectors each, as in
    :func:`leanbake.evaluation.evaluate.evaluate_surface`) and split into the
    texels the criterion flags (s_max < s) and the others.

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
        fraction of texels flagged, the RMS lobe error of the flagged and of
        the unflagged texels with its 95% confidence half-width (``*_ci95``:
        the sampling of texels and of half-vectors, as in
        :func:`leanbake.evaluation.confidence.level_figure`), their largest
        lobe error, and the fraction of the total squared error that sits on
        flagged texels.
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
        num, den = group_sums(log_d, log_g, s)
        est, var = lobe_texel_estimates(num, den)
        e = np.sqrt(np.maximum(est, 0.0))
        flagged = smax0[pick] < s
        everywhere = smax0 < s
        rms = {}
        for key, sel, population in (("flagged", flagged, int(everywhere.sum())),
                                     ("unflagged", ~flagged, int((~everywhere).sum()))):
            if sel.any():
                fig = confidence.level_figure(est[sel], var[sel], population, groups)
                rms[key] = (fig["value"], confidence.ci95(fig))
            else:
                rms[key] = (None, None)
        out["checks"].append({
            "what": what, "shininess": float(s), "flagged_fraction": float(np.mean(everywhere)),
            "lobe_rms_flagged": rms["flagged"][0], "lobe_rms_flagged_ci95": rms["flagged"][1],
            "lobe_rms_unflagged": rms["unflagged"][0], "lobe_rms_unflagged_ci95": rms["unflagged"][1],
            "lobe_max_flagged": float(e[flagged].max()) if flagged.any() else None,
            "lobe_max_unflagged": float(e[~flagged].max()) if (~flagged).any() else None,
            "error_share_flagged": float(np.sum(e[flagged] ** 2) / max(np.sum(e ** 2), 1e-300)),
        })
    return out
