"""Scene builds on a real Dask cluster (scheduler + worker processes on loopback).

The cluster is started here (``distributed.LocalCluster``); ``leanbake build``
runs as a subprocess against its ``tcp://127.0.0.1:PORT`` address, exactly as
against a studio's scheduler.  Outputs are compared byte for byte with a
local ``build -j 1``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import gpu

from conftest import height_png, run_cli
from leanbake import fileio
from leanbake.scene import plan as plan_mod
from test_build import snapshot
from test_scene import SCENE, make_sources

try:
    import distributed
except ImportError:  # fails on CI (LEANBAKE_REQUIRE_GPU=1) instead of skipping
    if gpu.REQUIRE:
        pytest.fail("LEANBAKE_REQUIRE_GPU=1 but the dask extra is missing", pytrace=False)
    pytest.skip("the dask extra: pip install 'leanbake[dask]'", allow_module_level=True)

TIMEOUT = 120  # seconds: any build here that takes longer has hung
STAGED = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp\.(exr|dds|json)$")
#: Fail fast when a scheduler or worker is missing (Dask's own setting; the default is 30 s).
FAST = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "5s"}


def cluster(n_workers: int, threads: int = 1, memory: float | None = 2**31):
    """A LocalCluster on loopback: n worker processes, each offering ``memory`` bytes of MEMORY."""
    return distributed.LocalCluster(n_workers=n_workers, threads_per_worker=threads, processes=True,
                                    host="127.0.0.1", dashboard_address=None,
                                    resources={} if memory is None else {"MEMORY": memory},
                                    silence_logs=50)


@pytest.fixture(scope="module")
def two_workers():
    with cluster(2) as c, distributed.Client(c) as client:
        yield c.scheduler_address, client


def leanbake(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "leanbake", *map(str, args)], capture_output=True, text=True,
                          timeout=TIMEOUT, env=env or FAST)


def outputs(out) -> dict[str, str]:
    """Every output file under ``out`` with its sha256 (lock files are no outputs)."""
    return {k: v for k, v in snapshot(out).items() if os.path.basename(k) != fileio.LOCK_NAME}


def staged_files(out) -> list[str]:
    return sorted(p.name for p in out.rglob(".*") if STAGED.match(p.name))


def mixed_scene(d, n: int, targets: str = '["dds"]'):
    """The planner test scene (every kind of job: lean, combined, mixture) with n x n sources."""
    make_sources(d, n)
    path = d / "scene.toml"
    path.write_text(SCENE.format(targets=targets))
    return path


def many_maps_scene(d, count: int, n: int) -> "os.PathLike":
    """A scene of ``count`` single-layer materials of n x n random heights, for both containers."""
    rng = np.random.default_rng(11)
    lines = ['[scene]\nname = "many"\ntargets = ["godot", "unreal"]\n']
    for i in range(count):
        height_png(d / f"m{i}.png", rng.uniform(0, 1, (n, n)))
        lines.append(f'[materials.m{i}]\nlayers = [{{ source = "m{i}.png", height_scale = 4 }}]\n')
    path = d / "many.toml"
    path.write_text("\n".join(lines))
    return path


def test_cluster_build_is_byte_identical_to_local_build(tmp_path, two_workers):
    address, _client = two_workers
    s = mixed_scene(tmp_path, 64, '["godot", "unreal"]')
    local, remote = tmp_path / "local", tmp_path / "remote"
    run_cli("build", s, "-o", local, "-j", 1, "-q", check=True)
    p = leanbake("build", s, "-o", remote, "--scheduler", address, "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["scheduler"] == address and len(res["built"]) == 18
    kinds = {j.kind for j in plan_mod.make_plan(s).jobs}
    assert kinds == {"lean", "combined", "mixture"}  # every kind of job ran on the cluster
    assert outputs(remote) == outputs(local)
    assert staged_files(remote) == []
    assert leanbake("check", remote, "--scene", s).returncode == 0
    # incremental on the cluster too: nothing to do, nothing touched
    p = leanbake("build", s, "-o", remote, "--scheduler", address, "--json")
    assert json.loads(p.stdout)["built"] == [] and outputs(remote) == outputs(local)


def test_local_cluster_scheduler(tmp_path):
    s = mixed_scene(tmp_path, 64)
    local, dask_out = tmp_path / "local", tmp_path / "dask"
    run_cli("build", s, "-o", local, "-j", 1, "-q", check=True)
    p = leanbake("build", s, "-o", dask_out, "--scheduler", "local:2")
    assert p.returncode == 0, p.stderr
    assert "on local:2" in p.stderr
    assert outputs(dask_out) == outputs(local)


def test_worker_killed_mid_job_reruns_elsewhere(tmp_path):
    """SIGKILL the worker that has a staged output open; the job reruns, nothing partial is left."""
    s = many_maps_scene(tmp_path, 4, 256)
    local, out = tmp_path / "local", tmp_path / "out"
    run_cli("build", s, "-o", local, "-j", 1, "-q", check=True)
    with cluster(2) as c, distributed.Client(c) as client:
        pids = set(client.run(os.getpid).values())
        build = subprocess.Popen([sys.executable, "-m", "leanbake", "build", s, "-o", out,
                                  "--scheduler", c.scheduler_address], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=FAST)
        killed = None
        deadline = time.monotonic() + TIMEOUT
        try:
            while killed is None and build.poll() is None and time.monotonic() < deadline:
                for pid, path in open_staged(pids, out):
                    os.kill(pid, signal.SIGKILL)
                    # the worker is gone; a staged file still there means it died mid-job
                    if os.path.exists(path):
                        killed = (pid, path)
                        break
                time.sleep(0.002)
            stdout, stderr = build.communicate(timeout=TIMEOUT)
        finally:
            if build.poll() is None:
                build.kill()
    assert killed is not None, "no job was caught mid-write; " + stderr
    assert build.returncode == 0, stderr
    assert not os.path.exists(killed[1])  # the build removed the dead worker's staged file
    assert staged_files(out) == []
    assert outputs(out) == outputs(local)
    assert leanbake("check", out, "--scene", s).returncode == 0


def open_staged(pids, out):
    """(pid, path) for every staged output under ``out`` a process in ``pids`` has open."""
    found = []
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                path = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if path.startswith(str(out)) and STAGED.match(os.path.basename(path)):
                found.append((pid, path))
    return found


def most_executing(dask_worker) -> int:
    """The largest number of leanbake tasks a worker ran at once, from its own transition log."""
    running, most = set(), 0
    for entry in dask_worker.state.log:
        if len(entry) == 7 and str(entry[0]).startswith("leanbake-"):
            key, start, _recommended, final = entry[:4]
            if final == "executing":
                running.add(key)
            elif start == "executing":
                running.discard(key)
            most = max(most, len(running))
    return most


@pytest.mark.parametrize("jobs_that_fit, most", [(1.5, 1), (2.5, 2)])
def test_memory_resource_bounds_tasks_per_worker(tmp_path, jobs_that_fit, most):
    """A 2-thread worker runs at once only as many jobs as its MEMORY holds."""
    s = many_maps_scene(tmp_path, 6, 64)
    need = plan_mod.job_memory("lean", (64, 64))
    assert all(j.memory == need for j in plan_mod.make_plan(s).jobs)
    with cluster(1, threads=2, memory=jobs_that_fit * need) as c, distributed.Client(c) as client:
        p = leanbake("build", s, "-o", tmp_path / "out", "--scheduler", c.scheduler_address)
        assert p.returncode == 0, p.stderr
        assert list(client.run(most_executing).values()) == [most]
        if most > 1:
            return
        # a mixture needs two bakes' memory: more than this worker offers, refused in one line
        # (godot's bakes run in memory, as these; see test_job_memory_comes_from_the_pipeline_a_bake_takes)
        mixed = mixed_scene(tmp_path, 64, '["godot"]')
        p = leanbake("build", mixed, "-o", tmp_path / "mixed", "--scheduler", c.scheduler_address)
        assert p.returncode == 1 and "Traceback" not in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1
        assert re.search(r"\.mix: needs about [\d.]+ GiB of memory; the largest MEMORY a worker offers", p.stderr)


def test_workers_without_memory_resource_are_refused(tmp_path):
    s = mixed_scene(tmp_path, 16)
    with cluster(1, memory=None) as c:
        p = leanbake("build", s, "-o", tmp_path / "out", "--scheduler", c.scheduler_address)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines() == [
        f"leanbake: error: {c.scheduler_address}: no worker offers a MEMORY resource; start workers "
        "with: dask worker ADDRESS --resources MEMORY=BYTES"]


@pytest.mark.parametrize("spec, message, code", [
    ("local:0", "expected local:N with N >= 1", 1),
    ("udp://x", "expected tcp://HOST:PORT", 1),
    ("tcp://127.0.0.1:9", "cannot reach the Dask scheduler", 69),
])
def test_bad_or_unreachable_scheduler_is_one_line(tmp_path, spec, message, code):
    s = mixed_scene(tmp_path, 16)
    p = leanbake("build", s, "-o", tmp_path / "out", "--scheduler", spec)
    assert p.returncode == code and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]


def test_two_cluster_builds_into_one_outdir_never_interleave(tmp_path, two_workers):
    """Dask builds take OUTDIR's lock: while it is held they write nothing; of two, one builds everything."""
    address, _client = two_workers
    s = many_maps_scene(tmp_path, 4, 64)
    local, out = tmp_path / "local", tmp_path / "out"
    run_cli("build", s, "-o", local, "-j", 1, "-q", check=True)
    logs = [tmp_path / f"build{i}.err" for i in range(2)]
    builds = []
    try:
        with fileio.output_lock(out):  # another writer holds OUTDIR
            for i, log in enumerate(logs):
                with open(log, "w") as err, open(tmp_path / f"build{i}.json", "w") as res:
                    builds.append(subprocess.Popen([sys.executable, "-m", "leanbake", "build", s, "-o", out,
                                                    "--scheduler", address, "--json"],
                                                   stdout=res, stderr=err, env=FAST))
            deadline = time.monotonic() + TIMEOUT
            while not all("waiting for another leanbake process" in log.read_text() for log in logs):
                assert time.monotonic() < deadline and all(b.poll() is None for b in builds)
                time.sleep(0.02)
            busy = leanbake("build", s, "-o", out, "--scheduler", address, "--no-wait")
            assert sorted(p.name for p in out.iterdir()) == [fileio.LOCK_NAME]  # nothing written meanwhile
        for b in builds:
            b.wait(timeout=TIMEOUT)
    finally:
        for b in builds:
            if b.poll() is None:
                b.kill()
    assert busy.returncode == 75 and len(busy.stderr.strip().splitlines()) == 1
    assert [b.returncode for b in builds] == [0, 0], [log.read_text() for log in logs]
    built = sorted(len(json.loads((tmp_path / f"build{i}.json").read_text())["built"]) for i in range(2))
    assert built == [0, 8]  # the second planned only after the first had finished everything
    assert outputs(out) == outputs(local)
    assert leanbake("check", out, "--scene", s).returncode == 0


