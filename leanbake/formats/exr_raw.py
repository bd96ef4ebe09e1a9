"""Uncompressed tiled EXR files written directly: the bytes of OpenEXR's layout, tile rows in place.

With no compression every tile of every level has a known size, so every
offset of the file is known before the first texel arrives, and a texture of
any size is written band by band with ``pwrite``: no level is held in memory
and no library call copies it tile by tile (OpenImageIO's ``write_tiles`` spends
about 5 ns per sample on that; this writer a transposing copy at under 1 ns).

The file is the one OpenImageIO writes for the same spec (``exr._spec`` with
``compression="none"``), byte for byte: single-part, tiled (version 2, flag
0x200), 64x64 tiles, MIPMAP_LEVELS with ROUND_DOWN sizes (ONE_LEVEL for a lone
level of a larger image), INCREASING_Y, and the header attributes sorted by
name.  Layout (OpenEXR "File Layout"):

* magic ``76 2f 31 01``, version ``02 02 00 00``;
* the header: ``name\\0 type\\0 int32 size value`` per attribute, then ``\\0``;
* the offset table: one uint64 per tile, level by level (largest first),
  within a level tile row by tile row, left to right;
* the tiles in that same order, each ``int32 dx, dy, lx, ly, data_size`` then,
  for each of its scanlines, each channel (in the header's sorted order) as
  the tile's width of little-endian samples.  Tiles at the right and bottom
  edges hold only the texels inside the level.

Tests read every level back with OpenImageIO and with the OpenEXR package,
and compare the bytes with OpenImageIO's own writer (``tests/test_exr.py``).
"""

from __future__ import annotations

import hashlib
import os
import struct

import numpy as np

from leanbake.errors import OutputError
from leanbake.fileio import finish_sha256, pwrite_all

TILE = 64
MAGIC = b"\x76\x2f\x31\x01"
#: Version 2, single-part tiled (flag 0x200).
VERSION = struct.pack("<i", 2 | 0x200)
#: EXR pixel type codes and sample dtypes.
PIXEL_CODES = {"half": (1, np.dtype("<f2")), "float": (2, np.dtype("<f4"))}
_LEVEL_MODES = {"one": 0, "mipmap": 1}   # tiledesc mode byte, ROUND_DOWN (rounding bits 0)
_TILE_HEADER = 20


def _attr(name: str, type_name: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + type_name.encode() + b"\0" + struct.pack("<i", len(value)) + value


def header_bytes(width: int, height: int, channel_names: tuple[str, ...], pixel_type: str,
                 level_mode: str, strings: dict[str, str]) -> bytes:
    """The magic number, version and header of an uncompressed tiled file.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels (the data and display windows).
    channel_names : tuple of str
        Channel names (stored sorted, as OpenEXR does).
    pixel_type : {"half", "float"}
        Every channel's sample type.
    level_mode : {"mipmap", "one"}
        MIPMAP_LEVELS (ROUND_DOWN) or ONE_LEVEL.
    strings : dict
        String attributes (``wrapmodes``, ``textureformat`` ...), name -> value.

    Returns
    -------
    bytes
        Everything before the offset table.
    """
    code = PIXEL_CODES[pixel_type][0]
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", code, 0, 1, 1)
                      for n in sorted(channel_names)) + b"\0"
    window = struct.pack("<4i", 0, 0, width - 1, height - 1)
    attrs = {
        "channels": ("chlist", chlist),
        "compression": ("compression", b"\0"),           # NO_COMPRESSION
        "dataWindow": ("box2i", window),
        "displayWindow": ("box2i", window),
        "lineOrder": ("lineOrder", b"\0"),               # INCREASING_Y
        "pixelAspectRatio": ("float", struct.pack("<f", 1.0)),
        "screenWindowCenter": ("v2f", struct.pack("<2f", 0.0, 0.0)),
        "screenWindowWidth": ("float", struct.pack("<f", 1.0)),
        "tiles": ("tiledesc", struct.pack("<IIB", TILE, TILE, _LEVEL_MODES[level_mode])),
    }
    for name, value in strings.items():
        if name in attrs:
            raise ValueError(f"EXR attribute {name!r} is set by the writer")
        attrs[name] = ("string", value.encode())
    body = b"".join(_attr(n, *attrs[n]) for n in sorted(attrs))
    return MAGIC + VERSION + body + b"\0"


