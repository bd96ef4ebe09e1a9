"""Independent references for the tests: the LEAN maths and the file formats, written
out again from LEAN-NOTES and the format specs, without using leanbake's own code.

* Slopes, moments and box mip levels are computed here with plain numpy
  (``np.roll`` / ``np.pad`` differences, box averages by upsampling).
* Output files are read with other readers: OpenImageIO for every EXR level,
  the OpenEXR bindings for EXR level 0, ``struct``/numpy at the documented
  DDS offsets, and tests/ktx2ref.py (from the KTX 2.0 spec) for KTX2.
* :func:`decode_manifest` decodes a bake using nothing but its manifest.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio

#: Semantic channel order of the reference (H, W, 8) LEAN arrays.
SEMANTICS = ("N.x", "N.y", "N.z", "B.x", "B.y", "M.xx", "M.xy", "M.yy")
IDX = {s: i for i, s in enumerate(SEMANTICS)}

#: Every encoding a bake can write: (container, manifest encoding name, CLI flags).
ENCODING_CASES = [
    ("exr", "half", ["--exr-type", "half"]),
    ("exr", "float", ["--exr-type", "float"]),
    ("dds", "unorm16", ["--dds-format", "unorm16"]),
    ("dds", "snorm16", ["--dds-format", "snorm16"]),
    ("dds", "half", ["--dds-format", "float16"]),
]
#: Option sets whose bakes together cover all five encodings (EXR + DDS each).
OPTION_SETS = [
    {"exr_type": "half", "dds_format": "unorm16"},
    {"exr_type": "float", "dds_format": "snorm16"},
    {"exr_type": "half", "dds_format": "float16"},
]


# --------------------------------------------------------------------------
# Maths
# --------------------------------------------------------------------------

def level_sizes(w: int, h: int) -> list[tuple[int, int]]:
    """ROUND_DOWN chain: each side max(1, floor(d / 2)) until 1x1; floor(log2 max)+1 levels."""
    n = int(np.floor(np.log2(max(w, h)))) + 1
    return [(max(1, w >> k), max(1, h >> k)) for k in range(n)]


def _neighbour(a: np.ndarray, step: int, axis: int, edge: str) -> np.ndarray:
    """a[i + step] along axis, wrapping (np.roll) or repeating the edge (np.pad)."""
    if edge == "wrap":
        return np.roll(a, -step, axis=axis)
    pad = [(0, 0)] * a.ndim
    pad[axis] = (1, 1)
    p = np.pad(a, pad, mode="edge")
    n = a.shape[axis]
    return np.take(p, np.arange(n) + 1 + step, axis=axis)


def ref_slopes(h: np.ndarray, scale: float = 1.0, edge: str = "wrap", slope_filter: str = "central",
               normal_y: str = "gl") -> np.ndarray:
    """b = -grad(scale * h) in texel units, (H, W, 2); y up (gl) or down (dx)."""
    h = np.asarray(h, np.float64) * scale

    def d(axis):
        g = 0.5 * (_neighbour(h, 1, axis, edge) - _neighbour(h, -1, axis, edge))
        if slope_filter == "sobel":
            o = 1 - axis
            g = 0.25 * _neighbour(g, -1, o, edge) + 0.5 * g + 0.25 * _neighbour(g, 1, o, edge)
        return g

    dh_dcol, dh_drow = d(1), d(0)
    dh_dy = -dh_drow if normal_y == "gl" else dh_drow  # gl: y up = decreasing row
    return np.stack([-dh_dcol, -dh_dy], axis=-1)


def ref_normals(b: np.ndarray) -> np.ndarray:
    """normalize(b.x, b.y, 1)."""
    v = np.concatenate([b, np.ones(b.shape[:2] + (1,))], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ref_moments(b: np.ndarray) -> np.ndarray:
    """(H, W, 8) in SEMANTICS order from (H, W, 2) slopes."""
    bx, by = b[..., 0], b[..., 1]
    return np.concatenate([ref_normals(b), b, np.stack([bx * bx, bx * by, by * by], -1)], -1)


def box_average(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Exact-area box average of (H, W, C) ``a`` onto ``size`` = (w, h).

    Every texel is split into h x w equal sub-texels (np.repeat); an output
    texel then covers exactly H x W sub-texels, whose plain mean is the
    area-weighted average.
    """
    H, W, C = a.shape
    w, h = size
    up = np.repeat(np.repeat(a, h, axis=0), w, axis=1)
    return up.reshape(h, H, w, W, C).mean(axis=(1, 3))


