"""Benchmark: ``leanbake bake`` against OpenImageIO's ``maketx --bumpslopes``, side by side.

Run with ``make bench`` (or ``python tools/bench.py``).  Not a test: it
prints figures, it asserts nothing about speed.

* Makes deterministic tiling 16-bit height maps (a seeded sum of periodic
  waves) of 1024^2 .. 16384^2 in ``bench_out/`` (once; written in bands).
* **4096^2, alternating in one run** (``--rounds``, at least 3): ``leanbake bake``
  writing EXR half + DDS unorm16 pairs + manifest, ``maketx --bumpslopes
  --bumpformat height -d half`` on the same file, and an EXR-only ``leanbake
  bake`` (the same container work as maketx).  Each run is its own process;
  wall time and peak RSS come from ``wait4``'s rusage of that process alone.
  Every run writes new files: its previous output is removed and the file
  systems synced before it starts (untimed).
  Prints medians with min-max and the ratios of medians.
* **Per-megatexel table**: the full bake at every size (alternating with
  maketx up to 8192^2; 16384^2 is leanbake only, once by default: maketx
  would need about 13 GiB there), the sizes interleaved round by round with
  the 64^2 bakes that measure the process's fixed cost.  Prints seconds per
  megatexel and each size's deviation from the mean of the sizes from 2048^2
  up, as measured and net of the fixed cost (the median of the 64^2 bakes).
* **Where the time goes**: one 4096^2 bake in this process, stage by stage
  (from its progress steps, wall and CPU seconds), the CPU cost of the per-texel
  precision criterion (the write pass with and without it, alternating), the EXR
  compression choices measured on the baked texture, and the isolated 16-bit PNG decode.
* Then the reference shader and ``leanbake report`` timings.

Machines are shared and noisy: the load average is printed before and after;
compare ratios of runs made in the same alternation, not absolute seconds.  Every
run also reports its CPU time (user + sys, all threads), which load inflates less,
and the steal share (``/proc/stat``: the machine's CPU time the hypervisor gave to
other guests).  A run with more than 10 % steal had less than the machine's cores:
it is printed as discarded and run again, at most twice (:data:`MAX_STEAL`), the
same for every tool.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

SIZE = 4096
SIZES = (1024, 2048, 4096, 8192, 16384)
HEIGHT_SCALE = 64


def make_height_map(path: Path, size: int = SIZE, seed: int = 7) -> Path:
    """A deterministic tiling 16-bit height map: a seeded sum of 24 periodic waves, min-max scaled.

    Up to 4096^2 the same waves at every size (frequencies in cycles per map), made in
    bands of rows (one pass for the extremes, one to write); the pixels are those of
    the whole-array formula.  Larger maps tile the 4096^2 one (it is periodic), band
    by band, so a 16384^2 map takes seconds and a few hundred MB to make.
    """
    if path.exists():
        return path
    if size > SIZE and size % SIZE == 0:
        return _tile_map(path, make_height_map(path.with_name(f"bench_height_{SIZE}.png"), SIZE), size)
    rng = np.random.default_rng(seed)
    waves = []
    for _ in range(24):
        fx, fy = rng.integers(-40, 41, 2)
        waves.append((fx, fy, rng.random() * 2 * np.pi, 1.0 / (1.0 + np.hypot(fx, fy))))
    coords = np.arange(size) / size
    step = max(1, (1 << 20) // size)  # OpenImageIO 3.0 crashes on much larger PNG scanline writes

    def band(r0: int) -> np.ndarray:
        rows = coords[r0:r0 + step, None]
        h = np.zeros((rows.shape[0], size))
        for fx, fy, phase, amp in waves:
            # sin(a + b) = sin a cos b + cos a sin b, separable
            a = 2 * np.pi * fx * coords[None, :] + phase
            b = 2 * np.pi * fy * rows
            h += amp * (np.sin(a) * np.cos(b) + np.cos(a) * np.sin(b))
        return h

    lo, hi = np.inf, -np.inf
    for r0 in range(0, size, step):
        h = band(r0)
        lo, hi = min(lo, h.min()), max(hi, h.max())
    tmp = path.with_suffix(".tmp.png")
    out = oiio.ImageOutput.create(str(tmp))
    spec = oiio.ImageSpec(size, size, 1, oiio.UINT16)
    spec.attribute("png:compressionLevel", 1)  # written fast; decodes as fast as any PNG
    out.open(str(tmp), spec)
    for r0 in range(0, size, step):
        h = (band(r0) - lo) / (hi - lo)
        out.write_scanlines(r0, r0 + h.shape[0], 0, np.rint(h * 65535).astype(np.uint16)[..., None])
    out.close()
    tmp.rename(path)
    return path


def _tile_map(path: Path, tile_path: Path, size: int) -> Path:
    inp = oiio.ImageInput.open(str(tile_path))
    tile = np.asarray(inp.read_image(0, 0, 0, 1, oiio.UINT16))
    inp.close()
    reps = size // tile.shape[1]
    tmp = path.with_suffix(".tmp.png")
    out = oiio.ImageOutput.create(str(tmp))
    spec = oiio.ImageSpec(size, size, 1, oiio.UINT16)
    spec.attribute("png:compressionLevel", 1)
    out.open(str(tmp), spec)
    step = max(1, (1 << 20) // size)  # OpenImageIO 3.0 crashes on much larger PNG scanline writes
    for r0 in range(0, size, step):
        rows = np.arange(r0, min(size, r0 + step)) % tile.shape[0]
        out.write_scanlines(r0, r0 + rows.size, 0, np.ascontiguousarray(np.tile(tile[rows], (1, reps, 1))))
    out.close()
    tmp.rename(path)
    return path


#: The environment of every timed run: this one without PYTHONDONTWRITEBYTECODE, so leanbake
#: runs from cached bytecode as an installed package does (compiling its modules at every start
#: cost about 0.1 s per run); :func:`warm_up` writes the cache first.
CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def warm_up() -> None:
    """One untimed ``leanbake --version``, which imports (and so byte-compiles) the command line."""
    subprocess.run([sys.executable, "-m", "leanbake", "--version"], env=CHILD_ENV, check=True,
                   stdout=subprocess.DEVNULL)


def cpu_jiffies() -> list[int]:
    """The machine's CPU time counters (``/proc/stat``'s ``cpu`` line: user .. steal), [] elsewhere."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return []


