#!/usr/bin/env python3
"""Deterministic generator for the leanbake sample assets.

Run from anywhere:

    .venv/bin/python sample_assets/generate.py

It writes, next to this file:

    rock_height.png      512x512 uint16 1-channel, tiling brick/rock height map
    pebbles_normal.png   512x512 uint8 RGB, tiling tangent-space normal map (OpenGL, +Y up)
    water_a_height.png   512x512 uint16 1-channel, tiling long-swell wave heights
    water_b_height.png   512x512 uint16 1-channel, tiling short-chop wave heights

Only numpy and OpenImageIO are used. Every field is built from functions that
are periodic on the 512x512 tile (integer-frequency Fourier modes, FFT-filtered
noise, a brick lattice whose period divides 512, Worley cells on a wrapped
lattice), so every map tiles seamlessly. Each map has its own seeded
numpy Generator, so the outputs are byte-identical from run to run.

Height maps are stored normalised to the full [0, 1] range of uint16
(0 -> 0, 1 -> 65535). The true height in texels is
``stored * HEIGHT_SCALE`` (the intended ``--height-scale``). The slope
statistics printed (and quoted in README.md) are measured on the stored,
quantised maps as read back from disk, at that scale, with central
differences and wrap-around, in texel units.
"""

from __future__ import annotations

import hashlib
import os
import sys

import numpy as np
import OpenImageIO as oiio

HERE = os.path.dirname(os.path.abspath(__file__))
N = 512  # tile size in texels

# Intended --height-scale for each height map: height range in texels per
# unit of stored value (stored value 1.0 == 65535).
HEIGHT_SCALE = {
    "rock_height.png": 8.0,
    "water_a_height.png": 16.0,
    "water_b_height.png": 5.0,
}
# Height scale (texels per unit of the normalised pebble height field) used
# to derive the normals of pebbles_normal.png. The height field is not shipped.
PEBBLES_SCALE = 7.0

# rock design parameters, texels
ROCK_GROOVE_DEPTH = 3.5
ROCK_BEVEL = 8.0

SEEDS = {"rock": 1001, "pebbles": 2002, "water_a": 3003, "water_b": 4004}

# Linear data, not colour: OIIO writes a gAMA=1.0 chunk (and no sRGB chunk)
# for this colour space. Without it the PNG writer tags the file as sRGB.
DATA_COLORSPACE = "lin_rec709_scene"

SLOPE_RMS_RANGE = (0.1, 0.4)
SLOPE_MAX_LIMIT = 2.0
MAX_FILE_BYTES = 1_000_000
SEAM_RATIO_LIMIT = 5.0


# ----------------------------------------------------------------------------
# periodic building blocks
# ----------------------------------------------------------------------------

def grid() -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre coordinates: x = column, y = row (both float64)."""
    y, x = np.mgrid[0:N, 0:N].astype(np.float64)
    return x, y


def periodic_noise(rng: np.random.Generator, beta: float, kmin: float,
                   kmax: float) -> np.ndarray:
    """Periodic fractal noise by spectral synthesis on the N x N torus.

    White Gaussian noise is filtered in the frequency domain with an
    amplitude |k|^-beta band-limited to kmin <= |k| <= kmax (cycles per
    tile), with a smooth roll-off. Output is zero mean, unit RMS.
    """
    white = rng.standard_normal((N, N))
    f = np.fft.fftfreq(N, d=1.0 / N)  # integer cycles per tile
    kx, ky = np.meshgrid(f, f)
    k = np.hypot(kx, ky)
    k[0, 0] = 1.0
    amp = k ** (-beta)
    amp *= 1.0 / (1.0 + np.exp(-(k - kmin) * 2.0))       # soft high-pass
    amp *= 1.0 / (1.0 + np.exp((k - kmax) / (0.1 * kmax)))  # soft low-pass
    amp[0, 0] = 0.0
    out = np.fft.ifft2(np.fft.fft2(white) * amp).real
    return out / out.std()


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def normalise01(h: np.ndarray) -> np.ndarray:
    lo, hi = h.min(), h.max()
    return (h - lo) / (hi - lo)


def slopes(h_texels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference slopes with wrap, texel units.

    Returns (dh/dx, dh/dy) with x = +column and y = UP = -row, i.e.
    dh/dy = -(d h / d row).
    """
    dhdx = 0.5 * (np.roll(h_texels, -1, axis=1) - np.roll(h_texels, 1, axis=1))
    dhdrow = 0.5 * (np.roll(h_texels, -1, axis=0) - np.roll(h_texels, 1, axis=0))
    return dhdx, -dhdrow


