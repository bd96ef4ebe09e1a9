"""Shared test helpers: write real image files with OpenImageIO, run the CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from hypothesis import settings

# In CI the property tests draw the same examples every run (a red run is then
# reproducible); locally they explore new ones each time.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

# The command lines these tests start (several hundred) run from cached bytecode, as an
# installed package does: a shell's PYTHONDONTWRITEBYTECODE would have each of them compile
# leanbake's modules again, about 0.1 s a run and 40 % of the suite's time.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

TYPES = {np.uint8: oiio.UINT8, np.uint16: oiio.UINT16, np.float16: oiio.HALF, np.float32: oiio.FLOAT}


def write_image(path, pixels: np.ndarray) -> Path:
    """Write (H, W) or (H, W, C) ``pixels`` in their own dtype (uint8/16, float16/32)."""
    path = Path(path)
    a = pixels if pixels.ndim == 3 else pixels[..., None]
    h, w, c = a.shape
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    spec = oiio.ImageSpec(w, h, c, TYPES[a.dtype.type])
    spec.attribute("oiio:ColorSpace", "lin_rec709_scene")
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(np.ascontiguousarray(a)), out.geterror()
    out.close()
    return path


def undecodable_error_exr(path) -> Path:
    """A 64x64 float EXR whose ``chlist`` type name is six 0xbc bytes: OpenImageIO refuses it
    with an error message that is not UTF-8 (its binding's ``geterror()`` cannot decode it)."""
    path = write_image(path, np.random.default_rng(0).random((64, 64)).astype(np.float32))
    data = bytearray(path.read_bytes())
    i = data.index(b"chlist")
    data[i:i + 6] = b"\xbc" * 6
    path.write_bytes(bytes(data))
    return path


def height_png(path, h: np.ndarray) -> Path:
    """Heights in [0, 1] as a 16-bit PNG (exactly representable if h = k/65535)."""
    return write_image(path, np.rint(np.clip(h, 0, 1) * 65535).astype(np.uint16))


def normal_png(path, n: np.ndarray) -> Path:
    """Unit normals (H, W, 3) as an 8-bit RGB PNG, rgb = n * 0.5 + 0.5."""
    return write_image(path, np.rint((n * 0.5 + 0.5) * 255).astype(np.uint8))


def run_cli(*args, check: bool = False) -> subprocess.CompletedProcess:
    """Run ``python -m leanbake ARGS`` in a subprocess, capturing text output."""
    p = subprocess.run([sys.executable, "-m", "leanbake", *map(str, args)],
                       capture_output=True, text=True, timeout=300)
    if check and p.returncode != 0:
        raise AssertionError(f"leanbake {' '.join(map(str, args))} failed:\n{p.stderr}")
    return p


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def pytest_terminal_summary(terminalreporter):
    """Print the worst GPU-vs-numpy relative errors that the GPU tests measured."""
    import gpu
    if gpu.MEASURED:
        terminalreporter.write_sep("-", "GPU vs numpy: worst relative error where D > 1e-3 max D")
        for label, m in sorted(gpu.MEASURED.items()):
            terminalreporter.write_line(f"{label:55s} D {m['ndf']:.2e}  specular {m['specular']:.2e}  "
                                        f"({m['pixels']} px)")
