"""Uncompressed KTX 2.0 with a full mip chain: writer, reader and summary.

Written from the Khronos KTX File Format Specification 2.0 and the Khronos
Data Format Specification 1.3 (the DFD).  All integers are little-endian.

File layout, in file order:

* bytes 0-11: identifier ``«KTX 20»\\r\\n\\x1a\\n``
* bytes 12-47: vkFormat, typeSize (bytes of one component: 2 for 16-bit, 4
  for 32-bit formats), pixelWidth, pixelHeight, pixelDepth = 0 (2D),
  layerCount = 0 (not an array), faceCount = 1, levelCount,
  supercompressionScheme = 0 (none)
* bytes 48-79: index: dfdByteOffset, dfdByteLength, kvdByteOffset,
  kvdByteLength (uint32), sgdByteOffset, sgdByteLength (uint64, both 0)
* byte 80 on: the level index, ``levelCount`` entries of (byteOffset,
  byteLength, uncompressedByteLength), uint64 each, **base level first**
* the DFD: dfdTotalSize, then one Khronos basic descriptor block
  (RGBSDA colour model, BT.709 primaries, linear transfer, straight alpha,
  1x1x1x1 texel block, bytesPlane0 = bytes per texel, one 16-byte sample
  per channel: R, G, B, A)
* the key/value data: ``KTXorientation`` = ``rd`` and ``KTXwriter``, sorted
  by key; each entry is uint32 keyAndValueByteLength, key, NUL, value, NUL,
  then zero padding to a multiple of 4
* the mip level data, **smallest level first** (level levelCount-1 first,
  the base level last).  Each level starts at a multiple of
  lcm(texel block size, 4) bytes (the spec's mipPadding, zero bytes); rows
  are tightly packed, channels interleaved.  Level k+1 is max(1, d // 2) of
  level k in each dimension.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leanbake import __version__
from leanbake.errors import BadInput, LeanbakeError
from leanbake.formats import dds

IDENTIFIER = b"\xabKTX 20\xbb\r\n\x1a\n"

#: VkFormat name -> number (Vulkan's VkFormat enum).
VK_FORMATS = {
    "R16G16B16A16_UNORM": 91,
    "R16G16B16A16_SNORM": 92,
    "R16G16B16A16_SFLOAT": 97,
    "R32G32B32A32_SFLOAT": 109,
}
FORMAT_NAMES = {num: name for name, num in VK_FORMATS.items()}
#: VkFormat number -> (little-endian numpy dtype, channel count)
FORMAT_LAYOUT = {
    91: (np.dtype("<u2"), 4),
    92: (np.dtype("<i2"), 4),
    97: (np.dtype("<f2"), 4),
    109: (np.dtype("<f4"), 4),
}

MAX_SIDE = dds.MAX_SIDE  # the same limit as the DDS container, for one room of checks
MAX_LEVELS = 15
HEADER_SIZE = 80
LEVEL_ENTRY = struct.Struct("<QQQ")
_HEADER = struct.Struct("<12s9I4I2Q")  # identifier, 9 header words, index

# Khronos Data Format Specification 1.3, basic descriptor block.
_KHR_DF_VERSION = 2
_KHR_DF_MODEL_RGBSDA = 1
_KHR_DF_PRIMARIES_BT709 = 1
_KHR_DF_TRANSFER_LINEAR = 1
_KHR_DF_FLAG_ALPHA_STRAIGHT = 0
_KHR_DF_CHANNEL_ALPHA = 15
_KHR_DF_SAMPLE_FLOAT, _KHR_DF_SAMPLE_SIGNED = 0x80, 0x40
_FLOAT_ONE, _FLOAT_MINUS_ONE = 0x3F800000, 0xBF800000


def _next_size(w: int, h: int) -> tuple[int, int]:
    return max(1, w // 2), max(1, h // 2)


def _align(n: int, a: int) -> int:
    return (n + a - 1) // a * a


def level_alignment(vk_format: int) -> int:
    """Byte alignment of each level's data: lcm(texel block size, 4).

    Parameters
    ----------
    vk_format : int
        A VkFormat number of :data:`FORMAT_LAYOUT`.

    Returns
    -------
    int
        Bytes.
    """
    dtype, chans = FORMAT_LAYOUT[vk_format]
    return math.lcm(dtype.itemsize * chans, 4)


def dfd_bytes(vk_format: int) -> bytes:
    """The Data Format Descriptor (dfdTotalSize + one basic block) of ``vk_format``.

    Parameters
    ----------
    vk_format : int
        A VkFormat number of :data:`FORMAT_LAYOUT`.

    Returns
    -------
    bytes
        Little-endian DFD: linear transfer, BT.709 primaries, straight alpha,
        one sample per channel.
    """
    dtype, chans = FORMAT_LAYOUT[vk_format]
    bits = dtype.itemsize * 8
    block_size = 24 + 16 * chans
    words = [
        0,  # vendorId 0 (Khronos) | descriptorType 0 (basic) << 17
        _KHR_DF_VERSION | block_size << 16,
        _KHR_DF_MODEL_RGBSDA | _KHR_DF_PRIMARIES_BT709 << 8 | _KHR_DF_TRANSFER_LINEAR << 16
        | _KHR_DF_FLAG_ALPHA_STRAIGHT << 24,
        0,  # texelBlockDimension0..3, each stored as (dimension - 1)
        dtype.itemsize * chans,  # bytesPlane0; bytesPlane1..3 = 0
        0,  # bytesPlane4..7
    ]
    if dtype.kind == "f":
        qualifiers, lower, upper = _KHR_DF_SAMPLE_FLOAT | _KHR_DF_SAMPLE_SIGNED, _FLOAT_MINUS_ONE, _FLOAT_ONE
    elif dtype.kind == "i":
        top = 2 ** (bits - 1) - 1
        qualifiers, lower, upper = _KHR_DF_SAMPLE_SIGNED, (-top) & 0xFFFFFFFF, top
    else:
        qualifiers, lower, upper = 0, 0, 2**bits - 1
    for k in range(chans):
        channel = _KHR_DF_CHANNEL_ALPHA if k == 3 else k
        words += [(k * bits) | (bits - 1) << 16 | (channel | qualifiers) << 24,
                  0,  # samplePosition0..3
                  lower, upper]
    body = struct.pack(f"<{len(words)}I", *words)
    return struct.pack("<I", 4 + len(body)) + body


def kvd_bytes(entries: dict[str, str]) -> bytes:
    """Key/value data: entries sorted by key (as UTF-8 bytes), each padded to 4 bytes.

    Values are written as UTF-8 strings with a terminating NUL, as the spec
    asks of KTXorientation and KTXwriter.

    Parameters
    ----------
    entries : dict
        Key -> string value.

    Returns
    -------
    bytes
    """
    out = b""
    for key in sorted(entries, key=lambda k: k.encode("utf-8")):
        kv = key.encode("utf-8") + b"\0" + entries[key].encode("utf-8") + b"\0"
        entry = struct.pack("<I", len(kv)) + kv
        out += entry + bytes(_align(len(entry), 4) - len(entry))
    return out


def _check_levels(levels: list[np.ndarray], vk_format: int) -> None:
    if vk_format not in FORMAT_LAYOUT:
        raise LeanbakeError(f"KTX2: unsupported VkFormat {vk_format!r}")
    dtype, chans = FORMAT_LAYOUT[vk_format]
    name = FORMAT_NAMES[vk_format]
    if not levels:
        raise LeanbakeError("KTX2: no mip levels given")
    if len(levels) > MAX_LEVELS:
        raise LeanbakeError(f"KTX2: {len(levels)} mip levels, at most {MAX_LEVELS} allowed")
    expect = None
    for k, lv in enumerate(levels):
        if lv.ndim != 3 or lv.shape[2] != chans:
            raise LeanbakeError(f"KTX2: level {k} has shape {lv.shape}, {name} needs (h, w, {chans})")
        if (lv.dtype.kind, lv.dtype.itemsize) != (dtype.kind, dtype.itemsize):
            raise LeanbakeError(f"KTX2: level {k} has dtype {lv.dtype}, {name} needs {dtype}")
        h, w = lv.shape[:2]
        if k == 0 and not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
            raise LeanbakeError(f"KTX2: base level {w}x{h} out of range (1..{MAX_SIDE})")
        if k > 0 and (w, h) != expect:
            raise LeanbakeError(f"KTX2: level {k} is {w}x{h}, expected {expect[0]}x{expect[1]} (max(1, d // 2))")
        if k > 0 and levels[k - 1].shape[:2] == (1, 1):
            raise LeanbakeError(f"KTX2: level {k} follows a 1x1 level; the chain ends at 1x1")
        expect = _next_size(w, h)


def ktx2_bytes(levels: list[np.ndarray], vk_format: int, writer: str | None = None) -> bytes:
    """Encode ``levels`` (each (h, w, C), base level first) as an uncompressed KTX2 file.

    Parameters
    ----------
    levels : list of numpy.ndarray
        The mip chain, base level first, each (h, w, 4) in the format's dtype
        (see FORMAT_LAYOUT); each level is max(1, d // 2) of the one before.
    vk_format : int
        One of VK_FORMATS (91, 92, 97, 109).
    writer : str, optional
        The ``KTXwriter`` value (default: ``leanbake <version>``).

    Returns
    -------
    bytes
        The whole file.  Raises LeanbakeError on any mismatch.
    """
    levels = [np.asarray(lv) for lv in levels]
    _check_levels(levels, vk_format)
    dtype, chans = FORMAT_LAYOUT[vk_format]
    h0, w0 = levels[0].shape[:2]
    n = len(levels)
    dfd = dfd_bytes(vk_format)
    kvd = kvd_bytes({"KTXorientation": "rd", "KTXwriter": writer or f"leanbake {__version__}"})
    dfd_off = HEADER_SIZE + LEVEL_ENTRY.size * n
    kvd_off = dfd_off + len(dfd)
    data_start = kvd_off + len(kvd)
    align = level_alignment(vk_format)
    # Level data from the smallest level to the base level.
    offsets: dict[int, int] = {}
    pos = data_start
    chunks = []
    for k in reversed(range(n)):
        start = _align(pos, align)
        chunks.append(bytes(start - pos))  # mipPadding
        raw = np.ascontiguousarray(levels[k], dtype=dtype).tobytes()
        chunks.append(raw)
        offsets[k] = start
        pos = start + len(raw)
    header = _HEADER.pack(IDENTIFIER, vk_format, dtype.itemsize, w0, h0, 0, 0, 1, n, 0,
                          dfd_off, len(dfd), kvd_off, len(kvd), 0, 0)
    index = b"".join(LEVEL_ENTRY.pack(offsets[k], levels[k].nbytes, levels[k].nbytes) for k in range(n))
    return header + index + dfd + kvd + b"".join(chunks)


def write_ktx2(path, levels: list[np.ndarray], vk_format: int) -> None:
    """Write ``ktx2_bytes(levels, vk_format)`` to ``path`` (a plain, non-atomic write).

    Parameters
    ----------
    path : str or Path
        The file to write.
    levels : list of ndarray
        (h, w, C) stored texels per level, base first, in the format's dtype.
    vk_format : int
        A VkFormat number of :data:`FORMAT_LAYOUT`.

    Returns
    -------
    None
        LeanbakeError on a failed write.
    """
    data = ktx2_bytes(levels, vk_format)
    try:
        Path(path).write_bytes(data)
    except OSError as e:
        raise LeanbakeError(f"{path}: cannot write KTX2: {e.strerror or e}") from None


@dataclass
class Ktx2Image:
    """A parsed KTX2 file: ``levels[k]`` is (h_k, w_k, C) in the format's dtype, base first.

    ``level_index``: (byteOffset, byteLength, uncompressedByteLength) per level,
    base first; ``key_values``: the key/value data, values without their NUL.

    Parameters
    ----------
    width, height : int
        Base-level size in texels.
    vk_format : int
        The VkFormat number.
    format_name : str
        Its name.
    header : dict
        The header fields by name.
    level_index : list of tuple of int
        (byteOffset, byteLength, uncompressedByteLength) per level, base first.
    key_values : dict
        Key -> value (without its NUL).
    levels : list of ndarray
        (h, w, C) stored texels per level, base first.
    """

    width: int
    height: int
    vk_format: int
    format_name: str
    header: dict
    level_index: list
    key_values: dict
    levels: list

    @property
    def mip_count(self) -> int:
        """Levels in the file.

        Returns
        -------
        int
        """
        return len(self.levels)


def read_ktx2(source) -> Ktx2Image:
    """Parse an uncompressed single-image 2D KTX2 from a path or from ``bytes``.

    Raises BadInput("<path>: <problem>") for anything that is not a 2D texture
    in one of VK_FORMATS with its DFD matching the format and every level of
    the declared chain present, in range, and aligned.

    Parameters
    ----------
    source : str, Path or bytes
        The file, or its whole contents.

    Returns
    -------
    Ktx2Image
        With every level, (h, w, C) in the format's dtype.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        label, data = "<bytes>", bytes(source)
    else:
        label = str(source)
        try:
            data = Path(source).read_bytes()
        except OSError as e:
            raise BadInput(f"{label}: cannot read: {e.strerror or e}") from None

    def bad(msg):
        return BadInput(f"{label}: {msg}")

    if data[:12] != IDENTIFIER:
        raise bad("not a KTX2 file (bad identifier)")
    if len(data) < HEADER_SIZE:
        raise bad(f"truncated KTX2 header ({len(data)} bytes, need {HEADER_SIZE})")
    (_, vk, type_size, w, h, depth, layers, faces, n, scheme,
     dfd_off, dfd_len, kvd_off, kvd_len, sgd_off, sgd_len) = _HEADER.unpack_from(data)
    hdr = {"vk_format": vk, "type_size": type_size, "pixel_width": w, "pixel_height": h,
           "pixel_depth": depth, "layer_count": layers, "face_count": faces, "level_count": n,
           "supercompression_scheme": scheme, "dfd_byte_offset": dfd_off, "dfd_byte_length": dfd_len,
           "kvd_byte_offset": kvd_off, "kvd_byte_length": kvd_len,
           "sgd_byte_offset": sgd_off, "sgd_byte_length": sgd_len}
    if vk not in FORMAT_LAYOUT:
        raise bad(f"unsupported VkFormat {vk}; supported: {sorted(FORMAT_NAMES)}")
    dtype, chans = FORMAT_LAYOUT[vk]
    if type_size != dtype.itemsize:
        raise bad(f"typeSize {type_size}, {FORMAT_NAMES[vk]} has {dtype.itemsize}")
    if scheme != 0 or sgd_len:
        raise bad(f"supercompression scheme {scheme}; only uncompressed KTX2 is supported")
    if depth != 0 or layers != 0 or faces != 1 or h == 0:
        raise bad(f"not a single 2D texture (pixelDepth {depth}, layerCount {layers}, faceCount {faces}, "
                  f"pixelHeight {h})")
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise bad(f"size {w}x{h} out of range (1..{MAX_SIDE})")
    full = max(w, h).bit_length()
    if not 1 <= n <= min(full, MAX_LEVELS):
        raise bad(f"levelCount {n} out of range for {w}x{h} (1..{min(full, MAX_LEVELS)}; "
                  "0, 'generate mips', is not accepted)")
    index_end = HEADER_SIZE + LEVEL_ENTRY.size * n
    if len(data) < index_end:
        raise bad(f"truncated level index ({len(data)} bytes, need {index_end})")
    index = [LEVEL_ENTRY.unpack_from(data, HEADER_SIZE + LEVEL_ENTRY.size * k) for k in range(n)]
    if dfd_off != index_end or dfd_off + dfd_len > len(data):
        raise bad(f"DFD at {dfd_off}+{dfd_len}, expected right after the level index at {index_end}")
    if data[dfd_off:dfd_off + dfd_len] != dfd_bytes(vk):
        raise bad(f"the data format descriptor does not describe {FORMAT_NAMES[vk]} as linear RGBA")
    kv = {}
    if kvd_len:
        if kvd_off != dfd_off + dfd_len or kvd_off + kvd_len > len(data):
            raise bad(f"key/value data at {kvd_off}+{kvd_len} out of place")
        pos, end = kvd_off, kvd_off + kvd_len
        while pos < end:
            if pos + 4 > end:
                raise bad("truncated key/value entry")
            (size,) = struct.unpack_from("<I", data, pos)
            entry = data[pos + 4:pos + 4 + size]
            if len(entry) != size or b"\0" not in entry or pos + 4 + size > end:
                raise bad(f"bad key/value entry at byte {pos}")
            key, value = entry.split(b"\0", 1)
            kv[key.decode("utf-8", "replace")] = value.rstrip(b"\0").decode("utf-8", "replace")
            pos += _align(4 + size, 4)
    align = level_alignment(vk)
    levels, lw, lh = [], w, h
    for k, (off, length, ulength) in enumerate(index):
        nbytes = lw * lh * chans * dtype.itemsize
        if length != nbytes or ulength != nbytes:
            raise bad(f"level {k} ({lw}x{lh}) has byteLength {length}/{ulength}, expected {nbytes}")
        if off % align:
            raise bad(f"level {k} starts at byte {off}, not a multiple of {align}")
        if off + nbytes > len(data):
            raise bad(f"truncated: level {k} needs bytes {off}..{off + nbytes}, file has {len(data)}")
        flat = np.frombuffer(data, dtype, lw * lh * chans, off)
        levels.append(flat.reshape(lh, lw, chans).copy())
        lw, lh = _next_size(lw, lh)
    for k in range(1, n):  # smallest level first in the file
        if index[k][0] + index[k][1] > index[k - 1][0]:
            raise bad(f"level {k} data does not come before level {k - 1}'s (smallest level first)")
    return Ktx2Image(w, h, vk, FORMAT_NAMES[vk], hdr, [list(e) for e in index], kv, levels)


def describe(img: Ktx2Image) -> dict:
    """A JSON-serialisable summary of ``img`` for ``leanbake info``.

    Parameters
    ----------
    img : Ktx2Image
        A parsed file.

    Returns
    -------
    dict
        Container, format, dtype, channels, sizes, level index, key/values.
    """
    dtype, chans = FORMAT_LAYOUT[img.vk_format]
    return {
        "container": "ktx2",
        "format": img.format_name,
        "vk_format": img.vk_format,
        "dtype": dtype.str,
        "channels": chans,
        "width": img.width,
        "height": img.height,
        "mip_count": img.mip_count,
        "level_sizes": [[int(lv.shape[1]), int(lv.shape[0])] for lv in img.levels],
        "level_index": img.level_index,
        "key_values": img.key_values,
        "supercompression": img.header["supercompression_scheme"],
    }