def slope_stats(dhdx: np.ndarray, dhdy: np.ndarray) -> dict:
    g2 = dhdx * dhdx + dhdy * dhdy
    cxx = float(np.mean(dhdx * dhdx))
    cyy = float(np.mean(dhdy * dhdy))
    cxy = float(np.mean(dhdx * dhdy))
    ev = np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))
    # direction (degrees, from +x towards +y=up) of the dominant slope axis,
    # i.e. the mean wave-travel axis; folded into [0, 180)
    theta = 0.5 * np.degrees(np.arctan2(2.0 * cxy, cxx - cyy)) % 180.0
    return {
        "rms": float(np.sqrt(g2.mean())),
        "max": float(np.sqrt(g2.max())),
        "rms_x": float(np.sqrt(cxx)),
        "rms_y": float(np.sqrt(cyy)),
        "aniso": float(np.sqrt(ev[1] / ev[0])),  # ratio of principal RMS slopes
        "axis_deg": float(theta),
    }


def seam_ratio(h: np.ndarray) -> tuple[float, float]:
    """Tiling check, for columns and for rows.

    For every column c take the mean over rows of the wrapped second
    difference |h[c+1] - 2 h[c] + h[c-1]|. Columns 0 and N-1 straddle the
    tile seam. Return max(seam columns) / median(all columns), likewise for
    rows. A seamless map gives ~1 (the seam looks like any other line); a
    map that does not tile has a jump there and gives >> 1 (cropping these
    maps to 400x400 gives 17-380).
    """
    out = []
    for axis in (1, 0):
        d2 = np.abs(np.roll(h, -1, axis=axis) - 2.0 * h
                    + np.roll(h, 1, axis=axis)).mean(axis=1 - axis)
        out.append(float(max(d2[0], d2[-1]) / np.median(d2)))
    return out[0], out[1]


# ----------------------------------------------------------------------------
# 1. rock / brick height map
# ----------------------------------------------------------------------------

def make_rock() -> np.ndarray:
    """Running-bond brick wall with bevelled mortar grooves, per-brick tilt
    and height offsets, a rough stone surface and gritty mortar.

    Bricks are 128 x 64 texels (4 per row, 8 rows, odd rows offset by half a
    brick), so the pattern has period 512 in both axes; the lattice is
    shifted by (37, 21) texels so the tile seam cuts through brick faces
    rather than hiding in a mortar line. Built in texel units (groove depth
    ROCK_GROOVE_DEPTH over a ROCK_BEVEL-wide chamfer), then normalised.
    """
    rng = np.random.default_rng(SEEDS["rock"])
    x, y = grid()
    x = (x + 37.0) % N
    y = (y + 21.0) % N
    bw, bh = 128, 64
    rows, cols = N // bh, N // bw

    row = np.floor(y / bh).astype(int)
    xs = (x + 0.5 * bw * (row % 2)) % N          # offset odd rows, wrapped
    col = np.floor(xs / bw).astype(int) % cols
    u = xs - col * bw + 0.5                       # 0.5 .. bw-0.5 inside brick
    v = y - row * bh + 0.5
    # distance (texels) to the nearest brick edge = mortar line centre
    d = np.minimum(np.minimum(u, bw - u), np.minimum(v, bh - v))
    # wobble the joint distance a little so the grooves are not ruler-straight
    d = d + 1.0 * periodic_noise(rng, 1.0, 4.0, 40.0)

    mortar_half = 2.5     # half width of the flat mortar bottom, texels
    face = smoothstep(mortar_half, mortar_half + ROCK_BEVEL, d)

    # per-brick random height offset and tilt (each face gets its own mean
    # slope, so a footprint over a few bricks has several slope modes)
    brick_id = row * cols + col
    n_bricks = rows * cols
    offs = rng.uniform(-0.4, 0.4, n_bricks)        # texels
    tilt_x = rng.normal(0.0, 0.025, n_bricks)       # slope, texel/texel
    tilt_y = rng.normal(0.0, 0.025, n_bricks)
    tilt = tilt_x[brick_id] * (u - 0.5 * bw) + tilt_y[brick_id] * (0.5 * bh - v)

    rough = periodic_noise(rng, 1.6, 2.0, 120.0)  # fractal stone grain
    pits = periodic_noise(rng, 0.5, 30.0, 90.0)   # fine pitting
    grit = periodic_noise(rng, 0.8, 20.0, 120.0)  # sandy mortar

    stone = ROCK_GROOVE_DEPTH + offs[brick_id] + tilt + 0.4 * rough + 0.04 * pits
    mortar = 0.07 * grit
    h = face * stone + (1.0 - face) * mortar
    return normalise01(h)


