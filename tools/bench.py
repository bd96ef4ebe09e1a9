"""Benchmark: ``leanbake bake`` against OpenImageIO's ``maketx --bumpslopes``.

Run with ``make bench`` (or ``python tools/bench.py``).  Not a test: it
prints figures, it asserts nothing about speed.

* Makes a deterministic 4096x4096 16-bit height map (a seeded sum of
  periodic waves) in ``bench_out/``.
* Runs, alternating, ``--rounds`` times each (at least 3):
  ``leanbake bake`` (EXR half + DDS unorm16) and
  ``maketx --bumpslopes --bumpformat height -d half`` on the same file, each
  in its own process.  ``maketx`` is the one shipped in the OpenImageIO wheel.
* Prints the median wall time of each, the ratio leanbake / maketx and each
  tool's peak RSS (from ``wait4``'s rusage of that process alone).

The two tools do not write the same thing: maketx writes one 6-channel EXR;
leanbake writes two 4-channel EXRs, two DDS files and a manifest.  The
ratio is end to end, input file to finished outputs.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

SIZE = 4096


def make_height_map(path: Path, size: int = SIZE, seed: int = 7) -> Path:
    """A deterministic tiling 16-bit height map: a seeded sum of 24 periodic waves."""
    if path.exists():
        return path
    rng = np.random.default_rng(seed)
    coords = np.arange(size) / size
    h = np.zeros((size, size))
    for _ in range(24):
        fx, fy = rng.integers(-40, 41, 2)
        phase = rng.random() * 2 * np.pi
        amp = 1.0 / (1.0 + np.hypot(fx, fy))
        # sin(a + b) = sin a cos b + cos a sin b, separable: cheap at 4096^2
        a = 2 * np.pi * fx * coords[None, :] + phase
        b = 2 * np.pi * fy * coords[:, None]
        h += amp * (np.sin(a) * np.cos(b) + np.cos(a) * np.sin(b))
    h = (h - h.min()) / (h.max() - h.min())
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(size, size, 1, oiio.UINT16))
    out.write_image(np.rint(h * 65535).astype(np.uint16))
    out.close()
    return path


def run_timed(cmd: list[str]) -> tuple[float, int]:
    """Run ``cmd``; return (wall seconds, peak RSS in bytes) of that process alone."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{err}")
    return wall, usage.ru_maxrss * 1024


def maketx_path() -> str:
    exe = Path(sys.executable).parent / "maketx"
    found = str(exe) if exe.exists() else shutil.which("maketx")
    if not found:
        raise SystemExit("bench: maketx not found (it ships in the OpenImageIO wheel)")
    return found


