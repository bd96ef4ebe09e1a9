"""EXR outputs against the OpenEXR format: header read with the OpenEXR bindings,
levels with OpenImageIO, level 0 cross-read by both; and the baked DDS read at the
documented byte offsets agrees with the package reader and with the manifest."""

from __future__ import annotations

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from conftest import height_png
from leanbake.core import pipeline
from leanbake.formats import dds
from leanbake.formats import exr, exr_raw
from leanbake.options import BakeOptions
from leanref import level_sizes, read_dds_raw, read_exr0_openexr, read_exr_levels_oiio


@pytest.fixture
def baked(tmp_path, rng, request):
    """Bake a random w x h height map with the requested options; return (outdir, doc)."""
    (w, h), opts = request.param
    src = height_png(tmp_path / "h.png", rng.random((h, w)))
    doc = pipeline.bake(src, tmp_path / "out", BakeOptions(height_scale=2.0, **opts))
    return tmp_path / "out", doc


SIZE_CASES = [(16, 16), (64, 4), (15, 17), (1, 9), (9, 1), (1, 1), (100, 37)]


COMPRESSION_CASES = [(s, {"exr_type": t, "exr_compression": exr.COMPRESSIONS[(i + j) % 3]})
                     for i, s in enumerate(SIZE_CASES) for j, t in enumerate(("half", "float"))]
#: --exr-compression -> (OpenEXR bindings constant, OpenImageIO's name)
COMPRESSION_HEADER = {"none": (OpenEXR.NO_COMPRESSION, "none"), "zip:1": (OpenEXR.ZIP_COMPRESSION, "zip"),
                      "zip": (OpenEXR.ZIP_COMPRESSION, "zip")}


@pytest.mark.parametrize("baked", COMPRESSION_CASES, indirect=True,
                         ids=lambda p: f"{p[0][0]}x{p[0][1]}-{p[1]['exr_type']}-{p[1]['exr_compression']}")
def test_exr_header_levels_and_level0(baked):
    """Tiled MIPMAP_LEVELS ROUND_DOWN, the chosen lossless compression, RGBA, the full chain of
    max(1, d//2) sizes, and level 0 identical through the OpenEXR bindings and OpenImageIO."""
    outdir, doc = baked
    w, h = doc["source"]["width"], doc["source"]["height"]
    pixel = {"half": np.float16, "float": np.float32}[doc["options"]["exr_type"]]
    for role in ("lean1", "lean2"):
        path = outdir / f"h.{role}.exr"
        header, level0 = read_exr0_openexr(path)
        assert header["type"] == OpenEXR.tiledimage
        compression, oiio_name = COMPRESSION_HEADER[doc["options"]["exr_compression"]]
        assert header["compression"] == compression
        tiles = header["tiles"]
        assert tiles.mode == OpenEXR.MIPMAP_LEVELS
        assert tiles.roundingMode == OpenEXR.ROUND_DOWN
        assert sorted(c.name for c in header["channels"]) == ["A", "B", "G", "R"]
        assert level0.dtype == pixel and level0.shape == (h, w, 4)

        levels = read_exr_levels_oiio(path)
        assert [(lv.shape[1], lv.shape[0]) for lv in levels] == level_sizes(w, h)
        assert len(levels) == int(np.floor(np.log2(max(w, h)))) + 1
        assert all(lv.dtype == pixel for lv in levels)
        assert np.array_equal(levels[0], level0)
        ours = exr.read_exr(path)
        assert all(np.array_equal(a, b) for a, b in zip(ours.levels, levels))
        assert (ours.tiled, ours.compression, ours.rounding) == (True, oiio_name, "down")


@pytest.mark.parametrize("baked", [((15, 17), {"dds_format": f}) for f in ("unorm16", "snorm16", "float16")],
                         indirect=True, ids=lambda p: p[1]["dds_format"])
