"""The LEAN maths: slopes, moments, mip filtering and covariance.

Conventions (``docs/conventions.md`` states them for users):

* Arrays are indexed ``[row, column]``; shapes are ``(H, W)`` for scalar fields
  and ``(H, W, C)`` for vector fields.  Row 0 is the top of the image.
* Tangent-space x points along increasing column.  Tangent-space y points
  *up* (decreasing row) for the OpenGL convention ``"gl"`` and *down*
  (increasing row) for the DirectX convention ``"dx"``.
* A bump slope is ``b = (n.x / n.z, n.y / n.z)``; for a height field ``h``
  (in texel units) it is ``b = -grad h``, so ``n = normalize(b.x, b.y, 1)``.
* Slopes and moments are dimensionless (height per texel).
* Everything is computed in float64; quantization happens only when writing.

The per-texel LEAN quantities are packed in one ``(H, W, 8)`` float64 array
with channel order :data:`CHANNELS` = N.x, N.y, N.z, B.x, B.y, M.xx, M.xy,
M.yy.  All eight are linear in the texel footprint, so every mip level is a
non-negative linear filter of level 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Channel order of a LEAN moment array, shape (H, W, 8).
CHANNELS = ("N.x", "N.y", "N.z", "B.x", "B.y", "M.xx", "M.xy", "M.yy")
#: Channel order of a mixture (cross-term) array, shape (H, W, 4):
#: E[bf.x bg.x], E[bf.y bg.y], E[bf.x bg.y], E[bg.x bf.y].
MIX_CHANNELS = ("C.xx", "C.yy", "C.xy", "C.yx")

#: Smallest n.z a normal may keep.  Steeper normals are clamped to this, so
#: every slope satisfies |b| <= MAX_SLOPE (about 100) and every second moment
#: stays below 1e4, inside the range of half floats (65504).
NZ_MIN = 0.01
MAX_SLOPE = math.sqrt(1.0 - NZ_MIN**2) / NZ_MIN

EDGE_MODES = ("wrap", "clamp")
SLOPE_FILTERS = ("central", "sobel")
MIP_FILTERS = ("box", "tent")
NORMAL_Y = ("gl", "dx")


# --------------------------------------------------------------------------
# Slopes
# --------------------------------------------------------------------------

def _shift(a: np.ndarray, offset: int, axis: int, edge: str) -> np.ndarray:
    """``a`` sampled at ``index + offset`` along ``axis``, wrapping or clamping."""
    n = a.shape[axis]
    idx = np.arange(n) + offset
    idx = idx % n if edge == "wrap" else np.clip(idx, 0, n - 1)
    return np.take(a, idx, axis=axis)


def _derivative(h: np.ndarray, axis: int, edge: str, slope_filter: str) -> np.ndarray:
    """d h / d index along ``axis`` in height units per texel.

    ``central``: (h[i+1] - h[i-1]) / 2.  ``sobel``: the same central difference
    smoothed by (1, 2, 1) / 4 across the other axis.  With ``clamp`` the
    outermost samples repeat, so the difference at an edge is one-sided / 2.
    """
    d = (_shift(h, 1, axis, edge) - _shift(h, -1, axis, edge)) * 0.5
    if slope_filter == "sobel":
        other = 1 - axis
        d = 0.25 * (_shift(d, -1, other, edge) + 2.0 * d + _shift(d, 1, other, edge))
    elif slope_filter != "central":
        raise ValueError(f"unknown slope filter {slope_filter!r}")
    return d


def slopes_from_height(h: np.ndarray, height_scale: float = 1.0, *, edge: str = "wrap",
                       slope_filter: str = "central", normal_y: str = "gl") -> np.ndarray:
    """Bump slopes ``b = -grad(height_scale * h)`` of a height field.

    ``h``: (H, W) heights in stored units; ``height_scale`` converts them to
    texels.  Returns (H, W, 2) float64 slopes (dimensionless) in the
    tangent frame of ``normal_y``.

    Parameters
    ----------
    h : ndarray
        (H, W) heights in stored units, row 0 at the top.
    height_scale : float
        Texels of height per stored unit.
    edge : {"wrap", "clamp"}
        How samples past the image edge are taken (:data:`EDGE_MODES`).
    slope_filter : {"central", "sobel"}
        The derivative filter (:data:`SLOPE_FILTERS`).
    normal_y : {"gl", "dx"}
        Tangent-space +y up (``gl``, decreasing row) or down (``dx``).

    Returns
    -------
    ndarray
        (H, W, 2) float64 texel-space slopes (b.x, b.y), height per texel.
    """
    with np.errstate(over="ignore"):   # a slope past float range is inf; clamp_slopes scales it back
        h = np.asarray(h, dtype=np.float64) * float(height_scale)
        dh_dcol = _derivative(h, 1, edge, slope_filter)
        dh_drow = _derivative(h, 0, edge, slope_filter)
    bx = -dh_dcol
    # gl: +y is up (decreasing row), so dh/dy = -dh/drow and b.y = +dh/drow.
    by = dh_drow if normal_y == "gl" else -dh_drow
    return np.stack([bx, by], axis=-1)


def _shift_cols(a: np.ndarray, offset: int, edge: str) -> np.ndarray:
    """(n, W) ``a`` sampled at column ``index + offset`` (offset +-1), wrapping or clamping, by slicing."""
    if a.shape[1] == 1:
        return a.copy()
    out = np.empty_like(a)
    if offset == 1:
        out[:, :-1] = a[:, 1:]
        out[:, -1] = a[:, 0] if edge == "wrap" else a[:, -1]
    else:
        out[:, 1:] = a[:, :-1]
        out[:, 0] = a[:, -1] if edge == "wrap" else a[:, 0]
    return out


def _col_derivative(a: np.ndarray, edge: str, scale: float = 0.5, out: np.ndarray | None = None) -> np.ndarray:
    """(a[:, j+1] - a[:, j-1]) * scale of (n, W) ``a``; with the default 0.5 the same numbers as
    ``_derivative(a, 1, edge, "central")``, with -0.5 exactly their negatives (a product by a power
    of two is rounded symmetrically).  ``out``: (n, W) float64 to write to (new when None)."""
    w = a.shape[1]
    if w <= 2:
        d = _shift_cols(a, 1, edge) - _shift_cols(a, -1, edge)
        if out is not None:
            out[...] = d
            d = out
    else:
        d = np.empty_like(a) if out is None else out
        np.subtract(a[:, 2:], a[:, :-2], out=d[:, 1:-1])
        if edge == "wrap":
            np.subtract(a[:, 1], a[:, -1], out=d[:, 0])
            np.subtract(a[:, 0], a[:, -2], out=d[:, -1])
        else:
            np.subtract(a[:, 1], a[:, 0], out=d[:, 0])
            np.subtract(a[:, -1], a[:, -2], out=d[:, -1])
    d *= scale
    return d


def band_slopes_from_height(h: np.ndarray, height_scale: float = 1.0, *, edge: str = "wrap",
                            slope_filter: str = "central", normal_y: str = "gl",
                            out: np.ndarray | None = None) -> np.ndarray:
    """:func:`slopes_from_height` of one band of rows, from the band and one halo row each side.

    ``h``: (n + 2, W) heights in stored units: rows r0 - 1 .. r1 of the image,
    the halo rows already wrapped or clamped by ``edge``.  Returns the slopes
    of rows r0 .. r1 - 1 as planes, (2, n, W) float64 = (b.x, b.y): the same
    numbers as the whole-image function gives for those rows (the same
    operations in the same order).

    Parameters
    ----------
    h : ndarray
        (n + 2, W) heights in stored units, halo rows included.
    height_scale : float
        Texels of height per stored unit.
    edge : {"wrap", "clamp"}
        Column edge handling (the row halo is already resolved).
    slope_filter : {"central", "sobel"}
        The derivative filter.
    normal_y : {"gl", "dx"}
        Tangent-space +y convention.
    out : ndarray, optional
        (2, n, W) float64 planes to write the slopes to (each plane's rows contiguous).

    Returns
    -------
    ndarray
        (2, n, W) float64 planes (b.x, b.y), texel-space slopes (``out`` when given).
    """
    if slope_filter not in SLOPE_FILTERS:
        raise ValueError(f"unknown slope filter {slope_filter!r}")
    with np.errstate(over="ignore"):   # a slope past float range is inf; clamp_slope_planes scales it back
        h = np.multiply(h, float(height_scale), dtype=np.float64)   # converted, then scaled: one pass
        b = np.empty((2, h.shape[0] - 2, h.shape[1])) if out is None else out
        if slope_filter == "sobel":
            dcol = _col_derivative(h, edge)
            np.negative(0.25 * (dcol[:-2] + 2.0 * dcol[1:-1] + dcol[2:]), out=b[0])
            del dcol
        else:   # -(d * 0.5) as d * -0.5, of the band's own rows only
            _col_derivative(h[1:-1], edge, -0.5, out=b[0])
        drow = np.subtract(h[2:], h[:-2], out=b[1])
        drow *= 0.5
        if slope_filter == "sobel":
            b[1] = 0.25 * (_shift_cols(drow, -1, edge) + 2.0 * drow + _shift_cols(drow, 1, edge))
    # gl: +y is up (decreasing row), so dh/dy = -dh/drow and b.y = +dh/drow.
    if normal_y != "gl":
        np.negative(b[1], out=b[1])
    return b


def _scaled_to_length(bx: np.ndarray, by: np.ndarray, max_slope: float) -> tuple[np.ndarray, np.ndarray]:
    """(k,) slopes ``bx, by``, each longer than ``max_slope``, scaled back to that length.

    A slope with an infinite component keeps the direction of its infinite
    components (inf, y) -> (max_slope, 0) and (inf, inf) -> max_slope (1, 1) / sqrt 2,
    so a slope past float range is clamped, not NaN.  ``np.hypot`` does not
    overflow, so finite slopes of any size give no warning.

    Parameters
    ----------
    bx, by : ndarray
        (k,) float64 texel-space slope components with hypot(bx, by) > max_slope.
    max_slope : float
        The length to scale to (dimensionless).

    Returns
    -------
    tuple of ndarray
        (k,) float64 (b.x, b.y), each of length ``max_slope`` (to rounding).
    """
    length = np.hypot(bx, by)
    inf = np.isinf(length)
    if inf.any():   # only the infinite components give the direction
        bx, by, length = bx.copy(), by.copy(), length.copy()
        for c in (bx, by):
            c[inf] = np.where(np.isinf(c[inf]), np.copysign(1.0, c[inf]), 0.0)
        length[inf] = np.hypot(bx[inf], by[inf])
    factor = max_slope / length
    return bx * factor, by * factor


def clamp_slope_planes(b: np.ndarray, max_slope: float = MAX_SLOPE) -> int:
    """:func:`clamp_slopes` in place on planes (2, ...) = (b.x, b.y); returns the number clamped.

    The same test and scaling (``hypot > max_slope``), evaluated only where
    max(|b.x|, |b.y|) comes near max_slope / sqrt 2 (no square is taken, so
    slopes of any size, inf included, give no overflow warning).

    Parameters
    ----------
    b : ndarray
        (2, ...) float64 slope planes (b.x, b.y), texel space; modified in place.
        Each plane must be contiguous (reshaped as a view).
    max_slope : float
        The longest slope kept (dimensionless, default :data:`MAX_SLOPE`).

    Returns
    -------
    int
        The number of texels whose slope was scaled back.
    """
    near = np.abs(b[0])
    np.maximum(near, np.abs(b[1]), out=near)   # hypot > m implies max(|x|, |y|) > m / sqrt 2
    cand = np.flatnonzero(near > max_slope * (1 - 1e-9) / math.sqrt(2.0))
    if not cand.size:
        return 0
    bx, by = b[0].reshape(-1), b[1].reshape(-1)
    over = cand[np.hypot(bx[cand], by[cand]) > max_slope]
    bx[over], by[over] = _scaled_to_length(bx[over], by[over], max_slope)
    return int(over.size)


def clamp_slopes(b: np.ndarray, max_slope: float = MAX_SLOPE) -> tuple[np.ndarray, int]:
    """Scale every slope longer than ``max_slope`` back to that length.

    This is the same as clamping n.z to ``NZ_MIN`` and renormalizing n.xy.
    Returns the clamped (H, W, 2) slopes and the number of texels clamped.
    An infinite slope keeps the direction of its infinite components
    (see :func:`_scaled_to_length`); no slope gives a NumPy warning.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes (b.x, b.y); not modified.
    max_slope : float
        The longest slope kept (dimensionless, default :data:`MAX_SLOPE`).

    Returns
    -------
    slopes : ndarray
        (H, W, 2) slopes, ``b`` itself when nothing was clamped, else a copy.
    count : int
        The number of texels clamped.
    """
    over = np.hypot(b[..., 0], b[..., 1]) > max_slope
    count = int(np.count_nonzero(over))
    if count:
        b = b.copy()
        x, y = _scaled_to_length(b[over][:, 0], b[over][:, 1], max_slope)
        b[over] = np.stack([x, y], axis=-1)
    return b, count


def normals_from_slopes(b: np.ndarray) -> np.ndarray:
    """Unit normals normalize(b.x, b.y, 1), shape (H, W, 3).

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes (b.x, b.y).

    Returns
    -------
    ndarray
        (H, W, 3) float64 unit tangent-space normals (n.x, n.y, n.z), n.z > 0.
    """
    inv = 1.0 / np.sqrt(1.0 + b[..., 0] ** 2 + b[..., 1] ** 2)
    return np.stack([b[..., 0] * inv, b[..., 1] * inv, inv], axis=-1)


def moments(b: np.ndarray, channels: tuple[str, ...] = CHANNELS) -> np.ndarray:
    """Level-0 LEAN quantities named ``channels`` (from :data:`CHANNELS`), (H, W, len).

    ``b``: (H, W, 2) slopes.  N = normalize(b.x, b.y, 1), B = b, M = b b^T.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes (b.x, b.y).
    channels : tuple of str
        Names from :data:`CHANNELS`, in the order wanted.

    Returns
    -------
    ndarray
        (H, W, len(channels)) float64: unit normal components, slopes (height per
        texel) and second moments (their squares and product).

    Raises
    ------
    ValueError
        A name not in :data:`CHANNELS`.
    """
    bx, by = b[..., 0], b[..., 1]
    out = np.empty(b.shape[:2] + (len(channels),))
    inv = 1.0 / np.sqrt(1.0 + bx * bx + by * by) if {"N.x", "N.y", "N.z"} & set(channels) else None
    for k, name in enumerate(channels):
        if name == "N.x":
            np.multiply(bx, inv, out=out[..., k])
        elif name == "N.y":
            np.multiply(by, inv, out=out[..., k])
        elif name == "N.z":
            out[..., k] = inv
        elif name == "B.x":
            out[..., k] = bx
        elif name == "B.y":
            out[..., k] = by
        elif name == "M.xx":
            np.multiply(bx, bx, out=out[..., k])
        elif name == "M.xy":
            np.multiply(bx, by, out=out[..., k])
        elif name == "M.yy":
            np.multiply(by, by, out=out[..., k])
        else:
            raise ValueError(f"unknown LEAN channel {name!r}")
    return out


def base_moments(b: np.ndarray) -> np.ndarray:
    """Level-0 LEAN array (H, W, 8) in :data:`CHANNELS` order from (H, W, 2) slopes.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes (b.x, b.y).

    Returns
    -------
    ndarray
        (H, W, 8) float64: N.x, N.y, N.z, B.x, B.y, M.xx, M.xy, M.yy.
    """
    return moments(b, CHANNELS)


def cross_moments(bf: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """Level-0 mixture array (H, W, 4) in :data:`MIX_CHANNELS` order.

    Parameters
    ----------
    bf, bg : ndarray
        (H, W, 2) texel-space slopes of the two layers f and g.

    Returns
    -------
    ndarray
        (H, W, 4) float64: bf.x bg.x, bf.y bg.y, bf.x bg.y, bg.x bf.y.
    """
    return np.stack([bf[..., 0] * bg[..., 0], bf[..., 1] * bg[..., 1],
                     bf[..., 0] * bg[..., 1], bg[..., 0] * bf[..., 1]], axis=-1)


# --------------------------------------------------------------------------
# Mip chain
# --------------------------------------------------------------------------

def level_sizes(width: int, height: int) -> list[tuple[int, int]]:
    """(width, height) of every level of a full ROUND_DOWN chain, down to 1x1.

    Parameters
    ----------
    width, height : int
        Level-0 size in texels.

    Returns
    -------
    list of tuple of int
        (width, height) per level, level 0 first; each side halves, rounding
        down, never below 1.
    """
    sizes = [(width, height)]
    while sizes[-1] != (1, 1):
        w, h = sizes[-1]
        sizes.append((max(1, w // 2), max(1, h // 2)))
    return sizes


@dataclass(frozen=True)
class _Taps:
    """A 1-D resampling filter: out[i] = sum_k weight[i, k] * in[index[i, k]]."""
    index: np.ndarray   # (n_out, K) int
    weight: np.ndarray  # (n_out, K) float64, non-negative, rows sum to 1


def _box_taps(n_in: int, n_out: int) -> _Taps:
    """Exact-area box: output i covers [i*r, (i+1)*r) of the input, r = n_in/n_out.

    Every input texel contributes exactly its overlap with that interval, so no
    row or column is dropped for odd sizes.
    """
    r = n_in / n_out
    k = int(math.ceil(r)) + 1
    lo = np.arange(n_out) * r
    first = np.floor(lo).astype(np.int64)
    index = first[:, None] + np.arange(k)[None, :]
    left = np.maximum(index, lo[:, None])
    right = np.minimum(index + 1, lo[:, None] + r)
    weight = np.clip(right - left, 0.0, None) / r
    return _Taps(np.clip(index, 0, n_in - 1), weight)


def _tent_integral(x: np.ndarray) -> np.ndarray:
    """Integral from -inf to x of the unit tent max(0, 1 - |x|)."""
    x = np.clip(x, -1.0, 1.0)
    return np.where(x < 0, 0.5 * (1 + x) ** 2, 1 - 0.5 * (1 - x) ** 2)


def _tent_taps(n_in: int, n_out: int, edge: str) -> _Taps:
    """Tent of half-width r = n_in/n_out (twice the box footprint), non-negative.

    Input texel j receives the tent's integral over [j, j+1].  Taps past the
    edge wrap (``wrap``) or fold onto the edge texel (``clamp``).
    """
    r = n_in / n_out
    k = 2 * int(math.ceil(r)) + 2
    centre = (np.arange(n_out) + 0.5) * r
    first = np.floor(centre - r).astype(np.int64)
    index = first[:, None] + np.arange(k)[None, :]
    weight = (_tent_integral((index + 1 - centre[:, None]) / r)
              - _tent_integral((index - centre[:, None]) / r))
    index = index % n_in if edge == "wrap" else np.clip(index, 0, n_in - 1)
    return _Taps(index, weight / weight.sum(axis=1, keepdims=True))


def _taps(n_in: int, n_out: int, mip_filter: str, edge: str) -> _Taps:
    if n_in == n_out:
        return _Taps(np.arange(n_in)[:, None], np.ones((n_in, 1)))
    if mip_filter == "box":
        return _box_taps(n_in, n_out)
    if mip_filter == "tent":
        return _tent_taps(n_in, n_out, edge)
    raise ValueError(f"unknown mip filter {mip_filter!r}")


def _resample_axis(a: np.ndarray, taps: _Taps, axis: int) -> np.ndarray:
    out = None
    for k in range(taps.index.shape[1]):
        w = taps.weight[:, k]
        if not np.any(w):
            continue
        shape = [1] * a.ndim
        shape[axis] = -1
        term = np.take(a, taps.index[:, k], axis=axis) * w.reshape(shape)
        out = term if out is None else out + term
    return out


def downsample(a: np.ndarray, size: tuple[int, int], *, mip_filter: str = "box",
               edge: str = "wrap") -> np.ndarray:
    """Filter (H, W, C) ``a`` down to ``size`` = (width, height) with non-negative weights.

    Parameters
    ----------
    a : ndarray
        (H, W, C) linear quantity (float64).
    size : tuple of int
        Output (width, height) in texels, note the order (width first).
    mip_filter : {"box", "tent"}
        Exact-area box or tent of twice the box footprint (:data:`MIP_FILTERS`).
    edge : {"wrap", "clamp"}
        How the tent's taps past the edge are taken (the box never crosses it).

    Returns
    -------
    ndarray
        (height, width, C) float64; weights sum to 1 for every output texel.
    """
    h, w = a.shape[:2]
    if mip_filter == "box" and h == 2 * size[1] and w == 2 * size[0]:
        # Fast path, the same exact-area box: mean of each 2x2 block.
        c = a.shape[2:]
        quads = a.reshape(size[1], 2, size[0], 2, *c)
        return (quads[:, 0, :, 0] + quads[:, 0, :, 1] + quads[:, 1, :, 0] + quads[:, 1, :, 1]) * 0.25
    a = _resample_axis(a, _taps(h, size[1], mip_filter, edge), 0)
    return _resample_axis(a, _taps(w, size[0], mip_filter, edge), 1)


def mip_chain(level0: np.ndarray, *, mip_filter: str = "box", edge: str = "wrap") -> list[np.ndarray]:
    """Full ROUND_DOWN mip chain of a linear (H, W, C) quantity, level 0 first.

    With the box filter the result equals the exact area average of the
    level-0 texels under each texel, at every level and for any size.  A box
    level is filtered from the smallest earlier level whose texels nest
    exactly inside its own (each side a multiple of the new side), which is
    the previous level for power-of-two sizes and level 0 at worst: chaining
    box filters across a non-integer ratio (e.g. 15 -> 7 -> 3) would weight a
    straddling texel's whole footprint and is not an exact area average.
    The tent filter is always applied to the previous level.

    Parameters
    ----------
    level0 : ndarray
        (H, W, C) linear quantity, e.g. the (H, W, 8) LEAN array.
    mip_filter : {"box", "tent"}
        The downsampling filter.
    edge : {"wrap", "clamp"}
        Edge handling of the tent filter.

    Returns
    -------
    list of ndarray
        (h, w, C) per level as :func:`level_sizes` gives, ``level0`` itself first,
        down to (1, 1, C).
    """
    h, w = level0.shape[:2]
    levels = [level0]
    for size in level_sizes(w, h)[1:]:
        src = levels[-1]
        if mip_filter == "box":
            src = next(lv for lv in reversed(levels)
                       if lv is level0
                       or (lv.shape[1] % size[0] == 0 and lv.shape[0] % size[1] == 0))
        levels.append(downsample(src, size, mip_filter=mip_filter, edge=edge))
    return levels


# --------------------------------------------------------------------------
# Covariance
# --------------------------------------------------------------------------

def covariance(B: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Sigma = M - B B^T as (..., 3) = (S.xx, S.xy, S.yy) from B (..., 2) and M (..., 3) = (M.xx, M.xy, M.yy).

    Parameters
    ----------
    B : ndarray
        (..., 2) first moments (mean slopes, height per texel).
    M : ndarray
        (..., 3) second moments (M.xx, M.xy, M.yy), slope units squared.

    Returns
    -------
    ndarray
        (..., 3) covariance (S.xx, S.xy, S.yy), slope units squared.
    """
    bx, by = B[..., 0], B[..., 1]
    return np.stack([M[..., 0] - bx * bx, M[..., 1] - bx * by, M[..., 2] - by * by], axis=-1)


def sigma(moments: np.ndarray) -> np.ndarray:
    """Covariance (..., 3) = (S.xx, S.xy, S.yy) from a (..., 8) LEAN array.

    Parameters
    ----------
    moments : ndarray
        (..., 8) LEAN array in :data:`CHANNELS` order.

    Returns
    -------
    ndarray
        (..., 3) covariance (S.xx, S.xy, S.yy), slope units squared.
    """
    return covariance(moments[..., 3:5], moments[..., 5:8])


# --------------------------------------------------------------------------
# Symmetric 2x2 matrices, given as (..., 3) = (xx, xy, yy)
# --------------------------------------------------------------------------

def _centre_radius(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, r, dd, xy): eigenvalues are t +- r, with t the half trace and r = hypot(dd, xy)."""
    s = np.asarray(s, dtype=np.float64)
    t = 0.5 * (s[..., 0] + s[..., 2])
    dd = 0.5 * (s[..., 0] - s[..., 2])
    return t, np.hypot(dd, s[..., 1]), dd, s[..., 1]


def eigen2(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigen-decomposition of symmetric 2x2 matrices (..., 3) = (xx, xy, yy).

    Returns ``(lam1, lam2, phi)``: eigenvalues with lam1 >= lam2, and the
    angle (radians, from +x toward +y) of lam1's eigenvector.  Closed form,
    no cancellation in the angle; ``lam2 = t - r`` is accurate to
    ``~1e-16 * |lam1|`` absolute, ample once ``1/s`` is added.

    Parameters
    ----------
    s : ndarray
        (..., 3) symmetric matrices (xx, xy, yy).

    Returns
    -------
    lam1, lam2 : ndarray
        (...) eigenvalues, lam1 >= lam2.
    phi : ndarray
        (...) angle of lam1's eigenvector in radians, in [-pi/2, pi/2].
    """
    t, r, dd, xy = _centre_radius(s)
    return t + r, t - r, 0.5 * np.arctan2(xy, dd)


def from_eigen2(lam1: np.ndarray, lam2: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The symmetric 2x2 matrices (..., 3) with eigenvalues lam1, lam2 and lam1's eigenvector at ``phi``.

    The inverse of :func:`eigen2`.

    Parameters
    ----------
    lam1, lam2 : ndarray
        (...) eigenvalues (broadcastable).
    phi : ndarray
        (...) angle of lam1's eigenvector, radians from +x toward +y.

    Returns
    -------
    ndarray
        (..., 3) matrices (xx, xy, yy).
    """
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([lam1 * c * c + lam2 * s * s, (lam1 - lam2) * c * s, lam1 * s * s + lam2 * c * c], axis=-1)


def spectral_norm2(s: np.ndarray) -> np.ndarray:
    """Spectral norm max(|lam1|, |lam2|) = |t| + r of symmetric 2x2 matrices (..., 3).

    Parameters
    ----------
    s : ndarray
        (..., 3) symmetric matrices (xx, xy, yy).

    Returns
    -------
    ndarray
        (...) spectral norms, in the units of ``s``.
    """
    t, r, _, _ = _centre_radius(s)
    return np.abs(t) + r


def psd_violation(s: np.ndarray) -> np.ndarray:
    """How far (..., 3) covariances are from positive semi-definite.

    Returns, per texel, ``max(0, -lambda_min)``: the amount that must be added
    to the diagonal to make Sigma PSD (0 for a valid covariance).  Compare it
    against the stored-variance error bound.

    Parameters
    ----------
    s : ndarray
        (..., 3) covariances (S.xx, S.xy, S.yy), slope units squared.

    Returns
    -------
    ndarray
        (...) float64, non-negative, slope units squared.
    """
    t, r, _, _ = _centre_radius(s)
    return np.maximum(0.0, r - t)
