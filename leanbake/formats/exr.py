"""OpenEXR container: tiled MIPMAP_LEVELS, ROUND_DOWN, ZIP, written through OpenImageIO.

Levels are (h, w, C) numpy arrays, largest first, of dtype float16 (stored as
EXR HALF) or float32 (EXR FLOAT), holding raw values (never biased).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import OpenImageIO as oiio

from leanbake.errors import BadInput, OutputError
from leanbake.fileio import write_probe

TILE = 64
#: Lossless compressions an EXR may use (OpenEXR names; "zip:1" is ZIP at zlib
#: level 1).  Never B44 or DWA: they are lossy.  docs/benchmarks.md measures them.
COMPRESSIONS = ("none", "zip:1", "zip")
PIXEL_TYPES = {"half": (oiio.HALF, np.float16), "float": (oiio.FLOAT, np.float32)}


def _spec(shape: tuple[int, int, int], channel_names: tuple[str, ...], pixel_type: str,
          wrap: str, compression: str = "zip") -> oiio.ImageSpec:
    h, w, c = shape
    spec = oiio.ImageSpec(w, h, c, PIXEL_TYPES[pixel_type][0])
    spec.channelnames = tuple(channel_names)
    spec.tile_width = spec.tile_height = TILE
    spec.attribute("compression", compression)
    spec.attribute("openexr:roundingmode", 0)  # ROUND_DOWN
    spec.attribute("textureformat", "Plain Texture")
    spec.attribute("wrapmodes", f"{wrap},{wrap}")
    spec.attribute("oiio:ColorSpace", "data")
    # An empty DateTime stops OpenImageIO from stamping the write time
    # (capDate), so identical inputs give byte-identical files.
    spec.attribute("DateTime", "")
    return spec


#: Rows of tiles written per call: OpenImageIO's whole-image write_image
#: deadlocks its worker threads when the disk fills up, while write_tiles
#: returns an error; this many tile rows per call keep the compression parallel.
BAND_TILE_ROWS = 4


def _write_failure(path: str, what: str, oiio_error: str) -> OutputError:
    """The one-line error of a failed write, naming the operating-system cause when there is one.

    OpenImageIO reports only "File output failed"; the cause (no space left
    on device, quota exceeded, I/O error) is found by writing to the file again.
    """
    cause = write_probe(path)
    detail = cause or (oiio_error.strip().splitlines() or ["unknown error"])[-1]
    return OutputError(f"{path}: cannot write {what}: {detail}")


def write_exr(path: str, levels: list[np.ndarray], channel_names: tuple[str, ...],
              pixel_type: str = "half", wrap: str = "periodic", attributes: dict | None = None,
              compression: str = "zip") -> None:
    """Write a mip chain as one tiled, ZIP-compressed, MIPMAP_LEVELS EXR file.

    ``levels``: (h, w, C) arrays, largest first, each half the size (rounded
    down) of the one before.  ``pixel_type``: half | float.  ``wrap``: the
    wrap mode recorded for texture samplers (periodic | clamp).  ``attributes``:
    extra string attributes for the header (e.g. ``leanbake:semantics``).
    Each level is written in bands of :data:`BAND_TILE_ROWS` tile rows, so a
    failed write (a full disk) ends in OutputError instead of a hang.
    ``compression``: one of :data:`COMPRESSIONS` (all lossless).
    """
    dtype = PIXEL_TYPES[pixel_type][1]
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise OutputError(f"{path}: cannot create an EXR writer: {oiio.geterror()}")
    failure = None
    try:
        for i, level in enumerate(levels):
            spec = _spec(level.shape, channel_names, pixel_type, wrap, compression)
            for key, value in (attributes or {}).items():
                spec.attribute(key, str(value))
            mode = "Create" if i == 0 else "AppendMIPLevel"
            if not out.open(path, spec, mode):
                failure = (f"EXR level {i}", out.geterror())
                break
            h, w = level.shape[:2]
            band = TILE * BAND_TILE_ROWS
            for y in range(0, h, band):
                rows = np.ascontiguousarray(level[y:y + band], dtype=dtype)
                if not out.write_tiles(0, w, y, min(h, y + band), 0, 1, rows):
                    failure = (f"EXR level {i}", out.geterror())
                    break
            if failure:
                break
    finally:
        if not out.close() and failure is None:
            failure = ("EXR", out.geterror())
    if failure:
        raise _write_failure(path, *failure)




class ExrStreamWriter:
    """Writes the same tiled MIPMAP_LEVELS file as :func:`write_exr`, band by band.

    Level 0 goes to the file as it arrives (:meth:`write_rows` with ``r0`` a
    multiple of :data:`TILE`, rows in order); the smaller levels, a third of
    level 0's size together, are kept until :meth:`close` appends them.
    ``compression``: one of :data:`COMPRESSIONS`.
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
        self._out = oiio.ImageOutput.create(self.path)
        if self._out is None:
            raise OutputError(f"{self.path}: cannot create an EXR writer: {oiio.geterror()}")
        self._open(0, "Create")

    def _open(self, level: int, mode: str) -> None:
        names, pixel_type, wrap, compression = self._args
        w, h = self.sizes[level]
        spec = _spec((h, w, len(names)), names, pixel_type, wrap, compression)
        for key, value in self._attributes.items():
            spec.attribute(key, str(value))
        if not self._out.open(self.path, spec, mode):
            raise _write_failure(self.path, f"EXR level {level}", self._out.geterror())

    def write_rows(self, level: int, r0: int, rows: np.ndarray) -> None:
        """Rows r0 .. r0 + n of ``level`` as (n, w, C) in the file's pixel dtype."""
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
                raise _write_failure(self.path, f"EXR level {level}", self._out.geterror())

    def close(self) -> None:
        """Append the kept levels and close the file."""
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
            raise _write_failure(self.path, "EXR", out.geterror())

    def abort(self) -> None:
        """Close without completing (the caller removes the partial file)."""
        out, self._out = self._out, None
        if out is not None:
            out.close()