def ref_levels(level0: np.ndarray) -> list[np.ndarray]:
    """Every ROUND_DOWN level as a box average of level 0 directly."""
    H, W = level0.shape[:2]
    return [box_average(level0, s) for s in level_sizes(W, H)]


def sigma(m: np.ndarray) -> np.ndarray:
    """(..., 3) = (S.xx, S.xy, S.yy) of a (..., 8) array in SEMANTICS order."""
    bx, by = m[..., 3], m[..., 4]
    return np.stack([m[..., 5] - bx * bx, m[..., 6] - bx * by, m[..., 7] - by * by], -1)


def min_eigenvalue(s: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of each symmetric 2x2 [[xx, xy], [xy, yy]]."""
    mats = np.stack([np.stack([s[..., 0], s[..., 1]], -1), np.stack([s[..., 1], s[..., 2]], -1)], -2)
    return np.linalg.eigvalsh(mats)[..., 0]


def sigma_error_bound(b: np.ndarray, err: dict[str, float]) -> np.ndarray:
    """Per texel, a bound on the spectral norm of the error of a decoded Sigma.

    ``b``: (..., 2) slopes; ``err``: per-semantic bound on |decoded - exact|.
    With dB, dM the decode errors, dS.xx = dM.xx - 2 Bx dBx - dBx^2 and
    dS.xy = dM.xy - Bx dBy - By dBx - dBx dBy; the 2x2 error's spectral norm is
    at most its largest absolute row sum.
    """
    ex, ey = err["B.x"], err["B.y"]
    ax, ay = np.abs(b[..., 0]) + ex, np.abs(b[..., 1]) + ey
    exx = err["M.xx"] + 2 * ax * ex + ex * ex
    eyy = err["M.yy"] + 2 * ay * ey + ey * ey
    exy = err["M.xy"] + ax * ey + ay * ex + ex * ey
    return np.maximum(exx + exy, eyy + exy)


# --------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------

def read_exr_levels_oiio(path) -> list[np.ndarray]:
    """Every mip level of an EXR through OpenImageIO, in the stored pixel type."""
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    levels = []
    try:
        while inp.seek_subimage(0, len(levels)):
            spec = inp.spec()
            levels.append(np.asarray(inp.read_image(0, len(levels), 0, spec.nchannels, oiio.UNKNOWN))
                          .reshape(spec.height, spec.width, spec.nchannels))
    finally:
        inp.close()
    return levels


def read_exr0_openexr(path) -> tuple[dict, np.ndarray]:
    """(header, level-0 RGBA pixels) through the OpenEXR bindings."""
    with OpenEXR.File(str(path)) as f:
        part = f.parts[0]
        header = dict(part.header)
        ch = part.channels
        if "RGBA" in ch:
            pixels = np.array(ch["RGBA"].pixels)
        else:
            pixels = np.stack([np.array(ch[c].pixels) for c in "RGBA"], axis=-1)
    return header, pixels


DDS_DTYPES = {2: ("<f4", 4), 10: ("<f2", 4), 11: ("<u2", 4), 13: ("<i2", 4)}


def read_dds_raw(path) -> tuple[dict, list[np.ndarray]]:
    """Header fields and levels of a DX10 DDS, parsed at the documented offsets."""
    data = Path(path).read_bytes()
    u32 = lambda off: struct.unpack_from("<I", data, off)[0]  # noqa: E731
    hdr = {"magic": data[:4], "size": u32(4), "flags": u32(8), "height": u32(12), "width": u32(16),
           "pitch": u32(20), "mips": u32(28), "fourcc": data[84:88], "caps": u32(108),
           "dxgi": u32(128), "dimension": u32(132), "array_size": u32(140)}
    dt, c = DDS_DTYPES[hdr["dxgi"]]
    off, levels = 148, []
    w, h = hdr["width"], hdr["height"]
    for _ in range(hdr["mips"]):
        n = w * h * c
        levels.append(np.frombuffer(data, dt, n, off).reshape(h, w, c))
        off += n * np.dtype(dt).itemsize
        w, h = max(1, w // 2), max(1, h // 2)
    hdr["trailing_bytes"] = len(data) - off
    return hdr, levels


# --------------------------------------------------------------------------
# Decoding from the manifest alone
# --------------------------------------------------------------------------

def read_stored(path, container: str) -> list[np.ndarray]:
    """A texture file's stored levels through the independent readers: OpenImageIO (EXR),
    documented offsets (DDS), tests/ktx2ref.py (KTX2, from the KTX 2.0 spec)."""
    if container == "exr":
        return read_exr_levels_oiio(path)
    if container == "ktx2":
        import ktx2ref
        return ktx2ref.parse(Path(path).read_bytes())["levels"]
    return read_dds_raw(path)[1]


def sampler_value(stored: np.ndarray, encoding: str) -> np.ndarray:
    """What a GPU sampler returns: unorm q/65535, snorm max(q/32767, -1), floats raw."""
    s = stored.astype(np.float64)
    if encoding == "unorm16":
        return s / 65535.0
    if encoding == "snorm16":
        return np.maximum(s / 32767.0, -1.0)
    return s


def decode_manifest(manifest_path) -> dict[str, dict]:
    """Decode every output of a bake from its manifest only.

    Returns container -> {"encoding": name, "levels": [(h, w, 8) in SEMANTICS
    order], "error": {semantic: max_error}}.  Files are found by the manifest's
    relative paths, read with OpenImageIO (EXR) or by offset (DDS), and each
    channel is ``sampler value * scale + offset``.
    """
    manifest_path = Path(manifest_path)
    doc = json.loads(manifest_path.read_text())
    out: dict[str, dict] = {}
    for tex in doc["textures"]:
        path = manifest_path.parent / tex["path"]
        stored = read_stored(path, tex["container"])
        entry = out.setdefault(tex["container"], {"encoding": tex["encoding"], "levels": None, "error": {}})
        if entry["levels"] is None:
            entry["levels"] = [np.full(lv.shape[:2] + (8,), np.nan) for lv in stored]
        for ch in tex["channels"]:
            entry["error"][ch["semantic"]] = ch["max_error"]
            k = "RGBA".index(ch["name"])
            for lv, s in zip(entry["levels"], stored):
                lv[..., IDX[ch["semantic"]]] = sampler_value(s[..., k], tex["encoding"]) * ch["scale"] + ch["offset"]
    return out


def decode_semantics(manifest_path, container: str) -> tuple[list[dict[str, np.ndarray]], dict[str, float]]:
    """Every level of one container's textures as {semantic: (h, w) float64}, and each
    semantic's max_error; decoded from the manifest alone, like :func:`decode_manifest`
    but for any channel semantics (LEAN pairs and mixtures alike)."""
    manifest_path = Path(manifest_path)
    doc = json.loads(manifest_path.read_text())
    levels: list[dict[str, np.ndarray]] = []
    bounds: dict[str, float] = {}
    for tex in doc["textures"]:
        if tex["container"] != container:
            continue
        path = manifest_path.parent / tex["path"]
        stored = read_stored(path, container)
        levels += [{} for _ in range(len(stored) - len(levels))]
        for ch in tex["channels"]:
            bounds[ch["semantic"]] = ch["max_error"]
            k = "RGBA".index(ch["name"])
            for lv, s in zip(levels, stored):
                lv[ch["semantic"]] = sampler_value(s[..., k], tex["encoding"]) * ch["scale"] + ch["offset"]
    return levels, bounds


def error_vector(err: dict[str, float]) -> np.ndarray:
    """The per-semantic bounds as an (8,) array in SEMANTICS order."""
    return np.array([err[s] for s in SEMANTICS])
