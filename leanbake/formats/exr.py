"""OpenEXR container: tiled 64x64, MIPMAP_LEVELS, ROUND_DOWN, lossless.

Levels are (h, w, C) numpy arrays, largest first, of dtype float16 (stored as
EXR HALF) or float32 (EXR FLOAT), holding raw values (never biased).
Uncompressed files (the default) are written directly, tile rows in place
(:mod:`leanbake.formats.exr_raw`, the same bytes as OpenImageIO's writer); ZIP
goes through OpenImageIO.  :func:`open_stream` picks the writer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import OpenImageIO as oiio

from leanbake.formats import exr_raw
from leanbake.formats.dds import MAX_LEVELS, MAX_SIDE  # one limit for every container
from leanbake.errors import BadInput, OutputError
from leanbake.fileio import write_probe
from leanbake.formats.oiio_text import oiio_error, oiio_path
from leanbake.paths import regular_source

TILE = 64
#: Lossless compressions an EXR may use (OpenEXR names; "zip:1" is ZIP at zlib
#: level 1).  Never B44 or DWA: they are lossy.  docs/benchmarks.md measures them.
COMPRESSIONS = ("none", "zip:1", "zip")
PIXEL_TYPES = {"half": (oiio.HALF, np.float16), "float": (oiio.FLOAT, np.float32)}


#: Header facts of every leanbake EXR: a plain texture of data, not colour.
TEXTURE_FORMAT = "Plain Texture"
COLOR_SPACE = "data"


def _spec(shape: tuple[int, int, int], channel_names: tuple[str, ...], pixel_type: str,
          wrap: str, compression: str = "zip") -> oiio.ImageSpec:
    h, w, c = shape
    spec = oiio.ImageSpec(w, h, c, PIXEL_TYPES[pixel_type][0])
    spec.channelnames = tuple(channel_names)
    spec.tile_width = spec.tile_height = TILE
    spec.attribute("compression", compression)
    spec.attribute("openexr:roundingmode", 0)  # ROUND_DOWN
    spec.attribute("textureformat", TEXTURE_FORMAT)
    spec.attribute("wrapmodes", f"{wrap},{wrap}")
    spec.attribute("oiio:ColorSpace", COLOR_SPACE)   # stored as colorInteropID
    # An empty DateTime stops OpenImageIO from stamping the write time
    # (capDate), so identical inputs give byte-identical files.
    spec.attribute("DateTime", "")
    return spec


#: Rows of tiles written per call: OpenImageIO's whole-image write_image
#: deadlocks its worker threads when the disk fills up, while write_tiles
#: returns an error; this many tile rows per call keep the compression parallel.
BAND_TILE_ROWS = 4


def _write_failure(path: str, what: str, message: str) -> OutputError:
    """The one-line error of a failed write, naming the operating-system cause when there is one.

    OpenImageIO reports only "File output failed"; the cause (no space left
    on device, quota exceeded, I/O error) is found by writing to the file again;
    ``message`` (OpenImageIO's own, from :func:`oiio_error`) is the fallback.
    """
    cause = write_probe(path)
    detail = cause or message
    return OutputError(f"{path}: cannot write {what}: {detail}")


def write_exr(path: str, levels: list[np.ndarray], channel_names: tuple[str, ...],
              pixel_type: str = "half", wrap: str = "periodic", attributes: dict | None = None,
              compression: str = "zip") -> None:
    """Write a mip chain as one tiled MIPMAP_LEVELS EXR file (:func:`open_stream`).

    ``levels``: (h, w, C) arrays, largest first, each half the size (rounded
    down) of the one before; one level of a larger image is written ONE_LEVEL.
    ``pixel_type``: half | float.  ``wrap``: the wrap mode recorded for texture
    samplers (periodic | clamp).  ``attributes``: extra string attributes for
    the header (e.g. ``leanbake:semantics``).  A failed write (a full disk)
    ends in OutputError instead of a hang.
    ``compression``: one of :data:`COMPRESSIONS` (all lossless).

    Parameters
    ----------
    path : str
        The file to write.
    levels : list of ndarray
        (h, w, C) per level, largest first (ROUND_DOWN sizes).
    channel_names : tuple of str
        C channel names (``R``, ``G`` ... or ``Y``).
    pixel_type : {"half", "float"}
        The stored pixel type.
    wrap : {"periodic", "clamp"}
        The recorded wrap mode.
    attributes : dict, optional
        Extra string header attributes.
    compression : str
        One of :data:`COMPRESSIONS`.

    Returns
    -------
    None
        OutputError on a failed write.
    """
    first = levels[0]
    writer = open_stream(path, first.shape[1], first.shape[0], len(levels), channel_names, pixel_type,
                         wrap=wrap, attributes=attributes, compression=compression)
    try:
        for k, level in enumerate(levels):
            writer.write_rows(k, 0, np.ascontiguousarray(level, dtype=PIXEL_TYPES[pixel_type][1]))
        writer.close()
    except BaseException:
        writer.abort()
        raise


def kept_bytes(width: int, height: int, channels: int, pixel_type: str, compression: str) -> int:
    """The most bytes one :func:`open_stream` writer of a ``width`` x ``height`` chain holds.

    Uncompressed: one tile row (64 scanlines) per level in flight, at most twice
    level 0's.  Through OpenImageIO: levels 1 and down, a third of level 0.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    channels : int
        Channels per texel.
    pixel_type : {"half", "float"}
        The stored sample type.
    compression : str
        One of :data:`COMPRESSIONS`.

    Returns
    -------
    int
        Bytes.
    """
    texel = channels * np.dtype(PIXEL_TYPES[pixel_type][1]).itemsize
    if compression == "none":
        return 2 * TILE * width * texel
    return sum(max(1, width >> k) * max(1, height >> k)
               for k in range(1, max(width, height).bit_length())) * texel


def open_stream(path, width: int, height: int, levels: int, channel_names: tuple[str, ...],
                pixel_type: str = "half", wrap: str = "periodic", attributes: dict | None = None,
                compression: str = "zip"):
    """A band-by-band writer of one tiled EXR: ``write_rows(level, r0, rows)``, ``close()``, ``abort()``.

    ``compression`` "none": :class:`leanbake.formats.exr_raw.RawExrStream`
    (every level written in place as its rows arrive, each level's rows in
    order, any interleaving; ``sha256()`` while open).  Otherwise
    :class:`ExrStreamWriter` through OpenImageIO (level 0 in order, the
    smaller levels kept until :meth:`ExrStreamWriter.close`).  ``levels`` is 1
    (ONE_LEVEL, or a 1x1 chain) or the whole ROUND_DOWN chain.

    Parameters
    ----------
    path : str or Path
        The file to write.
    width, height : int
        Level-0 size in texels.
    levels : int
        Mip levels written.
    channel_names, pixel_type, wrap, attributes, compression
        As for :func:`write_exr`.

    Returns
    -------
    RawExrStream or ExrStreamWriter
    """
    if compression not in COMPRESSIONS:
        raise ValueError(f"EXR compression {compression!r}; expected one of {COMPRESSIONS}")
    if compression != "none":
        return ExrStreamWriter(path, width, height, levels, channel_names, pixel_type, wrap, attributes,
                               compression)
    sizes = [(max(1, width >> k), max(1, height >> k)) for k in range(levels)]
    if levels not in (1, max(width, height).bit_length()):
        raise ValueError(f"EXR: {levels} levels of {width}x{height} is neither one level nor the whole chain")
    mode = "one" if levels == 1 and (width, height) != (1, 1) else "mipmap"
    strings = {"colorInteropID": COLOR_SPACE, "textureformat": TEXTURE_FORMAT, "wrapmodes": f"{wrap},{wrap}"}
    strings.update({k: str(v) for k, v in (attributes or {}).items()})
    return exr_raw.RawExrStream(path, sizes, tuple(channel_names), pixel_type, mode, strings)


class ExrStreamWriter:
    """Writes a tiled MIPMAP_LEVELS file band by band through OpenImageIO (the compressed ones;
    :func:`open_stream` picks it for any compression but "none").

    Level 0 goes to the file as it arrives (:meth:`write_rows` with ``r0`` a
    multiple of :data:`TILE`, rows in order); the smaller levels, a third of
    level 0's size together, are kept until :meth:`close` appends them.
    ``compression``: one of :data:`COMPRESSIONS`.

    Parameters
    ----------
    path : str or Path
        The file to write.
    width, height : int
        Level-0 size in texels.
    levels : int
        Mip levels (ROUND_DOWN chain).
    channel_names, pixel_type, wrap, attributes, compression
        As for :func:`write_exr`.
    """

    def __init__(self, path, width: int, height: int, levels: int, channel_names: tuple[str, ...],
                 pixel_type: str = "half", wrap: str = "periodic", attributes: dict | None = None,
                 compression: str = "zip") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"EXR compression {compression!r}; expected one of {COMPRESSIONS}")
        self.path, self.dtype = str(path), PIXEL_TYPES[pixel_type][1]
        self._args = (tuple(channel_names), pixel_type, wrap, compression)
        self._attributes = dict(attributes or {})
        c = len(channel_names)
        self.sizes = [(max(1, width >> k), max(1, height >> k)) for k in range(levels)]
        self.pending = [np.zeros((h, w, c), self.dtype) for w, h in self.sizes[1:]]
        self._next_row = 0
        self._out = oiio.ImageOutput.create(oiio_path(self.path, OutputError))
        if self._out is None:
            raise OutputError(f"{self.path}: cannot create an EXR writer: {oiio_error()}")
        self._open(0, "Create")

    def _open(self, level: int, mode: str) -> None:
        names, pixel_type, wrap, compression = self._args
        w, h = self.sizes[level]
        spec = _spec((h, w, len(names)), names, pixel_type, wrap, compression)
        if len(self.sizes) == 1 and max(w, h) > 1:
            # a lone level of a larger image is no mip chain (a MIPMAP file would lack levels)
            spec.attribute("openexr:levelmode", 0)
        for key, value in self._attributes.items():
            spec.attribute(key, str(value))
        if not self._out.open(self.path, spec, mode):
            raise _write_failure(self.path, f"EXR level {level}", oiio_error(self._out))

    def write_rows(self, level: int, r0: int, rows: np.ndarray) -> None:
        """Rows r0 .. r0 + n of ``level`` as (n, w, C) in the file's pixel dtype.

        Parameters
        ----------
        level : int
            Mip level, 0 the largest.
        r0 : int
            First row (level 0: a multiple of :data:`TILE`, in order).
        rows : ndarray
            (n, w, C) in the file's pixel dtype (float16 or float32).

        Returns
        -------
        None
        """
        if level > 0:
            self.pending[level - 1][r0:r0 + rows.shape[0]] = rows
            return
        w, h = self.sizes[0]
        r1 = r0 + rows.shape[0]
        if r0 != self._next_row or (r1 % TILE and r1 != h):
            raise OutputError(f"{self.path}: EXR rows {r0}..{r1} out of order or not tile-aligned")
        self._tiles(0, r0, np.ascontiguousarray(rows, dtype=self.dtype))
        self._next_row = r1

    def _tiles(self, level: int, r0: int, rows: np.ndarray) -> None:
        # write_tiles, never write_image: OpenImageIO's write_image deadlocks when the disk fills up
        w = self.sizes[level][0]
        band = TILE * BAND_TILE_ROWS
        for y in range(0, rows.shape[0], band):
            part = rows[y:y + band]
            if not self._out.write_tiles(0, w, r0 + y, r0 + y + part.shape[0], 0, 1, part):
                raise _write_failure(self.path, f"EXR level {level}", oiio_error(self._out))

    def close(self) -> None:
        """Append the kept levels and close the file.

        Returns
        -------
        None
            OutputError on a failed write.
        """
        try:
            if self._next_row != self.sizes[0][1]:
                raise OutputError(f"{self.path}: EXR level 0 incomplete ({self._next_row} rows written)")
            for k, level in enumerate(self.pending, start=1):
                self._open(k, "AppendMIPLevel")
                self._tiles(k, 0, level)
                self.pending[k - 1] = None
        except BaseException:
            self.abort()
            raise
        out, self._out = self._out, None
        if not out.close():
            raise _write_failure(self.path, "EXR", oiio_error(out))

    def abort(self) -> None:
        """Close without completing (the caller removes the partial file).

        Returns
        -------
        None
        """
        out, self._out = self._out, None
        if out is not None:
            out.close()


@dataclass
class ExrImage:
    """An EXR mip chain as read back: header facts and (h, w, C) levels.

    Parameters
    ----------
    path : str
        The file read.
    pixel_type : str
        ``half`` or ``float``.
    channel_names : tuple of str
        The file's channel names.
    tiled : bool
        Whether the file is tiled.
    tile_size : tuple of int
        (width, height) of a tile.
    compression : str
        The header's compression name.
    level_mode : str
        ``MIPMAP_LEVELS`` or ``ONE_LEVEL``.
    rounding : str
        ``down``, ``up`` or ``unknown``.
    attributes : dict
        Extra header attributes.
    levels : list of ndarray
        (h, w, C) stored texels per level, level 0 first ((h, w, 0) when only
        the header was read).
    """
    path: str
    pixel_type: str
    channel_names: tuple[str, ...]
    tiled: bool
    tile_size: tuple[int, int]
    compression: str
    level_mode: str
    rounding: str
    attributes: dict = field(default_factory=dict)
    levels: list[np.ndarray] = field(default_factory=list)

    @property
    def width(self) -> int:
        """Level-0 width.

        Returns
        -------
        int
            Texels.
        """
        return self.levels[0].shape[1]

    @property
    def height(self) -> int:
        """Level-0 height.

        Returns
        -------
        int
            Texels.
        """
        return self.levels[0].shape[0]


def _attributes(spec) -> dict:
    """The header's extra attributes; those whose name or value cannot be decoded are left out."""
    attrs = {}
    for a in spec.extra_attribs:
        try:
            name = a.name
            attrs[name] = spec.getattribute(name)
        except (UnicodeDecodeError, TypeError, ValueError):
            continue
    return attrs


class ExrReader:
    """An EXR opened for reading a mip chain level by level, in row bands.

    Parameters
    ----------
    path : str
        The file (must be a regular file).

    The header facts are read on opening: ``pixel_type`` (half | float),
    ``channel_names``, ``level_sizes`` [(w, h), ...] largest first, ``tiled``,
    ``tile_size``, ``compression``, ``rounding``, ``attributes``.
    Use as a context manager.

    Raises
    ------
    BadInput
        One line, for any file OpenImageIO cannot read (or whose name it
        cannot take, see :func:`oiio_path`) or whose header is not a half
        or float texture of at most MAX_SIDE per side.
    """

    def __init__(self, path):
        self.path = str(path)
        reason = regular_source(self.path)
        if reason is not None:
            raise BadInput(f"{path}: cannot read EXR: {'no such file' if reason == 'missing' else reason}")
        inp = oiio.ImageInput.open(oiio_path(self.path))
        if inp is None:
            raise BadInput(f"{path}: cannot read EXR: {oiio_error()}")
        self._inp = inp
        try:
            self._read_header()
        except (UnicodeDecodeError, TypeError, ValueError, OverflowError) as e:
            self.close()
            raise BadInput(f"{path}: cannot read EXR header: {type(e).__name__}") from None
        except BaseException:
            self.close()
            raise

    def _read_header(self) -> None:
        inp, path = self._inp, self.path
        spec0 = inp.spec()
        fmt = str(spec0.format)
        if fmt not in ("half", "float"):
            raise BadInput(f"{path}: EXR pixel type {fmt} is not half or float")
        if spec0.deep:
            raise BadInput(f"{path}: deep EXR is not a texture")
        self.pixel_type = fmt
        self.attributes = _attributes(spec0)
        self.channel_names = tuple(spec0.channelnames)
        self.nchannels = spec0.nchannels
        self.tiled = spec0.tile_width > 0
        self.tile_size = (spec0.tile_width, spec0.tile_height)
        self.level_sizes = []
        self._origins = []
        miplevel = 0
        while inp.seek_subimage(0, miplevel):
            spec = inp.spec()
            w, h = spec.width, spec.height
            if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE) or miplevel >= MAX_LEVELS:
                raise BadInput(f"{path}: EXR level {miplevel} is {w}x{h}; at most {MAX_SIDE} per side "
                               f"and {MAX_LEVELS} levels")
            if str(spec.format) != fmt or spec.nchannels != self.nchannels:
                raise BadInput(f"{path}: EXR level {miplevel} differs in pixel type or channels")
            self.level_sizes.append((w, h))
            self._origins.append((spec.x, spec.y))
            miplevel += 1
        if not self.level_sizes:
            raise BadInput(f"{path}: cannot read EXR: {oiio_error(inp)}")
        rounding = self.attributes.get("openexr:roundingmode")
        self.rounding = {0: "down", 1: "up"}.get(rounding, "unknown")
        self.compression = str(self.attributes.get("compression", ""))
        self.level_mode = "MIPMAP_LEVELS" if len(self.level_sizes) > 1 else "ONE_LEVEL"

    @property
    def band(self) -> int:
        """Row bands for :meth:`rows` start at multiples of this (the tile height).

        Returns
        -------
        int
            Rows; 1 for a scanline file.
        """
        return self.tile_size[1] if self.tiled and self.tile_size[1] > 0 else 1

    def rows(self, level: int, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of mip level ``level``: (y1 - y0, w, C) in the stored pixel type.

        ``y0`` is a multiple of :attr:`band`, and so is ``y1`` unless it is the level's height.

        Parameters
        ----------
        level : int
            Mip level, 0 the largest.
        y0, y1 : int
            Row range of that level.

        Returns
        -------
        ndarray
            (y1 - y0, w, C) float16 or float32; BadInput on a failed or short read.
        """
        w, _h = self.level_sizes[level]
        ox, oy = self._origins[level]
        fmt = PIXEL_TYPES[self.pixel_type][0]
        if self.tiled:  # y0 and y1 on tile rows (or the level's last row): see ``band``
            data = self._inp.read_tiles(0, level, ox, ox + w, oy + y0, oy + y1, 0, 1, 0, self.nchannels, fmt)
        else:
            data = self._inp.read_scanlines(0, level, oy + y0, oy + y1, 0, 0, self.nchannels, fmt)
        if data is None or not hasattr(data, "reshape"):
            raise BadInput(f"{self.path}: cannot read EXR level {level}: {oiio_error(self._inp)}")
        a = np.asarray(data)
        if a.size != (y1 - y0) * w * self.nchannels:
            raise BadInput(f"{self.path}: cannot read EXR level {level}: short read")
        return a.reshape(y1 - y0, w, self.nchannels)

    def close(self) -> None:
        """Close the file (safe to call twice).

        Returns
        -------
        None
        """
        if self._inp is not None:
            self._inp.close()
            self._inp = None

    def __enter__(self) -> "ExrReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_exr(path: str, read_pixels: bool = True) -> ExrImage:
    """Read every mip level of an EXR with OpenImageIO, in its stored pixel type.

    With ``read_pixels=False`` only the header is read and each level is an
    empty (h, w, 0) array.

    Parameters
    ----------
    path : str
        The EXR file.
    read_pixels : bool
        Read the texels too.

    Returns
    -------
    ExrImage
        Header facts and (h, w, C) levels.
    """
    with ExrReader(path) as r:
        levels = [r.rows(k, 0, h) if read_pixels else np.empty((h, w, 0))
                  for k, (w, h) in enumerate(r.level_sizes)]
        return ExrImage(path=str(path), pixel_type=r.pixel_type, channel_names=r.channel_names,
                        tiled=r.tiled, tile_size=r.tile_size, compression=r.compression,
                        level_mode=r.level_mode, rounding=r.rounding, attributes=r.attributes,
                        levels=levels)
