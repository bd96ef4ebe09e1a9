"""The per-texel criterion counted by the banded pipeline, against float64.

Every bake's manifest carries ``precision.<container>.texel_safe_shininess``,
counted band by band as the texels are quantized (``banded.TexelHistogram``).
Checked on hostile maps (height scale 500 checkerboards, spikes, 16-bit
extremes, 1xN and odd sizes) against

* the criterion of the files actually written: float64 exact values of the
  whole-map pipeline (``pipeline.lean_roles``) and the decoded files (read back
  by OpenImageIO and at DDS offsets, decoded from the manifest alone);
* the existing float64 in-memory criterion (``precision.texel_safe_shininess_of``
  on the float64 chain quantized in float64 to the written grid).

The minimum agrees within the proven bound W of the float32 pipeline
(``banded.texel_error_bound``, in 1/s), the quantiles within W and the
histogram's resolution (reported never above the truth, at most a factor
1 + 2^-HIST_BITS below).  docs/numerics.md derives W.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import leanref
from conftest import write_image
from leanbake.core import banded, inputs, pipeline, precision
from leanbake.core.encoding import ENCODINGS
from leanbake.core.pipeline import BakeOptions
from test_banded_precision import MAPS

RES = 2.0 ** -banded.HIST_BITS
KEYS = ("min", "p001", "p01", "p50")


def quantiles(levels):
    """min and the k-th smallest s_max, k = floor(q n), of (h, w) levels (None: unbounded)."""
    flat = np.sort(np.concatenate([lv.ravel() for lv in levels]))
    n = len(flat)
    pick = {"min": 0, "p001": int(math.floor(0.001 * n)), "p01": int(math.floor(0.01 * n)),
            "p50": int(math.floor(0.5 * n))}
    return {k: (None if not np.isfinite(flat[i]) else float(flat[i])) for k, i in pick.items()}


def inv(s):
    return 0.0 if s is None else 1.0 / s


def assert_agrees(got, want, w, where):
    """``got`` (the banded record) against ``want`` (float64), in 1/s: within W, quantiles also
    within the histogram resolution and never above the truth by more than W."""
    for key in KEYS:
        g, t = inv(got[key]), inv(want[key])
        if key == "min":
            assert abs(g - t) <= w * (1 + 1e-6) + 1e-300, f"{where} min: {got[key]} vs {want[key]} (W={w:.3g})"
        else:
            assert g >= t - w * (1 + 1e-6), f"{where} {key}: {got[key]} above {want[key]} (W={w:.3g})"
            assert g <= (t + w) * (1 + RES) * (1 + 1e-6) + 1e-300, f"{where} {key}: {got[key]} vs {want[key]}"
        if want[key] is None and w == 0:
            assert got[key] is None


def exact_roles(img, options):
    slopes = inputs.source_slopes(img, "height", height_scale=options.height_scale, normal_y=options.normal_y,
                                  edge=options.edge, slope_filter=options.slope_filter)
    return pipeline.lean_roles(slopes.b, options)


def as_semantics(roles, L):
    """(h, w, 8) in leanref.SEMANTICS order from the float64 lean1/lean2 level L."""
    l1, l2 = roles["lean1"][L], roles["lean2"][L]
    return np.concatenate([l1[..., :3], l2[..., :2], l2[..., 2:3], l1[..., 3:4], l2[..., 3:4]], axis=-1)


def smax_from_semantics(exact, decoded, tau=1.0):
    """precision.texel_safe_shininess_of on (h, w, 8) SEMANTICS arrays."""
    pack = lambda a: {"lean1": a[..., [0, 1, 2, 6]], "lean2": a[..., [3, 4, 5, 7]]}
    return precision.texel_safe_shininess_of(pack(exact), pack(decoded), tau)


OPTIONS = {
    "wrap-central": {},
    "clamp-sobel-tau2": {"edge": "clamp", "slope_filter": "sobel", "tau": 2.0},
    "dx-roughness": {"normal_y": "dx", "bake_roughness": 2000.0},
}


@pytest.mark.parametrize("opt_name", OPTIONS)
@pytest.mark.parametrize("map_name", MAPS)
def test_banded_texel_record_agrees_with_float64(tmp_path, map_name, opt_name):
    pixels, scale = MAPS[map_name]
    opts = dict(OPTIONS[opt_name])
    tau = opts.pop("tau", 1.0)
    options = BakeOptions(height_scale=scale, max_clamped=1.0, formats=("exr", "dds"), **opts)
    path = write_image(tmp_path / "h.png", pixels)
    doc = pipeline.bake(path, tmp_path / "out", options, name="h", tau=tau)
    img = inputs.read_image(path)
    roles = exact_roles(img, options)
    decoded = leanref.decode_manifest(tmp_path / "out" / "h.lean.json")
    bands = banded.ImageBands(img, "height", options)
    stats = banded.plan(bands, options, [ENCODINGS["half"], ENCODINGS["unorm16"]])   # as the bake's
    for container, enc in (("exr", "half"), ("dds", "unorm16")):
        rec = doc["precision"][container]
        assert rec["tau"] == tau
        got = rec["texel_safe_shininess"]
        w = banded.texel_error_bound(stats, ENCODINGS[enc], options, tau)
        where = f"{map_name} {opt_name} {container}"
        # 1. the criterion of the files as written
        files = [smax_from_semantics(as_semantics(roles, L), d, tau)
                 for L, d in enumerate(decoded[container]["levels"])]
        assert_agrees(got, quantiles(files), w, where + " (files)")
        # 2. the in-memory float64 criterion, the chain quantized in float64 to the written grid.
        # Where an exact value lies within the pipeline's error of a rounding boundary, float64
        # rounds it the other way (a different file); the criterion is compared where none does.
        tex = {t["role"]: t for t in doc["textures"] if t["container"] == container}
        stored = {role: leanref.read_stored(tmp_path / "out" / tex[role]["path"], container) for role in tex}
        mem, moved, total = [], 0, 0
        e = ENCODINGS[enc]
        for L in range(len(roles["lean1"])):
            ex, dec = {}, {}
            differs = False
            for role in ("lean1", "lean2"):
                sc = np.array([c["scale"] for c in tex[role]["channels"]])
                off = np.array([c["offset"] for c in tex[role]["channels"]])
                q = e.quantize(roles[role][L], sc, off)
                diff = q != stored[role][L]
                if np.any(diff):
                    # every texel rounded the other way lies within P of the boundary between the two
                    base = banded.bases(options)[role]
                    p_val = banded.pipeline_error(stats, role, e, sc, off, base)
                    mid = 0.5 * (e.decode(q, sc, off) + e.decode(stored[role][L], sc, off))
                    gap = np.abs(roles[role][L] - mid)
                    assert np.all((gap <= p_val * (1 + 1e-6) + 1e-300)[diff]), f"{where} {role} level {L}"
                differs = differs | np.any(diff, axis=-1)
                ex[role] = roles[role][L]
                dec[role] = e.decode(q, sc, off)
            mem.append(precision.texel_safe_shininess_of(ex, dec, tau))
            moved += int(np.count_nonzero(differs))
            total += differs.size
        if moved == 0:
            assert_agrees(got, quantiles(mem), w, where + " (in-memory)")


def test_quantiles_are_rounded_down_within_the_histogram_resolution():
    """TexelHistogram against an exact sort: min exact, quantiles in [true / (1 + 2^-HIST_BITS), true]."""
    rng = np.random.default_rng(5)
    worst = np.concatenate([10.0 ** rng.uniform(-12, 2, 200_001), np.zeros(150), -rng.random(70)])
    hist = banded.TexelHistogram(1.0)
    for part in np.array_split(worst.astype(np.float32), 7):
        hist.add(part)
        hist.flush()
    w32 = worst.astype(np.float32).astype(np.float64)
    s = np.where(w32 > 0, 1.0 / np.maximum(w32, 1e-300), np.inf)
    want = quantiles([s])
    got = hist.summary()
    assert got["min"] == want["min"]
    for key in KEYS[1:]:
        assert want[key] / (1 + RES) <= got[key] <= want[key], key
    # all unbounded above the median: p50 is unbounded
    hist = banded.TexelHistogram(1.0)
    hist.add(np.concatenate([np.full(10, 1e-3, np.float32), np.zeros(11, np.float32)]))
    got = hist.summary()
    assert got["min"] == pytest.approx(1e3) and got["p001"] == got["min"] and got["p50"] is None
    hist = banded.TexelHistogram(1.0)
    hist.add(np.zeros(5, np.float32))
    assert hist.summary() == {"min": None, "p001": None, "p01": None, "p50": None}
