"""Benchmark: scene-build throughput, ``leanbake build -j 1`` / ``-j 2`` and ``make -j2`` running maketx.

Run with ``make bench`` (or ``python tools/bench_scene.py``).  Not a test: it
prints figures and asserts nothing about speed.

* Makes ``--maps`` (64) deterministic 1024x1024 16-bit height maps (seeded
  sums of periodic waves, see ``tools/bench.py``) and a scene of one
  single-layer material per map, target ``default`` (EXR half + DDS unorm16
  pairs and a manifest per map), in ``bench_out/scene/``.
* Runs, alternating, ``--rounds`` times (at least 3), each into a fresh output
  directory so every map is baked:

  - ``leanbake build -j 1`` with the whole thread budget (``LEANBAKE_THREADS``
    = the usable cores: a single job's own threads use what they can);
  - ``leanbake build -j 1`` with ``LEANBAKE_THREADS=1`` (a single job of one
    thread: what each of the ``-j 2`` workers gets on 2 cores);
  - ``leanbake build -j 2`` (each worker's budget: cores // 2, see
    ``leanbake.workers``);
  - ``make -j1`` and ``make -j2`` of a makefile with one ``maketx --bumpslopes``
    rule per map (the maketx of the OpenImageIO wheel).

* Prints, per run, the median wall time with min-max, maps per second, CPU
  seconds per map (user + system of the run and its children: work that
  ``-j 2`` adds shows here even on a busy machine) and CPU use (CPU seconds /
  (wall seconds x cores)).  Then the ``-j 2`` throughput against **the ideal,
  2x a single job**, for both single jobs (the medians of the per-round
  ratios of alternating runs; the target is >= 85 % of ideal), how many cores
  the full-budget single job keeps busy (so whether 2x it is possible at
  all), the CPU per map ``-j 2`` adds, ``make -j2``'s own scaling under the
  same load, and ``-j 2``'s scaling relative to make's.  The load average
  before and after is printed too: on a shared machine the wall-time figures
  are only as good as the machine was quiet, and ``make -j2``'s scaling shows
  what the load left.  A run with more than 10 % steal is run again, as in
  ``tools/bench.py``.
* Alternates with them two one-thread ``-j 1`` builds of the whole scene at
  once (:data:`J1_TWICE`): against one alone, what two jobs side by side cost
  on this machine with no scheduling, a reference for what ``-j 2`` loses.
* Alternates with them a plain Python loop (:data:`LOOP`) alone and two of it
  at once (:data:`LOOP_TWICE`): no memory or file work at all, so what two at
  once lose is the machine's own (the hypervisor running the two virtual cores
  on one physical core's hyperthreads, say).  It bounds what any two processes
  can reach here, ``-j 2`` and ``make -j2`` alike.
"""

from __future__ import annotations

import argparse
import os
import resource
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import (CHILD_ENV, DISCARDED, cpu_jiffies, make_height_map, maketx_path, remove_output,  # noqa: E402
                   steal_share, until_quiet, warm_up)  # the single-map benchmark's helpers

SIZE = 1024
HEIGHT_SCALE = 4
#: leanbake's thread-budget variable (see leanbake.workers), and the cores the runs may use.
THREADS_ENV = "LEANBAKE_THREADS"
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
J1, J1_ONE, J2 = "leanbake build -j 1", "leanbake build -j 1 (1 thread)", "leanbake build -j 2"
#: Two one-thread builds of the whole scene at once, into two directories: two jobs' work side
#: by side with no scheduling at all.  Against one such build alone it shows what running two
#: at once costs on this machine (shared caches, memory, the host), whatever schedules them.
J1_TWICE = "two -j 1 (1 thread) at once"
#: A plain Python loop of about 4 s, alone and two at once: pure CPU work, no memory traffic,
#: no files.  Two at once taking longer than one alone is what the machine itself charges.
LOOP, LOOP_TWICE = "a Python loop alone", "two Python loops at once"
LOOP_CODE = "s = 0\nfor i in range(40_000_000):\n    s += i\n"


