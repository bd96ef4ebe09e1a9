"""The banded float32 pipeline against the float64 whole-map pipeline, on hostile maps.

At every level and channel the banded values differ from the float64 ones
(``bake.lean_roles`` of the whole map, the pipeline the bake used before bands)
by less than 1/8 of the quantization step of the encoding they are written in,
and by no more than the proven bound (:func:`banded.pipeline_error`) that the
manifests add to ``max_error``.  End to end, every decoded texel of a hostile
bake stays within its manifest's ``max_error`` of the independent reference
(``leanref``).  docs/numerics.md derives the bounds.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import write_image
from leanbake.core import pipeline
from leanbake.core import banded, inputs
from leanbake.core.pipeline import BakeOptions
from leanbake.core.encoding import ENCODINGS, channel_extremes
from leanbake.errors import BadInput
from leanref import IDX, decode_manifest, error_vector, ref_levels, ref_moments, ref_slopes

LAYOUT = banded.LEAN_LAYOUT
#: Encodings a LEAN pair is written in, checked one at a time (the float one always runs in float64).
ENCODING_NAMES = ("unorm16", "snorm16", "half", "float")


def checker(w, h, block):
    """0 / 65535 checkerboard of ``block``-texel squares, uint16 (H, W)."""
    r, c = np.mgrid[0:h, 0:w]
    return (((r // block + c // block) % 2) * 65535).astype(np.uint16)


def spikes(w, h, rng):
    a = np.zeros((h, w), np.uint16)
    a[rng.integers(0, h, 6), rng.integers(0, w, 6)] = 65535
    return a


def extremes(w, h, rng):
    """16-bit extremes: 0, 1, 65534, 65535 and noise."""
    a = rng.choice(np.array([0, 1, 65534, 65535], np.uint16), (h, w))
    a[rng.random((h, w)) < 0.3] = rng.integers(0, 65536, int(np.count_nonzero(rng.random((h, w)) < 0.3)))[:1]
    return a


def gentle(w, h):
    """A nearly flat map: N.z within 1e-4 of 1, where float32 N.z would lose the range."""
    r, c = np.mgrid[0:h, 0:w]
    x = 0.5 + 0.002 * np.sin(2 * np.pi * c / max(w, 2)) * np.cos(2 * np.pi * r / max(h, 2))
    return np.rint(x * 65535).astype(np.uint16)


rng0 = np.random.default_rng(11)
MAPS = {
    "checker1-scale500": (checker(32, 32, 1), 500.0),
    "checker2-scale500": (checker(32, 32, 2), 500.0),
    "checker3-odd-scale500": (checker(37, 23, 3), 500.0),
    "spikes-scale500": (spikes(40, 24, rng0), 500.0),
    "extremes-scale1": (extremes(33, 31, rng0), 1.0),
    "extremes-scale500": (extremes(16, 16, rng0), 500.0),
    "1xN": (rng0.integers(0, 65536, (53, 1)).astype(np.uint16), 40.0),
    "Nx1": (rng0.integers(0, 65536, (1, 37)).astype(np.uint16), 40.0),
    "odd-15x15": (rng0.integers(0, 65536, (15, 15)).astype(np.uint16), 8.0),
    "gentle": (gentle(32, 24), 1.0),
}
OPTIONS = {
    "wrap-central": {},
    "clamp-sobel": {"edge": "clamp", "slope_filter": "sobel"},
    "dx-roughness": {"normal_y": "dx", "bake_roughness": 2000.0},
}


def reference(img, kind, options):
    """The float64 whole-map pipeline: role -> levels (h, w, 4)."""
    slopes = inputs.source_slopes(img, kind, height_scale=options.height_scale, normal_y=options.normal_y,
                                  edge=options.edge, slope_filter=options.slope_filter)
    return pipeline.lean_roles(slopes.b, options)


def banded_levels(img, kind, options, encoding):
    """The banded pipeline's values of every level, in the working type it picks for ``encoding``."""
    bands = banded.ImageBands(img, kind, options)
    stats = banded.plan(bands, options, [encoding])
    _, levels = banded.run(bands, options, stats, [], collect=True)
    return stats, levels