def steal_share(before: list[int], after: list[int]) -> float:
    """The share of the machine's CPU time in between that the hypervisor gave to others (steal),
    0 .. 1 (nan where unknown).  A run with a large share had less than the machine's cores."""
    if len(before) < 8 or len(after) < 8:
        return float("nan")
    d = [b - a for a, b in zip(before, after)]
    return d[7] / sum(d) if sum(d) > 0 else float("nan")


def run_timed(cmd: list[str], cwd: str | None = None) -> tuple[float, int, float, float]:
    """Run ``cmd`` (in ``cwd``); return (wall seconds, peak RSS in bytes, CPU seconds user + sys)
    of that process alone (its threads included), and the machine's steal share meanwhile."""
    jiffies = cpu_jiffies()
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=cwd, env=CHILD_ENV)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    stolen = steal_share(jiffies, cpu_jiffies())
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{err}")
    return wall, usage.ru_maxrss * 1024, usage.ru_utime + usage.ru_stime, stolen


def maketx_path() -> str:
    exe = Path(sys.executable).parent / "maketx"
    found = str(exe) if exe.exists() else shutil.which("maketx")
    if not found:
        raise SystemExit("bench: maketx not found (it ships in the OpenImageIO wheel)")
    return found


def leanbake_cmd(src: Path, out: Path, formats: str = "exr,dds") -> list[str]:
    return [sys.executable, "-m", "leanbake", "bake", str(src), "-o", str(out),
            "--height-scale", str(HEIGHT_SCALE), "--format", formats, "--max-clamped", "1", "--quiet"]


def maketx_cmd(src: Path, out: Path) -> list[str]:
    return [maketx_path(), "--bumpslopes", "--bumpformat", "height", "-d", "half", str(src), "-o", str(out)]


def machine() -> str:
    mem = next((int(line.split()[1]) for line in open("/proc/meminfo") if line.startswith("MemTotal")), 0)
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    return (f"{os.cpu_count()} cores ({cpu}), {mem / 2**20:.0f} GiB, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, OpenImageIO {oiio.__version__}, numpy {np.__version__}")


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} cores"


