"""Tests for leanbake.formats.dds, checked against the DDS / DDS_HEADER_DXT10 layout as documented
(offsets and constants written out here, not taken from the module)."""

import re
import shutil
import struct
import subprocess

import numpy as np
import pytest

from leanbake.formats import dds
from leanbake.errors import BadInput, LeanbakeError

# Spec values, independent of leanbake.formats.dds.
SPEC = {  # DXGI number -> (dtype, channels)
    2: ("<f4", 4), 10: ("<f2", 4), 11: ("<u2", 4), 13: ("<i2", 4),
    34: ("<f2", 2), 35: ("<u2", 2), 37: ("<i2", 2),
}
NAMES = {2: "R32G32B32A32_FLOAT", 10: "R16G16B16A16_FLOAT", 11: "R16G16B16A16_UNORM",
         13: "R16G16B16A16_SNORM", 34: "R16G16_FLOAT", 35: "R16G16_UNORM", 37: "R16G16_SNORM"}
DDSD_FLAGS = 0x1 | 0x2 | 0x4 | 0x8 | 0x1000 | 0x20000
CAPS_TEXTURE, CAPS_COMPLEX, CAPS_MIPMAP = 0x1000, 0x8, 0x400000


def u32(data, off):
    return struct.unpack_from("<I", data, off)[0]


