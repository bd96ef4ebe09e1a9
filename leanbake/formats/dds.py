"""Uncompressed DX10 DDS with a mip chain: writer, reader and summary.

File layout (all integers little-endian uint32):

* bytes 0-3: magic ``b"DDS "``
* bytes 4-127: DDS_HEADER (124 bytes): dwSize=124, dwFlags=0x2100F
  (CAPS|HEIGHT|WIDTH|PITCH|PIXELFORMAT|MIPMAPCOUNT), dwHeight, dwWidth,
  dwPitchOrLinearSize = width * bytes per pixel, dwDepth=0, dwMipMapCount = levels,
  dwReserved1[11]=0, then DDS_PIXELFORMAT at byte 76 (dwSize=32, dwFlags=0x4 FOURCC,
  dwFourCC=b"DX10", dwRGBBitCount and the four masks 0), dwCaps at byte 108
  (0x401008 COMPLEX|TEXTURE|MIPMAP with more than one level, else 0x1000),
  dwCaps2, dwCaps3, dwCaps4, dwReserved2 = 0
* bytes 128-147: DDS_HEADER_DXT10: dxgiFormat, resourceDimension=3 (TEXTURE2D),
  miscFlag=0, arraySize=1, miscFlags2=0
* byte 148 on: the levels, largest first, each (h, w, C) with rows tightly packed,
  channels interleaved, little-endian.  Level k+1 is max(1, d // 2) of level k in
  each dimension.
"""

from __future__ import annotations

import hashlib
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leanbake.errors import BadInput, LeanbakeError
from leanbake.fileio import finish_sha256, open_regular, pwrite_all

DXGI_FORMATS = {
    "R32G32B32A32_FLOAT": 2,
    "R16G16B16A16_FLOAT": 10,
    "R16G16B16A16_UNORM": 11,
    "R16G16B16A16_SNORM": 13,
    "R16G16_FLOAT": 34,
    "R16G16_UNORM": 35,
    "R16G16_SNORM": 37,
}
FORMAT_NAMES = {num: name for name, num in DXGI_FORMATS.items()}
# DXGI format number -> (little-endian numpy dtype, channel count)
FORMAT_LAYOUT = {
    2: (np.dtype("<f4"), 4),
    10: (np.dtype("<f2"), 4),
    11: (np.dtype("<u2"), 4),
    13: (np.dtype("<i2"), 4),
    34: (np.dtype("<f2"), 2),
    35: (np.dtype("<u2"), 2),
    37: (np.dtype("<i2"), 2),
}

MAX_SIDE = 16384  # DirectXTex's default limit
MAX_LEVELS = 15  # a full chain for 16384
DATA_OFFSET = 148
_FLAGS = 0x1 | 0x2 | 0x4 | 0x8 | 0x1000 | 0x20000  # = 0x2100F
_CAPS_TEXTURE, _CAPS_MIPMAPPED = 0x1000, 0x401008
_DDPF_FOURCC = 0x4
_DIM_TEXTURE2D = 3

# Every uint32 field of the 144 bytes after the magic, in file order.
_FIELDS = (
    ["size", "flags", "height", "width", "pitch_or_linear_size", "depth", "mip_map_count"]
    + [f"reserved1_{i}" for i in range(11)]
    + ["pf_size", "pf_flags", "pf_fourcc", "pf_rgb_bit_count",
       "pf_r_mask", "pf_g_mask", "pf_b_mask", "pf_a_mask"]
    + ["caps", "caps2", "caps3", "caps4", "reserved2"]
    + ["dxgi_format", "resource_dimension", "misc_flag", "array_size", "misc_flags2"]
)
_HEADER = struct.Struct("<4s" + "I" * len(_FIELDS))  # 148 bytes
_FOURCC_DX10 = struct.unpack("<I", b"DX10")[0]