def test_baked_dds_by_offset_matches_reader_and_manifest(baked):
    """The baked DDS parsed at the documented offsets: DXGI number of --dds-format, the full
    mip chain with nothing trailing, and the same texels as leanbake's reader."""
    outdir, doc = baked
    dxgi = {"unorm16": 11, "snorm16": 13, "float16": 10}[doc["options"]["dds_format"]]
    for tex in (t for t in doc["textures"] if t["container"] == "dds"):
        hdr, levels = read_dds_raw(outdir / tex["path"])
        assert (hdr["magic"], hdr["fourcc"], hdr["dxgi"], hdr["dimension"]) == (b"DDS ", b"DX10", dxgi, 3)
        assert (hdr["width"], hdr["height"], hdr["mips"]) == (15, 17, 5) == (tex["width"], tex["height"],
                                                                           tex["levels"])
        assert hdr["trailing_bytes"] == 0
        assert tex["pixel_format"]["dxgi_format"] == dxgi
        ours = dds.read_dds(outdir / tex["path"])
        assert all(np.array_equal(a, b) for a, b in zip(ours.levels, levels))


def test_exr_roundtrip_is_exact(tmp_path, rng):
    """write_exr stores half/float values bit for bit, at every level, with RGBA names."""
    for pixel, dt in (("half", np.float16), ("float", np.float32)):
        levels = [rng.standard_normal((h, w, 4)).astype(dt) for w, h in level_sizes(13, 6)]
        path = str(tmp_path / f"x_{pixel}.exr")
        exr.write_exr(path, levels, ("R", "G", "B", "A"), pixel)
        back = read_exr_levels_oiio(path)
        assert len(back) == len(levels)
        assert all(np.array_equal(a, b) for a, b in zip(levels, back))
        assert np.array_equal(read_exr0_openexr(path)[1], levels[0])


RAW_SHAPES = [(15, 17), (64, 4), (1, 9), (9, 1), (1, 1), (100, 37), (130, 65), (64, 128)]


def _write_in_pieces(writer, levels, rng, planes: bool = False):
    """Every level's rows in ragged pieces, the levels interleaved (as the banded pipeline does);
    with ``planes`` each piece goes, at random, as texels (write_rows) or as channel planes
    (write_planes)."""
    at = [0] * len(levels)
    while any(a < lv.shape[0] for a, lv in zip(at, levels)):
        k = int(rng.choice([i for i, lv in enumerate(levels) if at[i] < lv.shape[0]]))
        n = int(rng.integers(1, 80))
        piece = levels[k][at[k]:at[k] + n]
        if planes and rng.random() < 0.5:
            writer.write_planes(k, at[k], np.ascontiguousarray(np.moveaxis(piece, -1, 0)))
        else:
            writer.write_rows(k, at[k], piece)
        at[k] += piece.shape[0]


@pytest.mark.parametrize("w, h", RAW_SHAPES)
@pytest.mark.parametrize("names, pixel", [(("R", "G", "B", "A"), "half"), (("Y",), "float"),
                                          (("N.x", "N.y", "N.z", "M.xy"), "half")])
