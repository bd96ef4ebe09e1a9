"""The one registry of containers and pixel formats.

Every fact about a container (its name, file extension, magic bytes, size
limit, the option that picks its pixel format, how to write, read and
describe it) and about a pixel format (its encoding, label and container
code) is written here once.  Everything else (the bake options, the writers
of a bake, ``info``, ``check``, the planner, the report) asks the registry.

Adding a container means one module (a writer, a reader and a header
summary) and one :class:`Container` entry in :data:`CONTAINERS`; adding a
pixel format means one :class:`PixelFormat` entry in :data:`PIXEL_FORMATS`.
``tests/test_registry.py`` walks the registry, so a new entry is tested
end to end (write, read back, ``info``, ``check``) without new tests.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from leanbake.formats import dds, exr, ktx2
from leanbake.errors import BadInput
from leanbake.fileio import open_regular

#: Texture channel names, in storage order.
RGBA = ("R", "G", "B", "A")
#: The value of a container's option that picks float16, or float32 when the
#: shininess the bake is checked for is above what float16 holds for the map.
AUTO = "auto"


@dataclass(frozen=True)
class PixelFormat:
    """One way of storing a 4-channel texture in one container.

    Parameters
    ----------
    container : str
        The container's name (a key of :data:`CONTAINERS`).
    name : str
        The value of the container's option (``exr_type``, ``dds_format``).
    encoding : str
        The storage encoding, a key of :data:`leanbake.core.encoding.ENCODINGS`.
    code : int or None
        The container's own format number (DXGI for DDS), None where the
        container has none (EXR names its pixel type).
    """
    container: str
    name: str
    encoding: str
    code: int | None = None

    @property
    def label(self) -> str:
        """Name in messages and tables: ``EXR half``, ``DDS unorm16``.

        Returns
        -------
        str
            The container's title and the format's option value.
        """
        return f"{CONTAINERS[self.container].title} {self.name}"

    @property
    def key(self) -> str:
        """Name in report options and file names: ``exr-half``, ``dds-unorm16``.

        Returns
        -------
        str
            ``CONTAINER-NAME``.
        """
        return f"{self.container}-{self.name}"

    def record(self) -> dict:
        """The manifest's ``pixel_format`` record of a texture in this format.

        Returns
        -------
        dict
            The container's own record (:attr:`Container.pixel_record`).
        """
        return CONTAINERS[self.container].pixel_record(self)


@dataclass(frozen=True)
class Container:
    """One texture container.

    Parameters
    ----------
    name : str
        Name in options, manifests and scene files (``exr``).
    title : str
        Name in messages (``EXR``).
    extension : str
        File extension with the dot.
    magic : bytes
        The first bytes of every file of this container.
    option : str
        The :class:`~leanbake.options.BakeOptions` field that picks the pixel format.
    default_format : str
        That option's default value.
    max_side : int or None
        Largest width or height the container's common readers accept.
    write : callable
        ``write(path, levels, pixel_format, semantics, wrap)``: stage the
        stored levels (largest first, (h, w, 4) each, in the encoding's
        dtype) to ``path``.  ``semantics``: the 4 channel semantics;
        ``wrap``: periodic | clamp.
    read : callable
        ``read(path) -> list of (h, w, 4) stored levels``.
    describe : callable
        ``describe(path) -> dict``: header facts only, no pixels.
    header : callable
        ``header(path) -> (pixel_format name, width, height, levels)``,
        from the header alone; ``check`` compares it with the manifest.
    pixel_record : callable
        ``pixel_record(pixel_format) -> dict``, the manifest's record.
    written_by_default : bool
        Whether a bake writes this container when ``--format`` is not given.
    auto : tuple of str, optional
        (narrow, wide) pixel formats that the option value :data:`AUTO`
        chooses between, or None where the container has no such choice.
    open : callable, optional
        ``open(path) -> TextureReader``: the header at once, then pixels in
        row bands, so ``check`` needs memory for one band, not one texture.
        Without it :func:`open_texture` reads the header with ``header`` and
        the pixels with ``read`` (the whole chain at once).
    stream : callable or None
        ``stream(path, width, height, levels, pixel_format, semantics, wrap, **write_options)``
        -> a writer with ``write_rows(level, r0, rows)``, ``close()`` and
        ``abort()`` that gets a bake's levels band by band (the banded
        pipeline, :mod:`leanbake.core.banded`).  None: :func:`open_stream`
        collects the levels and calls ``write`` at ``close``.
    write_options : tuple of str
        The :class:`~leanbake.options.BakeOptions` fields ``write`` and
        ``stream`` take as keyword arguments (``exr_compression``).
    """
    name: str
    title: str
    extension: str
    magic: bytes
    option: str
    default_format: str
    max_side: int | None
    write: Callable
    read: Callable
    describe: Callable
    header: Callable
    pixel_record: Callable
    written_by_default: bool = True
    auto: tuple[str, str] | None = None
    open: Callable | None = None
    stream: Callable | None = None
    write_options: tuple[str, ...] = ()

    @property
    def pixel_formats(self) -> dict[str, PixelFormat]:
        """This container's pixel formats by option value, in registry order.

        Returns
        -------
        dict
            Option value (``half``, ``unorm16``) -> :class:`PixelFormat`.
        """
        return {pf.name: pf for pf in PIXEL_FORMATS if pf.container == self.name}

    @property
    def choices(self) -> tuple[str, ...]:
        """The values its option accepts: every pixel format, and :data:`AUTO` where it has one.

        Returns
        -------
        tuple of str
        """
        return tuple(self.pixel_formats) + ((AUTO,) if self.auto else ())

    def resolve(self, value: str, wide: bool = False) -> PixelFormat:
        """The pixel format an option value stands for (:data:`AUTO`: narrow, or wide if ``wide``).

        Parameters
        ----------
        value : str
            An option value from :attr:`choices`.
        wide : bool
            Resolve :data:`AUTO` to the wide format (the map needs more precision).

        Returns
        -------
        PixelFormat
            BadInput for an unknown value.
        """
        if value == AUTO and self.auto:
            value = self.auto[1] if wide else self.auto[0]
        return pixel_format(self.name, value)


# --- Streaming readers ------------------------------------------------------

@dataclass
class TextureHeader:
    """What a texture file's header says, before any pixel is read.

    Parameters
    ----------
    pixel_format : str
        The registry's pixel format name (``half``, ``unorm16``), or
        ``DXGI n`` / the file's own name for a format the registry lacks.
    channels : int
        Channels per texel.
    level_sizes : list of (int, int)
        (width, height) of every level, largest first.
    """
    pixel_format: str
    channels: int
    level_sizes: list


class TextureReader:
    """A texture file opened for streaming: :attr:`header`, then :meth:`rows` band by band.

    ``band``: row bands start at multiples of this many rows (a tiled file's
    tile height).  Use as a context manager.

    Parameters
    ----------
    header : TextureHeader
        The file's header.
    rows : callable
        ``rows(level, y0, y1)`` -> (y1 - y0, w, C) stored texels.
    close : callable
        Releases the file.
    band : int
        Row-band alignment in rows.
    """

    def __init__(self, header: TextureHeader, rows: Callable, close: Callable = lambda: None, band: int = 1):
        self.header, self._rows, self._close, self.band = header, rows, close, band

    def rows(self, level: int, y0: int, y1: int) -> np.ndarray:
        """Stored texels of rows ``y0:y1`` of ``level``: (y1 - y0, w, C) in the stored dtype.

        Parameters
        ----------
        level : int
            Mip level, 0 the largest.
        y0, y1 : int
            Row range of that level, row 0 at the top.

        Returns
        -------
        ndarray
            (y1 - y0, w, C) stored texels (not decoded).
        """
        return self._rows(level, y0, y1)

    def close(self) -> None:
        """Release the file.

        Returns
        -------
        None
        """
        self._close()

    def __enter__(self) -> "TextureReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _chain(width: int, height: int, levels: int) -> list[tuple[int, int]]:
    sizes = [(width, height)]
    while len(sizes) < levels:
        w, h = sizes[-1]
        sizes.append((max(1, w // 2), max(1, h // 2)))
    return sizes


def open_texture(path, container_name: str) -> TextureReader:
    """Open a texture file and read its header only; pixels follow through ``rows``.

    Parameters
    ----------
    path : str or Path
        The texture file (a regular file).
    container_name : str
        A key of :data:`CONTAINERS`.

    Returns
    -------
    TextureReader
        Open on the file; close it (or use it as a context manager).

    Raises
    ------
    BadInput
        One line for a missing, non-regular or unreadable file.
    """
    c = container(container_name)
    if c.open is not None:
        return c.open(Path(path))
    name, w, h, n = c.header(Path(path))  # a container without a streaming reader
    whole: list = []

    def rows(level, y0, y1):
        if not whole:
            whole.extend(c.read(Path(path)))
        return whole[level][y0:y1]
    return TextureReader(TextureHeader(name, len(RGBA), _chain(w, h, n)), rows)


# --- EXR -------------------------------------------------------------------

def _exr_write(path, levels, pf: PixelFormat, semantics, wrap: str, exr_compression: str = "zip") -> None:
    exr.write_exr(path, levels, RGBA, pf.name, wrap=wrap,
                  attributes={"leanbake:semantics": ",".join(semantics)}, compression=exr_compression)


def _exr_stream(path, width, height, levels, pf: PixelFormat, semantics, wrap: str,
                exr_compression: str = "zip"):
    return exr.open_stream(path, width, height, levels, RGBA, pf.name, wrap=wrap,
                           attributes={"leanbake:semantics": ",".join(semantics)},
                           compression=exr_compression)


def _exr_header(path) -> tuple[str, int, int, int]:
    img = exr.read_exr(path, read_pixels=False)
    return img.pixel_type, img.width, img.height, len(img.levels)


def _exr_open(path) -> TextureReader:
    r = exr.ExrReader(path)
    return TextureReader(TextureHeader(r.pixel_type, r.nchannels, list(r.level_sizes)), r.rows, r.close, r.band)


def _exr_describe(path) -> dict:
    img = exr.read_exr(path, read_pixels=False)
    return {"pixel_type": img.pixel_type, "channels": list(img.channel_names),
            "semantics": img.attributes.get("leanbake:semantics", ""), "tiled": img.tiled,
            "tile_size": list(img.tile_size), "compression": img.compression,
            "level_mode": img.level_mode, "rounding": img.rounding,
            "width": img.width, "height": img.height, "mip_count": len(img.levels),
            "level_sizes": [[lv.shape[1], lv.shape[0]] for lv in img.levels]}


# --- DDS -------------------------------------------------------------------

def _dds_write(path, levels, pf: PixelFormat, semantics, wrap: str) -> None:
    dds.write_dds(path, levels, pf.code)


def _dds_stream(path, width, height, levels, pf: PixelFormat, semantics, wrap: str) -> dds.DdsStreamWriter:
    return dds.DdsStreamWriter(path, width, height, levels, pf.code)


def _dds_name(code: int) -> str:
    names = {pf.code: pf.name for pf in PIXEL_FORMATS if pf.container == "dds"}
    return names.get(code, f"DXGI {code}")


def _dds_header(path) -> tuple[str, int, int, int]:
    img = dds.read_dds_header(path)
    return _dds_name(img.dxgi_format), img.width, img.height, img.mip_count


def _dds_open(path) -> TextureReader:
    f = open_regular(path)  # BadInput for a missing or non-regular file
    try:
        img = dds.parse_header(f.read(dds.DATA_OFFSET), os.fstat(f.fileno()).st_size, str(path))
    except BaseException:
        f.close()
        raise
    return TextureReader(TextureHeader(_dds_name(img.dxgi_format), img.channels, list(img.level_sizes)),
                         lambda k, y0, y1: dds.read_dds_rows(f, img, k, y0, y1), f.close)


def _dds_describe(path) -> dict:
    return dds.describe(dds.read_dds_header(path))  # the header only, however large the file


# --- KTX2 ------------------------------------------------------------------

def _ktx2_write(path, levels, pf: PixelFormat, semantics, wrap: str) -> None:
    ktx2.write_ktx2(path, levels, pf.code)


def _ktx2_header(path) -> tuple[str, int, int, int]:
    img = ktx2.read_ktx2(path)
    names = {pf.code: pf.name for pf in PIXEL_FORMATS if pf.container == "ktx2"}
    return names.get(img.vk_format, f"VkFormat {img.vk_format}"), img.width, img.height, len(img.levels)


CONTAINERS: dict[str, Container] = {c.name: c for c in (
    Container("exr", "EXR", ".exr", b"\x76\x2f\x31\x01", "exr_type", "half", None,
              write=_exr_write, read=lambda path: exr.read_exr(path).levels,
              describe=_exr_describe, header=_exr_header,
              pixel_record=lambda pf: {"exr_type": pf.name}, open=_exr_open,
              stream=_exr_stream, write_options=("exr_compression",)),
    Container("dds", "DDS", ".dds", b"DDS ", "dds_format", "unorm16", dds.MAX_SIDE,
              write=_dds_write, read=lambda path: dds.read_dds(path).levels,
              describe=_dds_describe, header=_dds_header,
              pixel_record=lambda pf: {"dxgi_format": pf.code, "dxgi_name": dds.FORMAT_NAMES[pf.code]},
              auto=("float16", "float32"), open=_dds_open, stream=_dds_stream),
    Container("ktx2", "KTX2", ".ktx2", ktx2.IDENTIFIER, "ktx2_format", "float16", ktx2.MAX_SIDE,
              write=_ktx2_write, read=lambda path: ktx2.read_ktx2(path).levels,
              describe=lambda path: ktx2.describe(ktx2.read_ktx2(path)), header=_ktx2_header,
              pixel_record=lambda pf: {"vk_format": pf.code, "vk_name": ktx2.FORMAT_NAMES[pf.code]},
              written_by_default=False, auto=("float16", "float32")),
)}

#: The containers a bake writes when ``--format`` is not given.
DEFAULT_FORMATS = tuple(c.name for c in CONTAINERS.values() if c.written_by_default)

#: Every pixel format, ordered from the least to the most precise encoding.
#: EXR half, DDS float16 and KTX2 float16 are the same numbers (IEEE half) in three containers.
PIXEL_FORMATS: tuple[PixelFormat, ...] = (
    PixelFormat("exr", "half", "half"),
    PixelFormat("dds", "float16", "half", dds.DXGI_FORMATS["R16G16B16A16_FLOAT"]),
    PixelFormat("ktx2", "float16", "half", ktx2.VK_FORMATS["R16G16B16A16_SFLOAT"]),
    PixelFormat("dds", "unorm16", "unorm16", dds.DXGI_FORMATS["R16G16B16A16_UNORM"]),
    PixelFormat("ktx2", "unorm16", "unorm16", ktx2.VK_FORMATS["R16G16B16A16_UNORM"]),
    PixelFormat("dds", "snorm16", "snorm16", dds.DXGI_FORMATS["R16G16B16A16_SNORM"]),
    PixelFormat("ktx2", "snorm16", "snorm16", ktx2.VK_FORMATS["R16G16B16A16_SNORM"]),
    PixelFormat("exr", "float", "float"),
    PixelFormat("dds", "float32", "float", dds.DXGI_FORMATS["R32G32B32A32_FLOAT"]),
    PixelFormat("ktx2", "float32", "float", ktx2.VK_FORMATS["R32G32B32A32_SFLOAT"]),
)

#: Largest side any container accepts: inputs larger than this are refused.
MAX_SIDE = min(c.max_side for c in CONTAINERS.values() if c.max_side)

#: The pixel-format label of every encoding a LEAN pair can be stored in -> encoding name.
ENCODING_LABELS = {pf.label: pf.encoding for pf in PIXEL_FORMATS}


def container(name: str) -> Container:
    """The registry entry of a container by name, or BadInput.

    Parameters
    ----------
    name : str
        ``exr``, ``dds``, ``ktx2`` ...

    Returns
    -------
    Container
    """
    try:
        return CONTAINERS[name]
    except KeyError:
        raise BadInput(f"unknown container {name!r}; expected one of {', '.join(CONTAINERS)}") from None


def pixel_format(container_name: str, name: str) -> PixelFormat:
    """The registry entry of one of a container's pixel formats, or BadInput.

    Parameters
    ----------
    container_name : str
        A key of :data:`CONTAINERS`.
    name : str
        The container's option value (``half``, ``unorm16``).

    Returns
    -------
    PixelFormat
    """
    formats = container(container_name).pixel_formats
    try:
        return formats[name]
    except KeyError:
        raise BadInput(f"unknown {container_name} pixel format {name!r}; "
                       f"expected one of {', '.join(formats)}") from None


def by_key(key: str) -> PixelFormat:
    """A pixel format by its :attr:`PixelFormat.key` (``exr-half``), or BadInput.

    Parameters
    ----------
    key : str
        ``CONTAINER-NAME``.

    Returns
    -------
    PixelFormat
    """
    for pf in PIXEL_FORMATS:
        if pf.key == key:
            return pf
    raise BadInput(f"unknown pixel format {key!r}; expected one of "
                   f"{', '.join(pf.key for pf in PIXEL_FORMATS)}")


def sniff(path) -> Container | None:
    """The container whose magic bytes start ``path`` (reads only those bytes), or None.

    Parameters
    ----------
    path : str or Path
        A regular file (never blocks on a FIFO).

    Returns
    -------
    Container or None
    """
    longest = max(len(c.magic) for c in CONTAINERS.values())
    with open_regular(path) as f:  # never blocks on a FIFO
        head = f.read(longest)
    for c in CONTAINERS.values():
        if head.startswith(c.magic):
            return c
    return None


def read_levels(path, container_name: str) -> list[np.ndarray]:
    """The stored texels of every level of a texture file, (h, w, 4) each.

    Parameters
    ----------
    path : str or Path
        The texture file.
    container_name : str
        A key of :data:`CONTAINERS`.

    Returns
    -------
    list of ndarray
        (h, w, 4) stored texels (not decoded) per level, level 0 first.
    """
    return container(container_name).read(Path(path))


def manifest_format(container_name: str, record: dict) -> str | None:
    """The pixel format name of a manifest's ``pixel_format`` record, or None if no entry has it.

    Parameters
    ----------
    container_name : str
        A key of :data:`CONTAINERS`.
    record : dict
        A manifest texture's ``pixel_format`` record.

    Returns
    -------
    str or None
        The option value (``half``, ``unorm16``).
    """
    for pf in container(container_name).pixel_formats.values():
        if pf.record() == record:
            return pf.name
    return None


def write_options(container_name: str, options) -> dict:
    """The keyword arguments a container's ``write``/``stream`` takes from BakeOptions ``options``.

    Parameters
    ----------
    container_name : str
        A key of :data:`CONTAINERS`.
    options : BakeOptions
        The bake's options.

    Returns
    -------
    dict
        Option name -> value, for :attr:`Container.write_options`.
    """
    return {k: getattr(options, k) for k in container(container_name).write_options}


class _CollectingStream:
    """A stream writer for a container without one: keeps the levels, writes them at close."""

    def __init__(self, c: Container, path, width, height, levels, pf, semantics, wrap, **kw) -> None:
        self._write = lambda chain: c.write(path, chain, pf, semantics, wrap, **kw)
        self.levels = [None] * levels
        self.sizes = [(max(1, width >> k), max(1, height >> k)) for k in range(levels)]

    def write_rows(self, level: int, r0: int, rows: np.ndarray) -> None:
        if self.levels[level] is None:
            w, h = self.sizes[level]
            self.levels[level] = np.zeros((h, w) + rows.shape[2:], rows.dtype)
        self.levels[level][r0:r0 + rows.shape[0]] = rows

    def close(self) -> None:
        chain, self.levels = self.levels, []
        self._write(chain)

    def abort(self) -> None:
        self.levels = []


def open_stream(path, width: int, height: int, levels: int, pf: PixelFormat, semantics, wrap: str,
                options=None):
    """A writer for one texture of a banded bake: ``write_rows(level, r0, rows)``, ``close()``, ``abort()``.

    ``rows``: (n, w, 4) stored texels of ``pf``'s encoding; level 0 arrives in
    row order.  ``options``: the BakeOptions whose :attr:`Container.write_options` apply.

    Parameters
    ----------
    path : str or Path
        The (staged) file to write.
    width, height : int
        Level-0 size in texels.
    levels : int
        Mip levels (ROUND_DOWN chain).
    pf : PixelFormat
        The pixel format written.
    semantics : tuple of str
        The 4 channel semantics (``N.x`` ...).
    wrap : str
        ``periodic`` or ``clamp``, recorded in the file.
    options : BakeOptions, optional
        Supplies the container's write options.

    Returns
    -------
    object
        The stream writer; ``close()`` completes the file, ``abort()`` drops it.
    """
    c = container(pf.container)
    kw = write_options(pf.container, options) if options is not None else {}
    if c.stream is None:
        return _CollectingStream(c, path, width, height, levels, pf, semantics, wrap, **kw)
    return c.stream(path, width, height, levels, pf, semantics, wrap, **kw)
