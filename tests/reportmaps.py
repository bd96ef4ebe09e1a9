"""Test maps for the report tests: level-0 slopes (H, W, 2), chosen per property.

* ``iso_bumps``: isotropic band-limited random bumps (the single-lobe floor).
* ``grooves``: parallel sinusoidal grooves, slopes along x only (anisotropic).
* ``aniso_noise``: random bumps stretched 6:1 (anisotropic, random).
* ``bricks``: flat tiles with V-shaped grooves (multimodal footprints).
* ``sample``: a 128x128 crop of the slopes of a sample asset.
All random maps are seeded; RMS slope is normalized to ``rms``.
"""
from pathlib import Path

import numpy as np

from leanbake.core import pipeline as bm
from leanbake.core import maths
from leanbake.options import BakeOptions

ASSETS = Path(__file__).resolve().parent.parent / "sample_assets"


def band_noise(n, k0, width=1.5, aniso=1.0, seed=0):
    r = np.random.default_rng(seed)
    f = np.fft.fftfreq(n) * n
    fx, fy = np.meshgrid(f, f)
    k = np.hypot(fx, fy * aniso)
    amp = np.exp(-0.5 * ((k - k0) / width) ** 2)
    h = np.real(np.fft.ifft2(amp * (r.normal(size=(n, n)) + 1j * r.normal(size=(n, n)))))
    return h / np.std(h)
def slopes(h, rms):
    b = maths.slopes_from_height(h)
    return b * (rms / np.sqrt(np.mean(np.sum(b**2, -1))))
def iso_bumps(n=128, seed=0): return slopes(band_noise(n, 4, seed=seed), 0.3)
def grooves(n=128):
    x = np.arange(n)
    h = np.sin(2*np.pi*3*x/n)[None, :] * np.ones((n, 1)) + 0.05*band_noise(n, 4, seed=3)
    return slopes(h, 0.3)
def aniso_noise(n=128, seed=1): return slopes(band_noise(n, 3, aniso=6.0, seed=seed), 0.3)
def sample(name, scale, n=128):
    src = bm.load_source(ASSETS / name, BakeOptions(height_scale=scale), "/tmp")
    return src.slopes.b[:n, :n].copy()


def bricks(n=128, tile=32, groove=6, depth=3.0):
    """Flat tiles (running bond) separated by V grooves ``groove`` texels wide."""
    y, x = np.mgrid[0:n, 0:n].astype(float)
    xs = (x + (np.floor(y / tile) % 2) * tile / 2) % tile
    ys = y % tile
    d = np.minimum(np.minimum(xs, tile - xs), np.minimum(ys, tile - ys))
    h = -depth * np.clip(1 - d / groove, 0, None)
    return maths.slopes_from_height(h)


def layer_pair(rho, n=128, seed=11):
    """Two layers whose slopes have correlation ``rho``: g = rho f + sqrt(1 - rho^2) f2."""
    # short wavelengths (8 texels): a coarse footprint holds many independent bumps, so
    # independent layers are also nearly uncorrelated inside each footprint
    f, f2 = (slopes(band_noise(n, n / 8, width=3, seed=k), 0.3) for k in (seed, seed + 1))
    return f, rho * f + np.sqrt(1 - rho * rho) * f2