def test_jobs_and_scheduler_exclude_each_other(tmp_path):
    s = mixed_scene(tmp_path, 16)
    p = leanbake("build", s, "-o", tmp_path / "out", "-j", 2, "--scheduler", "local:2")
    assert p.returncode == 2 and "-j and --scheduler exclude each other" in p.stderr
    assert not (tmp_path / "out").exists()


DASK_CLI = os.path.join(os.path.dirname(sys.executable), "dask")


def start_scheduler(tmp_path, procs: list) -> tuple[str, "os.PathLike"]:
    """A `dask scheduler` process on loopback (appended to ``procs``); its address and scheduler file."""
    info = tmp_path / "scheduler.json"
    procs.append(subprocess.Popen([DASK_CLI, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                   "--scheduler-file", info], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    deadline = time.monotonic() + TIMEOUT
    while not info.exists() and time.monotonic() < deadline:
        assert procs[-1].poll() is None, "the dask scheduler did not start"
        time.sleep(0.05)
    while True:  # the file may be seen before it is complete
        try:
            return json.loads(info.read_text())["address"], info
        except (ValueError, KeyError):
            assert time.monotonic() < deadline, "the dask scheduler wrote no address"
            time.sleep(0.05)


def start_worker(info, procs: list, nanny: bool = True) -> subprocess.Popen:
    """A `dask worker` process of one thread offering MEMORY=2e9 (appended to ``procs``)."""
    procs.append(subprocess.Popen([DASK_CLI, "worker", "--scheduler-file", info, "--nthreads", "1",
                                   "--resources", "MEMORY=2e9", "--no-dashboard",
                                   *([] if nanny else ["--no-nanny"])],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    return procs[-1]


def stop_all(procs: list) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=TIMEOUT)


def test_all_workers_killed_mid_build_ends_in_one_line(tmp_path):
    """Every worker SIGKILLed while a job writes: the build ends after --worker-timeout, one line,
    exit 69 (cluster unavailable), no staged file left; a later build completes the outputs."""
    s = many_maps_scene(tmp_path, 6, 256)
    local, out = tmp_path / "local", tmp_path / "out"
    procs: list = []
    try:
        address, info = start_scheduler(tmp_path, procs)
        workers = [start_worker(info, procs, nanny=False) for _ in range(2)]
        build = subprocess.Popen([sys.executable, "-m", "leanbake", "build", s, "-o", out, "--scheduler", address,
                                  "--worker-timeout", "3"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAST)
        procs.append(build)
        deadline = time.monotonic() + TIMEOUT
        while not open_staged({w.pid for w in workers}, out) and build.poll() is None:
            assert time.monotonic() < deadline, "no job was caught mid-write"
            time.sleep(0.002)
        for w in workers:
            w.kill()
        started = time.monotonic()
        _stdout, stderr = build.communicate(timeout=TIMEOUT)
        waited = time.monotonic() - started
        # the same scheduler, a new worker: the build resumes where the dead ones stopped
        start_worker(info, procs)
        again = leanbake("build", s, "-o", out, "--scheduler", address, "--json")
    finally:
        stop_all(procs)
    assert build.returncode == 69, stderr
    lines = [line for line in stderr.splitlines() if not line.startswith("leanbake ")]  # progress lines
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    assert re.fullmatch(r"leanbake: error: tcp://127\.0\.0\.1:\d+: no worker for 3s \(all gone\) with "
                        r"\d+ of 12 jobs left; nothing partial was kept \(--worker-timeout\)", lines[0]), lines[0]
    assert waited >= 3  # it did wait for a worker to come back (the bound is the hard timeout above)
    assert staged_files(out) == []
    assert again.returncode == 0, again.stderr
    run_cli("build", s, "-o", local, "-j", 1, "-q", check=True)
    assert outputs(out) == outputs(local)


def test_scheduler_without_workers_ends_in_one_line(tmp_path):
    """A scheduler no worker ever joins: exit 69 after --worker-timeout, one line, nothing written."""
    s = many_maps_scene(tmp_path, 2, 64)
    out = tmp_path / "out"
    procs: list = []
    try:
        address, _info = start_scheduler(tmp_path, procs)
        p = leanbake("build", s, "-o", out, "--scheduler", address, "--worker-timeout", "2")
    finally:
        stop_all(procs)
    assert p.returncode == 69, p.stderr
    assert p.stderr.strip().splitlines() == [
        f"leanbake: error: {address}: no worker joined within 2s (--worker-timeout)"]
    assert not out.exists()  # the build created OUTDIR and removed it again: nothing was written


def test_worker_timeout_needs_a_scheduler(tmp_path):
    s = mixed_scene(tmp_path, 16)
    p = leanbake("build", s, "-o", tmp_path / "out", "--worker-timeout", "5")
    assert p.returncode == 2 and "--worker-timeout needs --scheduler" in p.stderr


def test_scheduler_killed_mid_build_is_one_line(tmp_path):
    """A `dask scheduler` and `dask worker` started here; SIGKILL the scheduler while a job runs."""
    s = many_maps_scene(tmp_path, 4, 256)
    out = tmp_path / "out"
    procs: list = []
    try:
        deadline = time.monotonic() + TIMEOUT
        address, info = start_scheduler(tmp_path, procs)
        start_worker(info, procs)
        build = subprocess.Popen([sys.executable, "-m", "leanbake", "build", s, "-o", out, "--scheduler", address],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAST)
        procs.append(build)
        while not staged_files(out) and build.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        procs[0].kill()
        _stdout, stderr = build.communicate(timeout=TIMEOUT)
    finally:
        stop_all(procs)
    assert build.returncode == 69, stderr
    lines = [line for line in stderr.splitlines() if not line.startswith("leanbake ")]  # progress lines
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    assert lines[0].startswith("leanbake: error: ") and "Dask scheduler" in lines[0]


class _Banded(Exception):
    """Raised by a stand-in for the banded pipeline: the bake took that path."""


def test_job_memory_comes_from_the_pipeline_a_bake_takes(tmp_path, monkeypatch):
    """Each lean job declares the memory model of the pipeline its bake really runs: the banded
    one (far below the in-memory bound) for box-filter bakes, the in-memory one otherwise."""
    from leanbake.core import banded, inputs, pipeline
    from leanbake.formats import exr
    s = mixed_scene(tmp_path, 64, '["default", "godot", "unity", "unreal"]')
    jobs = [j for j in plan_mod.make_plan(s).jobs if j.kind == "lean"]

    def took_banded(*args, **kwargs):
        raise _Banded

    monkeypatch.setattr(pipeline, "_banded_textures", took_banded)
    seen = set()
    for j in jobs:
        opts = j.layer_options[0]
        try:
            pipeline.bake(j.sources[0], tmp_path / "probe", opts, name="probe")
            banded_path = False
        except _Banded:
            banded_path = True
        assert pipeline.takes_banded_path(opts) == banded_path, j.id
        seen.add(banded_path)
        # 64 x 64 one-channel 16-bit PNGs (see make_sources)
        held = exr.kept_bytes(64, 64, 4, opts.exr_type, opts.exr_compression) if "exr" in opts.formats else 0
        expect = (banded.memory_need(64, 64, 1, 2, writer_bytes=held)
                  if banded_path else inputs.in_memory_need(64, 64, 1, 2))
        assert j.memory == expect, j.id
    assert seen == {True, False}  # both paths are among the targets
    big = plan_mod.job_memory("lean", (16384, 16384), options=jobs[0].layer_options[0].replace(engine=None,
                              formats=("exr", "dds"), exr_type="half", dds_format="unorm16"))
    assert big < 4 * 2**30 < inputs.bake_memory(16384, 16384)
