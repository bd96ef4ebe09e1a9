"""The banded bake pipeline: a LEAN pair of any size in bounded memory.

The decoded map stays in its file's type (2 bytes per texel for a 16-bit
height map).  Everything else is made one band of rows at a time:

1. **Statistics pass.**  Slopes (float64, the same numbers as the whole-image
   functions of :mod:`leanbake.core.maths`), then the level-0 LEAN values in
   the working type; per channel the extremes (every mip level is a convex
   combination of level 0, so these are the extremes of the chain), and the
   clamped and invalid texel counts.  The encodings' scales and offsets
   follow (:meth:`Encoding.range_for`), before any texel is written.  Two
   threads take bands; a one-channel map is still being decoded meanwhile
   (:meth:`leanbake.core.inputs.SourceImage.decoding`).
2. **Working type.**  float32 when the proven error of the float32 pipeline
   (:func:`pipeline_error`, derived in ``docs/numerics.md``) is at most 1/8 of
   the quantization step of every channel in every encoding evaluated;
   otherwise float64 (always for EXR float output).
3. **Write pass.**  Level-0 rows of each band go to the sinks (quantize,
   measure the actual error, count the per-texel criterion, write); reducers
   build levels 1 and down from the rows as they arrive, in float64, with
   exactly the weights of :func:`leanbake.core.maths.mip_chain` (box filter).
   The calling thread makes each band; each sink (one per texture) takes its
   bands in order on a :class:`leanbake.workers.SerialChain`, the sinks side
   by side with no barrier between bands, at most :data:`SINK_BANDS_AHEAD`
   bands queued; the pool is a :class:`leanbake.workers.HelpingPool`, so the
   calling thread runs sinks while it waits and the process never has more
   computing threads than its thread budget.  Band buffers rotate through
   :data:`BUFFER_SETS` sets.

Inside the pipeline N.z is carried as its complement Z = 1 - N.z =
t / (sqrt(1 + t) (1 + sqrt(1 + t))), t = |b|^2, which keeps float32's relative
precision for nearly flat maps; every stored value is
``base + sign * internal`` per channel (:data:`SIGNS`, :func:`bases`).

Peak memory: the decoded map, a few bands, and what the writers hold
(:func:`memory_need`): DDS and uncompressed EXR levels are written in place,
at their offsets; a ZIP EXR keeps levels 1 and down (a third of level 0)
until level 0 is written.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from leanbake import workers
from leanbake.core import inputs, maths
from leanbake.core.encoding import HALF_MAX, Encoding, EncodedTexture
from leanbake.errors import BadInput

#: Texture roles and the semantic channel each RGBA channel holds.
LEAN_LAYOUT = {"lean1": ("N.x", "N.y", "N.z", "M.xy"),
               "lean2": ("B.x", "B.y", "M.xx", "M.yy")}
#: value = base + sign * internal; lean1's third channel is carried as Z = 1 - N.z.
SIGNS = {"lean1": np.array([1.0, 1.0, -1.0, 1.0]), "lean2": np.ones(4)}

#: Level-0 error of the float32 LEAN values, in units of eps * max|internal|
#: of the channel (eps = 2^-24 for float32, 2^-53 for float64), from the
#: float64 slopes.  Derived in docs/numerics.md ("The float32 bound").
LEVEL0_ULPS = {"lean1": np.array([8.0, 8.0, 16.0, 4.0]), "lean2": np.array([2.0, 2.0, 4.0, 4.0])}
#: The float64 reducers' error relative to max|internal|: each level adds at most
#: 2 * 2^-53 (a 2x2 sum; the taps of a non-integer ratio at most K * 2^-53 with K <= 4),
#: 15 levels at most; 2^-47 covers it with margin.
REDUCER_ERROR = 2.0 ** -47
#: Levels 1 and down are summed in float64 and rounded once to float32 before they are
#: quantized (half the conversions and arithmetic of float64): 1 eps * max|internal|.
CAST_ULPS = 1.0
EPS = {np.dtype(np.float32): 2.0 ** -24, np.dtype(np.float64): 2.0 ** -53}

#: Level-0 texels per band (rows are a multiple of 64, the EXR tile height).  Measured with
#: numpy calls of PARALLEL_CHUNK_TEXELS on two threads, alternating, in-process: 2^19 is 2-4%
#: faster than 2^18 at 2048² and 4096² (fewer bands, each handed over once), while 2^20 makes
#: the first and last bands (which the threads cannot overlap) long enough to cost at 2048².
#: On one thread (what each worker of ``build -j 2`` gets on 2 cores), one-thread builds of 16
#: maps of 1024², alone and two at once, alternating: 2^17 and 2^16 took 13 % and 18 % longer
#: than 2^19, and two builds at once lost no less to each other with them (the smaller working
#: set does not make the two bakes share the caches or memory any better).
BAND_TEXELS = 1 << 19
TILE_ROWS = 64
#: Bands the sinks may have queued or in hand while the next one is made (:func:`run`).
SINK_BANDS_AHEAD = 2
#: Sets of band buffers that rotate (level-0 planes, reducer outputs, working-type copies):
#: band i's are read by its sinks until drain() in band i + SINK_BANDS_AHEAD has waited for
#: them, so only band i + SINK_BANDS_AHEAD + 1 may reuse them.
BUFFER_SETS = SINK_BANDS_AHEAD + 1
#: Peak bytes per texel of one band in flight (slopes, values, reducers, sinks),
#: measured; about three bands are alive at once (SINK_BANDS_AHEAD + the one being made).
BAND_BYTES_PER_TEXEL = 160
BANDS_IN_FLIGHT = 3
#: Interpreter, numpy and OpenImageIO, measured.
FIXED_BYTES = 160 << 20


def bases(options) -> dict[str, np.ndarray]:
    """value - sign * internal per role channel: 1 for N.z, 1/S on M.xx, M.yy with --bake-roughness S.

    Parameters
    ----------
    options : BakeOptions
        Its ``bake_roughness`` S (a Blinn-Phong exponent) or None.

    Returns
    -------
    dict
        ``lean1``/``lean2`` -> (4,) float64 bases (see :data:`SIGNS`).
    """
    r = 0.0 if options.bake_roughness is None else 1.0 / options.bake_roughness
    return {"lean1": np.array([0.0, 0.0, 1.0, 0.0]), "lean2": np.array([0.0, 0.0, r, r])}


def band_rows(width: int) -> int:
    """Rows per band for maps ``width`` texels wide: a multiple of 64, about BAND_TEXELS texels.

    Parameters
    ----------
    width : int
        Level-0 width in texels.

    Returns
    -------
    int
        Rows per band, at least :data:`TILE_ROWS`.
    """
    return max(TILE_ROWS, (BAND_TEXELS // max(1, width)) // TILE_ROWS * TILE_ROWS)


def memory_need(width: int, height: int, channels: int, itemsize: int, *,
                writer_bytes: int = 0, roles: int = 2) -> int:
    """Peak bytes of a banded bake of a ``width`` x ``height`` map.

    ``channels`` x ``itemsize``: the decoded map's bytes per texel (kept);
    ``writer_bytes``: what each texture's stream writer holds
    (:func:`leanbake.formats.exr.kept_bytes`; DDS writes in place, 0).
    The map is refused only when this exceeds the memory available.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.
    channels : int
        Channels of the decoded map.
    itemsize : int
        Bytes per stored channel of the decoded map.
    writer_bytes : int
        Bytes held by one texture's writer.
    roles : int
        Textures written per container (2 for the LEAN pair).

    Returns
    -------
    int
        Bytes.
    """
    rows = min(height, band_rows(width))
    in_flight = min(BANDS_IN_FLIGHT, -(-height // rows))   # a map of one band has one in flight
    return (width * height * channels * itemsize
            + roles * writer_bytes
            + in_flight * rows * width * BAND_BYTES_PER_TEXEL + FIXED_BYTES)


# --------------------------------------------------------------------------
# Level-0 values of a band
# --------------------------------------------------------------------------

def band_values(b: np.ndarray, dtype, buffers: _Buffers | None = None) -> dict[str, np.ndarray]:
    """Internal level-0 values of slope planes ``b`` (2, n, W) float64: role -> (4, n, W) planes in ``dtype``.

    lean1 = (N.x, N.y, Z = 1 - N.z, M.xy), lean2 = (B.x, B.y, M.xx, M.yy), without
    the bases (see :func:`bases`).  Channel planes keep every operation contiguous.

    Parameters
    ----------
    b : ndarray
        (2, n, W) float64 texel-space slope planes (b.x, b.y).
    dtype : numpy dtype
        The working type, float32 or float64.
    buffers : _Buffers, optional
        Where the planes are made (overwriting what a previous call left there); new arrays if None.

    Returns
    -------
    dict
        ``lean1``/``lean2`` -> (4, n, W) internal planes in ``dtype``.
    """
    buffers = _Buffers() if buffers is None else buffers
    l1 = buffers.get("lean1", (4,) + b.shape[1:], dtype)
    l2 = buffers.get("lean2", (4,) + b.shape[1:], dtype)
    n, w = b.shape[1:]
    step = chunk_rows(w)   # temporaries stay in cache (see CHUNK_TEXELS)
    for r in range(0, n, step):
        sl = slice(r, r + step)
        _values_into(b[:, sl], l1[:, sl], l2[:, sl])
    return {"lean1": l1, "lean2": l2}


def _values_into(b: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> None:
    """:func:`band_values` of slope planes ``b`` (2, m, W) float64 into ``l1``, ``l2`` (4, m, W) of
    the working type (each plane contiguous)."""
    bx, by = l2[0], l2[1]
    bx[...] = b[0]
    by[...] = b[1]
    xx = np.multiply(bx, bx, out=l2[2])
    yy = np.multiply(by, by, out=l2[3])
    t = xx + yy
    s = t + 1
    np.sqrt(s, out=s)
    np.multiply(bx, by, out=l1[3])
    inv = np.divide(1, s, out=l1[2])  # l1[2] is reused for Z below
    np.multiply(bx, inv, out=l1[0])
    np.multiply(by, inv, out=l1[1])
    s1 = s + 1
    s1 *= s
    np.divide(t, s1, out=l1[2])


#: Channels whose zeros may carry either sign (B.x, B.y, N.x, N.y, M.xy); M.xx, M.yy and Z are
#: squares or quotients of them, whose zeros are all +0.
_SIGNED_ZEROS = {"lean1": (0, 1, 3), "lean2": (0, 1)}


def band_extremes(b: np.ndarray, dtype) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(lo, hi): role -> (4,) minimum and maximum over the band of :func:`band_values` ``(b, dtype)``,
    in ``dtype``, the same numbers (and bits) as reducing those planes whole.

    Made chunk by chunk, so no band-sized value planes are allocated (fresh planes cost a
    page fault per 4 KiB).  A minimum or maximum is one of the values, so chunking cannot
    change it, except for which zero is picked when +0 and -0 both occur; so when an
    extreme of a channel that may hold -0 (:data:`_SIGNED_ZEROS`) is zero, or one is NaN,
    the band is reduced whole as before.

    Parameters
    ----------
    b : ndarray
        (2, n, W) float64 texel-space slope planes (b.x, b.y).
    dtype : numpy dtype
        The working type, float32 or float64.

    Returns
    -------
    lo, hi : dict
        ``lean1``/``lean2`` -> (4,) extremes in ``dtype``.
    """
    n, w = b.shape[1:]
    step = chunk_rows(w)
    planes = {r: np.empty((4, min(step, n), w), dtype) for r in LEAN_LAYOUT}
    parts: dict[str, list] = {r: [] for r in LEAN_LAYOUT}
    for r in range(0, n, step):
        m = min(step, n - r)
        v = {role: a[:, :m] for role, a in planes.items()}
        _values_into(b[:, r:r + m], v["lean1"], v["lean2"])
        for role, a in v.items():
            parts[role].append((a.min(axis=(1, 2)), a.max(axis=(1, 2))))
    lo = {r: np.minimum.reduce([p[0] for p in ps]) for r, ps in parts.items()}
    hi = {r: np.maximum.reduce([p[1] for p in ps]) for r, ps in parts.items()}
    exact = all(np.all(np.isfinite(lo[r])) and np.all(np.isfinite(hi[r]))
                and not any(lo[r][k] == 0 or hi[r][k] == 0 for k in ks) for r, ks in _SIGNED_ZEROS.items())
    if not exact:
        vals = band_values(b, dtype)
        lo = {r: v.reshape(4, -1).min(axis=1) for r, v in vals.items()}
        hi = {r: v.reshape(4, -1).max(axis=1) for r, v in vals.items()}
    return lo, hi