#: A run during which the hypervisor gave more than this share of the machine's CPU time to
#: other guests (steal) had less than the machine's cores: it is run again, after a pause of
#: RETRY_PAUSE seconds (steal comes in bursts), at most MAX_REPEATS times, and the discarded
#: run is printed.  Every tool gets the same rule.
MAX_STEAL = 0.10
MAX_REPEATS = 4
RETRY_PAUSE = 5.0


#: Printed after a discarded run.
DISCARDED = f"  (discarded: steal above {MAX_STEAL:.0%}, run again)"


def until_quiet(run, show):
    """``run()`` -> a result whose last item is the steal share, shown by ``show(result,
    discarded)``; run again while the share exceeds :data:`MAX_STEAL`, at most
    :data:`MAX_REPEATS` times, each after :data:`RETRY_PAUSE` seconds.  Returns the last result
    (the one that counts)."""
    for attempt in range(MAX_REPEATS + 1):
        if attempt:
            time.sleep(RETRY_PAUSE)
        result = run()
        discarded = result[-1] > MAX_STEAL and attempt < MAX_REPEATS
        show(result, discarded)
        if not discarded:
            return result


def remove_output(target: Path) -> None:
    """Delete a run's output, a file or a directory (missing is fine)."""
    shutil.rmtree(target, ignore_errors=True) if target.is_dir() else target.unlink(missing_ok=True)


def measure(label: str, name: str, cmd: list[str], cwd: str | None = None) -> tuple[float, int, float, float]:
    """One timed run of ``cmd`` (see :func:`run_timed`), printed, with :func:`until_quiet`.

    Before each run (untimed) the command's output (``-o OUT``) is removed and the file
    systems synced: every tool writes new files, none replaces its last run's output (ext4
    writes a replaced file to disk at once, which leanbake avoids and maketx does not), and
    no run pays for writing back the one before."""
    target = Path(cwd or ".") / cmd[cmd.index("-o") + 1]

    def run():
        remove_output(target)
        os.sync()
        return run_timed(cmd, cwd)

    def show(result, discarded):
        wall, peak, cpu, stolen = result
        print(f"  {label}  {name:18s} {wall:7.2f} s  CPU {cpu:7.2f} s  peak RSS {peak / 2**20:7.0f} MiB  "
              f"steal {100 * stolen:3.0f}%" + (DISCARDED if discarded else ""), flush=True)

    return until_quiet(run, show)


def alternate(commands: dict[str, list[str]], rounds: int, label: str,
              cwd: dict[str, str] | None = None) -> dict[str, list[tuple[float, int, float, float]]]:
    """Run every command once per round, in turn, ``rounds`` times (each run: :func:`measure`)."""
    runs: dict[str, list[tuple[float, int, float, float]]] = {k: [] for k in commands}
    for r in range(rounds):
        for name, cmd in commands.items():
            runs[name].append(measure(f"{label} round {r + 1}/{rounds}", name, cmd, (cwd or {}).get(name)))
    return runs


def med(runs: list[tuple[float, int, float]]) -> float:
    return statistics.median(r[0] for r in runs)


def med_cpu(runs: list[tuple[float, int, float]]) -> float:
    return statistics.median(r[2] for r in runs)


def row(name: str, runs: list[tuple[float, int, float]]) -> str:
    walls = [r[0] for r in runs]
    return (f"  {name:18s} {med(runs):9.2f} {min(walls):7.2f} {max(walls):7.2f} "
            f"{max(r[1] for r in runs) / 2**20:13.0f} {med_cpu(runs):9.2f} "
            f"{100 * statistics.median(r[3] for r in runs):7.0f}%")


