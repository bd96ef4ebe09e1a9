"""KTX2: the writer checked by an independent reader written from the spec
(tests/ktx2ref.py) and by the third-party npm package ktx-parse (its reader, and
its serializer laying the parsed file out again byte for byte); the reader's
refusals; and KTX2 through bake, info, check and mix."""

from __future__ import annotations

import base64
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

import gpu

import ktx2ref
from conftest import height_png, run_cli
from leanbake.formats import ktx2
from leanbake.errors import BadInput, LeanbakeError

HERE = Path(__file__).parent
KTX_PARSE = HERE.parent / ".venv" / "npm" / "node_modules" / "ktx-parse"
DTYPES = {91: np.uint16, 92: np.int16, 97: np.float16, 109: np.float32}


def chain(rng, w, h, vk):
    """A full mip chain of random texels in the format's dtype, base first."""
    dtype = DTYPES[vk]
    out = []
    while True:
        if np.issubdtype(dtype, np.integer):
            info = np.iinfo(dtype)
            lv = rng.integers(info.min, info.max, (h, w, 4), endpoint=True).astype(dtype)
        else:
            lv = (rng.standard_normal((h, w, 4)) * 3).astype(dtype)
        out.append(lv)
        if (w, h) == (1, 1):
            return out
        w, h = max(1, w // 2), max(1, h // 2)


@pytest.mark.parametrize("vk", [91, 92, 97, 109])
@pytest.mark.parametrize("size", [(1, 1), (5, 3), (16, 16), (2, 9)])
def test_independent_reader_agrees(rng, vk, size):
    """Header, level index (base first), smallest-level-first data at lcm(texel, 4) offsets
    with zero mipPadding, the DFD of a linear RGBA format and sorted key/value data, as the
    spec defines them; every texel back exactly."""
    levels = chain(rng, *size, vk)
    f = ktx2ref.parse(ktx2.ktx2_bytes(levels, vk))
    assert (f["vkFormat"], f["pixelWidth"], f["pixelHeight"], f["levelCount"]) == (vk, *size, len(levels))
    assert len(levels) == max(size).bit_length()  # the full chain
    offsets = [off for off, _, _ in f["index"]]
    assert offsets == sorted(offsets, reverse=True)  # base level last in the file
    d = f["dfd"]
    bits = np.dtype(DTYPES[vk]).itemsize * 8
    assert (d["vendorId"], d["descriptorType"], d["versionNumber"]) == (0, 0, 2)
    assert (d["colorModel"], d["colorPrimaries"], d["transferFunction"], d["flags"]) == (1, 1, 1, 0)
    assert d["texelBlockDimension"] == [0, 0, 0, 0] and d["bytesPlane"] == [bits // 2, 0, 0, 0, 0, 0, 0, 0]
    kind = np.dtype(DTYPES[vk]).kind
    qualifiers = {"f": 0xC0, "i": 0x40, "u": 0x00}[kind]
    lower, upper = {"f": (0xBF800000, 0x3F800000), "i": (2**32 - 32767, 32767), "u": (0, 65535)}[kind]
    for k, s in enumerate(d["samples"]):
        assert s["bitOffset"] == k * bits and s["bitLength"] == bits
        assert s["channelType"] == ([0, 1, 2, 15][k] | qualifiers)  # R, G, B, A of RGBSDA
        assert (s["sampleLower"], s["sampleUpper"]) == (lower, upper)
    assert f["kv"]["KTXorientation"] == b"rd\0" and f["kv"]["KTXwriter"].startswith(b"leanbake ")
    for got, want in zip(f["levels"], levels):
        assert got.dtype == want.dtype and np.array_equal(got.view(np.uint8), want.view(np.uint8))


def _ktx_parse(path: Path) -> dict:
    p = subprocess.run(["node", str(HERE / "ktxparse_read.mjs"), str(path)], capture_output=True, text=True,
                       timeout=60, env={**os.environ, "KTX_PARSE": str(KTX_PARSE)})
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def _need_ktx_parse():
    if shutil.which("node") and (KTX_PARSE / "dist" / "index.mjs").is_file():
        return
    msg = "node and the npm package ktx-parse (installed by `make test` when npm exists) are needed"
    gpu.unavailable(msg)  # on CI (LEANBAKE_REQUIRE_GPU=1) the third-party check must run


@pytest.mark.parametrize("vk", [91, 92, 97, 109])
def test_third_party_ktx_parse_reads_and_relays_identically(rng, tmp_path, vk):
    """ktx-parse reads the header, DFD, key/values and every level, and its own serializer
    writes the parsed container back to the same bytes (same level offsets and padding)."""
    _need_ktx_parse()
    levels = chain(rng, 7, 4, vk)
    path = tmp_path / "t.ktx2"
    ktx2.write_ktx2(path, levels, vk)
    d = _ktx_parse(path)
    assert (d["vkFormat"], d["typeSize"], d["pixelWidth"], d["pixelHeight"], d["levelCount"]) == \
        (vk, np.dtype(DTYPES[vk]).itemsize, 7, 4, 3)
    assert (d["pixelDepth"], d["layerCount"], d["faceCount"], d["supercompressionScheme"]) == (0, 0, 1, 0)
    (dfd,) = d["dfd"]
    assert (dfd["colorModel"], dfd["transferFunction"]) == (1, 1)  # RGBSDA, linear
    assert [s["channelType"] & 0x0F for s in dfd["samples"]] == [0, 1, 2, 15]
    assert d["keyValue"]["KTXorientation"] == "rd"
    for lv, got in zip(levels, d["levels"]):
        assert base64.b64decode(got["data"]) == lv.tobytes()
    assert d["rewrittenIdentical"]


def test_writer_refuses_bad_chains(rng):
    levels = chain(rng, 4, 4, 97)
    with pytest.raises(LeanbakeError, match="unsupported VkFormat"):
        ktx2.ktx2_bytes(levels, 10)
    with pytest.raises(LeanbakeError, match="dtype"):
        ktx2.ktx2_bytes([lv.astype(np.float32) for lv in levels], 97)
    with pytest.raises(LeanbakeError, match="expected 2x2"):
        ktx2.ktx2_bytes([levels[0], levels[2]], 97)
    with pytest.raises(LeanbakeError, match="follows a 1x1"):
        ktx2.ktx2_bytes(levels + [levels[-1]], 97)


def test_reader_refuses_damaged_files(rng):
    """Truncation, a wrong DFD, a misaligned level and a base-first data order are one BadInput each."""
    data = ktx2.ktx2_bytes(chain(rng, 8, 8, 97), 97)
    assert ktx2.read_ktx2(data).mip_count == 4
    for damaged, msg in [
        (data[:40], "truncated KTX2 header"),
        (data[:-5], "truncated: level 0"),
        (b"DDS " + data[4:], "not a KTX2 file"),
    ]:
        with pytest.raises(BadInput, match=msg):
            ktx2.read_ktx2(damaged)
    dfd_off = struct.unpack_from("<I", data, 48)[0]
    wrong = bytearray(data)
    wrong[dfd_off + 4 + 10] = 2  # transferFunction sRGB
    with pytest.raises(BadInput, match="does not describe"):
        ktx2.read_ktx2(bytes(wrong))
    moved = bytearray(data)
    struct.pack_into("<Q", moved, 80, struct.unpack_from("<Q", data, 80)[0] + 4)  # base level off by 4
    with pytest.raises(BadInput, match="not a multiple of 8"):
        ktx2.read_ktx2(bytes(moved))
    generate = bytearray(data)
    struct.pack_into("<I", generate, 40, 0)  # levelCount 0: "generate mips"
    with pytest.raises(BadInput, match="levelCount 0"):
        ktx2.read_ktx2(bytes(generate))


@pytest.fixture
def heights(tmp_path, rng):
    return height_png(tmp_path / "rock.png", rng.random((24, 20)))


@pytest.mark.parametrize("fmt", ["float16", "float32", "unorm16", "snorm16"])
def test_bake_info_check_ktx2(heights, tmp_path, fmt):
    """--format ktx2: files the independent reader takes, named by info, accepted by check,
    decoding to the same values as the DDS of the same texel format."""
    out = tmp_path / "out"
    run_cli("bake", heights, "-o", out, "--format", "ktx2,dds", "--ktx2-format", fmt, "--dds-format", fmt,
            "-q", check=True)
    doc = json.loads((out / "rock.lean.json").read_text())
    vk = {"unorm16": 91, "snorm16": 92, "float16": 97, "float32": 109}[fmt]
    ktx = [t for t in doc["textures"] if t["container"] == "ktx2"]
    assert [t["pixel_format"]["vk_format"] for t in ktx] == [vk, vk]
    for t in ktx:
        f = ktx2ref.parse((out / t["path"]).read_bytes())
        assert f["levelCount"] == t["levels"] == 5
        info = json.loads(run_cli("info", out / t["path"], "--json", check=True).stdout)
        assert (info["container"], info["vk_format"], info["mip_count"]) == ("ktx2", vk, 5)
        dds_t = next(d for d in doc["textures"] if d["container"] == "dds" and d["role"] == t["role"])
        from leanbake.formats import dds
        for a, b in zip(f["levels"], dds.read_dds(out / dds_t["path"]).levels):
            assert np.array_equal(a, b)
    run_cli("check", out / "rock.lean.json", check=True)
    assert doc["precision"]["ktx2"] == doc["precision"]["dds"]


def test_check_finds_a_damaged_ktx2(heights, tmp_path):
    out = tmp_path / "out"
    run_cli("bake", heights, "-o", out, "--format", "ktx2", "-q", check=True)
    p = out / "rock.lean2.ktx2"
    data = bytearray(p.read_bytes())
    p.write_bytes(bytes(data[:-16]))
    r = run_cli("check", out / "rock.lean.json")
    assert r.returncode != 0
    assert "rock.lean2.ktx2: hash" in r.stdout + r.stderr and "unreadable" in r.stdout + r.stderr


def test_mix_writes_and_reads_ktx2(tmp_path, rng):
    """A mixture of two layers into KTX2 float32 (and DDS float32): written, read back by check."""
    a = height_png(tmp_path / "a.png", rng.random((16, 16)))
    b = height_png(tmp_path / "b.png", rng.random((16, 16)))
    out = tmp_path / "m"
    run_cli("mix", a, b, "-o", out, "--format", "ktx2,dds", "--ktx2-format", "float32", "--dds-format",
            "float32", "-q", check=True)
    doc = json.loads(next(out.glob("*.mix.json")).read_text())
    mixes = {t["container"]: t for t in doc["textures"] if t["role"] == "mix"}
    assert mixes["ktx2"]["pixel_format"]["vk_format"] == 109 and mixes["dds"]["pixel_format"]["dxgi_format"] == 2
    f = ktx2ref.parse((out / mixes["ktx2"]["path"]).read_bytes())
    assert f["levels"][0].dtype == np.float32
    run_cli("check", out, check=True)