# --------------------------------------------------------------------------
# Reducers: one mip level from the rows of its source level, as they arrive
# --------------------------------------------------------------------------

def _sources(sizes: list[tuple[int, int]]) -> list[int]:
    """The level each level is filtered from, by the rule of :func:`maths.mip_chain` (box)."""
    src = [-1]
    for k in range(1, len(sizes)):
        w, h = sizes[k]
        src.append(next(j for j in range(k - 1, -1, -1)
                        if j == 0 or (sizes[j][0] % w == 0 and sizes[j][1] % h == 0)))
    return src


class _Nested:
    """Box filter over whole blocks of ry x rx source texels (the source nests exactly)."""

    def __init__(self, src_size: tuple[int, int], size: tuple[int, int]) -> None:
        self.rx, self.ry = src_size[0] // size[0], src_size[1] // size[1]
        self.pending: dict[str, np.ndarray] | None = None
        self.out_row = 0
        # outputs rotate through BUFFER_SETS kept sets of buffers: at most one push per band, and
        # the rows of a push are read (by the sinks of a float64 pipeline) until that band is drained
        self.buffers = tuple(_Buffers() for _ in range(BUFFER_SETS))
        self.pushes = 0

    def push(self, rows: dict[str, np.ndarray]) -> tuple[int, dict[str, np.ndarray]] | None:
        if self.pending is not None:
            rows = {r: np.concatenate([self.pending[r], a], axis=1) for r, a in rows.items()}
            self.pending = None
        n = next(iter(rows.values())).shape[1]
        m = n // self.ry
        if n > m * self.ry:
            self.pending = {r: a[:, m * self.ry:].copy() for r, a in rows.items()}
        if m == 0:
            return None
        buffers = self.buffers[self.pushes % BUFFER_SETS]
        self.pushes += 1
        out = {r: self._reduce(a[:, :m * self.ry], buffers, r) for r, a in rows.items()}
        r0, self.out_row = self.out_row, self.out_row + m
        return r0, out

    def _reduce(self, a: np.ndarray, buffers: _Buffers | None = None, name: str = "") -> np.ndarray:
        if (self.rx, self.ry) == (2, 2):  # the order of maths.downsample's fast path
            shape = (a.shape[0], a.shape[1] // 2, a.shape[2] // 2)
            out = None if buffers is None else buffers.get(name, shape, np.float64)
            out = np.add(a[:, 0::2, 0::2], a[:, 0::2, 1::2], out=out, dtype=np.float64)
            out += a[:, 1::2, 0::2]
            out += a[:, 1::2, 1::2]
            out *= 0.25
            return out
        m, w = a.shape[1] // self.ry, a.shape[2] // self.rx
        out = a.reshape(a.shape[0], m, self.ry, w, self.rx).sum(axis=(2, 4), dtype=np.float64)
        out *= 1.0 / (self.rx * self.ry)
        return out


class _Taps:
    """Exact-area box filter across a non-integer ratio (from level 0), rows arriving in order."""

    def __init__(self, src_size: tuple[int, int], size: tuple[int, int], edge: str) -> None:
        self.cols = maths._taps(src_size[0], size[0], "box", edge)
        rows = maths._taps(src_size[1], size[1], "box", edge)
        live = rows.weight > 0
        self.rows = rows
        self.last = np.where(live, rows.index, -1).max(axis=1)
        self.first = np.where(live, rows.index, src_size[1]).min(axis=1)
        self.buf: dict[str, np.ndarray] | None = None
        self.buf0 = 0          # source row index of buf[0]
        self.received = 0
        self.out_row = 0

    def _cols(self, a: np.ndarray) -> np.ndarray:
        out = None
        for k in range(self.cols.index.shape[1]):
            w = self.cols.weight[:, k]
            if not np.any(w):
                continue
            term = np.take(a, self.cols.index[:, k], axis=2) * w
            out = term if out is None else out + term
        return out

    def push(self, rows: dict[str, np.ndarray]) -> tuple[int, dict[str, np.ndarray]] | None:
        cols = {r: self._cols(a) for r, a in rows.items()}
        self.received += next(iter(cols.values())).shape[1]
        self.buf = cols if self.buf is None else {r: np.concatenate([self.buf[r], a], axis=1)
                                                  for r, a in cols.items()}
        j0 = self.out_row
        j1 = int(np.searchsorted(self.last, self.received - 1, side="right"))
        if j1 <= j0:
            return None
        J = np.arange(j0, j1)
        out = {}
        for r, buf in self.buf.items():
            acc = None
            for k in range(self.rows.index.shape[1]):
                w = self.rows.weight[J, k]
                if not np.any(w):
                    continue
                term = buf[:, self.rows.index[J, k] - self.buf0] * w[:, None]
                acc = term if acc is None else acc + term
            out[r] = acc
        self.out_row = j1
        keep = int(self.first[j1]) if j1 < len(self.first) else self.received
        drop = keep - self.buf0
        self.buf = {r: a[:, drop:].copy() for r, a in self.buf.items()}
        self.buf0 = keep
        return j0, out


# --------------------------------------------------------------------------
# Sinks: quantize, measure, write
# --------------------------------------------------------------------------

@dataclass
class Target:
    """One encoded texture of the pair: ``encoding`` of ``role``, written to ``writer`` (or only measured).

    ``writer``: has ``write_rows(level, r0, stored_rows)`` (and, if it takes channel planes,
    ``write_planes(level, r0, stored_planes)``, used instead); None to measure the
    error only (the --shininess table of encodings that are not written).

    Parameters
    ----------
    encoding : Encoding
        The storage encoding.
    role : str
        ``lean1`` or ``lean2``.
    writer : object or None
        Receives ``write_rows(level, r0, stored)`` with stored (n, w, 4) texels, or
        ``write_planes(level, r0, stored)`` with (4, n, w) planes where it has that method.
    scale, offset : ndarray
        (4,) decode constants, set by :func:`run`.
    error : ndarray
        (4,) largest rounding error, in stored units (set by :func:`run`).
    """
    encoding: Encoding
    role: str
    writer: object | None = None
    scale: np.ndarray = field(default=None)
    offset: np.ndarray = field(default=None)
    error: np.ndarray = field(default_factory=lambda: np.zeros(4))


#: Texels per numpy call inside a band (values, extremes, quantizing, the criterion), on one
#: thread: the temporaries stay in the core's cache (measured, 4096² on one thread: 2^15 as fast
#: as 2^16 and 7% faster than 2^14, 2^18 15% slower).
CHUNK_TEXELS = 1 << 15
#: The same with more than one thread: every numpy call releases and takes back the
#: interpreter lock, and a thread that finds it taken sleeps until woken, so short calls
#: spend their time in hand-overs (45,000 context switches in a 4096² bake at 2^15, 8,500
#: at 2^18); the bake is about 15% faster at 2^18 (the whole band of a 4096-wide map).
PARALLEL_CHUNK_TEXELS = 1 << 18


def chunk_texels() -> int:
    """Texels per numpy call inside a band: :data:`CHUNK_TEXELS` with a thread budget of 1
    (:func:`leanbake.workers.thread_budget`), else :data:`PARALLEL_CHUNK_TEXELS`.

    The chunking never changes a number: every kernel is elementwise or an exact extreme.

    Returns
    -------
    int
    """
    return CHUNK_TEXELS if workers.thread_budget() == 1 else PARALLEL_CHUNK_TEXELS


def chunk_rows(width: int, texels: int | None = None) -> int:
    """Rows per numpy call inside a band of maps ``width`` texels wide: ``texels`` (None:
    :func:`chunk_texels`) // width, at least 1.

    Returns
    -------
    int
    """
    return max(1, (chunk_texels() if texels is None else texels) // max(1, width))


_U32 = np.uint32
_F32 = np.float32


def _to_half(x: np.ndarray, out: np.ndarray | None, d: np.ndarray, work: np.ndarray | None = None) -> None:
    """float32 ``x`` rounded to half (to nearest, ties to even) by float32 "magic number" adds.

    The same bits as ``x.astype(np.float16)`` for every finite |x| < 65520
    (larger values are refused before, :func:`check_range`), error included:
    about twice as fast as ``astype`` followed by the error (3.5 against 6.5 ns
    per value on chunks of 2^15 normal values, measured), and numpy's conversion
    also takes a slow path where values fall in half's subnormal range.
    ``x``: float32, contiguous.
    ``out`` (float16, any strides, the shape of ``x``) receives the half
    texels (None: only ``d``); ``d`` (float32) the error q - x.  ``work``:
    scratch, (3,) + x.shape uint32 (None: allocated here).

    With e the exponent of |x| and E = max(e, -14), M = 2^(E + 13): the exact
    sum |x| + M lies in [M, 2M], where float32's spacing is 2^(E - 10), so the
    float32 sum rounds |x| to a multiple of 2^(E - 10), to nearest with ties to
    even, which is half's rounding (11 significant bits for |x| >= 2^-14, a
    multiple of 2^-24 below); subtracting M is exact.  The sign is put back by
    its bit (a tiny negative x rounds to -0, as numpy's does).  The half bits are
    read off the sum: its significand field is |q| / 2^(E - 10) (< 2^12) and its
    exponent field E + 140, so half = significand + (E + 14) << 10.
    """
    if work is None:
        work = np.empty((3,) + x.shape, _U32)
    a, sign, m = work[0], work[1], work[2]
    b = x.view(_U32)
    np.bitwise_and(b, _U32(0x7FFFFFFF), out=a)      # |x|
    np.bitwise_xor(b, a, out=sign)
    np.maximum(a.view(_F32), _F32(2.0 ** -14), out=m.view(_F32))
    m &= _U32(0x7F800000)                           # 2^E
    m += _U32(13 << 23)                             # M = 2^(E + 13)
    s = np.add(a.view(_F32), m.view(_F32), out=a.view(_F32)).view(_U32)   # |x| + M, rounded
    q = np.subtract(s.view(_F32), m.view(_F32), out=d).view(_U32)         # |q|, exact
    q |= sign
    np.subtract(d, x, out=d)
    if out is not None:
        h = np.right_shift(s, _U32(13), out=m)      # (E + 140) << 10: the significand is < 2^13
        s &= _U32(0x1FFF)
        h += s
        sign >>= _U32(16)
        sign -= _U32(126 << 10)
        np.add(h, sign, out=out.view(np.uint16), casting="unsafe")   # modulo 2^16


class _Quantizer:
    """Turns internal rows of one role into one encoding's stored texels, measuring the error."""

    def __init__(self, target: Target, sign: np.ndarray, base: np.ndarray) -> None:
        enc = target.encoding
        self.target, self.enc = target, enc
        if enc.is_float:
            self.a, self.c = sign, base
        else:
            self.a = sign * enc.levels / target.scale
            self.c = (base - target.offset) * enc.levels / target.scale
            self.lo = 0.0 if enc.name == "unorm16" else -float(enc.levels)
        self.dtype = np.dtype(enc.dtype)
        #: value units per stored unit of the rounding error d (1 for the float encodings)
        self.unit = np.ones(4) if enc.is_float else target.scale / enc.levels

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """Stored texels (n, w, 4) of internal planes ``rows`` (4, n, w); updates the target's
        largest error (in stored units).  Half overflow is ruled out beforehand (:func:`plan`)."""
        n, w = rows.shape[1:]
        out = np.empty((n, w, 4), self.dtype)
        step = chunk_rows(w)
        d_buf = np.empty((4, min(step, n), w), rows.dtype)
        work = _scratch(min(step, n), w, rows.dtype)
        for r in range(0, n, step):
            m = min(step, n - r)
            self.chunk(rows, out, r, m, d_buf[:, :m], work=work)
        return out

    def chunk(self, rows: np.ndarray, out: np.ndarray | None, r: int, m: int, d: np.ndarray,
              channels=range(4), work: tuple[np.ndarray, np.ndarray] | None = None,
              planar: bool = False) -> None:
        """Rows r .. r + m of internal planes ``rows`` (4, n, w) into ``out``: (n, w, 4) stored
        texels, or with ``planar`` (4, n, w) stored channel planes.

        ``d`` (4, m, w), in the type of ``rows``, receives the rounding error
        stored - exact of each of ``channels`` in stored units.  With ``out``
        None only ``d`` is computed (the same numbers; the target's error is
        left alone), else the target's largest error is updated.  ``work``:
        scratch from :func:`_scratch` for at least m rows of width w (None:
        allocated here), so that a sink allocates it once per band.
        """
        dt = rows.dtype
        a, c = self.a.astype(dt), self.c.astype(dt)
        err = self.target.error
        x_buf, h_buf = _scratch(m, rows.shape[2], dt) if work is None else work
        x_buf, h_buf = x_buf[:m], h_buf[:, :m]
        half32 = self.enc.name == "half" and dt == np.float32
        for k in channels:
            src = rows[k, r:r + m]
            dk = d[k]
            if a[k] == 1 and c[k] == 0:
                x = src
            elif a[k] == -1:   # N.z = 1 - Z: c - src is src * -1 + c exactly (-src is exact)
                x = np.subtract(c[k], src, out=x_buf)
            else:
                x = np.multiply(src, a[k], out=x_buf)
                x += c[k]
            dst = None if out is None else out[k, r:r + m] if planar else out[r:r + m, :, k]
            if half32:
                _to_half(x, dst, dk, h_buf)
                continue
            if self.enc.is_float:
                q = x.astype(self.dtype)
                if dst is not None:
                    dst[...] = q
                dk[...] = q
            else:
                np.clip(x, self.lo, self.enc.levels, out=dk)
                np.rint(dk, out=dk)
                if dst is not None:
                    dst[...] = dk
            dk -= x
        if out is not None:
            if tuple(channels) == (0, 1, 2, 3):   # one reduction per direction for the four planes
                hi, lo = d.max(axis=(1, 2)), d.min(axis=(1, 2))
            else:
                hi = {k: d[k].max() for k in channels}
                lo = {k: d[k].min() for k in channels}
            for k in channels:
                err[k] = max(err[k], float(hi[k]), -float(lo[k]))


def _scratch(m: int, w: int, dtype, pool: _Buffers | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scratch of :meth:`_Quantizer.chunk` for m rows of width w: (m, w) ``dtype`` and (3, m, w) uint32
    (from ``pool`` when given)."""
    if pool is None:
        return np.empty((m, w), dtype), np.empty((3, m, w), _U32)
    return pool.get("x", (m, w), dtype), pool.get("h", (3, m, w), _U32)


class _Buffers:
    """Named scratch arrays kept from one call to the next (one owner at a time, never shared
    between threads): each name's bytes grow to the largest shape asked for, and arrays of any
    smaller shape are contiguous views of them.  Fresh arrays of a band's size cost a page fault
    per 4 KiB on first touch; a sink asks for the same few chunk-sized arrays at every level of
    every band."""

    def __init__(self) -> None:
        self._raw: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        dtype = np.dtype(dtype)
        need = int(np.prod(shape)) * dtype.itemsize
        raw = self._raw.get(name)
        if raw is None or raw.size < need:
            raw = self._raw[name] = np.empty(need, np.uint8)
        return raw[:need].view(dtype).reshape(shape)


# --------------------------------------------------------------------------
# The per-texel criterion, in bands
# --------------------------------------------------------------------------

#: Mantissa bits of float32 kept by the quantile histogram of the per-texel criterion:
#: bins [v, v (1 + 2^-HIST_BITS)) of the texel's 1 / s_max, log-spaced (see :class:`TexelHistogram`).
HIST_BITS = 10
_HIST_SHIFT = 23 - HIST_BITS
_HIST_BINS = (0x7F800000 >> _HIST_SHIFT) + 1     # up to +inf


class TexelHistogram:
    """s_max of every texel of every level in bounded memory: the exact minimum and quantiles.

    Each texel contributes ``worst`` = 1 / s_max (<= 0: unbounded).  The
    largest worst is kept exactly (so the minimum s_max is exact); the others
    go to a histogram of float32 ``worst`` by its top bits (exponent and
    :data:`HIST_BITS` mantissa bits), bins of relative width 2^-HIST_BITS.
    A quantile is reported as the s_max at the upper edge of its bin's worst,
    never above the true quantile and at most a factor 1 + 2^-HIST_BITS below it.

    Parameters
    ----------
    tau : float
        The criterion's tolerance (recorded).
    """

    def __init__(self, tau: float) -> None:
        self.tau = float(tau)
        self.counts = np.zeros(_HIST_BINS, np.int64)
        self.unbounded = 0
        self.n = 0
        self.top = -np.inf          # largest worst seen (float64)
        self._keys: list[np.ndarray] = []

    def add(self, worst: np.ndarray) -> None:
        """Count the texels of ``worst`` (any shape, float32 or float64; <= 0: unbounded).

        Parameters
        ----------
        worst : ndarray
            1 / s_max per texel.

        Returns
        -------
        None
        """
        if worst.size == 0:
            return
        self.n += worst.size
        self.top = max(self.top, float(worst.max()))
        self.unbounded += int(np.count_nonzero(worst <= 0))
        w32 = np.maximum(worst, 0, dtype=np.float32, casting="unsafe")
        keys = w32.view(np.int32).reshape(-1)
        keys >>= _HIST_SHIFT
        self._keys.append(keys)

    def flush(self) -> None:
        """Fold the keys gathered since the last flush into the counts (one bincount per band).

        Returns
        -------
        None
        """
        if self._keys:
            keys = np.concatenate(self._keys, dtype=np.intp)   # bincount counts intp without a copy
            self._keys = []
            # up to the largest key only (< _HIST_BINS): a fresh 2 MiB of bins per band, zeroed and
            # added, cost twice the bincount itself
            counts = np.bincount(keys)
            self.counts[:counts.size] += counts

    def summary(self) -> dict:
        """``{"min", "p001", "p01", "p50"}`` as :func:`leanbake.core.precision.texel_summary` defines them.

        Returns
        -------
        dict
            Key -> Blinn-Phong exponent (None: unbounded); ``min`` exact, the
            quantiles rounded down to their bin's edge (never above the truth).
        """
        from leanbake.core.precision import TEXEL_QUANTILES

        self.flush()
        n = self.n
        bins = np.flatnonzero(self.counts)[::-1]    # the occupied bins, largest worst (smallest s_max) first
        counts = self.counts[bins]
        if len(bins) and bins[-1] == 0:
            counts[-1] -= self.unbounded        # the unbounded texels were counted in bin 0
        desc = np.cumsum(counts)
        top_s = (1.0 / self.top) if self.top > 0 else None
        out = {"min": top_s}
        for key, q in TEXEL_QUANTILES.items():
            k = min(n - 1, int(np.floor(q * n)))
            j = int(np.searchsorted(desc, k, side="right"))   # first bin with more than k texels above
            if j >= len(desc) or top_s is None:
                out[key] = None
                continue
            b = int(bins[j])                                  # the quantile's bin
            hi_edge = np.array([(b + 1) << _HIST_SHIFT], np.int32).view(np.float32)[0]
            s = 1.0 / float(hi_edge) if np.isfinite(hi_edge) else 0.0
            out[key] = max(top_s, s)
        return out

    def record(self) -> dict:
        """The manifest's per-texel record: ``{"tau", "texel_safe_shininess": summary}``.

        Returns
        -------
        dict
        """
        return {"tau": self.tau, "texel_safe_shininess": self.summary()}


def texel_error_bound(stats: Stats, encoding: Encoding, options, tau: float = 1.0) -> float:
    """Proven bound W on |1/s_max computed here - 1/s_max against the float64 pipeline's values|,
    per texel of every level, for a pair stored in ``encoding`` (derived in docs/numerics.md,
    "The per-texel criterion in bands").

    The stored texels are the file's; only the exact values they are compared
    with carry the pipeline's error e = :func:`pipeline_error` per channel.
    With b = max|B| and h the largest rounding error per channel (the
    encoding's bound): dSigma moves by at most
    W_S = max_i(e_Mii + e_Bi (2 b + e_Bi)) + e_Mxy + b (e_Bx + e_By) + e_Bx e_By
    (Gershgorin), lam by at most W_S (Weyl), |dB|^2 by at most
    W_B = sum_i (2 h_Bi e_Bi + e_Bi^2); with the arithmetic of the criterion
    itself (32 eps of the working type times the largest term, 16 eps (max M + b^2) for lam,
    2^-63 for squares below float32's normal range),
    W = max(W_S / tau, W_B / tau^2) + W_S + rounding.  Every texel's 1/s_max,
    so the minimum and every quantile too, moves by at most W.

    Parameters
    ----------
    stats : Stats
        A complete statistics pass (after :func:`run`).
    encoding : Encoding
        The storage encoding of the pair.
    options : BakeOptions
        For the bases.
    tau : float
        The criterion's tolerance.

    Returns
    -------
    float
        W, in units of 1/s (Blinn-Phong exponent^-1).
    """
    base = bases(options)
    e, h = {}, {}
    for role in LEAN_LAYOUT:
        lo, hi = stats.value_range(role, base[role])
        scale, offset = encoding.range_for(lo, hi)
        e[role] = pipeline_error(stats, role, encoding, scale, offset, base[role])
        h[role] = encoding.error_bound(np.maximum(np.abs(lo), np.abs(hi)), scale, offset)
    ebx, eby, exx, eyy = e["lean2"]
    exy = e["lean1"][3]
    hbx, hby, hxx, hyy = h["lean2"]
    hxy = h["lean1"][3]
    b = stats.b_max
    w_s = max(exx + ebx * (2 * b + ebx), eyy + eby * (2 * b + eby)) + exy + b * (ebx + eby) + ebx * eby
    w_b = 2 * hbx * ebx + ebx ** 2 + 2 * hby * eby + eby ** 2
    terms = (max(hxx, hyy) + hxy + hbx * (2 * b + hbx) + hby * (2 * b + hby)) / tau + (hbx ** 2 + hby ** 2) / tau ** 2
    m_max = float(np.max(stats.max_internal("lean2")[2:])) + float(base["lean2"][2])
    eps = EPS[np.dtype(stats.dtype)]
    # the criterion's arithmetic: the error terms, and lam's Sigma = M - B B^T (levels 1..)
    rounding = 32 * eps * terms + 16 * eps * (m_max + b * b) + 2.0 ** -63
    return float(max(w_s / tau, w_b / tau ** 2) + w_s + rounding)


def _hypot(a: np.ndarray, b: np.ndarray, scratch: np.ndarray) -> None:
    """a <- sqrt(a^2 + b^2) in place (numpy's hypot is a scalar libm call per element, 20x slower).

    Relative error a few eps; squares below the type's smallest normal lose
    their relative precision (an absolute error under 2^-63 for float32, far
    below any 1/s a criterion could report).
    """
    np.multiply(a, a, out=a)
    np.multiply(b, b, out=scratch)
    a += scratch
    np.sqrt(a, out=a)


class _Criterion:
    """Per-texel 1 / s_max of one encoding's chunks, from the rounding errors of both roles.

    With stored values decoding to value + d (value units), B = (B.x, B.y)
    and dB = d of lean2's first two channels, dM = d of (M.xx, M.xy, M.yy):
    dSigma = dM - (dB B^T + B dB^T + dB dB^T), exactly Sigma_decoded - Sigma.
    lam = max(0, lambda_min(Sigma)) + the baked roughness (level 0 holds one
    slope per texel, so there Sigma = 0 and lam is the baked roughness alone).
    """

    def __init__(self, q1: _Quantizer, q2: _Quantizer, base2: np.ndarray, tau: float) -> None:
        self.u2 = q2.unit             # lean2: B.x, B.y, M.xx, M.yy
        self.u1 = float(q1.unit[3])   # lean1: M.xy
        self.r = float(base2[2])      # the baked roughness 1/S on M.xx and M.yy
        self.tau = float(tau)

    def worst(self, level: int, l1: np.ndarray, l2: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """1 / s_max (<= 0: unbounded) of m x w texels: internal rows ``l1``, ``l2`` (4, m, w) and
        their stored-unit errors ``d1``, ``d2`` (4, m, w), which are overwritten."""
        dt = l2.dtype
        bx, by = l2[0], l2[1]
        dbx, dby, dxx, dyy = d2[0], d2[1], d2[2], d2[3]
        dxy = d1[3]
        for plane, u in ((dbx, self.u2[0]), (dby, self.u2[1]), (dxx, self.u2[2]), (dyy, self.u2[3]),
                         (dxy, self.u1)):
            if u != 1:
                plane *= dt.type(u)
        t = d1[0]
        # P_xx = dM_xx - dB_x (2 B_x + dB_x), likewise yy; P_xy = dM_xy - dB_x (B_y + dB_y) - B_x dB_y
        np.multiply(bx, 2, out=t)
        t += dbx
        t *= dbx
        dxx -= t
        np.multiply(by, 2, out=t)
        t += dby
        t *= dby
        dyy -= t
        np.add(by, dby, out=t)
        t *= dbx
        dxy -= t
        np.multiply(bx, dby, out=t)
        dxy -= t
        # |dB|^2 into dbx
        dbx *= dbx
        dby *= dby
        dbx += dby
        # spectral norm of [[P_xx, P_xy], [P_xy, P_yy]]: |mean| + hypot(half difference, P_xy)
        half = d1[1]
        np.subtract(dxx, dyy, out=half)
        half *= 0.5
        _hypot(half, dxy, t)
        dxx += dyy
        np.abs(dxx, out=dxx)
        dxx *= 0.5
        dxx += half
        if self.tau != 1:
            dxx *= dt.type(1 / self.tau)
            dbx *= dt.type(1 / self.tau ** 2)
        worst = np.maximum(dxx, dbx, out=dxx)
        if level > 0:      # lam = max(0, lambda_min(Sigma) + r), Sigma = M - B B^T from the exact values
            sxx, syy, sxy = d2[1], d2[3], d1[1]
            np.multiply(bx, bx, out=sxx)
            np.subtract(l2[2], sxx, out=sxx)
            np.multiply(by, by, out=syy)
            np.subtract(l2[3], syy, out=syy)
            np.multiply(bx, by, out=sxy)
            np.subtract(l1[3], sxy, out=sxy)
            lam = d1[2]
            np.subtract(sxx, syy, out=lam)
            lam *= 0.5
            _hypot(lam, sxy, t)
            sxx += syy
            sxx *= 0.5
            sxx -= lam
            if self.r:
                sxx += self.r
            np.maximum(sxx, 0, out=sxx)
            worst -= sxx
        elif self.r:
            worst -= dt.type(self.r)
        return worst


class _Collect:
    """Test sink: keeps every level's float64 values (base + sign * internal)."""

    def __init__(self, sizes, sign, base) -> None:
        self.levels = [np.zeros((h, w, 4)) for w, h in sizes]
        self.sign, self.base = sign, base

    def __call__(self, level: int, r0: int, rows: np.ndarray) -> None:
        self.levels[level][r0:r0 + rows.shape[1]] = np.moveaxis(rows, 0, -1) * self.sign + self.base


# --------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------

@dataclass
class Stats:
    """What the statistics pass found: per role (4,) extremes of the internal and stored values.

    Parameters
    ----------
    texels : int
        Level-0 texels.
    clamped, invalid : int
        Texels clamped to ``MAX_SLOPE`` and invalid normal texels.
    lo, hi : dict or None
        ``lean1``/``lean2`` -> (4,) float64 extremes of the internal values over
        level 0 (which bound every level); None until gathered.
    dtype : numpy dtype
        The working type the pass ran in.
    """
    texels: int
    clamped: int
    invalid: int
    lo: dict[str, np.ndarray] | None
    hi: dict[str, np.ndarray] | None
    dtype: np.dtype

    @property
    def complete(self) -> bool:
        """False until the write pass has gathered them (a half-only bake has no statistics pass).

        Returns
        -------
        bool
        """
        return self.lo is not None

    def value_range(self, role: str, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the stored values base + sign * internal, each (4,).

        Parameters
        ----------
        role : str
            ``lean1`` or ``lean2``.
        base : ndarray
            (4,) the role's bases (:func:`bases`).

        Returns
        -------
        lo, hi : ndarray
            (4,) float64 per-channel extremes of the values.
        """
        a = base + SIGNS[role] * self.lo[role]
        b = base + SIGNS[role] * self.hi[role]
        return np.minimum(a, b), np.maximum(a, b)

    def max_internal(self, role: str) -> np.ndarray:
        """Largest |internal value| per channel of ``role``.

        Parameters
        ----------
        role : str
            ``lean1`` or ``lean2``.

        Returns
        -------
        ndarray
            (4,) float64.
        """
        return np.maximum(np.abs(self.lo[role]), np.abs(self.hi[role]))

    @property
    def b_max(self) -> float:
        """Largest |B.x|, |B.y| (the mean slope never exceeds level 0's).

        Returns
        -------
        float
            Slope units (height per texel).
        """
        return float(self.max_internal("lean2")[:2].max())


def _bands(height: int, width: int) -> list[tuple[int, int]]:
    """Rows (r0, r1) of each band of a map ``height`` x ``width``, top to bottom.

    :func:`band_rows` rows each, except that the first two and the last two bands taper to a
    quarter and a half of that where those are whole tile rows (TILE_ROWS), on maps tall
    enough for them; every band but the last starts and ends on a tile row.  The first band
    is made before any sink can start and the last ones are written after the last band is
    made, so on two threads one of them idles while they run: short ones shorten that.
    Measured on fresh processes, alternating, on 2 cores: 6 % off a 2048^2 bake, 4 % off
    1024^2 and 4096^2.  Level-0 texels do not depend on the banding; levels smaller than a
    band are float64 sums carried from band to band, whose last bits can (float32 output
    shows them; inside ``max_error``, see docs/benchmarks.md).  The bench maps' and the
    sample scene's outputs are byte-identical to those of even bands.

    Parameters
    ----------
    height, width : int
        Level-0 size in texels.

    Returns
    -------
    list of (int, int)
        Half-open row ranges covering 0 .. height.
    """
    step = band_rows(width)
    # a quarter and a half of a band, rounded down to whole tile rows (none below one)
    taper = sorted({t // TILE_ROWS * TILE_ROWS for t in (step // 4, step // 2)} - {0})
    if not taper or height < 2 * sum(taper) + TILE_ROWS:
        return [(r0, min(height, r0 + step)) for r0 in range(0, height, step)]
    # every band but the last starts and ends on a tile row; the last takes the rows past one
    aligned = height // TILE_ROWS * TILE_ROWS
    middle = aligned - 2 * sum(taper)
    sizes = taper + [step] * (middle // step) + ([middle % step] if middle % step else []) + taper[::-1]
    sizes[-1] += height - aligned
    edges = list(itertools.accumulate(sizes, initial=0))
    return list(zip(edges[:-1], edges[1:]))


class ImageBands:
    """Level-0 slopes of a decoded image, band by band: ``bands(r0, r1)`` -> (planes (2, n, W), clamped, invalid).

    Parameters
    ----------
    img : leanbake.core.inputs.SourceImage
        The decoded image, (H, W, C).
    kind : str
        ``height`` or ``normal``.
    options : BakeOptions
        Slope options (see :func:`leanbake.core.inputs.band_slopes`).
    """

    def __init__(self, img: inputs.SourceImage, kind: str, options) -> None:
        self.img, self.kind, self.options = img, kind, options
        self.shape = img.shape[:2]

    def __call__(self, r0: int, r1: int):
        o = self.options
        return inputs.band_slopes(self.img, self.kind, r0, r1, height_scale=o.height_scale,
                                  normal_y=o.normal_y, edge=o.edge, slope_filter=o.slope_filter,
                                  input_normal_y=o.input_normal_y)


class SlopeBands:
    """Level-0 slopes already in memory, (H, W, 2) float64 (tools and tests), band by band.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) float64 texel-space slopes; calls return (2, n, W) planes and
        zero counts.
    """

    def __init__(self, b: np.ndarray) -> None:
        self.b = b
        self.shape = b.shape[:2]

    def __call__(self, r0: int, r1: int):
        return np.moveaxis(self.b[r0:r1], -1, 0).copy(), 0, 0


def statistics(bands, options, dtype=np.float32) -> Stats:
    """The statistics pass over ``bands`` (:class:`ImageBands`), two bands at a time on two threads.

    Parameters
    ----------
    bands : ImageBands or SlopeBands
        Level-0 slopes band by band, with ``shape`` = (H, W).
    options : BakeOptions
        The bake's options.
    dtype : numpy dtype
        Working type, float32 or float64.

    Returns
    -------
    Stats
        Counts and internal extremes of every role channel.
    """
    h, w = bands.shape
    # the first band last: with wrapped edges it reads the bottom row, so a map still being
    # decoded (inputs.SourceImage.decoding) is read top to bottom
    band_list = _bands(h, w)
    band_list = band_list[1:] + band_list[:1]

    def one(band):
        b, clamped, invalid = bands(*band)
        lo, hi = band_extremes(b, dtype)
        return clamped, invalid, lo, hi

    with workers.thread_pool() as pool:  # the process's thread budget
        parts = list(pool.map(one, band_list))
    lo = {r: np.min([p[2][r] for p in parts], axis=0).astype(np.float64) for r in LEAN_LAYOUT}
    hi = {r: np.max([p[3][r] for p in parts], axis=0).astype(np.float64) for r in LEAN_LAYOUT}
    return Stats(h * w, sum(p[0] for p in parts), sum(p[1] for p in parts), lo, hi, np.dtype(dtype))


def pipeline_error(stats: Stats, role: str, encoding: Encoding, scale, offset, base,
                   dtype=None) -> np.ndarray:
    """Proven bound (4,) on |stored value computed here - the float64 pipeline's value|, before
    rounding to ``encoding``, plus the rounding-decision arithmetic, in value units.

    eps * (LEVEL0_ULPS * max|internal|) + REDUCER_ERROR * max|internal| (+ CAST_ULPS * eps *
    max|internal| in float32, for levels 1 and down rounded to float32) + the quantizer's
    arithmetic: 1.5 eps * (2 max|internal| + |base - offset| + scale) for the integer
    encodings (first order 1 eps; 0.5 covers the higher orders with room), eps * max|value|
    for the float ones.  See docs/numerics.md.

    Parameters
    ----------
    stats : Stats
        A complete statistics pass.
    role : str
        ``lean1`` or ``lean2``.
    encoding : Encoding
        The target encoding.
    scale, offset : ndarray
        (4,) its decode constants.
    base : ndarray
        (4,) the role's bases.
    dtype : numpy dtype, optional
        Working type (default ``stats.dtype``).

    Returns
    -------
    ndarray
        (4,) float64 bound in value units.
    """
    dtype = np.dtype(stats.dtype if dtype is None else dtype)
    eps = EPS[dtype]
    m = stats.max_internal(role)
    values = eps * LEVEL0_ULPS[role] * m + REDUCER_ERROR * m
    if dtype == np.float32:
        values = values + eps * CAST_ULPS * m
    if encoding.is_float:
        lo, hi = stats.value_range(role, base)
        return values + eps * np.maximum(np.abs(lo), np.abs(hi))
    return values + 1.5 * eps * (2 * m + np.abs(base - offset) + np.abs(scale))


def quantization_step(encoding: Encoding, scale, max_value) -> np.ndarray:
    """The step (4,) of ``encoding`` per channel: scale / levels, or for floats one ulp at max|value|.

    Parameters
    ----------
    encoding : Encoding
        The storage encoding.
    scale : ndarray
        (4,) decode scale (integer encodings).
    max_value : ndarray
        (4,) largest |value| per channel (float encodings).

    Returns
    -------
    ndarray
        (4,) float64 step in value units.
    """
    if encoding.name == "half":
        return 2.0 ** -10 * max_value
    if encoding.name == "float":
        return 2.0 ** -23 * max_value
    return scale / encoding.levels


def float32_is_enough(stats: Stats, encodings, options) -> bool:
    """True when the float32 pipeline's proven error is <= 1/8 of every step of every encoding.

    Parameters
    ----------
    stats : Stats
        A complete statistics pass.
    encodings : iterable of Encoding
        The encodings to be written or measured.
    options : BakeOptions
        For the bases.

    Returns
    -------
    bool
    """
    base = bases(options)
    for enc in encodings:
        for role in LEAN_LAYOUT:
            lo, hi = stats.value_range(role, base[role])
            scale, offset = enc.range_for(lo, hi)
            err = pipeline_error(stats, role, enc, scale, offset, base[role], np.float32)
            step = quantization_step(enc, scale, np.maximum(np.abs(lo), np.abs(hi)))
            if np.any(err > step / 8):
                return False
    return True


@dataclass
class PairResult:
    """A banded LEAN pair: the statistics and (encoding name, role) -> EncodedTexture (no texels kept).

    Parameters
    ----------
    stats : Stats
        The statistics (gathered by the write pass for half-only bakes).
    coded : dict
        (encoding name, role) -> EncodedTexture with empty ``stored`` and
        ``decoded``; ``bound`` and ``error`` include :func:`pipeline_error`.
    levels : int
        Mip levels of the chain.
    texel : dict
        Encoding name -> the per-texel record ``{"tau", "texel_safe_shininess"}``
        (:meth:`TexelHistogram.record`), for the encodings written with ``texel``.
    """
    stats: Stats
    coded: dict[tuple[str, str], EncodedTexture]
    levels: int
    texel: dict[str, dict] = field(default_factory=dict)


def check_range(stats: Stats, encodings, options) -> None:
    """Fail (BadInput) before anything is written when a value overflows a half encoding.

    Parameters
    ----------
    stats : Stats
        A complete statistics pass.
    encodings : iterable of Encoding
        The encodings asked for (nothing is checked without a half one).
    options : BakeOptions
        For the bases.

    Returns
    -------
    None
    """
    if not any(e.name == "half" for e in encodings):
        return
    base = bases(options)
    for role in LEAN_LAYOUT:
        lo, hi = stats.value_range(role, base[role])
        top = float(np.maximum(np.abs(lo), np.abs(hi)).max())
        if top >= HALF_MAX + 16:  # 65504 + half an ulp (32) rounds to inf
            raise BadInput(f"a value of {top:.6g} exceeds the half-float range (±{HALF_MAX:g})")


def plan(bands, options, encodings) -> Stats:
    """The statistics pass in the working type the encodings need (float32 unless that is not enough).

    Fails (BadInput) when a value cannot be stored in a half encoding asked for.
    Half encodings need no ranges, and float32 is always enough for them (its
    proven error is below 2^-13 of max|value|, docs/numerics.md), so a
    half-only bake skips the pass: :func:`run` gathers the statistics as it goes.

    Parameters
    ----------
    bands : ImageBands or SlopeBands
        Level-0 slopes band by band.
    options : BakeOptions
        The bake's options.
    encodings : iterable of Encoding
        The encodings to be written.

    Returns
    -------
    Stats
        Complete, or empty (``lo``/``hi`` None) for a half-only bake.
    """
    if all(e.name == "half" for e in encodings):
        h, w = bands.shape
        return Stats(h * w, 0, 0, None, None, np.dtype(np.float32))
    stats = statistics(bands, options, np.float32)
    check_range(stats, encodings, options)
    if not float32_is_enough(stats, encodings, options):
        stats = statistics(bands, options, np.float64)
    return stats


def measure(bands, options, stats: Stats, encodings, done: dict | None = None) -> dict:
    """(encoding name, role) -> EncodedTexture of every encoding in ``encodings`` not in ``done``,
    each measured in the working type a bake writing it would use (no texels kept).

    ``stats``: a statistics pass of ``bands`` (either type).  Used for the
    max-safe-shininess table of encodings a bake does not write.

    Parameters
    ----------
    bands : ImageBands or SlopeBands
        Level-0 slopes band by band.
    options : BakeOptions
        The bake's options.
    stats : Stats
        A complete statistics pass of ``bands``.
    encodings : iterable of Encoding
        The encodings wanted.
    done : dict, optional
        Results already known, (encoding name, role) -> EncodedTexture.

    Returns
    -------
    dict
        ``done`` extended with every encoding wanted, both roles.
    """
    done = dict(done or {})
    todo = [e for e in dict.fromkeys(encodings) if (e.name, "lean1") not in done]
    by_type: dict[np.dtype, list] = {}
    for e in todo:
        dt = np.dtype(np.float32 if float32_is_enough(stats, [e], options) else np.float64)
        by_type.setdefault(dt, []).append(e)
    for dt, encs in by_type.items():
        st = stats if stats.dtype == dt else statistics(bands, options, dt)
        targets = [Target(e, role) for e in encs for role in LEAN_LAYOUT]
        done.update(run(bands, options, st, targets).coded)
    return done


class _Sink:
    """One target, band by band: quantize, write, and for a lean2 target with a criterion count
    each texel's 1 / s_max (the criterion needs lean1's M.xy error too, recomputed here
    with the lean1 quantizer's own arithmetic, so the same numbers)."""

    def __init__(self, q: _Quantizer, t: Target, criterion: _Criterion | None = None,
                 q1: _Quantizer | None = None, hist: TexelHistogram | None = None,
                 keep_worst: bool = False) -> None:
        self.q, self.t, self.criterion, self.q1, self.hist = q, t, criterion, q1, hist
        self.keep_worst = keep_worst
        self.buffers = _Buffers()   # a sink's bands run one at a time, in order (a SerialChain)
        self.chunk = chunk_texels()   # the bake's thread budget, read once
        # channel planes for a writer that takes them (the raw EXR layout is planar per scanline)
        self.planar = hasattr(t.writer, "write_planes")

    def __call__(self, items) -> list[tuple[int, int, np.ndarray]]:
        worst_rows = []
        q, t, crit = self.q, self.t, self.criterion
        for level, r0, rows in items:
            own = rows[t.role]
            n, w = own.shape[1:]
            step = chunk_rows(w, self.chunk)
            d = self.buffers.get("d", (4, min(step, n), w), own.dtype)
            d1 = self.buffers.get("d1", (4, min(step, n), w), own.dtype) if crit is not None else None
            work = _scratch(min(step, n), w, own.dtype, self.buffers)
            planar = self.planar
            out = np.empty((4, n, w) if planar else (n, w, 4), q.dtype)
            keep = np.empty((n, w), own.dtype) if self.keep_worst else None
            for r in range(0, n, step):
                m = min(step, n - r)
                q.chunk(own, out, r, m, d[:, :m], work=work, planar=planar)
                if crit is not None:
                    self.q1.chunk(rows["lean1"], None, r, m, d1[:, :m], channels=(3,), work=work)
                    worst = crit.worst(level, rows["lean1"][:, r:r + m], own[:, r:r + m], d1[:, :m], d[:, :m])
                    self.hist.add(worst)
                    if keep is not None:
                        keep[r:r + m] = worst
            if planar:
                t.writer.write_planes(level, r0, out)
            elif t.writer is not None:
                t.writer.write_rows(level, r0, out)
            if keep is not None:
                worst_rows.append((level, r0, keep))
        if self.hist is not None:
            self.hist.flush()
        return worst_rows


def _cast(a: np.ndarray, dtype, buffers: _Buffers, name: str) -> np.ndarray:
    """``a.astype(dtype, copy=False)``, into ``buffers`` when a copy is needed (the same rounding)."""
    if a.dtype == dtype:
        return a
    out = buffers.get(name, a.shape, dtype)
    np.copyto(out, a, casting="same_kind")
    return out


def _map_rows(parts: list[list[tuple[int, int, np.ndarray]]], texel_map) -> None:
    """Write s_max per texel, safe in every encoding (the largest 1 / s_max of them), to ``texel_map``."""
    for pieces in zip(*parts):
        level, r0 = pieces[0][0], pieces[0][1]
        if level >= len(texel_map.sizes):
            continue
        worst = np.maximum.reduce([p[2] for p in pieces]).astype(np.float32)
        s = np.full(worst.shape, np.inf, np.float32)
        np.divide(1, worst, out=s, where=worst > 0)
        texel_map.write_rows(level, r0, s[..., None])


def run(bands, options, stats: Stats, targets: list[Target], collect: bool = False, progress=None,
        texel: bool = False, tau: float = 1.0, texel_map=None) -> PairResult | tuple[PairResult, dict]:
    """The write pass: every target's texels, band by band.

    ``targets`` with a writer get their stored rows; all get their error
    measured.  Scales and offsets come from ``stats``.  With ``collect`` the
    float64 values of every level are returned too (tests only: it keeps
    the whole chain).  With ``texel`` the per-texel criterion of every
    encoding written (both roles present) is counted as the texels are
    quantized (:class:`TexelHistogram`).

    Parameters
    ----------
    bands : ImageBands or SlopeBands
        Level-0 slopes band by band.
    options : BakeOptions
        Edge mode and bases.
    stats : Stats
        From :func:`plan`; an incomplete one is filled in (float encodings only).
    targets : list of Target
        The textures to write or measure; their ``scale``, ``offset`` and
        ``error`` are set.
    collect : bool
        Also return every level's float64 values.
    progress : callable, optional
        Called with a ``band i/n`` line about eight times.
    texel : bool
        Count the per-texel criterion of every encoding with both roles written.
    tau : float
        The criterion's tolerance (> 0).
    texel_map : object, optional
        A stream writer with ``sizes`` (its levels) and ``write_rows(level, r0,
        rows)``: receives (n, w, 1) float32 s_max per texel, the minimum over
        the encodings (+inf: unbounded), for its levels (needs ``texel``).

    Returns
    -------
    PairResult or (PairResult, dict)
        The result and, with ``collect``, role -> (h, w, 4) float64 levels.
    """
    h, w = bands.shape
    sizes = maths.level_sizes(w, h)
    src = _sources(sizes)
    reducers = {k: (_Nested(sizes[src[k]], sizes[k])
                    if sizes[src[k]][0] % sizes[k][0] == 0 and sizes[src[k]][1] % sizes[k][1] == 0
                    else _Taps(sizes[src[k]], sizes[k], options.edge)) for k in range(1, len(sizes))}
    children = {k: [c for c in range(1, len(sizes)) if src[c] == k] for k in range(len(sizes))}
    base = bases(options)
    gather = not stats.complete
    if gather:
        if any(not t.encoding.is_float for t in targets):
            raise ValueError("integer encodings need a statistics pass (plan) first")
        stats.lo = {r: np.full(4, np.inf) for r in LEAN_LAYOUT}
        stats.hi = {r: np.full(4, -np.inf) for r in LEAN_LAYOUT}
    for t in targets:
        t.scale, t.offset = t.encoding.range_for(np.zeros(4), np.zeros(4)) if gather else \
            t.encoding.range_for(*stats.value_range(t.role, base[t.role]))
        t.error = np.zeros(4)
    quant = [(_Quantizer(t, SIGNS[t.role], base[t.role]), t) for t in targets]
    hists: dict[str, TexelHistogram] = {}
    sinks = []
    for q, t in quant:
        mate = next((q1 for q1, t1 in quant if t1.role == "lean1" and t1.encoding.name == t.encoding.name
                     and t1.writer is not None), None)
        if texel and t.role == "lean2" and t.writer is not None and mate is not None \
                and t.encoding.name not in hists:
            hists[t.encoding.name] = TexelHistogram(tau)
            sinks.append(_Sink(q, t, _Criterion(mate, q, base["lean2"], tau), mate, hists[t.encoding.name],
                               keep_worst=texel_map is not None))
        else:
            sinks.append(_Sink(q, t))
    if texel_map is not None and not hists:
        raise ValueError("a precision map needs the per-texel criterion of a written pair")
    # the sinks with a criterion first: they take longest
    sinks.sort(key=lambda sink: sink.criterion is None)
    collectors = {r: _Collect(sizes, SIGNS[r], base[r]) for r in LEAN_LAYOUT} if collect else None

    band_list = _bands(h, w)
    # level-0 planes and the working-type copies of levels 1.. rotate through BUFFER_SETS sets
    # of buffers (fresh band-sized arrays cost a page fault per 4 KiB)
    planes = [_Buffers() for _ in range(BUFFER_SETS)]
    casts = [_Buffers() for _ in range(BUFFER_SETS)]
    # the process's thread budget, this thread included: it makes each band, then runs sinks
    # while it waits for the bands before (no more computing threads than cores)
    with workers.helping_pool() as pool:
        # each sink takes its bands in order, the sinks side by side with no barrier between
        # bands; at most SINK_BANDS_AHEAD bands are queued or being written
        chains = [workers.SerialChain(pool, sink) for sink in sinks]
        queued: list[list] = []

        def drain(keep: int) -> None:
            while len(queued) > keep:
                try:
                    pool.wait(queued[0])
                    parts = [f.result() for f in queued[0]]
                except BaseException:
                    for c in chains:
                        c.stop()
                    raise
                del queued[0]
                if texel_map is not None:
                    _map_rows([p for p, sink in zip(parts, sinks) if sink.keep_worst], texel_map)

        for i, (r0, r1) in enumerate(band_list):
            b, clamped, invalid = bands(r0, r1)
            rows0 = band_values(b, stats.dtype, planes[i % BUFFER_SETS])
            del b
            if gather:
                stats.clamped += clamped
                stats.invalid += invalid
                for r, v in rows0.items():
                    flat = v.reshape(4, -1)
                    np.minimum(stats.lo[r], flat.min(axis=1), out=stats.lo[r])
                    np.maximum(stats.hi[r], flat.max(axis=1), out=stats.hi[r])
            items: list[tuple[int, int, dict]] = []

            def emit(level, row, rows):
                # levels 1.. are float64 sums: quantized in the working type (CAST_ULPS)
                items.append((level, row, rows if level == 0 else
                              {r: _cast(a, stats.dtype, casts[i % BUFFER_SETS], f"{r}{level}") for r, a in rows.items()}))
                for c in children[level]:
                    out = reducers[c].push(rows)
                    if out is not None:
                        emit(c, *out)

            emit(0, r0, rows0)
            drain(SINK_BANDS_AHEAD - 1)
            queued.append([c.submit(items) for c in chains])
            if collectors:
                for level, row, rows in items:
                    for r, c in collectors.items():
                        c(level, row, rows[r])
            every = max(1, len(band_list) // 8)
            if progress is not None and len(band_list) > 1 and (i + 1) % every == 0:
                progress(f"band {i + 1}/{len(band_list)}")
        drain(0)
    if gather:
        check_range(stats, [t.encoding for t in targets], options)
        if not float32_is_enough(stats, [t.encoding for t in targets], options):  # proven impossible
            raise AssertionError("float32 pipeline not precise enough for half; see docs/numerics.md")
    coded = {}
    for q, t in quant:
        lo, hi = stats.value_range(t.role, base[t.role])
        max_abs = np.maximum(np.abs(lo), np.abs(hi))
        extra = pipeline_error(stats, t.role, t.encoding, t.scale, t.offset, base[t.role])
        unit = 1.0 if t.encoding.is_float else t.scale / t.encoding.levels
        error = t.error * unit + extra
        bound = t.encoding.error_bound(max_abs, t.scale, t.offset) + extra
        coded[(t.encoding.name, t.role)] = EncodedTexture(t.encoding, [], [], t.scale, t.offset,
                                                         np.asarray(bound, float), error)
    result = PairResult(stats, coded, len(sizes), {name: hist.record() for name, hist in hists.items()})
    if collect:
        return result, {r: c.levels for r, c in collectors.items()}
    return result