# ----------------------------------------------------------------------------
# 2. pebbles: Worley-cell height field -> tangent-space normal map
# ----------------------------------------------------------------------------

def make_pebbles_height() -> np.ndarray:
    """Rounded pebbles from periodic Worley (cellular) noise.

    A 10 x 10 wrapped lattice (cell = 51.2 texels) with one jittered feature
    point per cell. Each pebble is a paraboloid cap (random radius 22-32
    texels, random height 0.6-1) around its feature point, multiplied by a
    smoothstep of the distance to the cell border, approximated by
    (F2 - F1) / 2, so neighbours meet in a crevice; plus a little periodic
    grain and a light periodic blur. Distances are measured on the torus so
    the result tiles.
    """
    rng = np.random.default_rng(SEEDS["pebbles"])
    x, y = grid()
    g = 10
    cell = N / g
    # feature points in texel units, one per lattice cell
    jit = rng.uniform(0.15, 0.85, (g, g, 2))
    iy, ix = np.mgrid[0:g, 0:g]
    px = ((ix + jit[..., 0]) * cell).ravel()
    py = ((iy + jit[..., 1]) * cell).ravel()
    scale = rng.uniform(0.6, 1.0, g * g)

    f1 = np.full((N, N), np.inf)
    f2 = np.full((N, N), np.inf)
    id1 = np.zeros((N, N), dtype=np.int64)
    for i in range(g * g):
        dx = np.abs(x - px[i])
        dx = np.minimum(dx, N - dx)
        dy = np.abs(y - py[i])
        dy = np.minimum(dy, N - dy)
        dist = np.hypot(dx, dy)
        closer = dist < f1
        f2 = np.where(closer, f1, np.minimum(f2, dist))
        id1 = np.where(closer, i, id1)
        f1 = np.where(closer, dist, f1)

    e = 0.5 * (f2 - f1)                # ~distance to the cell border, texels
    # each pebble: a paraboloid cap of random radius around its feature
    # point, pinched to zero at the cell border so touching pebbles leave a
    # crevice; sand (height 0) where the cap does not reach
    rad = rng.uniform(22.0, 32.0, g * g)[id1]
    cap = np.clip(1.0 - (f1 / rad) ** 2, 0.0, 1.0)
    h = cap * smoothstep(0.0, 6.0, e) * scale[id1]
    h = h + 0.025 * periodic_noise(rng, 1.2, 8.0, 100.0)
    # soften the crease at the cell borders (periodic 3x3 box blur, twice)
    for _ in range(2):
        h = sum(np.roll(np.roll(h, a, 0), b, 1)
                for a in (-1, 0, 1) for b in (-1, 0, 1)) / 9.0
    return normalise01(h)