def bench_bake(workdir: Path, rounds: int, baseline: str | None = None) -> dict[str, list[tuple[float, int]]]:
    """The 4096^2 comparison: full bake, maketx, EXR-only bake, alternating.

    ``baseline``: a directory holding another leanbake checkout (its ``leanbake``
    package is imported from there), run in the same alternation as ``before``.
    """
    src = make_height_map(workdir / f"bench_height_{SIZE}.png", SIZE).resolve()
    workdir = workdir.resolve()
    commands = {
        "leanbake exr+dds": leanbake_cmd(src, workdir / "leanbake"),
        "maketx": maketx_cmd(src, workdir / "maketx_bumpslopes.exr"),
        "leanbake exr only": leanbake_cmd(src, workdir / "leanbake_exr", "exr"),
    }
    if baseline:
        commands["before exr+dds"] = leanbake_cmd(src, workdir / "leanbake_before")
    print(f"bake of a {SIZE}x{SIZE} 16-bit height map, {rounds} alternating rounds; {load()}", flush=True)
    runs = alternate(commands, rounds, f"{SIZE}^2", {"before exr+dds": baseline} if baseline else None)
    print()
    print(f"  {'tool':18s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'peak RSS MiB':>13s} {'CPU s':>9s} "
          f"{'steal':>8s}")
    for k in commands:
        print(row(k, runs[k]))
    m = med(runs["maketx"])
    print(f"  ratio leanbake exr+dds / maketx: {med(runs['leanbake exr+dds']) / m:.2f}")
    print(f"  ratio leanbake exr only / maketx: {med(runs['leanbake exr only']) / m:.2f}")
    print(f"  CPU (user + sys) ratio exr+dds / maketx: {med_cpu(runs['leanbake exr+dds']) / med_cpu(runs['maketx']):.2f}"
          " (less distorted by a loaded machine than wall time)")
    if baseline:
        print(f"  CPU ratio exr+dds / before: {med_cpu(runs['leanbake exr+dds']) / med_cpu(runs['before exr+dds']):.3f}")
        print(f"  ratio before exr+dds / maketx: {med(runs['before exr+dds']) / m:.2f} "
              f"(the checkout in {baseline})")
    per_round = [a[0] / b[0] for a, b in zip(runs["leanbake exr+dds"], runs["maketx"])]
    print(f"  per-round ratio exr+dds / maketx: median {statistics.median(per_round):.2f}, "
          f"{min(per_round):.2f}-{max(per_round):.2f}")
    print("  (leanbake: EXR half pair + DDS unorm16 pair + manifest, or the EXR half pair + manifest; "
          "maketx: one 6-channel half EXR)")
    print(f"  {load()}", flush=True)
    return runs


#: Sizes below this side are "small": a run takes a second or two, so a round runs them once
#: before each larger size (several samples per round, spread over it).
SMALL_SIDE = 4096


def bench_sizes(workdir: Path, rounds: int, sizes, big_rounds: int) -> None:
    """Seconds per megatexel of the full bake at each size, maketx alongside up to 8192^2.

    The sizes are interleaved: each round runs every size (and the 64^2 bake that measures
    the fixed cost), so a drift of the shared machine's speed falls on all sizes alike
    instead of on whichever size was being measured then.  The small sizes (below
    :data:`SMALL_SIDE`) and the 64^2 bake run once before each larger size of the round:
    a single run of them lasts a second or two, about as long as one of the host's bursts
    of slowness, so their medians need more runs.  16384^2 runs in the first ``big_rounds``
    rounds only."""
    plan = []
    for size in sizes:
        src = make_height_map(workdir / f"bench_height_{size}.png", size)
        commands = {"leanbake": leanbake_cmd(src, workdir / f"leanbake_{size}")}
        if size <= 8192:
            commands["maketx"] = maketx_cmd(src, workdir / f"maketx_{size}.exr")
        plan.append((size, commands, rounds if size <= 8192 else big_rounds))
    # the cost of a process that bakes almost nothing (start-up, imports, a 64^2 map's few bands)
    tiny = make_height_map(workdir / "bench_height_64.png", 64)
    plan.append((64, {"leanbake": leanbake_cmd(tiny, workdir / "leanbake_64")}, rounds))
    print(f"sizes {', '.join(f'{s}^2' for s in sizes)} and 64^2 (the fixed cost), interleaved, {rounds} rounds "
          f"({big_rounds} at 16384^2); {load()}", flush=True)
    results: dict[int, dict[str, list]] = {size: {k: [] for k in commands} for size, commands, _ in plan}
    small = [p for p in plan if p[0] < SMALL_SIDE]
    large = [p for p in plan if p[0] >= SMALL_SIDE]
    for r in range(rounds):
        for group in ([small + [p] for p in large if r < p[2]] or [small]):
            for size, commands, n in group:
                for name, cmd in commands.items():
                    results[size][name].append(measure(f"{size}^2 round {r + 1}/{n}", name, cmd))
    for size, commands, _ in plan:  # outputs are not needed afterwards
        for cmd in commands.values():
            remove_output(Path(cmd[cmd.index("-o") + 1]))
    fixed = med(results.pop(64)["leanbake"])
    print()
    print("full bake (EXR half pair + DDS unorm16 pair + manifest), seconds per megatexel (2^20 texels):")
    print(f"  {'size':>6s} {'runs':>4s} {'median s':>9s} {'s/Mtexel':>9s} {'vs mean':>8s} "
          f"{'net s/Mtexel':>13s} {'vs mean':>8s} {'peak RSS MiB':>13s} {'maketx s/Mtexel':>16s}")
    mtex = {size: size * size / 2**20 for size in results}
    per = {size: med(r["leanbake"]) / mtex[size] for size, r in results.items()}
    net = {size: (med(r["leanbake"]) - fixed) / mtex[size] for size, r in results.items()}
    flat = [per[s] for s in per if s >= 2048]
    flat_net = [net[s] for s in net if s >= 2048]
    mean = statistics.mean(flat) if flat else float("nan")
    mean_net = statistics.mean(flat_net) if flat_net else float("nan")
    for size, r in results.items():
        mk = f"{med(r['maketx']) / mtex[size]:16.3f}" if "maketx" in r else f"{'-':>16s}"
        print(f"  {size:6d} {len(r['leanbake']):4d} {med(r['leanbake']):9.2f} {per[size]:9.3f} "
              f"{100 * (per[size] / mean - 1):+7.0f}% {net[size]:13.3f} {100 * (net[size] / mean_net - 1):+7.0f}% "
              f"{max(x[1] for x in r['leanbake']) / 2**20:13.0f} {mk}")
    print(f"  (net: less the {fixed:.2f} s of a 64^2 bake, the process's fixed cost)")
    if flat:
        print(f"  spread from 2048^2 up: {100 * (min(flat) / mean - 1):+.0f}% .. {100 * (max(flat) / mean - 1):+.0f}% "
              f"of the mean; net of the fixed cost {100 * (min(flat_net) / mean_net - 1):+.0f}% .. "
              f"{100 * (max(flat_net) / mean_net - 1):+.0f}%")
    print(f"  {load()}", flush=True)