def twice(cmd: list[str], first: tuple[str, ...] = (), second: tuple[str, ...] = ()) -> list[str]:
    """``sh -c`` running ``cmd`` twice at once, with ``first`` and ``second`` appended to each, and
    failing if either fails."""
    script = (f'"$@" {shlex.join(first)} & a=$!; "$@" {shlex.join(second)} & b=$!; '
              "wait $a && wait $b")
    return ["sh", "-c", script, "sh", *cmd]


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


def timed(cmd: list[str], cwd: Path, fresh: Path, env: dict | None = None) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds of it and its children, the machine's steal share meanwhile) of
    ``cmd`` run in ``cwd`` with extra environment ``env`` (over ``bench.CHILD_ENV``), after
    removing ``fresh`` (its outputs) and syncing the file systems (so no run pays for writing
    back the one before)."""
    remove_output(fresh)
    os.sync()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    jiffies = cpu_jiffies()
    start = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                       env={**CHILD_ENV, **(env or {})})
    wall = time.perf_counter() - start
    stolen = steal_share(jiffies, cpu_jiffies())
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_scene: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), stolen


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
    full = {THREADS_ENV: str(CORES)}  # the whole machine for one job, whatever the caller's environment
    runs = {
        J1: (leanbake + ["-o", "out_j1", "-j", "1"], workdir / "out_j1", full),
        J1_ONE: (leanbake + ["-o", "out_j1t1", "-j", "1"], workdir / "out_j1t1", {THREADS_ENV: "1"}),
        J2: (leanbake + ["-o", "out_j2", "-j", "2"], workdir / "out_j2", full),
        "make -j1 maketx": (["make", "-s", "-j1", "-f", makefile.name], workdir / "maketx", None),
        "make -j2 maketx": (["make", "-s", "-j2", "-f", makefile.name], workdir / "maketx", None),
        J1_TWICE: (twice(leanbake + ["-j", "1"], ("-o", "out_twice/a"), ("-o", "out_twice/b")),
                   workdir / "out_twice", {THREADS_ENV: "1"}),
        LOOP: ([sys.executable, "-c", LOOP_CODE], workdir / "no_output", None),
        LOOP_TWICE: (twice([sys.executable, "-c", LOOP_CODE]), workdir / "no_output", None),
    }
    before = load()
    times: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    warm_up()
    stolen: list[float] = []
    for r in range(rounds):
        for name, (cmd, fresh, env) in runs.items():
            def show(result, discarded, name=name):
                wall, used, steal = result
                print(f"  round {r + 1}/{rounds}  {name:26s} {wall:8.2f} s wall {used:8.2f} s CPU "
                      f"({100 * used / wall / CORES:3.0f}% of {CORES} cores)   load {load()}   "
                      f"steal {100 * steal:3.0f}%" + (DISCARDED if discarded else ""), flush=True)
            wall, used, steal = until_quiet(lambda: timed(cmd, workdir, fresh, env), show)
            times[name].append(wall)
            cpu[name].append(used)
            stolen.append(steal)
    after = load()

    def per_round(a: str, b: str) -> list[float]:
        """Per round, run ``a``'s wall time / run ``b``'s: b's throughput against a's."""
        return [x / y for x, y in zip(times[a], times[b])]

    pairs = {k: per_round(k, J2) for k in (J1, J1_ONE)}  # -j 2 throughput / each single job's
    make_pairs = per_round("make -j1 maketx", "make -j2 maketx")
    side = per_round(J1_ONE, J1_TWICE)  # two builds at once: each one's throughput / one alone's
    loop = per_round(LOOP, LOOP_TWICE)
    med = {k: statistics.median(v) for k, v in times.items()}
    rate = {k: args.maps / m for k, m in med.items()}
    print()
    print(f"scene build of {args.maps} maps of {args.size}x{args.size} 16-bit heights, target default "
          f"(EXR half + DDS unorm16 pairs + manifests), median of {rounds} alternating runs, "
          f"{CORES} usable cores")
    print(f"load average (1, 5, 15 min) before: {before}; after: {after} "
          "(above ~0.2 the machine was shared; ratios of alternating runs are the figure to trust)")
    print(f"steal (the share of the machine's CPU time the hypervisor gave to other guests): median "
          f"{100 * statistics.median(stolen):.0f}%, {100 * min(stolen):.0f}-{100 * max(stolen):.0f}% over the runs")
    print(f"  {'run':28s} {'median s':>9s} {'min-max s':>15s} {'maps/s':>8s} {'CPU s/map':>10s} {'CPU use':>8s}")
    for k in runs:
        spread = f"{min(times[k]):.2f}-{max(times[k]):.2f}"
        use = statistics.median(c / t for c, t in zip(cpu[k], times[k])) / CORES
        print(f"  {k:28s} {med[k]:9.2f} {spread:>15s} {rate[k]:8.3f} "
              f"{statistics.median(cpu[k]) / args.maps:10.3f} {100 * use:7.0f}%")
    print("  (CPU use: CPU seconds of the run and its children / (wall seconds x cores))")
    for k, what in ((J1, f"a single job with the whole thread budget ({CORES} threads)"),
                    (J1_ONE, "a single job of one thread (LEANBAKE_THREADS=1)")):
        ratio = statistics.median(pairs[k])
        print(f"  -j 2 throughput vs {what}: {ratio:.2f}x (rounds {min(pairs[k]):.2f}-{max(pairs[k]):.2f}) "
              f"= {100 * ratio / 2:.0f}% of ideal (ideal: 2x that single job; target >= 85%)")
    used = statistics.median(c / t for c, t in zip(cpu[J1], times[J1]))
    print(f"  -j 1 with {CORES} threads keeps {used:.2f} cores busy (on an idle machine: its own parallelism): "
          f"2x it needs {2 * used:.2f} cores of the {CORES}, so -j 2 can gain at most "
          f"{min(2.0, CORES / used):.2f}x over it")
    cpu_j1 = statistics.median(cpu[J1_ONE]) / args.maps
    cpu_j2 = statistics.median(cpu[J2]) / args.maps
    print(f"  CPU per map: -j 2 {cpu_j2:.3f} s vs one-thread -j 1 {cpu_j1:.3f} s "
          f"({100 * (cpu_j2 / cpu_j1 - 1):+.0f}%: the per-job cost -j 2 adds, load-independent)")
    mk = statistics.median(make_pairs)
    print(f"  make -j2 maketx throughput: {mk:.2f}x make -j1 = {100 * mk / 2:.0f}% of ideal "
          "(what the machine's load left for a second job)")
    print(f"  -j 2 scaling relative to make's under the same load: one-thread single job "
          f"{statistics.median(pairs[J1_ONE]) / mk:.2f}, full-budget single job {statistics.median(pairs[J1]) / mk:.2f}")
    print(f"  build -j 2 / make -j2 maketx wall time: {med[J2] / med['make -j2 maketx']:.2f}")
    both = statistics.median(side)
    print(f"  two one-thread builds at once: {2 * both:.2f}x the throughput of one alone = {100 * both:.0f}% of "
          f"ideal (rounds {100 * min(side):.0f}-{100 * max(side):.0f}%): what running two jobs at "
          f"once leaves on this machine with no scheduler at all; -j 2 reaches "
          f"{100 * statistics.median(pairs[J1_ONE]) / 2 / both:.0f}% of that")
    print(f"  two Python loops at once: each {1 / statistics.median(loop):.2f}x as long as one alone (rounds "
          f"{1 / max(loop):.2f}-{1 / min(loop):.2f}x), so this machine gives two processes of pure CPU work "
          f"{100 * statistics.median(loop):.0f}% of ideal; -j 2 reaches "
          f"{100 * statistics.median(p / 2 / c for p, c in zip(pairs[J1_ONE], loop)):.0f}% of that, make -j2 "
          f"{100 * statistics.median(m / 2 / c for m, c in zip(make_pairs, loop)):.0f}% "
          "(medians of the per-round ratios)")
    print("  (leanbake: two EXRs, two DDS files and a manifest per map; maketx: one 6-channel half EXR)")


if __name__ == "__main__":
    main()