def _next_size(w: int, h: int) -> tuple[int, int]:
    return max(1, w // 2), max(1, h // 2)


def dds_bytes(levels: list[np.ndarray], dxgi_format: int) -> bytes:
    """Encode ``levels`` (each (h, w, C), largest first) as a DX10 DDS file.

    Arrays must already hold the format's dtype and channel count (see FORMAT_LAYOUT);
    the chain may stop before 1x1 but must start at the base level.
    Raises LeanbakeError on any mismatch.

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) stored texels per level, each max(1, d // 2) of the one before.
    dxgi_format : int
        A DXGI format number of :data:`FORMAT_LAYOUT`.

    Returns
    -------
    bytes
        The whole file: the 148-byte header, then the levels tightly packed.
    """
    if dxgi_format not in FORMAT_LAYOUT:
        raise LeanbakeError(f"DDS: unsupported DXGI format {dxgi_format!r}")
    dtype, chans = FORMAT_LAYOUT[dxgi_format]
    name = FORMAT_NAMES[dxgi_format]
    levels = [np.asarray(lv) for lv in levels]
    if not levels:
        raise LeanbakeError("DDS: no mip levels given")
    if len(levels) > MAX_LEVELS:
        raise LeanbakeError(f"DDS: {len(levels)} mip levels, at most {MAX_LEVELS} allowed")
    prev = expect = None
    for k, lv in enumerate(levels):
        if lv.ndim != 3 or lv.shape[2] != chans:
            raise LeanbakeError(
                f"DDS: level {k} has shape {lv.shape}, {name} needs (h, w, {chans})")
        if (lv.dtype.kind, lv.dtype.itemsize) != (dtype.kind, dtype.itemsize):
            raise LeanbakeError(f"DDS: level {k} has dtype {lv.dtype}, {name} needs {dtype}")
        h, w = lv.shape[:2]
        if k == 0:
            if h < 1 or w < 1:
                raise LeanbakeError(f"DDS: zero-sized base level {w}x{h}")
            if h > MAX_SIDE or w > MAX_SIDE:
                raise LeanbakeError(f"DDS: base level {w}x{h} has a side over {MAX_SIDE}")
        elif prev == (1, 1):
            raise LeanbakeError(f"DDS: level {k} follows a 1x1 level; the chain ends at 1x1")
        elif (w, h) != expect:
            raise LeanbakeError(
                f"DDS: level {k} is {w}x{h}, expected {expect[0]}x{expect[1]} (max(1, d // 2))")
        prev, expect = (w, h), _next_size(w, h)
    h0, w0 = levels[0].shape[:2]
    parts = [header_bytes(w0, h0, len(levels), dxgi_format)]
    parts += [np.ascontiguousarray(lv, dtype=dtype).tobytes() for lv in levels]
    return b"".join(parts)


def header_bytes(width: int, height: int, levels: int, dxgi_format: int) -> bytes:
    """The 148 bytes before the pixel data: magic, DDS_HEADER and DDS_HEADER_DXT10.

    Parameters
    ----------
    width, height : int
        Base-level size in texels.
    levels : int
        Mip levels in the file.
    dxgi_format : int
        A DXGI format number of :data:`FORMAT_LAYOUT`.

    Returns
    -------
    bytes
        148 bytes, little-endian.
    """
    dtype, chans = FORMAT_LAYOUT[dxgi_format]
    hdr = dict.fromkeys(_FIELDS, 0)
    hdr.update(size=124, flags=_FLAGS, height=height, width=width, mip_map_count=levels,
               pitch_or_linear_size=width * chans * dtype.itemsize,
               pf_size=32, pf_flags=_DDPF_FOURCC, pf_fourcc=_FOURCC_DX10,
               caps=_CAPS_MIPMAPPED if levels > 1 else _CAPS_TEXTURE,
               dxgi_format=dxgi_format, resource_dimension=_DIM_TEXTURE2D, array_size=1)
    return _HEADER.pack(b"DDS ", *(hdr[f] for f in _FIELDS))


class DdsStreamWriter:
    """Writes a DX10 DDS mip chain band by band, in any order, at the documented offsets.

    The file gets the same bytes as :func:`write_dds` of the whole chain:
    the header, then each level (largest first, rows tightly packed).
    :meth:`write_rows` puts rows ``r0 ..`` of one level in place with
    ``pwrite``, so no level has to be held in memory.  ``levels``: the
    number of levels of the full ROUND_DOWN chain to write.

    Parameters
    ----------
    path : str or Path
        The file to write (mode 0600 when created), cut or grown to the file's size.
    width, height : int
        Base-level size, 1..MAX_SIDE texels.
    levels : int
        Mip levels, at most :data:`MAX_LEVELS`.
    dxgi_format : int
        A DXGI format number of :data:`FORMAT_LAYOUT`.
    """

    def __init__(self, path, width: int, height: int, levels: int, dxgi_format: int) -> None:
        if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
            raise LeanbakeError(f"DDS: base level {width}x{height} has a side outside 1..{MAX_SIDE}")
        if levels > MAX_LEVELS:
            raise LeanbakeError(f"DDS: {levels} mip levels, at most {MAX_LEVELS} allowed")
        self.path = str(path)
        self.dtype, self.channels = FORMAT_LAYOUT[dxgi_format]
        texel = self.channels * self.dtype.itemsize
        self.sizes, self.offsets, off, w, h = [], [], DATA_OFFSET, width, height
        for _ in range(levels):
            self.sizes.append((w, h))
            self.offsets.append(off)
            off += w * h * texel
            w, h = _next_size(w, h)
        self.size = off
        header = header_bytes(width, height, levels, dxgi_format)
        # sha256 of the bytes in file order, as they are written: the header and every row
        # that continues the hashed prefix (level 0 arrives in order); the rest is read back
        self._sha, self._hashed = hashlib.sha256(header), len(header)
        try:
            # no O_TRUNC: truncating the staged file to zero makes ext4 flush it on close
            # (auto_da_alloc); the exact size is set below and every byte is written
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
            pwrite_all(self._fd, header, 0)
            os.ftruncate(self._fd, off)
        except OSError as e:
            self.close()
            raise LeanbakeError(f"{self.path}: cannot write DDS: {e.strerror or e}") from None

    def write_rows(self, level: int, r0: int, rows: np.ndarray) -> None:
        """Rows r0 .. r0 + n of ``level``: (n, w, C) in the format's dtype and channel count.

        Parameters
        ----------
        level : int
            Mip level, 0 the largest.
        r0 : int
            First row of the band.
        rows : ndarray
            (n, w, C) in the format's dtype.

        Returns
        -------
        None
            LeanbakeError when the rows do not fit the level or cannot be written.
        """
        w, h = self.sizes[level]
        if rows.shape[1:] != (w, self.channels) or r0 + rows.shape[0] > h or rows.dtype != self.dtype:
            raise LeanbakeError(f"DDS: rows {rows.shape} {rows.dtype} at {r0} do not fit level {level} "
                                f"({w}x{h}, {self.channels} x {self.dtype})")
        data = memoryview(np.ascontiguousarray(rows)).cast("B")
        off = self.offsets[level] + r0 * w * self.channels * self.dtype.itemsize
        if off == self._hashed:
            self._sha.update(data)
            self._hashed += len(data)
        try:
            pwrite_all(self._fd, data, off)
        except OSError as e:
            raise LeanbakeError(f"{self.path}: cannot write DDS: {e.strerror or e}") from None

    def sha256(self) -> str:
        """Hex sha256 of the whole file: the bytes hashed as they were written, then the rest
        (the smaller levels, written out of file order) read back.  Call before :meth:`close`.

        Returns
        -------
        str
            64 lowercase hex digits; LeanbakeError when the file cannot be read back.
        """
        try:
            return finish_sha256(self._fd, self._sha, self._hashed, self.size)
        except OSError as e:
            raise LeanbakeError(f"{self.path}: cannot read DDS back: {e.strerror or e}") from None

    def close(self) -> None:
        """Close the file (also :meth:`abort`; safe to call twice).

        Returns
        -------
        None
        """
        fd, self._fd = getattr(self, "_fd", None), None
        if fd is not None:
            os.close(fd)

    abort = close


def write_dds(path, levels: list[np.ndarray], dxgi_format: int) -> None:
    """Write ``dds_bytes(levels, dxgi_format)`` to ``path`` (a plain, non-atomic write).

    Parameters
    ----------
    path : str or Path
        The file to write.
    levels, dxgi_format
        As for :func:`dds_bytes`.

    Returns
    -------
    None
    """
    data = dds_bytes(levels, dxgi_format)
    try:
        Path(path).write_bytes(data)
    except OSError as e:
        raise LeanbakeError(f"{path}: cannot write DDS: {e.strerror or e}") from None


@dataclass
class DdsImage:
    """A parsed DDS file: ``levels[k]`` is (h_k, w_k, C) in the format's dtype.

    ``level_sizes[k]`` is level k's (width, height); ``levels`` is empty when
    only the header was read (:func:`read_dds_header`).

    Parameters
    ----------
    width, height : int
        Base-level size in texels.
    mip_count : int
        Levels declared in the header.
    dxgi_format : int
        The DXGI format number.
    format_name : str
        Its name (``R16G16B16A16_UNORM`` ...).
    header : dict
        The header fields by name.
    levels : list of ndarray
        (h, w, C) stored texels per level.
    level_sizes : list of (int, int)
        (width, height) per level.
    """

    width: int
    height: int
    mip_count: int
    dxgi_format: int
    format_name: str
    header: dict
    levels: list
    level_sizes: list = field(default_factory=list)

    @property
    def dtype(self) -> np.dtype:
        """The format's numpy dtype (little-endian).

        Returns
        -------
        numpy.dtype
        """
        return FORMAT_LAYOUT[self.dxgi_format][0]

    @property
    def channels(self) -> int:
        """Channels per texel of the format.

        Returns
        -------
        int
        """
        return FORMAT_LAYOUT[self.dxgi_format][1]

    def level_offset(self, k: int) -> int:
        """Byte offset of level ``k``'s first texel in the file.

        Parameters
        ----------
        k : int
            Mip level.

        Returns
        -------
        int
            Bytes from the start of the file.
        """
        texel = self.channels * self.dtype.itemsize
        return DATA_OFFSET + sum(w * h * texel for w, h in self.level_sizes[:k])


def parse_header(head: bytes, file_size: int, label: str = "<bytes>") -> DdsImage:
    """Validate a DDS header against the file's size, without reading any texel.

    Parameters
    ----------
    head : bytes
        The file's first bytes (at least :data:`DATA_OFFSET` of them when
        the file has that many).
    file_size : int
        The whole file's size in bytes: every declared level must fit.
    label : str
        The file's name for messages.

    Returns
    -------
    DdsImage
        With ``levels`` empty and ``level_sizes`` filled in.

    Raises
    ------
    BadInput
        ``"<label>: <problem>"`` for anything that is not a single 2D texture
        in one of DXGI_FORMATS with all of its declared levels present.
    """
    def bad(msg):
        return BadInput(f"{label}: {msg}")

    if head[:4] != b"DDS ":
        raise bad("not a DDS file (magic is not 'DDS ')")
    if file_size < 128:
        raise bad(f"truncated DDS header ({file_size} bytes, need 128)")
    magic, *vals = _HEADER.unpack_from(bytes(head[:DATA_OFFSET]) + bytes(max(0, DATA_OFFSET - len(head))))
    hdr = {"magic": magic.decode("latin-1"), **dict(zip(_FIELDS, vals))}
    if hdr["size"] != 124 or hdr["pf_size"] != 32:
        raise bad(f"bad header sizes (dwSize {hdr['size']}, ddspf.dwSize {hdr['pf_size']})")
    if not hdr["pf_flags"] & _DDPF_FOURCC:
        raise bad(f"legacy DDS without a DX10 header (ddspf.dwFlags {hdr['pf_flags']:#x}); "
                  "only uncompressed DX10 DDS is supported")
    if hdr["pf_fourcc"] != _FOURCC_DX10:
        fourcc = struct.pack("<I", hdr["pf_fourcc"]).decode("latin-1")
        raise bad(f"fourCC is {fourcc!r}, not 'DX10'; only uncompressed DX10 DDS is supported")
    if file_size < DATA_OFFSET:
        raise bad(f"truncated DX10 header ({file_size} bytes, need {DATA_OFFSET})")
    fmt = hdr["dxgi_format"]
    if fmt not in FORMAT_LAYOUT:
        raise bad(f"unsupported DXGI format {fmt}; supported: {sorted(FORMAT_NAMES)}")
    single_2d = hdr["resource_dimension"] == _DIM_TEXTURE2D and hdr["array_size"] == 1
    if not single_2d or hdr["misc_flag"] & 0x4:  # 0x4 = TEXTURECUBE
        raise bad(f"not a single 2D texture (resourceDimension {hdr['resource_dimension']}, "
                  f"arraySize {hdr['array_size']}, miscFlag {hdr['misc_flag']:#x})")
    w, h = hdr["width"], hdr["height"]
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise bad(f"size {w}x{h} out of range (1..{MAX_SIDE})")
    n = hdr["mip_map_count"] or 1  # 0 means no mip chain in practice
    full = max(w, h).bit_length()
    if n > min(full, MAX_LEVELS):
        raise bad(f"mip count {n} too large for {w}x{h} (at most {min(full, MAX_LEVELS)})")
    dtype, chans = FORMAT_LAYOUT[fmt]
    sizes, off, lw, lh = [], DATA_OFFSET, w, h
    for k in range(n):
        nbytes = lw * lh * chans * dtype.itemsize
        if off + nbytes > file_size:
            raise bad(f"truncated: level {k} ({lw}x{lh}) needs bytes {off}..{off + nbytes}, "
                      f"file has {file_size}")
        sizes.append((lw, lh))
        off += nbytes
        lw, lh = _next_size(lw, lh)
    return DdsImage(w, h, n, fmt, FORMAT_NAMES[fmt], hdr, [], sizes)


def _open(path):
    """``path`` opened for reading (a regular file only), or BadInput ``PATH: cannot read: ...``."""
    try:
        return open_regular(path)
    except BadInput as e:
        raise BadInput(f"{path}: cannot read: {str(e).removeprefix(f'{path}: ')}") from None


def read_dds_header(path) -> DdsImage:
    """The header of a DDS file (148 bytes read, however large the file); ``levels`` is empty.

    Parameters
    ----------
    path : str or Path
        The DDS file (a regular file).

    Returns
    -------
    DdsImage
        Header facts and ``level_sizes``; BadInput for an invalid header.
    """
    try:
        with _open(path) as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(DATA_OFFSET)
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    return parse_header(head, size, str(path))


def read_dds_rows(f, img: DdsImage, level: int, y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` of one level, (y1 - y0, w, C) in the format's dtype, from an open file ``f``.

    Parameters
    ----------
    f : file
        The DDS file open for binary reading.
    img : DdsImage
        Its header.
    level : int
        Mip level.
    y0, y1 : int
        Row range of that level.

    Returns
    -------
    ndarray
        (y1 - y0, w, C) stored texels; BadInput when the file is truncated.
    """
    w, _h = img.level_sizes[level]
    row = w * img.channels
    f.seek(img.level_offset(level) + y0 * row * img.dtype.itemsize)
    a = np.fromfile(f, img.dtype, (y1 - y0) * row)
    if a.size != (y1 - y0) * row:
        raise BadInput(f"{getattr(f, 'name', '<file>')}: truncated while reading level {level}")
    return a.reshape(y1 - y0, w, img.channels)


def read_dds(source) -> DdsImage:
    """Parse a DX10 uncompressed DDS from a path or from ``bytes``, every level.

    Raises BadInput("<path>: <problem>") for anything that is not a single 2D texture
    in one of DXGI_FORMATS with all of its declared levels present.

    Parameters
    ----------
    source : str, Path or bytes
        The file, or its whole contents.

    Returns
    -------
    DdsImage
        With every level, (h, w, C) in the format's dtype.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        img = parse_header(data[:DATA_OFFSET], len(data), "<bytes>")
        for k, (lw, lh) in enumerate(img.level_sizes):
            flat = np.frombuffer(data, img.dtype, lw * lh * img.channels, img.level_offset(k))
            img.levels.append(flat.reshape(lh, lw, img.channels).copy())
        return img
    label = str(source)
    try:
        with _open(source) as f:
            img = parse_header(f.read(DATA_OFFSET), os.fstat(f.fileno()).st_size, label)
            for k, (_lw, lh) in enumerate(img.level_sizes):  # levels are contiguous from byte 148
                img.levels.append(read_dds_rows(f, img, k, 0, lh))
    except OSError as e:
        raise BadInput(f"{label}: cannot read: {e.strerror or e}") from None
    return img


def describe(img: DdsImage) -> dict:
    """A JSON-serialisable summary of ``img`` for ``leanbake info``.

    Parameters
    ----------
    img : DdsImage
        A parsed file (the header is enough).

    Returns
    -------
    dict
        Container, format, dtype, channels, sizes, header flags and pitch.
    """
    dtype, chans = FORMAT_LAYOUT[img.dxgi_format]
    return {
        "container": "DDS (DX10)",
        "format": img.format_name,
        "dxgi_format": img.dxgi_format,
        "dtype": dtype.str,
        "channels": chans,
        "width": img.width,
        "height": img.height,
        "mip_count": img.mip_count,
        "level_sizes": [[w, h] for w, h in img.level_sizes],
        "flags": f"{img.header['flags']:#x}",
        "caps": f"{img.header['caps']:#x}",
        "caps2": f"{img.header['caps2']:#x}",
        "pitch": img.header["pitch_or_linear_size"],
    }