@pytest.mark.parametrize("opt_name", OPTIONS)
@pytest.mark.parametrize("map_name", MAPS)
def test_banded_values_within_an_eighth_of_a_step_of_float64(tmp_path, map_name, opt_name):
    pixels, scale = MAPS[map_name]
    img = inputs.read_image(write_image(tmp_path / "h.png", pixels))
    options = BakeOptions(height_scale=scale, max_clamped=1.0, **OPTIONS[opt_name])
    assert_within_bounds_of_float64(img, options, f"{map_name} {opt_name}")


@pytest.mark.parametrize("opt_name", OPTIONS)
def test_tapered_bands_within_an_eighth_of_a_step_of_float64(tmp_path, monkeypatch, opt_name):
    """A map of many bands, the first two and last two tapered, its height not a whole number of
    tile rows (the last band takes the rest): every level within the bounds of the float64
    whole-map pipeline, as for the one-band maps above."""
    w, h = 45, 1000
    monkeypatch.setattr(banded, "BAND_TEXELS", 256 * w)   # bands of 256 rows
    sizes = [r1 - r0 for r0, r1 in banded._bands(h, w)]
    assert sizes[:2] == [64, 128] and sizes[-2:] == [128, 64 + 40] and max(sizes) == 256, sizes
    pixels = np.where(checker(w, h, 3) > 0, extremes(w, h, np.random.default_rng(5)), 0).astype(np.uint16)
    img = inputs.read_image(write_image(tmp_path / "h.png", pixels))
    options = BakeOptions(height_scale=500.0, max_clamped=1.0, **OPTIONS[opt_name])
    assert_within_bounds_of_float64(img, options, f"tapered {opt_name}")


def assert_within_bounds_of_float64(img, options, what: str) -> None:
    """Every level of every role, in every encoding's working type, within 1/8 of that encoding's
    step and within the proven bound (banded.pipeline_error) of the float64 whole-map pipeline."""
    ref = reference(img, "height", options)
    base = banded.bases(options)
    for name in ENCODING_NAMES:
        enc = ENCODINGS[name]
        stats, got = banded_levels(img, "height", options, enc)
        if name == "float":
            assert stats.dtype == np.float64
        for role in LAYOUT:
            lo, hi = channel_extremes(ref[role])
            scale_, offset = enc.range_for(lo, hi)
            step = banded.quantization_step(enc, scale_, np.maximum(np.abs(lo), np.abs(hi)))
            proven = banded.pipeline_error(stats, role, enc, scale_, offset, base[role])
            assert len(got[role]) == len(ref[role])
            for k, (g, r) in enumerate(zip(got[role], ref[role])):
                diff = np.abs(g - r).reshape(-1, 4).max(axis=0)
                where = f"{what} {name} {role} level {k}"
                assert np.all(diff <= step / 8), f"{where}: {diff} vs step/8 {step / 8}"
                # float64 slack: the reference's own rounding (sums of up to 4^15 terms)
                assert np.all(diff <= proven + 1e-13 * np.maximum(np.abs(lo), np.abs(hi))), \
                    f"{where}: {diff} above the proven bound {proven}"


@settings(max_examples=400, deadline=None)
@given(st.integers(1, 20000), st.integers(1, 20000))
def test_bands_cover_the_map_on_tile_rows_and_taper_at_both_ends(height, width):
    """Property: the bands are contiguous and cover rows 0 .. height; each but the last starts and
    ends on a tile row; none is longer than band_rows; on a map of at least six bands' worth, the
    first and last are at most a quarter of a band plus a tile row (the last takes the rows past
    the last whole tile row), the second and second-last at most half."""
    step, tile = banded.band_rows(width), banded.TILE_ROWS
    bands = banded._bands(height, width)
    assert bands[0][0] == 0 and bands[-1][1] == height
    assert all(a[1] == b[0] for a, b in zip(bands, bands[1:]))
    assert all(0 < r1 - r0 <= step for r0, r1 in bands)
    assert all(r0 % tile == 0 for r0, _ in bands)
    if step >= 4 * tile and height >= 6 * step:
        sizes = [r1 - r0 for r0, r1 in bands]
        assert sizes[0] <= step // 4 and sizes[-1] < step // 4 + tile
        assert sizes[1] <= step // 2 and sizes[-2] <= step // 2