class _Steps:
    """A Progress stand-in that records when each step of a bake begins."""

    def __init__(self) -> None:
        self.t0, self.c0 = time.perf_counter(), time.process_time()
        self.steps: list[tuple[float, str, float]] = []

    def step(self, text: str) -> None:
        self.steps.append((time.perf_counter() - self.t0, text.split(": ", 1)[-1], time.process_time() - self.c0))

    def now(self) -> tuple[float, str, float]:
        return time.perf_counter() - self.t0, "", time.process_time() - self.c0

    message = advance = step

    def finish(self) -> None:
        pass


def bench_stages(workdir: Path) -> None:
    """One 4096^2 bake in this process, stage by stage; EXR compression; PNG decode."""
    from leanbake.core import pipeline
    from leanbake.core.pipeline import BakeOptions
    from leanbake.formats import exr

    src = make_height_map(workdir / f"bench_height_{SIZE}.png", SIZE)
    print()
    print(f"where the time goes: one {SIZE}x{SIZE} bake (EXR half + DDS unorm16) in this process; {load()}")
    steps = _Steps()
    out = workdir / "stages"
    pipeline.bake(src, out, BakeOptions(height_scale=HEIGHT_SCALE, max_clamped=1.0), progress=steps)
    end = steps.now()
    marks = [m for m in steps.steps if not m[1].startswith("band ")]
    print(f"  {'stage':60s} {'wall':>8s} {'CPU':>8s}")
    for (t, text, c), (t_next, _, c_next) in zip(marks, marks[1:] + [end]):
        print(f"  {text[:60]:60s} {t_next - t:6.2f} s {c_next - c:6.2f} s")
    print(f"  {'total':60s} {end[0]:6.2f} s {end[2]:6.2f} s")
    criterion_cost(src)

    t = time.perf_counter()
    inp = oiio.ImageInput.open(str(src))
    inp.read_image(0, 0, 0, 1, oiio.UNKNOWN)
    inp.close()
    print(f"  isolated: 16-bit PNG decode through OpenImageIO {time.perf_counter() - t:.2f} s")

    level0 = exr.read_exr(out / f"{src.stem}.lean1.exr").levels
    print(f"  EXR compression of the baked lean1 texture ({len(level0)} levels, half RGBA), "
          f"default {BakeOptions().exr_compression!r}:")
    raw = sum(lv.nbytes for lv in level0)
    for comp in exr.COMPRESSIONS:
        path = workdir / f"compression_{comp.replace(':', '_')}.exr"
        times = []
        for _ in range(3):
            t = time.perf_counter()
            w = exr.open_stream(path, level0[0].shape[1], level0[0].shape[0], len(level0),
                                ("R", "G", "B", "A"), "half", compression=comp)
            for r0 in range(0, level0[0].shape[0], 256):
                w.write_rows(0, r0, level0[0][r0:r0 + 256])
            for k, lv in enumerate(level0[1:], start=1):
                w.write_rows(k, 0, lv)
            w.close()
            times.append(time.perf_counter() - t)
        size = path.stat().st_size
        print(f"    {comp:6s} median {statistics.median(times):5.2f} s ({min(times):.2f}-{max(times):.2f}), "
              f"{size / 2**20:6.1f} MiB = {100 * size / raw:3.0f}% of the raw {raw / 2**20:.1f} MiB")
        path.unlink()
    shutil.rmtree(out, ignore_errors=True)
    print(f"  {load()}", flush=True)