def bench_bake(workdir: Path, rounds: int) -> None:
    src = make_height_map(workdir / "bench_height.png")
    commands = {
        "leanbake": [sys.executable, "-m", "leanbake", "bake", str(src), "-o", str(workdir / "leanbake"),
                     "--height-scale", "64", "--format", "exr,dds", "--max-clamped", "1", "--quiet"],
        "maketx": [maketx_path(), "--bumpslopes", "--bumpformat", "height", "-d", "half",
                   str(src), "-o", str(workdir / "maketx_bumpslopes.exr")],
    }
    times: dict[str, list[float]] = {k: [] for k in commands}
    rss: dict[str, int] = {k: 0 for k in commands}
    for r in range(rounds):
        for name, cmd in commands.items():
            wall, peak = run_timed(cmd)
            times[name].append(wall)
            rss[name] = max(rss[name], peak)
            print(f"  round {r + 1}/{rounds}  {name:9s} {wall:7.2f} s  peak RSS {peak / 2**20:7.0f} MiB",
                  flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print()
    print(f"bake of a {SIZE}x{SIZE} 16-bit height map, median of {rounds} alternating runs, "
          f"{os.cpu_count()} cores")
    print(f"  {'tool':10s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'peak RSS MiB':>13s}")
    for k in commands:
        print(f"  {k:10s} {med[k]:9.2f} {min(times[k]):7.2f} {max(times[k]):7.2f} {rss[k] / 2**20:13.0f}")
    print(f"  ratio leanbake / maketx: {med['leanbake'] / med['maketx']:.2f}")
    print("  (leanbake: EXR half pair + DDS unorm16 pair + manifest; maketx: one 6-channel half EXR)")


def bench_report(workdir: Path, shininess: float = 1000.0) -> None:
    """Time the reference shader on one megapixel and ``leanbake report`` on the benchmark map.

    In-process (numpy); prints each stage's seconds so it is clear where the time goes.
    """
    from leanbake.core import bake as bake_mod
    from leanbake.evaluation import evaluate
    from leanbake.core import maths
    from leanbake.evaluation import report
    from leanbake.evaluation import shading
    from leanbake.options import BakeOptions
    from leanbake.progress import Progress

    n = 1 << 20
    rng = np.random.default_rng(3)
    B = rng.normal(0, 0.3, (n, 2))
    A = rng.normal(0, 0.2, (n, 2, 2))
    cov = np.einsum("nij,nkj->nik", A, A)
    M = np.stack([cov[:, 0, 0] + B[:, 0] ** 2, cov[:, 0, 1] + B[:, 0] * B[:, 1],
                  cov[:, 1, 1] + B[:, 1] ** 2], axis=-1)
    l = shading.normalize(np.concatenate([rng.normal(0, 0.3, (n, 2)), np.ones((n, 1))], axis=1))
    v = shading.normalize(np.concatenate([rng.normal(0, 0.3, (n, 2)), np.ones((n, 1))], axis=1))
    stages = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        stages[name] = time.perf_counter() - t0
        return out

    center, sigma = timed("moments -> (B, Sigma)", lambda: shading.lean_lobe(B, M))
    h = timed("half-vector", lambda: shading.half_vector(l, v))
    timed("eigen-decomposition of Sigma", lambda: maths.eigen2(sigma))
    timed("log D (log_ndf, incl. eigen)", lambda: shading.log_ndf(h, center, sigma, shininess))
    timed("specular D/(4 l.z v.z)", lambda: shading.specular(l, v, center, sigma, shininess))
    timed("specular + Schlick F + Smith G", lambda: shading.specular(l, v, center, sigma, shininess,
                                                                  f0=0.04, shadowing=True))
    print()
    print(f"reference LEAN shading of 1 megapixel ({n} texel/half-vector pairs), s = {shininess:g}:")
    for k, t in stages.items():
        print(f"  {k:34s} {t * 1e3:8.1f} ms")

    src_path = make_height_map(workdir / "bench_height.png")
    options = BakeOptions(height_scale=64.0, max_clamped=1.0)
    t0 = time.perf_counter()
    src = bake_mod.load_source(src_path, options, workdir)
    load_s = time.perf_counter() - t0
    surface = evaluate.Surface("bench", src.slopes.b)
    t0 = time.perf_counter()
    doc = report.run([surface], [shininess], options, progress=Progress(quiet=True))
    total = time.perf_counter() - t0
    tm = doc["surfaces"][0]["timings_s"]
    accounted = sum(tm.values())
    print()
    print(f"leanbake report on the {SIZE}x{SIZE} map, s = {shininess:g}, 5 techniques x 4 encodings "
          f"(defaults: 256 texels/level, 48 half-vectors): {total:.1f} s (+ {load_s:.1f} s reading)")
    for k, label in (("footprints_s", "footprint weights"), ("truth_s", "ground truth (mixtures)"),
                     ("bake_s", "technique bakes (float64 mips)"), ("encode_s", "quantize + decode"),
                     ("shade_s", "shading + metrics")):
        print(f"  {label:34s} {tm[k]:8.2f} s")
    print(f"  {'shading-time measurement, other':34s} {total - accounted:8.2f} s")
    lean = next(r for r in doc["surfaces"][0]["results"] if r["technique"] == "lean"
                and r["encoding"] == "exr-half")
    plain = next(r for r in doc["surfaces"][0]["results"] if r["technique"] == "plain"
                 and r["encoding"] == "exr-half")
    print(f"  coarse lobe error, EXR half: LEAN {lean['lobe_coarse']:.3f}, plain {plain['lobe_coarse']:.3f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="runs of each tool (at least 3)")
    parser.add_argument("--workdir", default="bench_out", help="where inputs and outputs go")
    args = parser.parse_args(argv)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    bench_bake(workdir, max(3, args.rounds))
    bench_report(workdir)


if __name__ == "__main__":
    main()