def test_gentle_map_keeps_float32_through_the_complement_of_nz(tmp_path):
    """N.z in [1 - 1e-4, 1] still runs in float32 for unorm16 (carried as 1 - N.z)."""
    img = inputs.read_image(write_image(tmp_path / "g.png", gentle(64, 48)))
    stats = banded.plan(banded.ImageBands(img, "height", BakeOptions()), BakeOptions(),
                        [ENCODINGS["unorm16"], ENCODINGS["half"]])
    assert stats.dtype == np.float32
    assert stats.value_range("lean1", banded.bases(BakeOptions())["lean1"])[0][2] > 1 - 1e-4


def test_tilted_normals_need_float64(tmp_path, rng):
    """Normals tilted to b.x = 0.5 with ripples of 1e-4: B.x spans a range 10^4 times smaller than
    its size, float32 cannot hold it to 1/8 of a unorm16 step, and the pipeline proves that and
    runs in float64 (which then matches the float64 pipeline to 1/8 step as well)."""
    bx = 0.5 + 1e-4 * rng.random((24, 20))
    n = np.stack([bx, np.zeros_like(bx), np.ones_like(bx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    img = inputs.read_image(write_image(tmp_path / "n.exr", n.astype(np.float32)))
    options = BakeOptions(kind="normal")
    enc = ENCODINGS["unorm16"]
    stats, got = banded_levels(img, "normal", options, enc)
    assert stats.dtype == np.float64
    slopes = inputs.source_slopes(img, "normal")
    ref = pipeline.lean_roles(slopes.b, options)
    for role in LAYOUT:
        lo, hi = channel_extremes(ref[role])
        step = banded.quantization_step(enc, enc.range_for(lo, hi)[0], None)
        for g, r in zip(got[role], ref[role]):
            assert np.all(np.abs(g - r).reshape(-1, 4).max(axis=0) <= step / 8)


@pytest.mark.parametrize("fmt", [{"exr_type": "half", "dds_format": "unorm16"},
                                 {"exr_type": "float", "dds_format": "snorm16"}],
                         ids=lambda f: f"{f['exr_type']}-{f['dds_format']}")
@pytest.mark.parametrize("map_name", ["checker3-odd-scale500", "extremes-scale500", "1xN", "gentle"])
def test_hostile_bakes_decode_within_max_error(tmp_path, map_name, fmt):
    """Every decoded texel of every level within the manifest's max_error of the independent reference."""
    pixels, scale = MAPS[map_name]
    path = write_image(tmp_path / "h.png", pixels)
    out = tmp_path / "out"
    pipeline.bake(path, out, BakeOptions(height_scale=scale, max_clamped=1.0, edge="clamp", **fmt), name="h")
    b, _ = np.asarray(ref_slopes(pixels / 65535.0, scale, "clamp")), None
    length = np.hypot(b[..., 0], b[..., 1])
    over = length > pipeline.maths.MAX_SLOPE
    b[over] *= (pipeline.maths.MAX_SLOPE / length[over])[:, None]
    expected = ref_levels(ref_moments(b))
    for container, d in decode_manifest(out / "h.lean.json").items():
        bound = error_vector(d["error"]) * (1 + 1e-9) + 1e-12
        for k, (lv, e) in enumerate(zip(d["levels"], expected)):
            excess = (np.abs(lv - e) - bound).reshape(-1, 8).max(axis=0)
            assert np.all(excess <= 0), f"{container} level {k}: {dict(zip(IDX, excess))}"


def test_refusal_uses_the_banded_memory_model(tmp_path, monkeypatch):
    """A box bake is refused only when the banded pipeline's own need (the map, what the EXR
    writers hold, a few bands) exceeds the memory available, in one line before any pixel is read;
    the in-memory float64 estimate (the tent filter) is far larger."""
    path = write_image(tmp_path / "big.png", np.zeros((64, 32), np.uint16))
    banded_need = pipeline.memory_need(BakeOptions())(32, 64, 1, 2)
    assert banded_need == banded.memory_need(32, 64, 1, 2, writer_bytes=2 * 64 * 32 * 4 * 2)
    monkeypatch.setattr(inputs, "available_memory", lambda: banded_need - 1)
    with pytest.raises(BadInput,
                       match=r"big\.png: a 32x64 bake needs about .* GiB of memory; .* available"):
        pipeline.bake(path, tmp_path / "out", BakeOptions())
    monkeypatch.setattr(inputs, "available_memory", lambda: banded_need)
    pipeline.bake(path, tmp_path / "out", BakeOptions())
    assert (tmp_path / "out" / "big.lean.json").is_file()


def test_memory_model_of_a_16k_bake_fits_4_gib():
    """The estimate the refusal uses for 16384^2 (16-bit height, EXR half + DDS): under 4 GiB,
    dominated by the map (0.5 GiB): uncompressed EXR and DDS are written in place, while ZIP
    EXR keeps levels 1.. for two textures (1.33 GiB more); docs/benchmarks.md gives the
    measured peaks next to it."""
    need = pipeline.memory_need(BakeOptions())(16384, 16384, 1, 2)
    assert need < 1.5 * 2**30
    zipped = pipeline.memory_need(BakeOptions(exr_compression="zip:1"))(16384, 16384, 1, 2)
    assert abs((zipped - need) - 2 * 16384 * 16384 * 8 / 3) < 2**26  # the two chains' levels 1..
    assert zipped < 4 * 2**30
    assert need < 16384 * 16384 * inputs.BAKE_BYTES_PER_TEXEL / 10


def test_half_rounding_by_bits_is_numpys():
    """banded._to_half (float32 magic-number rounding) gives numpy's float16 for every finite
    |x| < 65520: all patterns of the subnormal range (sampled), around every boundary, and random;
    the error d is numpy's q - x to the bit, and the same without ``out``."""
    def check(x):
        out = np.empty(x.shape, np.float16)
        d = np.empty(x.shape, np.float32)
        banded._to_half(x, out, d)
        q = x.astype(np.float16)
        np.testing.assert_array_equal(out.view(np.uint16), q.view(np.uint16))
        np.testing.assert_array_equal(d.view(np.uint32), (q.astype(np.float32) - x).view(np.uint32))
        d2 = np.empty(x.shape, np.float32)
        banded._to_half(x, None, d2)
        np.testing.assert_array_equal(d2.view(np.uint32), d.view(np.uint32))

    for lo, hi, step in ((0, 0x38800000, 97), (0x38800000 - 8192, 0x38800000 + 8192, 1),
                         (0x33000000 - 512, 0x33000000 + 512, 1), (0x477FE000 - 4096, 0x477FF000, 1),
                         (0x3F7FE000, 0x3F802000, 1)):
        a = np.arange(lo, hi, step, dtype=np.uint32)
        for sign in (0, 0x80000000):
            check((a | np.uint32(sign)).view(np.float32))
    rng = np.random.default_rng(2)
    x = (rng.standard_normal(1 << 18) * 10.0 ** rng.uniform(-12, 4.7, 1 << 18)).astype(np.float32)
    check(x[np.abs(x) < 65520])


@pytest.mark.parametrize("exr_type", ["half", "float"])
def test_band_buffers_are_not_reused_while_sinks_read_them(tmp_path, monkeypatch, rng, exr_type):
    """With slowed sinks the band being made runs as far ahead of the sinks as the pipeline lets
    it: a band buffer (level-0 planes, reducer outputs, working-type copies) reused too early
    would show in the bytes.  Every file is byte-identical to the bake of one thread (whose numpy
    calls take chunks of CHUNK_TEXELS, the two threads' chunks of PARALLEL_CHUNK_TEXELS, both
    splitting each band differently), in float32 and, for EXR float, float64 working types
    (whose sinks read the reducers' buffers)."""
    h, w = 2700, 1000
    path = write_image(tmp_path / "h.png", (rng.random((h, w)) * 65535).astype(np.uint16))
    opts = BakeOptions(height_scale=40.0, formats=("exr", "dds"), exr_type=exr_type)
    assert len(banded._bands(h, w)) > banded.BUFFER_SETS + 1
    rows = banded.band_rows(w)
    assert banded.chunk_rows(w, banded.CHUNK_TEXELS) < banded.chunk_rows(w, banded.PARALLEL_CHUNK_TEXELS) < rows
    assert rows % banded.chunk_rows(w, banded.PARALLEL_CHUNK_TEXELS) != 0   # a short last chunk in every band
    monkeypatch.setenv("LEANBAKE_THREADS", "1")
    pipeline.bake(path, tmp_path / "one", opts)
    real_call = banded._Sink.__call__

    def slow(self, items):
        time.sleep(0.1)
        return real_call(self, items)
    monkeypatch.setattr(banded._Sink, "__call__", slow)
    monkeypatch.setenv("LEANBAKE_THREADS", "2")
    pipeline.bake(path, tmp_path / "slow", opts)
    files = sorted(p.name for p in (tmp_path / "one").iterdir() if not p.name.startswith("."))
    assert len(files) == 5
    for name in files:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "slow" / name).read_bytes(), name


_HALF_FINITE = st.floats(-65519.99609375, 65519.99609375, width=32, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(_HALF_FINITE, min_size=1, max_size=64),
       st.lists(st.integers(0, 0x477FEFFF) | st.integers(0x38000000, 0x38FFFFFF)
                | st.integers(0x32FFFF00, 0x33800100), min_size=0, max_size=64),
       st.booleans())
def test_half_rounding_property(values, patterns, strided):
    """Property: for any finite float32 |x| < 65520 (drawn as values and as bit patterns, dense
    around half's subnormal boundary and its smallest subnormal), _to_half's bits are numpy's
    ``astype(np.float16)`` (the independent reference), with -0, ties and subnormals, written
    through a strided ``out`` as the quantizer does, and d = q - x to the bit."""
    bits = np.array(patterns, np.uint32)
    bits = np.concatenate([bits, bits | np.uint32(0x80000000)])
    x = np.concatenate([np.array(values, np.float32), bits.view(np.float32)])
    x = x[np.abs(x) < 65520]
    out = np.empty((x.size, 4), np.float16)[:, 2] if strided else np.empty(x.size, np.float16)
    d = np.empty(x.size, np.float32)
    banded._to_half(x, out, d)
    with np.errstate(under="ignore"):
        q = x.astype(np.float16)
    np.testing.assert_array_equal(out.view(np.uint16), q.view(np.uint16))
    np.testing.assert_array_equal(d.view(np.uint32), (q.astype(np.float32) - x).view(np.uint32))


def test_band_extremes_are_the_whole_band_reductions():
    """banded.band_extremes (chunk by chunk, no band-sized value planes) gives the bits of the
    whole band's min and max of band_values, in both working types, also where the extreme is
    a zero of either sign (flat bands, -0 and +0 mixed, which fall back to the whole band)."""
    rng = np.random.default_rng(5)
    mixed = rng.standard_normal((2, 64, 512))
    mixed[mixed < 0] = 0.0
    mixed[0, ::3] = -0.0
    flat = np.zeros((2, 70, 333))
    flat[0] = -0.0
    cases = [rng.standard_normal((2, 64, 1000)) * 3, np.abs(rng.standard_normal((2, 130, 700))),
             flat, mixed, rng.standard_normal((2, 3, 1))]
    for dt in (np.float32, np.float64):
        for b in cases:
            lo, hi = banded.band_extremes(b, dt)
            for role, v in banded.band_values(b, dt).items():
                flat_v = v.reshape(4, -1)
                assert lo[role].dtype == dt and hi[role].dtype == dt
                np.testing.assert_array_equal(lo[role].view(np.uint8), flat_v.min(axis=1).view(np.uint8))
                np.testing.assert_array_equal(hi[role].view(np.uint8), flat_v.max(axis=1).view(np.uint8))