def height_to_normals(h_texels: np.ndarray) -> np.ndarray:
    """n = normalize(-dh/dx, -dh/dy, 1), x = +column, y = up = -row."""
    dhdx, dhdy = slopes(h_texels)
    n = np.stack([-dhdx, -dhdy, np.ones_like(dhdx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------
# 3. water waves
# ----------------------------------------------------------------------------

def make_waves(rng: np.random.Generator, direction_deg: float,
               spread_deg: float, kmin: float, kmax: float, count: int,
               amp_power: float, sharpen: float) -> tuple[np.ndarray, list]:
    """Sum of `count` directional cosine waves with integer wave vectors.

    Wave vectors (cycles per tile) are drawn around `direction_deg`
    (measured from +x towards +y = up, i.e. towards decreasing rows) with
    Gaussian angular spread and log-uniform magnitude in [kmin, kmax], then
    rounded to integers, so each wave is exactly periodic on the tile.
    Amplitude ~ |k|^-amp_power. `sharpen` > 0 adds a second-order
    Stokes-like harmonic, cos(p) + sharpen/2 * cos(2p), giving sharper crests
    and flatter troughs (2k is an integer wave vector too, so still periodic).
    """
    x, y_row = grid()
    y = -y_row                          # y up
    waves = []
    seen = set()
    while len(waves) < count:
        ang = np.radians(direction_deg + rng.normal(0.0, spread_deg))
        mag = np.exp(rng.uniform(np.log(kmin), np.log(kmax)))
        kx = int(np.rint(mag * np.cos(ang)))
        ky = int(np.rint(mag * np.sin(ang)))
        if (kx, ky) == (0, 0) or (kx, ky) in seen or (-kx, -ky) in seen:
            continue
        seen.add((kx, ky))
        phase = rng.uniform(0.0, 2.0 * np.pi)
        amp = np.hypot(kx, ky) ** (-amp_power) * rng.uniform(0.7, 1.3)
        waves.append((kx, ky, amp, phase))
    h = np.zeros((N, N))
    for kx, ky, amp, phase in waves:
        p = 2.0 * np.pi * (kx * x + ky * y) / N + phase
        h += amp * (np.cos(p) + 0.5 * sharpen * np.cos(2.0 * p))
    return normalise01(h), waves


def make_water_a() -> tuple[np.ndarray, list]:
    """Long swell: a few long waves travelling along ~25 deg, narrow spread."""
    rng = np.random.default_rng(SEEDS["water_a"])
    return make_waves(rng, direction_deg=25.0, spread_deg=8.0, kmin=2.5,
                      kmax=9.0, count=7, amp_power=1.0, sharpen=0.25)


def make_water_b() -> tuple[np.ndarray, list]:
    """Short chop: more, shorter, steeper waves along ~120 deg, wider spread."""
    rng = np.random.default_rng(SEEDS["water_b"])
    return make_waves(rng, direction_deg=120.0, spread_deg=18.0, kmin=12.0,
                      kmax=40.0, count=14, amp_power=1.0, sharpen=0.45)


# ----------------------------------------------------------------------------
# I/O
# ----------------------------------------------------------------------------

def write_png(path: str, pixels: np.ndarray, fmt: str) -> None:
    """Write H x W x C `pixels` (already uint16/uint8) as PNG via OIIO."""
    hgt, wid, nch = pixels.shape
    spec = oiio.ImageSpec(wid, hgt, nch, fmt)
    spec.attribute("oiio:ColorSpace", DATA_COLORSPACE)
    spec.attribute("png:compressionLevel", 9)
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec):
        raise RuntimeError(f"cannot open {path}: {oiio.geterror()}")
    if not out.write_image(pixels):
        raise RuntimeError(f"cannot write {path}: {out.geterror()}")
    out.close()


def read_png(path: str, nch: int, fmt: str, dtype) -> np.ndarray:
    """Read back with OIIO and check size, channel count and bit depth."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise RuntimeError(f"cannot read {path}: {oiio.geterror()}")
    spec = inp.spec()
    ok = (spec.width == N and spec.height == N and spec.nchannels == nch
          and spec.format == oiio.TypeDesc(fmt))
    if not ok:
        raise RuntimeError(f"{path}: unexpected spec {spec.width}x{spec.height}"
                           f" ch={spec.nchannels} fmt={spec.format}")
    pix = inp.read_image(fmt)
    inp.close()
    assert pix.dtype == dtype and pix.shape == (N, N, nch), (pix.dtype, pix.shape)
    return pix


def save_height(name: str, h01: np.ndarray) -> np.ndarray:
    q = np.rint(np.clip(h01, 0.0, 1.0) * 65535.0).astype(np.uint16)
    path = os.path.join(HERE, name)
    write_png(path, q[..., None], "uint16")
    back = read_png(path, 1, "uint16", np.uint16)
    assert np.array_equal(back[..., 0], q), f"{name}: read-back mismatch"
    return back[..., 0].astype(np.float64) / 65535.0


def check_file(name: str) -> tuple[int, str]:
    path = os.path.join(HERE, name)
    size = os.path.getsize(path)
    if size >= MAX_FILE_BYTES:
        raise RuntimeError(f"{name} is {size} bytes (limit {MAX_FILE_BYTES})")
    with open(path, "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    return size, digest


def check_slopes(name: str, st: dict) -> None:
    lo, hi = SLOPE_RMS_RANGE
    if not (lo <= st["rms"] <= hi and st["max"] < SLOPE_MAX_LIMIT):
        raise RuntimeError(f"{name}: slope stats out of range: {st}")


def check_seam(name: str, ratios: tuple[float, float]) -> None:
    if max(ratios) >= SEAM_RATIO_LIMIT:
        raise RuntimeError(f"{name}: tile seam stands out (ratios {ratios})")


def fmt_stats(st: dict) -> str:
    return (f"rms={st['rms']:.4f} max={st['max']:.4f} "
            f"rms_x={st['rms_x']:.4f} rms_y={st['rms_y']:.4f} "
            f"aniso={st['aniso']:.2f} axis={st['axis_deg']:.1f}deg")


def main() -> int:
    report = []

    # --- height maps -------------------------------------------------------
    water_a, waves_a = make_water_a()
    water_b, waves_b = make_water_b()
    for name, h in (("rock_height.png", make_rock()),
                    ("water_a_height.png", water_a),
                    ("water_b_height.png", water_b)):
        stored = save_height(name, h)
        s = HEIGHT_SCALE[name]
        st = slope_stats(*slopes(stored * s))
        check_slopes(name, st)
        seam = seam_ratio(stored)
        check_seam(name, seam)
        size, digest = check_file(name)
        report.append((name, size, digest,
                       f"--height-scale {s:g}: {fmt_stats(st)}"
                       f" seam(col,row)=({seam[0]:.2f},{seam[1]:.2f})"))

    # --- normal map --------------------------------------------------------
    name = "pebbles_normal.png"
    hp = make_pebbles_height()
    st_h = slope_stats(*slopes(hp * PEBBLES_SCALE))
    check_slopes(name, st_h)
    seam_h = seam_ratio(hp)
    check_seam(name, seam_h)
    n = height_to_normals(hp * PEBBLES_SCALE)
    assert np.all(n[..., 2] > 0.0)
    q = np.rint((n * 0.5 + 0.5) * 255.0).clip(0, 255).astype(np.uint8)
    path = os.path.join(HERE, name)
    write_png(path, q, "uint8")
    back = read_png(path, 3, "uint8", np.uint8)
    assert np.array_equal(back, q), f"{name}: read-back mismatch"
    dec = back.astype(np.float64) / 255.0 * 2.0 - 1.0
    length = np.linalg.norm(dec, axis=-1)
    assert dec[..., 2].min() > 0.0
    # slopes implied by the decoded normals: dh/dx = -nx/nz, dh/dy = -ny/nz
    st_n = slope_stats(-dec[..., 0] / dec[..., 2], -dec[..., 1] / dec[..., 2])
    size, digest = check_file(name)
    report.append((name, size, digest,
                   f"source height x{PEBBLES_SCALE:g}: {fmt_stats(st_h)}"
                   f" seam(col,row)=({seam_h[0]:.2f},{seam_h[1]:.2f})\n"
                   f"    decoded normals: {fmt_stats(st_n)}\n"
                   f"    decoded |n| in [{length.min():.4f}, {length.max():.4f}],"
                   f" min nz={dec[..., 2].min():.4f}"))

    for name, size, digest, text in report:
        print(f"{name}: {size} bytes sha256={digest}\n    {text}")
    for label, waves in (("water_a", waves_a), ("water_b", waves_b)):
        print(f"{label} wave vectors (kx, ky cycles/tile, y up; amp):",
              ", ".join(f"({kx},{ky};{a:.3f})" for kx, ky, a, _ in waves))
    return 0


if __name__ == "__main__":
    sys.exit(main())