def sizes(w, h, n=None):
    """Level sizes (w, h), max(1, d // 2) each step, full chain unless n is given."""
    out = [(w, h)]
    while out[-1] != (1, 1) and (n is None or len(out) < n):
        w, h = max(1, w // 2), max(1, h // 2)
        out.append((w, h))
    return out


def make_levels(fmt, w, h, n=None, seed=0):
    dt, c = SPEC[fmt]
    rng = np.random.default_rng(seed)
    out = []
    for lw, lh in sizes(w, h, n):
        if dt.startswith("<f"):
            a = rng.standard_normal((lh, lw, c)).astype(dt)
        else:
            info = np.iinfo(np.dtype(dt))
            a = rng.integers(info.min, info.max, (lh, lw, c), endpoint=True).astype(dt)
        out.append(a)
    return out


@pytest.mark.parametrize("fmt", sorted(SPEC))
@pytest.mark.parametrize("w,h,n", [(16, 8, None), (15, 17, None), (8, 4, 1), (32, 32, 3)])
def test_header_fields_and_layout(fmt, w, h, n):
    levels = make_levels(fmt, w, h, n)
    data = dds.dds_bytes(levels, fmt)
    dt, c = SPEC[fmt]
    bpp = np.dtype(dt).itemsize * c
    nlev = len(levels)
    assert data[0:4] == b"DDS "
    assert u32(data, 4) == 124
    assert u32(data, 8) == 0x2100F == DDSD_FLAGS
    assert (u32(data, 12), u32(data, 16)) == (h, w)
    assert u32(data, 20) == w * bpp
    assert u32(data, 24) == 0
    assert u32(data, 28) == nlev
    assert data[32:76] == bytes(44)  # dwReserved1[11]
    assert (u32(data, 76), u32(data, 80)) == (32, 0x4)
    assert data[84:88] == b"DX10"
    assert data[88:108] == bytes(20)  # bit count + 4 masks
    expect_caps = CAPS_TEXTURE | CAPS_COMPLEX | CAPS_MIPMAP if nlev > 1 else CAPS_TEXTURE
    assert u32(data, 108) == expect_caps == (0x401008 if nlev > 1 else 0x1000)
    assert data[112:128] == bytes(16)  # caps2, caps3, caps4, reserved2
    assert [u32(data, o) for o in (128, 132, 136, 140, 144)] == [fmt, 3, 0, 1, 0]
    level_bytes = [lw * lh * bpp for lw, lh in sizes(w, h, n)]
    assert len(data) == 148 + sum(level_bytes)
    off = 148
    for k, (lv, (lw, lh)) in enumerate(zip(levels, sizes(w, h, n))):
        got = np.frombuffer(data, dt, lw * lh * c, off).reshape(lh, lw, c)
        assert got.tobytes() == lv.tobytes(), f"level {k}"
        off += level_bytes[k]


@pytest.mark.parametrize("fmt", sorted(SPEC))
@pytest.mark.parametrize("w,h", [(16, 16), (64, 8), (15, 17), (1, 9), (9, 1), (1, 1)])
def test_round_trip(tmp_path, fmt, w, h):
    levels = make_levels(fmt, w, h, seed=fmt)
    path = tmp_path / "t.dds"
    dds.write_dds(path, levels, fmt)
    img = dds.read_dds(path)
    assert (img.width, img.height, img.mip_count) == (w, h, len(sizes(w, h)))
    assert (img.dxgi_format, img.format_name) == (fmt, NAMES[fmt])
    assert img.header["dxgi_format"] == fmt and img.header["mip_map_count"] == img.mip_count
    assert [lv.shape[:2] for lv in img.levels] == [(lh, lw) for lw, lh in sizes(w, h)]
    for a, b in zip(levels, img.levels):
        assert b.dtype == np.dtype(SPEC[fmt][0])
        assert a.tobytes() == b.tobytes()
    assert dds.read_dds(path.read_bytes()).levels[-1].tobytes() == levels[-1].tobytes()


def test_odd_chain_sizes():
    img = dds.read_dds(dds.dds_bytes(make_levels(10, 15, 17), 10))
    assert [(lv.shape[1], lv.shape[0]) for lv in img.levels] == [
        (15, 17), (7, 8), (3, 4), (1, 2), (1, 1)]


def test_partial_chain_and_describe():
    import json
    img = dds.read_dds(dds.dds_bytes(make_levels(35, 32, 16, n=2), 35))
    d = dds.describe(img)
    json.dumps(d)
    assert d["format"] == "R16G16_UNORM" and d["dxgi_format"] == 35
    assert (d["width"], d["height"], d["mip_count"]) == (32, 16, 2)
    assert d["level_sizes"] == [[32, 16], [16, 8]]
    assert d["flags"] == "0x2100f" and d["caps"] == "0x401008"


def test_format_table():
    assert dds.DXGI_FORMATS == {v: k for k, v in NAMES.items()}
    assert {k: (v[0].str, v[1]) for k, v in dds.FORMAT_LAYOUT.items()} == SPEC


# ---- writer errors ----

@pytest.mark.parametrize("levels,fmt,pattern", [
    (lambda: [np.zeros((4, 4, 4), "<f4")], 10, "dtype"),
    (lambda: [np.zeros((4, 4, 4), "<u2")], 13, "dtype"),
    (lambda: [np.zeros((4, 4, 3), "<f2")], 10, "shape"),
    (lambda: [np.zeros((4, 4), "<f2")], 34, "shape"),
    (lambda: [np.zeros((8, 8, 4), "<f2"), np.zeros((3, 4, 4), "<f2")], 10, "level 1 is 4x3"),
    (lambda: [np.zeros((8, 8, 4), "<f2"), np.zeros((2, 2, 4), "<f2")], 10, "expected 4x4"),
    (lambda: [np.zeros((2, 2, 4), "<f2"), np.zeros((1, 1, 4), "<f2"),
              np.zeros((1, 1, 4), "<f2")], 10, "level 2"),
    (lambda: [np.zeros((0, 4, 4), "<f2")], 10, "zero"),
    (lambda: [], 10, "no mip levels"),
    (lambda: [np.zeros((1, 16385, 2), "<f2")], 34, "16384"),
    (lambda: [np.zeros((1, 1, 2), "<f2")] * 16, 34, "16 mip levels"),
    (lambda: [np.zeros((1, 1, 4), "<f2")], 99, "DXGI format 99"),
])
def test_writer_rejects(levels, fmt, pattern):
    with pytest.raises(LeanbakeError, match=re.escape(pattern)):
        dds.dds_bytes(levels(), fmt)


# ---- reader errors ----

def fake_header(width=4, height=4, mips=1, fmt=10, fourcc=b"DX10", magic=b"DDS ",
                dim=3, array=1, pf_flags=0x4):
    """A hand-built 148-byte header (no pixel data), following the documented offsets."""
    b = bytearray(148)
    b[0:4] = magic
    struct.pack_into("<7I", b, 4, 124, 0x2100F, height, width, width * 8, 0, mips)
    struct.pack_into("<II4s", b, 76, 32, pf_flags, fourcc)
    struct.pack_into("<I", b, 108, 0x1000)
    struct.pack_into("<5I", b, 128, fmt, dim, 0, array, 0)
    return bytes(b)


GOOD = fake_header() + bytes(4 * 4 * 8)


@pytest.mark.parametrize("data,pattern", [
    (GOOD[:-1], "truncated"),
    (GOOD[:100], "truncated"),
    (GOOD[:140], "truncated"),
    (b"", "not a DDS"),
    (b"PNG " + GOOD[4:], "not a DDS"),
    (fake_header(fourcc=b"DXT5"), "DXT5"),
    (fake_header(pf_flags=0x40, fourcc=b"\0\0\0\0"), "legacy DDS"),
    (fake_header(fmt=71), "DXGI format 71"),
    (fake_header(fmt=28), "DXGI format 28"),
    (fake_header(dim=4), "resourceDimension 4"),
    (fake_header(array=6), "arraySize 6"),
    (fake_header(width=16385), "16385x4"),
    (fake_header(height=16385), "4x16385"),
    (fake_header(width=0), "0x4"),
    (fake_header(mips=4), "mip count 4"),
    (fake_header(width=16, height=16, mips=3) + bytes(16 * 16 * 8 + 8 * 8 * 8), "level 2"),
])
def test_reader_rejects(data, pattern):
    with pytest.raises(BadInput, match=re.escape(pattern)) as ei:
        dds.read_dds(data)
    assert "\n" not in str(ei.value)


def test_reader_names_path(tmp_path):
    p = tmp_path / "broken.dds"
    p.write_bytes(GOOD[:-3])
    with pytest.raises(BadInput, match=r"broken\.dds: truncated"):
        dds.read_dds(p)
    with pytest.raises(BadInput, match="missing.dds: cannot read"):
        dds.read_dds(tmp_path / "missing.dds")


def test_fake_header_is_valid():
    img = dds.read_dds(GOOD)
    assert (img.width, img.height, img.mip_count, img.format_name) == (4, 4, 1, NAMES[10])


# ---- cross-check with NVIDIA Texture Tools (Debian libnvtt-bin) ----

@pytest.mark.skipif(shutil.which("nvddsinfo") is None,
                    reason="nvddsinfo not on PATH (apt-get install libnvtt-bin)")
@pytest.mark.parametrize("fmt,w,h,n", [(10, 15, 17, None), (37, 64, 2, None), (2, 8, 4, 1)])
def test_nvddsinfo_agrees(tmp_path, fmt, w, h, n):
    path = tmp_path / "x.dds"
    dds.write_dds(path, make_levels(fmt, w, h, n), fmt)
    out = subprocess.run(["nvddsinfo", str(path)], capture_output=True, text=True,
                         timeout=10).stdout

    def field(name):
        m = re.search(rf"^\s*{name}:\s*(.+)$", out, re.M)
        assert m, f"nvddsinfo printed no {name!r}:\n{out}"
        return m.group(1).strip()

    assert int(field("Width")) == w and int(field("Height")) == h
    assert int(field("Mipmap count")) == len(sizes(w, h, n))
    assert field("DXGI Format") == f"{fmt} ({NAMES[fmt]})"
    assert field("Resource dimension") == "3 (TEXTURE2D)"
    assert field("FourCC") == "'DX10'"
    assert int(field("Array size")) == 1


def test_reader_never_crashes_on_corruption():
    """Every truncation and many single-word header corruptions give BadInput or a valid image."""
    good = dds.dds_bytes(make_levels(34, 5, 3), 34)
    rng = np.random.default_rng(1)
    cases = [good[:n] for n in range(len(good))]
    for off in range(0, 148, 4):
        for val in (0, 1, 3, 0xFFFFFFFF, int(rng.integers(0, 2**32))):
            b = bytearray(good)
            struct.pack_into("<I", b, off, val)
            cases.append(bytes(b))
    for data in cases:
        try:
            dds.read_dds(data)
        except BadInput as e:
            assert "\n" not in str(e)


@pytest.mark.parametrize("order", ["level0-first", "interleaved", "reversed"])
def test_stream_writer_hashes_the_bytes_of_the_file(tmp_path, order):
    """DdsStreamWriter.sha256 (hashed as rows are written, the out-of-order rest read back) is
    the sha256 of the file's bytes, whatever order the rows come in, and the file is write_dds's."""
    import hashlib

    rng = np.random.default_rng(4)
    levels = [rng.integers(0, 65536, (h, w, 4)).astype(np.uint16)
              for w, h in [(37, 20), (18, 10), (9, 5), (4, 2), (2, 1), (1, 1)]]
    rows = [(k, r0, lv[r0:r0 + 3]) for k, lv in enumerate(levels) for r0 in range(0, lv.shape[0], 3)]
    if order == "interleaved":
        rows.sort(key=lambda x: (x[1], x[0]))
    elif order == "reversed":
        rows.reverse()
    path = tmp_path / "s.dds"
    path.write_bytes(b"stale" * 4000)   # a longer file there before: cut to size
    w = dds.DdsStreamWriter(path, 37, 20, len(levels), 11)
    for k, r0, part in rows:
        w.write_rows(k, r0, part)
    digest = w.sha256()
    w.close()
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    dds.write_dds(tmp_path / "w.dds", levels, 11)
    assert path.read_bytes() == (tmp_path / "w.dds").read_bytes()
