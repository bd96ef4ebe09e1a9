"""Benchmark: scene-build throughput, ``leanbake build -j 1`` / ``-j 2`` and ``make -j2`` running maketx.

Run with ``make bench`` (or ``python tools/bench_scene.py``).  Not a test: it
prints figures and asserts nothing about speed.

* Makes ``--maps`` (64) deterministic 1024x1024 16-bit height maps (seeded
  sums of periodic waves, see ``tools/bench.py``) and a scene of one
  single-layer material per map, target ``default`` (EXR half + DDS unorm16
  pairs and a manifest per map), in ``bench_out/scene/``.
* Runs, alternating, ``--rounds`` times (at least 3): ``leanbake build -j 1``,
  ``leanbake build -j 2`` (each into a fresh output directory, so every map is
  baked), ``make -j1`` and ``make -j2`` of a makefile with one
  ``maketx --bumpslopes`` rule per map (the maketx of the OpenImageIO wheel).
* Prints the median wall time of each with its min-max, the throughput in
  maps per second, the median CPU seconds per map (user + system of the
  run and its children: work that ``-j 2`` adds shows here even when the
  machine is busy), the ``-j 2`` throughput against the ideal (twice the
  ``-j 1`` throughput; the target is at least 85 %), and leanbake against
  maketx.  The load average before and after is printed too: on a shared
  machine the figures are only as good as the machine was quiet.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import make_height_map, maketx_path  # noqa: E402  (the single-map benchmark's helpers)

SIZE = 1024
HEIGHT_SCALE = 4


def make_scene(workdir: Path, maps: int, size: int = SIZE) -> tuple[Path, list[Path]]:
    """``maps`` height maps and a scene baking each of them once, for target ``default``."""
    workdir.mkdir(parents=True, exist_ok=True)
    sources = [make_height_map(workdir / f"map{i:03d}.png", size, seed=100 + i) for i in range(maps)]
    lines = ['[scene]\nname = "bench"\ntargets = ["default"]\n']
    for src in sources:
        lines.append(f'[materials.{src.stem}]\nlayers = [{{ source = "{src.name}", height_scale = {HEIGHT_SCALE} }}]\n')
    scene = workdir / "bench_scene.toml"
    scene.write_text("\n".join(lines))
    return scene, sources


def make_makefile(workdir: Path, sources: list[Path]) -> Path:
    """One ``maketx --bumpslopes`` rule per map, for ``make -jN``."""
    maketx = maketx_path()
    rules = [f"all: {' '.join(f'maketx/{s.stem}.exr' for s in sources)}\n"]
    for s in sources:
        rules.append(f"maketx/{s.stem}.exr: {s.name}\n\t@mkdir -p maketx\n"
                     f"\t@{maketx} --bumpslopes --bumpformat height -d half $< -o $@\n")
    path = workdir / "maketx.mk"
    path.write_text("\n".join(rules))
    return path


def load() -> str:
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def timed(cmd: list[str], cwd: Path, fresh: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds of it and its children) of ``cmd`` run in ``cwd``, after removing
    ``fresh`` (its outputs)."""
    shutil.rmtree(fresh, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_scene: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", type=int, default=64, help="height maps in the scene [64]")
    parser.add_argument("--size", type=int, default=SIZE, help=f"side of each map [{SIZE}]")
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs of each (at least 3)")
    parser.add_argument("--workdir", default="bench_out/scene", help="where inputs and outputs go")
    args = parser.parse_args(argv)
    rounds = max(3, args.rounds)
    workdir = Path(args.workdir).resolve()
    scene, sources = make_scene(workdir, args.maps, args.size)
    makefile = make_makefile(workdir, sources)
    leanbake = [sys.executable, "-m", "leanbake", "build", str(scene), "--quiet"]
    runs = {
        "leanbake build -j 1": (leanbake + ["-o", "out_j1", "-j", "1"], workdir / "out_j1"),
        "leanbake build -j 2": (leanbake + ["-o", "out_j2", "-j", "2"], workdir / "out_j2"),
        "make -j1 maketx": (["make", "-s", "-j1", "-f", makefile.name], workdir / "maketx"),
        "make -j2 maketx": (["make", "-s", "-j2", "-f", makefile.name], workdir / "maketx"),
    }
    before = load()
    times: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    for r in range(rounds):
        for name, (cmd, fresh) in runs.items():
            wall, used = timed(cmd, workdir, fresh)
            times[name].append(wall)
            cpu[name].append(used)
            print(f"  round {r + 1}/{rounds}  {name:20s} {wall:8.2f} s wall {used:8.2f} s CPU   load {load()}",
                  flush=True)
    after = load()
    med = {k: statistics.median(v) for k, v in times.items()}
    rate = {k: args.maps / m for k, m in med.items()}
    print()
    print(f"scene build of {args.maps} maps of {args.size}x{args.size} 16-bit heights, target default "
          f"(EXR half + DDS unorm16 pairs + manifests), median of {rounds} alternating runs, "
          f"{os.cpu_count()} cores")
    print(f"load average (1, 5, 15 min) before: {before}; after: {after}")
    print(f"  {'run':22s} {'median s':>9s} {'min-max s':>17s} {'maps/s':>8s} {'CPU s/map':>10s}")
    for k in runs:
        spread = f"{min(times[k]):.2f}-{max(times[k]):.2f}"
        print(f"  {k:22s} {med[k]:9.2f} {spread:>17s} {rate[k]:8.3f} {statistics.median(cpu[k]) / args.maps:10.3f}")
    speedup = rate["leanbake build -j 2"] / rate["leanbake build -j 1"]
    print(f"  build -j 2 throughput: {speedup:.2f}x build -j 1 = {100 * speedup / 2:.0f}% of ideal "
          f"(2x a single job; target >= 85%)")
    used = statistics.median(cpu["leanbake build -j 1"]) / med["leanbake build -j 1"]
    print(f"  build -j 1 keeps {used:.2f} cores busy (CPU s / wall s): on {os.cpu_count()} free cores "
          f"-j 2 could gain at most {os.cpu_count() / used:.2f}x over it")
    mk = rate["make -j2 maketx"] / rate["make -j1 maketx"]
    print(f"  make -j2 maketx throughput: {mk:.2f}x make -j1 = {100 * mk / 2:.0f}% of ideal")
    print(f"  build -j 2 / make -j2 maketx wall time: {med['leanbake build -j 2'] / med['make -j2 maketx']:.2f}")
    print("  (leanbake: two EXRs, two DDS files and a manifest per map; maketx: one 6-channel half EXR)")


if __name__ == "__main__":
    main()