class RawExrStream:
    """Writes an uncompressed tiled EXR band by band, every tile row in place.

    Rows of each level arrive in order (any interleaving of levels); a level's
    tile row is assembled in a buffer of 64 scanlines and written with one
    ``pwrite`` when complete, so the memory held is two tile rows of level 0
    at most.  The bytes of the file in order (header, table, level 0) are hashed
    as they are written; the smaller levels are read back for :meth:`sha256`.

    Parameters
    ----------
    path : str or Path
        The file to write (mode 0600 when created), cut or grown to the file's size.
    sizes : list of (int, int)
        (width, height) of each level written, largest first (ROUND_DOWN chain).
    channel_names : tuple of str
        The names of the C channels of the rows given, in their order.
    pixel_type : {"half", "float"}
        The stored sample type; rows must have its dtype.
    level_mode : {"mipmap", "one"}
        MIPMAP_LEVELS (``sizes`` the whole chain) or ONE_LEVEL (one size).
    strings : dict
        String header attributes.
    """

    def __init__(self, path, sizes: list[tuple[int, int]], channel_names: tuple[str, ...],
                 pixel_type: str, level_mode: str, strings: dict[str, str]) -> None:
        self.path, self.sizes = str(path), list(sizes)
        self.dtype = PIXEL_CODES[pixel_type][1]
        self.channels = len(channel_names)
        #: source channel of each stored channel (stored sorted by name)
        self._order = [channel_names.index(n) for n in sorted(channel_names)]
        header = header_bytes(*sizes[0], channel_names, pixel_type, level_mode, strings)
        tiles = [(-(-w // TILE), -(-h // TILE)) for w, h in self.sizes]
        table_len = 8 * sum(nx * ny for nx, ny in tiles)
        # offset of each level's tile rows, and the offset of every tile, in file order
        self._row_offsets: list[list[int]] = []
        table, off = [], len(header) + table_len
        bs = self.dtype.itemsize * self.channels
        for (w, h), (nx, ny) in zip(self.sizes, tiles):
            rows = []
            for ty in range(ny):
                rows.append(off)
                th = min(TILE, h - ty * TILE)
                for tx in range(nx):
                    table.append(off)
                    off += _TILE_HEADER + th * min(TILE, w - tx * TILE) * bs
            rows.append(off)
            self._row_offsets.append(rows)
        self.size = off
        head = header + np.asarray(table, "<u8").tobytes()
        self._next = [0] * len(self.sizes)      # next row expected, per level
        self._buf: list[np.ndarray | None] = [None] * len(self.sizes)
        self._sha, self._hashed = hashlib.sha256(head), len(head)
        self._fd = None
        try:
            # no O_TRUNC (as the DDS writer): ext4 flushes a file truncated to zero when it is
            # closed; ftruncate sets the exact size and every byte is written
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
            pwrite_all(self._fd, head, 0)
            os.ftruncate(self._fd, self.size)
        except OSError as e:
            self.abort()   # not close(): nothing is written yet, and its completeness check would hide e
            raise OutputError(f"{self.path}: cannot write EXR: {e.strerror or e}") from None

    def _tile_row(self, level: int, ty: int) -> np.ndarray:
        """A zeroed tile-row buffer of ``level`` with its tile headers filled in (uint8)."""
        w, h = self.sizes[level]
        start, end = self._row_offsets[level][ty], self._row_offsets[level][ty + 1]
        buf = np.zeros(end - start, np.uint8)
        th, bs = min(TILE, h - ty * TILE), self.dtype.itemsize * self.channels
        pos = 0
        for tx in range(-(-w // TILE)):
            size = th * min(TILE, w - tx * TILE) * bs
            buf[pos:pos + _TILE_HEADER] = np.frombuffer(struct.pack("<5i", tx, ty, level, level, size), np.uint8)
            pos += _TILE_HEADER + size
        return buf

    def _fill(self, buf: np.ndarray, level: int, ty: int, y0: int, part: np.ndarray, planar: bool) -> None:
        """Scanlines y0 .. y0 + n (within tile row ``ty``) of ``part`` into ``buf``: (n, w, C)
        texels, or with ``planar`` (C, n, w) channel planes (a copy of 64-sample runs)."""
        w, h = self.sizes[level]
        th = min(TILE, h - ty * TILE)
        c = self.channels
        full = w // TILE
        rest = w - full * TILE
        stride = _TILE_HEADER + th * TILE * c * self.dtype.itemsize
        tiles = buf[:full * stride].reshape(full, stride)[:, _TILE_HEADER:].view(self.dtype).reshape(full, th, c, TILE)
        edge = buf[full * stride + _TILE_HEADER:].view(self.dtype).reshape(th, c, rest) if rest else None
        if planar:
            n = part.shape[1]
            ident = list(range(c))
            stored = part if self._order == ident else part[::-1] if self._order == ident[::-1] else None
            if stored is not None:   # the planes in stored order as a view: one copy (1.7x faster)
                if full:
                    tiles[:, y0:y0 + n] = stored[..., :full * TILE].reshape(c, n, full, TILE).transpose(2, 1, 0, 3)
                if rest:
                    edge[y0:y0 + n] = stored[..., full * TILE:].transpose(1, 0, 2)
                return
            for j, k in enumerate(self._order):   # stored channel j is source plane k
                src = part[k]
                if full:
                    tiles[:, y0:y0 + n, j] = src[:, :full * TILE].reshape(n, full, TILE).transpose(1, 0, 2)
                if rest:
                    edge[y0:y0 + n, j] = src[:, full * TILE:]
            return
        n = part.shape[0]
        if self._order == list(range(c)):
            src = part
        elif self._order == list(range(c))[::-1]:   # RGBA stored ABGR: a view, no copy
            src = part[..., ::-1]
        else:
            src = part[..., self._order]
        if full:
            tiles[:, y0:y0 + n] = src[:, :full * TILE].reshape(n, full, TILE, c).transpose(1, 0, 3, 2)
        if rest:
            edge[y0:y0 + n] = src[:, full * TILE:].transpose(0, 2, 1)

    def write_rows(self, level: int, r0: int, rows: np.ndarray) -> None:
        """Rows r0 .. r0 + n of ``level``: (n, w, C) in the pixel dtype, each level's rows in order.

        Parameters
        ----------
        level : int
            Mip level, 0 the largest.
        r0 : int
            First row; the level's rows so far end there.
        rows : ndarray
            (n, w, C) samples in the file's pixel dtype, channels in the order of ``channel_names``.

        Returns
        -------
        None
            OutputError when the rows do not fit or cannot be written.
        """
        self._write(level, r0, rows, planar=False)

    def write_planes(self, level: int, r0: int, planes: np.ndarray) -> None:
        """:meth:`write_rows` of the same rows as channel planes: (C, n, w) in the pixel dtype.

        The file's own layout is a scanline of each channel in turn, so planes are copied
        into it in runs of a tile's width (cheaper than transposing interleaved texels).

        Parameters
        ----------
        level, r0
            As for :meth:`write_rows`.
        planes : ndarray
            (C, n, w) samples, channels in the order of ``channel_names``; each plane's rows
            contiguous.

        Returns
        -------
        None
            OutputError when the rows do not fit or cannot be written.
        """
        self._write(level, r0, planes, planar=True)

    def _write(self, level: int, r0: int, data: np.ndarray, planar: bool) -> None:
        w, h = self.sizes[level]
        n = data.shape[1] if planar else data.shape[0]
        fits = data.shape == ((self.channels, n, w) if planar else (n, w, self.channels))
        if not fits or r0 != self._next[level] or r0 + n > h or data.dtype != self.dtype:
            raise OutputError(f"{self.path}: EXR rows {r0}..{r0 + n} {data.shape} {data.dtype} out of "
                              f"order or do not fit level {level} ({w}x{h}, {self.channels} x {self.dtype})")
        y = r0
        while y < r0 + n:
            ty, y0 = divmod(y, TILE)
            th = min(TILE, h - ty * TILE)
            m = min(th - y0, r0 + n - y)
            if self._buf[level] is None:
                self._buf[level] = self._tile_row(level, ty)
            part = data[:, y - r0:y - r0 + m] if planar else data[y - r0:y - r0 + m]
            self._fill(self._buf[level], level, ty, y0, part, planar)
            y += m
            if y0 + m == th:   # the tile row is complete
                buf, self._buf[level] = self._buf[level], None
                off = self._row_offsets[level][ty]
                if off == self._hashed:
                    self._sha.update(buf)
                    self._hashed += len(buf)
                try:
                    pwrite_all(self._fd, buf, off)
                except OSError as e:
                    raise OutputError(f"{self.path}: cannot write EXR: {e.strerror or e}") from None
        self._next[level] = r0 + n

    def sha256(self) -> str:
        """Hex sha256 of the whole file: the prefix hashed as written, the rest read back.

        Returns
        -------
        str
            64 lowercase hex digits; OutputError when a level is incomplete or unreadable.
        """
        self._check_complete()
        try:
            return finish_sha256(self._fd, self._sha, self._hashed, self.size)
        except OSError as e:
            raise OutputError(f"{self.path}: cannot read EXR back: {e.strerror or e}") from None

    def _check_complete(self) -> None:
        for k, ((_, h), got) in enumerate(zip(self.sizes, self._next)):
            if got != h:
                raise OutputError(f"{self.path}: EXR level {k} incomplete ({got} of {h} rows written)")

    def close(self) -> None:
        """Check every level is complete and close the file.

        Returns
        -------
        None
            OutputError on an incomplete level (the file is closed either way).
        """
        try:
            if self._fd is not None:
                self._check_complete()
        finally:
            self.abort()

    def abort(self) -> None:
        """Close without completing (the caller removes the partial file); safe to call twice.

        Returns
        -------
        None
        """
        fd, self._fd = self._fd, None
        self._buf = [None] * len(self.sizes)
        if fd is not None:
            os.close(fd)