@dataclass
class ExrImage:
    """An EXR mip chain as read back: header facts and (h, w, C) levels."""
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
        return self.levels[0].shape[1]

    @property
    def height(self) -> int:
        return self.levels[0].shape[0]


def read_exr(path: str, read_pixels: bool = True) -> ExrImage:
    """Read every mip level of an EXR with OpenImageIO, in its stored pixel type."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        msg = oiio.geterror().strip().splitlines()
        raise BadInput(f"{path}: cannot read EXR: {msg[-1] if msg else 'unknown error'}")
    try:
        spec0 = inp.spec()
        fmt = str(spec0.format)
        if fmt not in ("half", "float"):
            raise BadInput(f"{path}: EXR pixel type {fmt} is not half or float")
        attrs = {a.name: spec0.getattribute(a.name) for a in spec0.extra_attribs}
        levels = []
        miplevel = 0
        while inp.seek_subimage(0, miplevel):
            spec = inp.spec()
            if read_pixels:
                data = inp.read_image(0, miplevel, 0, spec.nchannels, PIXEL_TYPES[fmt][0])
                if data is None:
                    raise BadInput(f"{path}: cannot read EXR level {miplevel}: {inp.geterror()}")
                levels.append(np.asarray(data).reshape(spec.height, spec.width, spec.nchannels))
            else:
                levels.append(np.empty((spec.height, spec.width, 0)))
            miplevel += 1
        rounding = attrs.get("openexr:roundingmode")
        return ExrImage(
            path=str(path), pixel_type=fmt, channel_names=tuple(spec0.channelnames),
            tiled=spec0.tile_width > 0, tile_size=(spec0.tile_width, spec0.tile_height),
            compression=str(attrs.get("compression", "")),
            level_mode="MIPMAP_LEVELS" if miplevel > 1 else "ONE_LEVEL",
            rounding={0: "down", 1: "up"}.get(rounding, "unknown"),
            attributes=attrs, levels=levels)
    finally:
        inp.close()
