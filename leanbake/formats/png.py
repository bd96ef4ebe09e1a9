"""8-bit RGB PNG encoding (the preview's image), written from the PNG specification.

A PNG is the signature, then chunks (length, type, data, CRC-32 of type and data): ``IHDR``
(size, bit depth 8, colour type 2 = RGB, no interlace), ``sRGB`` (the values are sRGB
display values), one ``IDAT`` (the zlib stream of every row, each prefixed by filter type 0)
and ``IEND``.  The bytes are built in memory and written by the caller, so a failed write
(a full disk) is the caller's own OSError, not a library's silent one.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_rgb8(pixels: np.ndarray, level: int = 6) -> bytes:
    """The PNG file of ``pixels``, (H, W, 3) uint8 sRGB display values, rows top to bottom.

    Parameters
    ----------
    pixels : ndarray
        (H, W, 3) uint8.
    level : int
        zlib compression level.

    Returns
    -------
    bytes
    """
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3) uint8 pixels, got {pixels.shape} {pixels.dtype}")
    h, w = pixels.shape[:2]
    rows = np.zeros((h, 1 + 3 * w), np.uint8)  # filter type 0 (none) in each row's first byte
    rows[:, 1:] = pixels.reshape(h, 3 * w)
    return (SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _chunk(b"sRGB", b"\x00") + _chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
            + _chunk(b"IEND", b""))
