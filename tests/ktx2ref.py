"""An independent KTX 2.0 reader for the tests, written from the Khronos KTX 2.0
specification (sections 3 "File Structure", 3.9 "Level Index", 3.10 "Data Format
Descriptor", 3.11 "Key/Value Data", 3.14 "Mip Level Array") and the Khronos Data
Format Specification 1.3 (basic descriptor block).  It imports nothing from
leanbake and checks every rule as it goes, raising AssertionError with the rule.
"""

from __future__ import annotations

import math
import struct

import numpy as np

KTX2_IDENTIFIER = bytes([0xAB, 0x4B, 0x54, 0x58, 0x20, 0x32, 0x30, 0xBB, 0x0D, 0x0A, 0x1A, 0x0A])
# VkFormat -> (component numpy dtype, components), from the Vulkan spec's format table.
VK = {91: ("<u2", 4), 92: ("<i2", 4), 97: ("<f2", 4), 109: ("<f4", 4)}


def u32(b, o):
    return struct.unpack_from("<I", b, o)[0]


def u64(b, o):
    return struct.unpack_from("<Q", b, o)[0]


def parse(data: bytes) -> dict:
    """Every field of an uncompressed 2D KTX2, with the spec's rules asserted."""
    assert data[:12] == KTX2_IDENTIFIER, "identifier"
    f = {name: u32(data, 12 + 4 * i) for i, name in enumerate(
        ["vkFormat", "typeSize", "pixelWidth", "pixelHeight", "pixelDepth", "layerCount", "faceCount",
         "levelCount", "supercompressionScheme"])}
    f.update(dfdByteOffset=u32(data, 48), dfdByteLength=u32(data, 52), kvdByteOffset=u32(data, 56),
             kvdByteLength=u32(data, 60), sgdByteOffset=u64(data, 64), sgdByteLength=u64(data, 72))
    dtype, comps = VK[f["vkFormat"]]
    comp_bytes = np.dtype(dtype).itemsize
    texel = comp_bytes * comps
    assert f["typeSize"] == comp_bytes, "typeSize is the size of one component"
    assert f["pixelDepth"] == 0 and f["layerCount"] == 0 and f["faceCount"] == 1, "a plain 2D texture"
    assert f["supercompressionScheme"] == 0 and f["sgdByteOffset"] == 0 and f["sgdByteLength"] == 0
    n = f["levelCount"]
    assert n >= 1
    # 3.9: level index right after the 80-byte header, base level (0) first
    index = [(u64(data, 80 + 24 * k), u64(data, 88 + 24 * k), u64(data, 96 + 24 * k)) for k in range(n)]
    # 3.10: DFD right after the level index, a 4-byte aligned block
    assert f["dfdByteOffset"] == 80 + 24 * n and f["dfdByteOffset"] % 4 == 0
    dfd = data[f["dfdByteOffset"]:f["dfdByteOffset"] + f["dfdByteLength"]]
    assert u32(dfd, 0) == f["dfdByteLength"], "dfdTotalSize == dfdByteLength"
    d = {"vendorId": u32(dfd, 4) & 0x1FFFF, "descriptorType": u32(dfd, 4) >> 17,
         "versionNumber": u32(dfd, 8) & 0xFFFF, "descriptorBlockSize": u32(dfd, 8) >> 16,
         "colorModel": dfd[12], "colorPrimaries": dfd[13], "transferFunction": dfd[14], "flags": dfd[15],
         "texelBlockDimension": list(dfd[16:20]), "bytesPlane": list(dfd[20:28]), "samples": []}
    assert d["descriptorBlockSize"] == 24 + 16 * comps and f["dfdByteLength"] == 4 + d["descriptorBlockSize"]
    for s in range(comps):
        o = 28 + 16 * s
        word = u32(dfd, o)
        d["samples"].append({"bitOffset": word & 0xFFFF, "bitLength": ((word >> 16) & 0xFF) + 1,
                             "channelType": word >> 24, "samplePosition": list(dfd[o + 4:o + 8]),
                             "sampleLower": u32(dfd, o + 8), "sampleUpper": u32(dfd, o + 12)})
    f["dfd"] = d
    # 3.11: key/value data right after the DFD; entries sorted by key, each padded to 4
    kv, keys = {}, []
    if f["kvdByteLength"]:
        assert f["kvdByteOffset"] == f["dfdByteOffset"] + f["dfdByteLength"]
        pos, end = f["kvdByteOffset"], f["kvdByteOffset"] + f["kvdByteLength"]
        while pos < end:
            size = u32(data, pos)
            kvb = data[pos + 4:pos + 4 + size]
            key, value = kvb.split(b"\0", 1)
            keys.append(key)
            kv[key.decode()] = value
            pad = (-(4 + size)) % 4
            assert data[pos + 4 + size:pos + 4 + size + pad] == bytes(pad), "valuePadding is zero"
            pos += 4 + size + pad
        assert pos == end and keys == sorted(keys), "key/value entries sorted by key bytes"
    f["kv"] = kv
    # 3.14: mip level array, smallest level first; each level aligned to lcm(texel, 4)
    align = math.lcm(texel, 4)
    first = f["kvdByteOffset"] + f["kvdByteLength"] if f["kvdByteLength"] else f["dfdByteOffset"] + f["dfdByteLength"]
    expected = first
    levels, sizes = [], []
    w, h = f["pixelWidth"], f["pixelHeight"]
    for k in range(n):
        sizes.append((w, h))
        w, h = max(1, w >> 1), max(1, h >> 1)
    for k in reversed(range(n)):
        off, length, ulength = index[k]
        expected = (expected + align - 1) // align * align
        assert off == expected, f"level {k} at {off}, expected {expected} (lcm alignment, no gaps)"
        w, h = sizes[k]
        assert length == ulength == w * h * texel, f"level {k} byteLength"
        expected = off + length
    assert expected == len(data), "the last level (the base) ends the file"
    # every mipPadding byte is zero: the bytes between consecutive levels
    pos = first
    for k in reversed(range(n)):
        off, length, _ = index[k]
        assert data[pos:off] == bytes(off - pos), f"mipPadding before level {k} is zero"
        w, h = sizes[k]
        levels.append((k, np.frombuffer(data, dtype, w * h * comps, off).reshape(h, w, comps)))
        pos = off + length
    f["index"] = index
    f["levels"] = [lv for _, lv in sorted(levels, key=lambda t: t[0])]
    return f