@pytest.mark.parametrize("planes", [False, True])
def test_uncompressed_writer_gives_the_bytes_of_openimageio(tmp_path, rng, w, h, names, pixel, planes):
    """The direct uncompressed writer: byte for byte the file OpenImageIO writes for the same chain
    (partial edge tiles, 1 and 4 channels, stored in the given, reversed or another order, half
    and float), whatever the order of the pieces and whether they come as texels or as channel
    planes, its sha256 that of the file, and every level read back by OpenImageIO and by the
    OpenEXR bindings."""
    import hashlib
    dt = exr.PIXEL_TYPES[pixel][1]
    levels = [rng.standard_normal((lh, lw, len(names))).astype(dt) for lw, lh in level_sizes(w, h)]
    attrs = {"leanbake:semantics": "a,b"}
    ref = exr.ExrStreamWriter(tmp_path / "oiio.exr", w, h, len(levels), names, pixel, "clamp", attrs, "none")
    for k, lv in enumerate(levels):
        ref.write_rows(k, 0, lv)
    ref.close()
    (tmp_path / "ours.exr").write_bytes(b"stale" * 40000)   # a longer file there before: cut to size
    ours = exr.open_stream(tmp_path / "ours.exr", w, h, len(levels), names, pixel, "clamp", attrs, "none")
    assert isinstance(ours, exr_raw.RawExrStream)
    _write_in_pieces(ours, levels, rng, planes)
    digest = ours.sha256()
    ours.close()
    data = (tmp_path / "ours.exr").read_bytes()
    assert data == (tmp_path / "oiio.exr").read_bytes()
    assert digest == hashlib.sha256(data).hexdigest()
    back = read_exr_levels_oiio(tmp_path / "ours.exr")
    inp = oiio.ImageInput.open(str(tmp_path / "ours.exr"))
    order = [names.index(n) for n in inp.spec().channelnames]   # OpenImageIO's channel order
    inp.close()
    assert all(np.array_equal(a[..., order], b) for a, b in zip(levels, back)) and len(back) == len(levels)
    with OpenEXR.File(str(tmp_path / "ours.exr")) as f:
        part = f.parts[0]
        assert part.header["tiles"].mode == OpenEXR.MIPMAP_LEVELS
        if names == ("Y",):
            assert np.array_equal(np.array(part.channels["Y"].pixels), levels[0][..., 0])


@pytest.mark.parametrize("w, h", [(100, 37), (1, 9), (64, 64)])
def test_uncompressed_single_level_is_one_level(tmp_path, rng, w, h):
    """One level of a larger image is a ONE_LEVEL file (a MIPMAP file would lack levels), read back
    by both readers; OpenImageIO's own ONE_LEVEL file differs only by its ``openexr:levelmode`` hint."""
    level = rng.standard_normal((h, w, 1)).astype(np.float32)
    ours = exr.open_stream(tmp_path / "one.exr", w, h, 1, ("Y",), "float", compression="none")
    _write_in_pieces(ours, [level], rng)
    ours.close()
    with OpenEXR.File(str(tmp_path / "one.exr")) as f:
        part = f.parts[0]
        assert part.header["tiles"].mode == OpenEXR.ONE_LEVEL
        assert np.array_equal(np.array(part.channels["Y"].pixels), level[..., 0])
    back = read_exr_levels_oiio(tmp_path / "one.exr")
    assert len(back) == 1 and np.array_equal(back[0], level)


def test_uncompressed_writer_refuses_bad_rows_and_incomplete_levels(tmp_path):
    """Rows out of order, of the wrong shape or type, or a level left short: one OutputError line."""
    from leanbake.errors import OutputError
    w = exr.open_stream(tmp_path / "x.exr", 8, 8, 4, ("R", "G", "B", "A"), "half", compression="none")
    with pytest.raises(OutputError, match="out of order"):
        w.write_rows(0, 4, np.zeros((4, 8, 4), np.float16))
    with pytest.raises(OutputError, match="do not fit"):
        w.write_rows(0, 0, np.zeros((4, 8, 4), np.float32))
    w.write_rows(0, 0, np.zeros((8, 8, 4), np.float16))
    with pytest.raises(OutputError, match="level 1 incomplete"):
        w.close()
    with pytest.raises(ValueError, match="neither one level nor the whole chain"):
        exr.open_stream(tmp_path / "y.exr", 8, 8, 2, ("R",), "half", compression="none")


def test_stream_writers_never_follow_a_symlink_at_their_path(tmp_path):
    """A symlink where a staged texture should be (planted after staging) is refused in one
    OutputError/LeanbakeError line; the file it points to, outside the output, is untouched."""
    from leanbake.errors import LeanbakeError
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"precious")
    for name, open_writer in [("t.exr", lambda p: exr.open_stream(p, 8, 8, 4, ("R", "G", "B", "A"), "half",
                                                                   compression="none")),
                              ("t.dds", lambda p: dds.DdsStreamWriter(p, 8, 8, 4, 11))]:
        link = tmp_path / name
        link.symlink_to(outside)
        with pytest.raises(LeanbakeError, match="cannot write"):
            open_writer(link)
        assert outside.read_bytes() == b"precious"