def criterion_cost(src: Path, rounds: int = 3) -> None:
    """CPU seconds of the banded write pass (EXR half + DDS unorm16 pair, writers discarded) with
    and without the per-texel criterion, alternating in this process; prints the medians."""
    from leanbake.core import banded, inputs
    from leanbake.core.encoding import ENCODINGS
    from leanbake.options import BakeOptions

    class Discard:
        def write_rows(self, *args) -> None:
            pass

    options = BakeOptions(height_scale=HEIGHT_SCALE, max_clamped=1.0)
    bands = banded.ImageBands(inputs.read_image(src), "height", options)
    encodings = [ENCODINGS["half"], ENCODINGS["unorm16"]]
    stats = banded.plan(bands, options, encodings)
    cpu: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for texel in (False, True):
            targets = [banded.Target(e, role, Discard()) for e in encodings for role in banded.LEAN_LAYOUT]
            c0 = time.process_time()
            banded.run(bands, options, stats, targets, texel=texel)
            cpu[texel].append(time.process_time() - c0)
    off, on = statistics.median(cpu[False]), statistics.median(cpu[True])
    print(f"  per-texel criterion, {SIZE}^2, two containers: write pass {off:.2f} CPU s without, {on:.2f} with "
          f"(+{on - off:.2f} CPU s, {1e9 * (on - off) / (2 * SIZE * SIZE * 4 / 3):.1f} ns per texel and container; "
          f"medians of {rounds} alternating runs)")


def bench_report(workdir: Path, shininess: float = 1000.0) -> None:
    """Time the reference shader on one megapixel and ``leanbake report`` on the benchmark map.

    In-process (numpy); prints each stage's seconds so it is clear where the time goes.
    """
    from leanbake.core import pipeline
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

    src_path = make_height_map(workdir / f"bench_height_{SIZE}.png", SIZE)
    options = BakeOptions(height_scale=64.0, max_clamped=1.0)
    t0 = time.perf_counter()
    src = pipeline.load_source(src_path, options, workdir)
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
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds up to 8192^2 (at least 3)")
    parser.add_argument("--big-rounds", type=int, default=1, help="rounds at 16384^2 (memory is shared)")
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="sizes of the per-megatexel table")
    parser.add_argument("--workdir", default="bench_out", help="where inputs and outputs go")
    parser.add_argument("--no-report", action="store_true", help="skip the shader and report timings")
    parser.add_argument("--baseline", metavar="DIR",
                        help="another leanbake checkout to run alongside at 4096^2 (before/after)")
    args = parser.parse_args(argv)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"machine: {machine()}")
    print(f"start: {time.strftime('%Y-%m-%d %H:%M:%S')}, {load()}", flush=True)
    print("(steal: the share of the machine's CPU time the hypervisor gave to other guests during a run)")
    warm_up()
    rounds = max(3, args.rounds)
    bench_bake(workdir, rounds, args.baseline)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    if sizes:
        bench_sizes(workdir, rounds, sizes, max(1, args.big_rounds))
    bench_stages(workdir)
    if not args.no_report:
        bench_report(workdir)
    print(f"end: {time.strftime('%Y-%m-%d %H:%M:%S')}, {load()}")


if __name__ == "__main__":
    main()
