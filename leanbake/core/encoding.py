"""Storage encodings: how float64 LEAN values become 16- or 32-bit texels.

Every stored channel decodes as ``value = stored * scale + offset``, where
``stored`` is what a GPU sampler returns:

========== ================= =====================================================
encoding   stored            scale / offset
========== ================= =====================================================
half       the half value    1 / 0 (raw, never biased)
float      the float value   1 / 0 (raw)
unorm16    q / 65535, [0,1]  per channel from the data: scale = hi - lo, offset = lo
snorm16    q / 32767, [-1,1] per channel from the data: scale = max|v|, offset = 0
========== ================= =====================================================

``lo`` and ``hi`` are the channel's extremes over all mip levels, so each
quantity spans the full 16-bit range.  A constant channel gets scale 1 and
stores zeros, which decode to the constant exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leanbake.errors import BadInput

HALF_MAX = 65504.0


@dataclass(frozen=True)
class Encoding:
    """One storage encoding.

    ``name``: half | float | unorm16 | snorm16.  ``dtype``: numpy storage
    dtype (little-endian).  ``levels``: quantization steps of ``stored`` for the
    integer encodings (65535 or 32767), 0 for floats.

    Parameters
    ----------
    name : str
        ``half``, ``float``, ``unorm16`` or ``snorm16``.
    dtype : str
        Little-endian numpy storage dtype (``<f2``, ``<f4``, ``<u2``, ``<i2``).
    levels : int
        Steps of the normalized stored value (65535, 32767), 0 for floats.
    """
    name: str
    dtype: str
    levels: int = 0

    @property
    def is_float(self) -> bool:
        """Whether texels are stored raw as floating point.

        Returns
        -------
        bool
            True for ``half`` and ``float`` (``levels == 0``).
        """
        return self.levels == 0

    def choose_range(self, levels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel (scale, offset), each shape (C,), for (h, w, C) float64 levels.

        Parameters
        ----------
        levels : list of ndarray
            A float64 mip chain, (h, w, C) per level.

        Returns
        -------
        scale, offset : ndarray
            (C,) float64 decode constants, ``value = stored * scale + offset``;
            1 and 0 for the float encodings.
        """
        if self.is_float:  # raw values: no extremes needed
            c = levels[0].shape[-1]
            return np.ones(c), np.zeros(c)
        return self.range_for(*channel_extremes(levels))

    def range_for(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel (scale, offset) for channel extremes ``lo``, ``hi`` (C,).

        Parameters
        ----------
        lo, hi : ndarray
            (C,) smallest and largest value of each channel over all levels.

        Returns
        -------
        scale, offset : ndarray
            (C,) float64: unorm16 ``hi - lo`` and ``lo``; snorm16 ``max(|lo|, |hi|)``
            and 0; floats 1 and 0.  A zero scale (constant channel) becomes 1.
        """
        if self.is_float:
            return np.ones(lo.shape), np.zeros(lo.shape)
        if self.name == "unorm16":
            scale, offset = hi - lo, lo
        else:
            scale, offset = np.maximum(np.abs(lo), np.abs(hi)), np.zeros(lo.shape)
        scale = np.where(scale > 0, scale, 1.0)
        return scale, offset

    def quantize(self, values: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Stored texels (dtype ``self.dtype``) for float64 ``values`` (..., C).

        Parameters
        ----------
        values : ndarray
            (..., C) float64 values.
        scale, offset : ndarray
            (C,) decode constants from :meth:`range_for`.

        Returns
        -------
        ndarray
            (..., C) in ``self.dtype``: the raw float, or the integer rounded to
            nearest and clipped to [0, levels] (unorm) or [-levels, levels] (snorm).

        Raises
        ------
        BadInput
            A finite value overflows half float (|v| > 65504).
        """
        if self.is_float:
            q = values.astype(self.dtype)
            if self.name == "half" and np.isinf(q).any():  # finite input overflowed
                raise BadInput(f"a value of {np.abs(values).max():.6g} exceeds the half-float range "
                               f"(±{HALF_MAX:g})")
            return q
        unit = values - offset
        unit *= self.levels / scale
        np.clip(unit, 0.0 if self.name == "unorm16" else -self.levels, self.levels, out=unit)
        return np.rint(unit, out=unit).astype(self.dtype)

    def decode(self, stored: np.ndarray, scale, offset) -> np.ndarray:
        """float64 values from stored texels: ``stored_normalized * scale + offset``.

        Parameters
        ----------
        stored : ndarray
            (..., C) texels in ``self.dtype``.
        scale, offset : array_like
            (C,) decode constants (or broadcastable scalars).

        Returns
        -------
        ndarray
            (..., C) float64 decoded values (snorm -32768 decodes as -1).
        """
        s = stored.astype(np.float64)
        if not self.is_float:
            s *= 1.0 / self.levels
            np.maximum(s, -1.0, out=s)  # snorm: -32768 also means -1
        s *= np.asarray(scale, np.float64)
        s += np.asarray(offset, np.float64)
        return s

    def error_bound(self, values: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Per-texel bound (..., C) on |decoded - values|.

        The bound grows with |values|, so the bound at a channel's largest
        |value| bounds the whole channel.

        Floats: half an ulp (relative 2^-11 for half, 2^-24 for float, with the
        subnormal floor).  Integers: half a step, ``scale / (2 * levels)``,
        plus the float32 rounding of a shader's ``stored * scale + offset``.

        Parameters
        ----------
        values : ndarray
            (..., C) float64 values (or their largest magnitudes, shape (C,)).
        scale, offset : ndarray
            (C,) decode constants.

        Returns
        -------
        ndarray
            (..., C) float64 bound, in the units of ``values``.
        """
        a = np.abs(values)
        if self.name == "half":
            return np.maximum(a * 2.0**-11, 2.0**-25)
        if self.name == "float":
            return np.maximum(a * 2.0**-24, 2.0**-150)
        step = scale / (2.0 * self.levels)
        return np.broadcast_to(step + (np.abs(scale) + np.abs(offset) + a) * 2.0**-23, a.shape)


ENCODINGS = {
    "half": Encoding("half", "<f2"),
    "float": Encoding("float", "<f4"),
    "unorm16": Encoding("unorm16", "<u2", 65535),
    "snorm16": Encoding("snorm16", "<i2", 32767),
}


@dataclass
class EncodedTexture:
    """A quantized mip chain of one 4-channel texture.

    ``stored``: levels of (h, w, C) arrays in the encoding's dtype.
    ``decoded``: the float64 values a sampler-and-decode returns.
    ``scale``/``offset``: (C,) decode constants.  ``bound``: (C,) largest
    per-texel error bound over all levels; ``error``: (C,) largest actual
    |decoded - value| over all levels.

    Parameters
    ----------
    encoding : Encoding
        The storage encoding.
    stored : list of ndarray
        (h, w, C) per level in ``encoding.dtype``, level 0 first.
    decoded : list of ndarray
        (h, w, C) float64 per level, or empty when not kept.
    scale, offset : ndarray
        (C,) float64 decode constants.
    bound : ndarray
        (C,) largest per-texel error bound over all levels (value units).
    error : ndarray
        (C,) largest actual |decoded - value| over all levels (value units).
    """
    encoding: Encoding
    stored: list[np.ndarray]
    decoded: list[np.ndarray]
    scale: np.ndarray
    offset: np.ndarray
    bound: np.ndarray
    error: np.ndarray


def channel_extremes(levels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest value of each channel over (h, w, C) levels, each (C,).

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) arrays, e.g. a mip chain.

    Returns
    -------
    lo, hi : ndarray
        (C,) per-channel minimum and maximum over every texel of every level.
    """
    lo = np.min([_channel_min(lv) for lv in levels], axis=0)
    hi = np.max([_channel_max(lv) for lv in levels], axis=0)
    return lo, hi


def _channel_min(a: np.ndarray) -> np.ndarray:
    return a.min(axis=tuple(range(a.ndim - 1)))


def _channel_max(a: np.ndarray) -> np.ndarray:
    """Largest value of each channel of an (..., C) array, shape (C,)."""
    return a.max(axis=tuple(range(a.ndim - 1))) if a.ndim > 1 else a


ROWS_PER_CHUNK = 256  # bounds the float64 temporaries of one encode to a few MB per row of 4096


def encode_levels(levels: list[np.ndarray], encoding: Encoding, keep_decoded: bool = True) -> EncodedTexture:
    """Quantize a float64 mip chain (list of (h, w, C)) with ``encoding``.

    Works in chunks of rows to keep temporaries small.  ``keep_decoded=False``
    saves memory: ``decoded`` is then left empty (the actual errors are still
    measured).

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) float64 per level, level 0 first.
    encoding : Encoding
        The storage encoding (one of :data:`ENCODINGS`).
    keep_decoded : bool
        Keep the decoded float64 levels in the result.

    Returns
    -------
    EncodedTexture
        The stored levels, decode constants (range over the whole chain), error
        bound and measured error.
    """
    lo, hi = channel_extremes(levels)
    scale, offset = encoding.range_for(lo, hi)
    max_abs = np.maximum(np.abs(lo), np.abs(hi))
    stored, decoded = [], []
    error = np.zeros(levels[0].shape[-1])
    for lv in levels:
        q = np.empty(lv.shape, encoding.dtype)
        d_level = np.empty(lv.shape) if keep_decoded else None
        for r0 in range(0, lv.shape[0], ROWS_PER_CHUNK):
            block = lv[r0:r0 + ROWS_PER_CHUNK]
            q[r0:r0 + ROWS_PER_CHUNK] = encoding.quantize(block, scale, offset)
            d = encoding.decode(q[r0:r0 + ROWS_PER_CHUNK], scale, offset)
            if d_level is not None:
                d_level[r0:r0 + ROWS_PER_CHUNK] = d
            d -= block
            error = np.maximum(error, _channel_max(np.abs(d, out=d)))
        stored.append(q)
        if d_level is not None:
            decoded.append(d_level)
    bound = encoding.error_bound(max_abs, scale, offset)
    return EncodedTexture(encoding, stored, decoded, scale, offset, bound, error)
