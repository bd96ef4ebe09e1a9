"""Input decoding: height or tangent-space normal maps in, bump slopes out.

Images are read with OpenImageIO in their native type and converted to float64:
unsigned-integer data becomes [0, 1] (``c / (2^bits - 1)``), float data is
taken as it is.  No colour transform is ever applied (no sRGB decode).
Only regular files are opened; alpha is read unassociated (as stored, never
multiplied into the colour) and ignored by the bake; deep images and files of
several images (multi-part EXR, multi-page TIFF) are refused.

* **Heights** (1 channel, or RGB with equal channels): ``h`` in stored units,
  times ``height_scale`` gives texels; slopes ``b = -grad h`` (see
  :func:`leanbake.core.maths.slopes_from_height`).
* **Normals** (2, 3 or 4 channels): unorm data decodes as ``2c - 1``, float
  data as it is.  Two channels (RG, BC5-style) get ``z = sqrt(1 - x^2 - y^2)``.
  Every normal is renormalized; n.z is clamped to at least
  :data:`leanbake.core.maths.NZ_MIN`.  The map is read in the ``normal_y``
  convention (or ``input_normal_y``, flipping y), and the outputs are in ``normal_y``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np
import OpenImageIO as oiio

from leanbake.core import maths
from leanbake.errors import BadInput
from leanbake.formats import registry
from leanbake.formats.oiio_text import oiio_error, oiio_path
from leanbake.fileio import require_regular_file

MAX_SIDE = registry.MAX_SIDE  # the smallest container limit per side (DDS, DirectXTex)
KINDS = ("height", "normal", "auto")
INTEGER_TYPES = {"uint8": 8, "uint16": 16, "uint32": 32, "uint": 32}


@dataclass
class SourceImage:
    """A decoded input image.

    ``raw``: (H, W, C) in the file's own type (unsigned integers as they are
    stored; half, float or double as floats), so a 16-bit map costs 2 bytes
    per texel and channel.  ``pixels``: the same as float64, unorm types
    scaled to [0, 1] (``c / (2^bits - 1)``), made on first use.
    ``pixel_type``: the file's stored type (uint8, uint16, half, float...).

    Parameters
    ----------
    path : str
        The file read.
    raw : ndarray
        (H, W, C) pixels in the file's type, row 0 at the top.
    pixel_type : str
        OpenImageIO's name of the stored type.
    channel_names : tuple of str
        The file's channel names.
    alpha_channel : int
        Index of the alpha channel, -1 for none.
    decoder : _RowDecoder, optional
        While rows are still being decoded (:func:`read_image` with ``progressive``):
        every accessor here waits for the rows it reads.
    """
    path: str
    raw: np.ndarray
    pixel_type: str
    channel_names: tuple[str, ...]
    alpha_channel: int = -1
    decoder: "_RowDecoder | None" = field(default=None, repr=False, compare=False)

    def decoded(self, rows: int | None = None) -> np.ndarray:
        """``raw`` once its first ``rows`` rows (None: all) are decoded.

        Parameters
        ----------
        rows : int, optional
            Rows needed from the top.

        Returns
        -------
        ndarray
            (H, W, C) ``raw``; BadInput when the file cannot be decoded that far.
        """
        if self.decoder is not None:
            self.decoder.upto(self.raw.shape[0] if rows is None else rows)
        return self.raw

    @contextlib.contextmanager
    def decoding(self):
        """The span in which rows are decoded on demand: C libraries' messages on file descriptor 2
        are caught for the one-line error (as in :func:`read_image`), and every row is decoded
        by the end.  A no-op for an image read whole.

        Returns
        -------
        context manager
            BadInput (with libpng's reason) when the file cannot be decoded.
        """
        if self.decoder is None:
            yield
            return
        notes: list[str] = []
        try:
            with _library_messages(notes):
                yield
                self.decoded()
        except BadInput as e:
            if notes and notes[-1] not in str(e):
                raise BadInput(f"{e} ({notes[-1]})") from None
            raise
        finally:
            self.decoder.close()

    @cached_property
    def pixels(self) -> np.ndarray:
        """All channels as float64, made on first use.

        Returns
        -------
        ndarray
            (H, W, C) float64; unorm types scaled to [0, 1].
        """
        return to_float64(self.decoded())

    @property
    def colour_index(self) -> list[int]:
        """The channels other than alpha (alpha never affects a bake).

        Returns
        -------
        list of int
            Channel indices into ``raw``, in file order.
        """
        return [k for k in range(self.raw.shape[2]) if k != self.alpha_channel]

    @property
    def colour(self) -> np.ndarray:
        """(H, W, C') the pixels without the alpha channel (alpha never affects a bake).

        Returns
        -------
        ndarray
            (H, W, C') float64, unorm types scaled to [0, 1].
        """
        if self.alpha_channel < 0:
            return self.pixels
        return np.delete(self.pixels, self.alpha_channel, axis=-1)

    def rows(self, index) -> np.ndarray:
        """float64 colour pixels (alpha left out) of the rows ``index`` (a slice or an index array), (n, W, C').

        Parameters
        ----------
        index : slice or ndarray
            Rows of ``raw`` (an index array may repeat or reorder rows).

        Returns
        -------
        ndarray
            (n, W, C') float64, unorm types scaled to [0, 1].
        """
        if self.decoder is not None:   # the rows asked for, decoded first
            picked = np.arange(self.raw.shape[0])[index]
            self.decoded(int(np.max(picked)) + 1 if np.size(picked) else 0)
        rows = self.raw[index]
        return to_float64(rows if self.alpha_channel < 0 else rows[..., self.colour_index])

    @property
    def unorm(self) -> bool:
        """Whether the stored type is an unsigned integer (unorm).

        Returns
        -------
        bool
            True for uint8, uint16, uint32.
        """
        return self.pixel_type in INTEGER_TYPES

    @property
    def shape(self) -> tuple[int, int, int]:
        """The image shape.

        Returns
        -------
        tuple of int
            (H, W, C) of ``raw``, alpha included.
        """
        return self.raw.shape


def to_float64(raw: np.ndarray) -> np.ndarray:
    """float64 copy of native pixels; unsigned integers scaled to [0, 1] exactly as ``c / (2^bits - 1)``.

    Parameters
    ----------
    raw : ndarray
        Pixels of any shape in their stored dtype.

    Returns
    -------
    ndarray
        Same shape, float64 (floats unchanged in value).
    """
    out = raw.astype(np.float64)
    if raw.dtype.kind == "u":
        out /= np.iinfo(raw.dtype).max
    return out


@dataclass
class Slopes:
    """Level-0 slopes of a source: ``b`` is (H, W, 2) float64, dimensionless.

    ``clamped``: texels whose slope was limited to ``MAX_SLOPE`` (n.z < NZ_MIN).
    ``invalid``: normal texels with n.z <= 0 or zero length (also clamped).

    Parameters
    ----------
    b : ndarray
        (H, W, 2) float64 texel-space slopes (b.x, b.y), height per texel.
    kind : str
        ``height`` or ``normal``.
    clamped : int
        Texels limited to ``MAX_SLOPE``.
    invalid : int
        Normal texels with n.z <= 0 or zero length.
    """
    b: np.ndarray
    kind: str
    clamped: int
    invalid: int

    @property
    def texels(self) -> int:
        """The number of texels.

        Returns
        -------
        int
            H * W.
        """
        return self.b.shape[0] * self.b.shape[1]


@contextlib.contextmanager
def _library_messages(notes: list[str]):
    """Catch what C libraries print on file descriptor 2 while reading.

    libpng's default error handler prints "libpng error: ..." itself; those
    lines are collected into ``notes`` (to go into our one-line error) instead
    of appearing as stray stderr lines.  Any other output is passed on.
    """
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        sys.stderr.flush()
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            for line in tmp.read().decode("utf-8", "replace").splitlines():
                if line.startswith("libpng"):
                    notes.append(line.partition(":")[2].strip())
                elif line.strip():
                    sys.stderr.write(line + "\n")


#: Peak memory per base texel of the in-memory float64 pipeline (layers,
#: mixtures, reports and the tent mip filter), measured (4096^2: about 2.6 GB;
#: with --shininess, which quantizes every encoding, about 3.5 GB).  A box
#: bake uses the banded pipeline and its own estimate
#: (:func:`leanbake.core.banded.memory_need`).
BAKE_BYTES_PER_TEXEL = 220


def available_memory() -> int | None:
    """Bytes of memory available now (Linux MemAvailable), or None when unknown.

    Returns
    -------
    int or None
        Bytes, None where ``/proc/meminfo`` cannot be read.
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


#: ``need(width, height, channels, bytes per channel) -> bytes`` of a bake.
MemoryNeed = Callable[[int, int, int, int], int]


def in_memory_need(w: int, h: int, c: int, itemsize: int) -> int:
    """Peak bytes of the in-memory float64 pipeline for a w x h map.

    Parameters
    ----------
    w, h : int
        Size in texels.
    c : int
        Channels (unused: the float64 pipeline's peak does not depend on it).
    itemsize : int
        Bytes per stored channel (unused, as ``c``).

    Returns
    -------
    int
        ``w * h * BAKE_BYTES_PER_TEXEL`` bytes.
    """
    return w * h * BAKE_BYTES_PER_TEXEL


def bake_memory(w: int, h: int) -> int:
    """Peak bytes one bake of a w x h source may need, for scheduling scene jobs (an upper bound:
    the in-memory float64 pipeline's).

    Parameters
    ----------
    w, h : int
        Source size in texels.

    Returns
    -------
    int
        Bytes.
    """
    return in_memory_need(w, h, 1, 2)


def check_memory(path: str, w: int, h: int, need: int | None = None) -> None:
    """Fail clearly, before reading pixels, when a bake of w x h would not fit in memory.

    ``need``: the bake's peak bytes (default: the in-memory float64 pipeline's).

    Parameters
    ----------
    path : str
        The input, for the message.
    w, h : int
        Size in texels.
    need : int, optional
        Peak bytes of the bake.

    Returns
    -------
    None
        BadInput when ``need`` exceeds the memory available (no check when unknown).
    """
    need = w * h * BAKE_BYTES_PER_TEXEL if need is None else need
    have = available_memory()
    if have is not None and need > have:
        raise BadInput(f"{path}: a {w}x{h} bake needs about {need / 2**30:.1f} GiB of memory; "
                       f"{have / 2**30:.1f} GiB is available")


def read_image(path: str, memory_need: MemoryNeed = in_memory_need, progressive: bool = False) -> SourceImage:
    """Read an image with OpenImageIO and check it is something we can bake.

    Fails with BadInput for a missing, unreadable, truncated, zero-size,
    oversized (> 16384 per side, or more than ``memory_need`` says fits in
    memory) image, an unsupported channel count, or NaN/Inf pixels.
    Pixels stay in the file's type (:attr:`SourceImage.raw`).

    Parameters
    ----------
    path : str or Path
        A regular file (FIFOs and devices are refused).
    memory_need : MemoryNeed
        ``need(width, height, channels, bytes per channel) -> bytes`` of the bake.
    progressive : bool
        For a one-channel scanline image of integer pixels (which cannot hold NaN,
        and whose kind is known without its pixels): check the header and
        return at once, the rows decoded as they are asked for, inside
        :meth:`SourceImage.decoding` (the banded pipeline's statistics pass runs
        beside the decoding).  Decoding errors then surface there, as one line.

    Returns
    -------
    SourceImage
        The single image of the file, (H, W, C) with C in 1..4.
    """
    notes: list[str] = []
    try:
        with _library_messages(notes):
            return _read_image(str(path), memory_need, progressive)
    except BadInput as e:
        if notes and notes[-1] not in str(e):
            raise BadInput(f"{e} ({notes[-1]})") from None
        raise


def _open_config() -> oiio.ImageSpec:
    """Reader hints: keep alpha unassociated (never premultiply colour by alpha on read)."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    return config


def _check_single_image(path: str, inp, spec) -> None:
    """Refuse deep images and files of several images (multi-part EXR, multi-page TIFF)."""
    if spec.deep:
        raise BadInput(f"{path}: a deep image (several samples per pixel); leanbake bakes flat images only")
    if inp.seek_subimage(1, 0):
        parts = 2
        while inp.seek_subimage(parts, 0):
            parts += 1
        raise BadInput(f"{path}: holds {parts} images (parts or pages); leanbake reads single-image "
                       "files only, extract the one to bake")
    oiio_error(inp)  # seeking past the last image is not an error: discard it


def _read_image(path: str, memory_need: MemoryNeed, progressive: bool = False) -> SourceImage:
    require_regular_file(path)  # a FIFO or device would block or never end
    inp = oiio.ImageInput.open(oiio_path(path), _open_config())
    if inp is None:
        raise BadInput(f"{path}: cannot read image: {oiio_error(default='unknown format')}")
    handed_over = False
    try:
        spec = inp.spec()
        _check_single_image(path, inp, spec)
        if not inp.seek_subimage(0, 0):
            raise BadInput(f"{path}: cannot read image: {oiio_error(inp, default='no first image')}")
        spec = inp.spec()
        w, h, c = spec.width, spec.height, spec.nchannels
        if w <= 0 or h <= 0:
            raise BadInput(f"{path}: image has zero size ({w}x{h})")
        if w > MAX_SIDE or h > MAX_SIDE:
            raise BadInput(f"{path}: {w}x{h} is larger than {MAX_SIDE} per side, the limit of the DDS container")
        if c not in (1, 2, 3, 4):
            raise BadInput(f"{path}: {c} channels; expected 1 (height), 2 (RG normal), "
                           "3 or 4 (RGB[A] normal or grey height)")
        pixel_type = str(spec.format)
        check_memory(path, w, h, memory_need(w, h, c, spec.format.size()))
        # Unsigned integers are kept native and scaled in float64 when used
        # (exact c / (2^bits - 1)); OpenImageIO's own conversion would round to float32.
        native = pixel_type in INTEGER_TYPES or pixel_type == "half"
        # one channel: kind detection reads no pixels; scanline files only (a tiled file has no
        # scanlines to read in order)
        if progressive and pixel_type in INTEGER_TYPES and c == 1 and spec.tile_width == 0:
            raw = np.empty((h, w, c), _INTEGER_DTYPES[pixel_type])
            img = SourceImage(path, raw, pixel_type, tuple(spec.channelnames), spec.alpha_channel,
                              _RowDecoder(path, inp, raw))
            handed_over = True
            return img
        data = inp.read_image(0, 0, 0, c, oiio.UNKNOWN if native else
                              oiio.FLOAT if pixel_type != "double" else oiio.DOUBLE)
        err = oiio_error(inp, default="")
        if data is None or err:
            raise BadInput(f"{path}: cannot read pixels: {err or 'truncated or corrupt'}")
        raw = np.asarray(data).reshape(h, w, c)
    finally:
        if not handed_over:
            inp.close()
    if raw.dtype.kind == "f":
        bad = sum(int(np.count_nonzero(~np.isfinite(raw[r:r + 256]))) for r in range(0, h, 256))
        if bad:
            raise BadInput(f"{path}: {bad} pixel values are NaN or Inf")
    return SourceImage(path, raw, pixel_type, tuple(spec.channelnames), spec.alpha_channel)


#: Largest |height| x height scale a bake differentiates: a slope filter adds up to eight
#: scaled heights (sobel's weights), and every sum must stay inside float64.
MAX_SCALED_HEIGHT = float(np.finfo(np.float64).max) / 8


def check_height_range(img: "SourceImage", height_scale: float, path) -> None:
    """Refuse a float height map whose heights times ``height_scale`` leave float64's range.

    An integer map's heights lie in [0, 1], so only float maps are checked (one pass, in
    bands of rows).  Past the range a difference of two infinite heights is NaN, a slope no
    clamping can repair.

    Parameters
    ----------
    img : SourceImage
        A decoded height map; its first channel is the height.
    height_scale : float
        Height per unit of the source, in texels.
    path : str or Path
        The input, for the message.

    Returns
    -------
    None
        BadInput, one line, when max |height| x |height_scale| > :data:`MAX_SCALED_HEIGHT`.
    """
    raw = img.raw
    if raw.dtype.kind != "f" or raw.size == 0:
        return
    peak = max(float(np.max(np.abs(raw[r:r + 256, :, 0]))) for r in range(0, raw.shape[0], 256))
    if peak * abs(float(height_scale)) > MAX_SCALED_HEIGHT:
        raise BadInput(f"{path}: heights up to {peak:.4g} times --height-scale {height_scale:.4g} exceed "
                       f"float64's range for slopes ({MAX_SCALED_HEIGHT:.4g}); lower the height scale")


_INTEGER_DTYPES = {"uint8": np.dtype(np.uint8), "uint16": np.dtype(np.uint16), "uint32": np.dtype(np.uint32),
                   "uint": np.dtype(np.uint32)}


class _RowDecoder:
    """Rows of an open image decoded in order, on demand, by whichever thread needs them first.

    Parameters
    ----------
    path : str
        The file (for messages).
    inp : OpenImageIO.ImageInput
        Open on the image, positioned at subimage 0; closed when every row is in.
    raw : ndarray
        (H, W, C) receiving the rows, in the file's type.
    """

    def __init__(self, path: str, inp, raw: np.ndarray) -> None:
        self.path, self.inp, self.raw = path, inp, raw
        self.next = 0
        self.chunk = max(64, (1 << 18) // max(1, raw.shape[1]))
        self.error: str | None = None
        self.lock = threading.Lock()

    def upto(self, rows: int) -> None:
        """Decode until the first ``rows`` rows are in (BadInput when the file cannot be read).

        OpenImageIO releases the interpreter while it decodes, so threads that need
        no new rows go on meanwhile.
        """
        if self.next >= rows and self.error is None:
            return
        h, w, c = self.raw.shape
        with self.lock:
            while self.next < rows or self.error is not None:
                if self.error is not None:
                    raise BadInput(self.error)
                if self.inp is None:
                    raise BadInput(f"{self.path}: closed after {self.next} of {h} rows were decoded")
                y0, y1 = self.next, min(h, max(rows, self.next + self.chunk))
                data = self.inp.read_scanlines(0, 0, y0, y1, 0, 0, c, oiio.UNKNOWN)
                err = oiio_error(self.inp, default="")
                if data is None or err:
                    self.error = f"{self.path}: cannot read pixels: {err or 'truncated or corrupt'}"
                    continue
                self.raw[y0:y1] = np.asarray(data).reshape(y1 - y0, w, c)
                self.next = y1
            if self.next == h:
                self.close()

    def close(self) -> None:
        """Close the file (safe to call twice; rows not yet decoded stay undecoded)."""
        inp, self.inp = self.inp, None
        if inp is not None:
            inp.close()


def detect_kind(img: SourceImage, requested: str = "auto") -> str:
    """``height`` or ``normal``: the requested kind, or the one ``auto`` implies.

    auto: 1 channel, or 3-4 channels with R == G == B everywhere, is a height
    map; any other 2-, 3- or 4-channel image is a normal map.  An alpha
    channel (as the file declares it) is not counted: grey + alpha is a
    height map, RGBA a normal map or, with R == G == B, a height map.

    Parameters
    ----------
    img : SourceImage
        The decoded image.
    requested : str
        ``auto``, ``height`` or ``normal``.

    Returns
    -------
    str
        ``height`` or ``normal``; BadInput when the image cannot be the kind requested.
    """
    if requested not in KINDS:
        raise BadInput(f"unknown kind {requested!r}; expected one of {', '.join(KINDS)}")
    c = len(img.colour_index)
    if requested == "height":
        if c == 2:
            raise BadInput(f"{img.path}: a 2-channel image cannot be a height map")
        return "height"
    if requested == "normal":
        if c == 1:
            raise BadInput(f"{img.path}: a 1-channel image cannot be a normal map")
        return "normal"
    if c == 1:
        return "height"
    if c >= 3:  # compared in the file's type, on views: no copy of the image
        p, (r, g, b) = img.decoded(), img.colour_index[:3]
        if np.array_equal(p[..., r], p[..., g]) and np.array_equal(p[..., r], p[..., b]):
            return "height"
    return "normal"


def decode_normals(img: SourceImage) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (H, W, 3) of a normal map, and a mask of invalid texels.

    Invalid: zero length or n.z <= 0 after renormalization.  Alpha is ignored
    (read unassociated, so it never scales the stored normal).

    Parameters
    ----------
    img : SourceImage
        A normal map, 2 colour channels (n.z reconstructed) or 3.

    Returns
    -------
    normals : ndarray
        (H, W, 3) float64 unit tangent-space normals in the file's y convention
        (zero-length texels become (0, 0, -1)).
    invalid : ndarray
        (H, W) bool.
    """
    return decode_normal_pixels(img.colour, img.unorm)


def decode_normal_pixels(colour: np.ndarray, unorm: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`decode_normals` of float64 colour pixels (..., C'), unorm-scaled to [0, 1] when ``unorm``.

    Parameters
    ----------
    colour : ndarray
        (n, W, C') float64 colour pixels, C' >= 2.
    unorm : bool
        The pixels are unorm in [0, 1] (mapped to [-1, 1]); else signed as stored.

    Returns
    -------
    normals : ndarray
        (n, W, 3) float64 unit normals.
    invalid : ndarray
        (n, W) bool, zero length or n.z <= 0.
    """
    p = colour[..., :3] if colour.shape[-1] >= 3 else colour[..., :2]
    v = 2.0 * p - 1.0 if unorm else p.copy()
    if v.shape[2] == 2:
        z = np.sqrt(np.clip(1.0 - v[..., 0] ** 2 - v[..., 1] ** 2, 0.0, None))
        v = np.concatenate([v, z[..., None]], axis=-1)
    length = np.linalg.norm(v, axis=-1)
    zero = length == 0
    n = v / np.where(zero, 1.0, length)[..., None]
    n[zero] = (0.0, 0.0, -1.0)
    return n, n[..., 2] <= 0


def normal_map_slopes(n: np.ndarray, invalid: np.ndarray) -> tuple[np.ndarray, int]:
    """Slopes of unit normals with n.z clamped to NZ_MIN; returns (b, clamped count).

    Invalid normals (n.z <= 0) keep their xy direction at the largest slope.

    Parameters
    ----------
    n : ndarray
        (..., 3) unit normals.
    invalid : ndarray
        (...) bool mask of invalid normals.

    Returns
    -------
    b : ndarray
        (..., 2) float64 texel-space slopes (n.x / n.z, n.y / n.z), |b| <= MAX_SLOPE.
    clamped : int
        Texels clamped (n.z < NZ_MIN, invalid ones included).
    """
    b = n[..., :2] / np.maximum(n[..., 2:3], maths.NZ_MIN)
    if np.any(invalid):
        xy = n[invalid, :2]
        r = np.hypot(xy[:, 0], xy[:, 1])
        b[invalid] = xy / np.where(r > 0, r, 1.0)[:, None] * maths.MAX_SLOPE
    b, clamped = maths.clamp_slopes(b)
    steep = int(np.count_nonzero(n[..., 2] < maths.NZ_MIN))
    return b, max(clamped, steep)


def source_slopes(img: SourceImage, kind: str, *, height_scale: float = 1.0,
                  normal_y: str = "gl", edge: str = "wrap",
                  slope_filter: str = "central", input_normal_y: str | None = None) -> Slopes:
    """Level-0 slopes of a decoded image of the given kind, in the ``normal_y`` frame.

    A normal map is read in ``input_normal_y`` (default: ``normal_y``); when the
    two differ its y is flipped.  Height-map slopes are computed in ``normal_y``.

    Parameters
    ----------
    img : SourceImage
        The decoded image.
    kind : str
        ``height`` or ``normal``.
    height_scale : float
        Texels of height per stored unit (height maps).
    normal_y : {"gl", "dx"}
        The output tangent frame's y convention.
    edge : {"wrap", "clamp"}
        Edge handling of the height derivative.
    slope_filter : {"central", "sobel"}
        The height derivative filter.
    input_normal_y : {"gl", "dx"}, optional
        The normal map's own y convention.

    Returns
    -------
    Slopes
        (H, W, 2) float64 texel-space slopes and the clamp counts.
    """
    if kind == "height":
        b = maths.slopes_from_height(img.colour[..., 0], height_scale, edge=edge,
                                     slope_filter=slope_filter, normal_y=normal_y)
        b, clamped = maths.clamp_slopes(b)
        return Slopes(b, kind, clamped, 0)
    n, invalid = decode_normals(img)
    b, clamped = normal_map_slopes(n, invalid)
    if (input_normal_y or normal_y) != normal_y:
        b[..., 1] = -b[..., 1]
    return Slopes(b, kind, clamped, int(np.count_nonzero(invalid)))


#: Texels of slopes made at a time inside a band: the float64 temporaries stay in cache
#: (the same numbers as the whole band at once, about twice as fast).
SLOPE_CHUNK_TEXELS = 1 << 15


def band_slopes(img: SourceImage, kind: str, r0: int, r1: int, *, height_scale: float = 1.0,
                normal_y: str = "gl", edge: str = "wrap", slope_filter: str = "central",
                input_normal_y: str | None = None) -> tuple[np.ndarray, int, int]:
    """:func:`source_slopes` of rows [r0, r1) only: ((2, r1 - r0, W) float64 planes b.x, b.y, clamped, invalid).

    The same arithmetic as the whole-image functions (a height band reads one
    row more on each side, wrapped or clamped by ``edge``), so the slopes are
    the same numbers; only one band of float64 temporaries exists at a time.

    Parameters
    ----------
    img, kind
        As for :func:`source_slopes`.
    r0, r1 : int
        The band's rows, 0 <= r0 < r1 <= H.
    height_scale, normal_y, edge, slope_filter, input_normal_y
        As for :func:`source_slopes`.

    Returns
    -------
    b : ndarray
        (2, r1 - r0, W) float64 texel-space slope planes (b.x, b.y).
    clamped : int
        Texels of the band clamped.
    invalid : int
        Invalid normal texels of the band (0 for height maps).
    """
    if kind == "height":
        h = img.raw.shape[0]
        halo = np.arange(r0 - 1, r1 + 1)
        halo = halo % h if edge == "wrap" else np.clip(halo, 0, h - 1)
        heights = img.rows(halo)[..., 0]
        n, w = r1 - r0, heights.shape[1]
        b = np.empty((2, n, w))
        clamped = 0
        step = max(1, SLOPE_CHUNK_TEXELS // max(1, w))  # each output row needs its rows +-1 only
        for c0 in range(0, n, step):
            c1 = min(n, c0 + step)
            part = maths.band_slopes_from_height(heights[c0:c1 + 2], height_scale, edge=edge,
                                                 slope_filter=slope_filter, normal_y=normal_y,
                                                 out=b[:, c0:c1])
            clamped += maths.clamp_slope_planes(part)
        return b, clamped, 0
    n, invalid = decode_normal_pixels(img.rows(slice(r0, r1)), img.unorm)
    b, clamped = normal_map_slopes(n, invalid)
    if (input_normal_y or normal_y) != normal_y:
        b[..., 1] = -b[..., 1]
    return np.moveaxis(b, -1, 0).copy(), clamped, int(np.count_nonzero(invalid))


def check_clamping(path: str, s: Slopes, max_clamped: float) -> None:
    """Fail when too many texels are invalid or had to be clamped.

    Parameters
    ----------
    path : str
        The input, for the message.
    s : Slopes
        The slopes and their counts.
    max_clamped : float
        Largest fraction of texels (0..1) that may be clamped.

    Returns
    -------
    None
        BadInput when more than half the texels are invalid or more than
        ``max_clamped`` were clamped.
    """
    check_clamp_counts(path, s.texels, s.clamped, s.invalid, max_clamped)


def check_clamp_counts(path: str, texels: int, clamped: int, invalid: int, max_clamped: float) -> None:
    """:func:`check_clamping` from the counts: ``texels`` in all, ``clamped``, ``invalid``.

    Parameters
    ----------
    path : str
        The input, for the message.
    texels, clamped, invalid : int
        Texel counts.
    max_clamped : float
        Largest fraction of texels (0..1) that may be clamped.

    Returns
    -------
    None
    """
    if invalid > 0.5 * texels:
        raise BadInput(f"{path}: n.z <= 0 at {invalid} of {texels} texels; "
                       "this is not a tangent-space normal map")
    if clamped > max_clamped * texels:
        raise BadInput(
            f"{path}: {clamped} of {texels} texels ({100 * clamped / texels:.2f}%) are "
            f"steeper than n.z = {maths.NZ_MIN} and were clamped, above the "
            f"{100 * max_clamped:g}% allowed by --max-clamped")
