"""Process and file safety: full disks, signals, dead workers and parents, stale temporary files,
the output lock, inputs that are not regular files, alpha, multi-part and deep EXR, atomic mixes.

Everything that could hang runs in a subprocess with a hard timeout, so a regression fails
instead of hanging.  Jobs are held at a known point (textures staged, manifest not yet written)
by a ``sitecustomize`` hook on PYTHONPATH, which every spawned worker imports too; the same hook
can send a signal to the build's group once its first worker has been spawned.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from conftest import height_png, undecodable_error_exr
from leanbake import fileio

TIMEOUT = 60  # seconds; every subprocess here ends far sooner unless it hangs

HOOK = '''
import os
if os.environ.get("LEANBAKE_TEST_HOLD"):
    import pathlib, time
    from leanbake import fileio
    _write_text = fileio.OutputSet.write_text
    def _held(self, target, text):
        if str(target).endswith(".lean.json"):
            d = pathlib.Path(os.environ["LEANBAKE_TEST_HOLD"])
            (d / str(os.getpid())).write_text(str(target))
            time.sleep(float(os.environ.get("LEANBAKE_TEST_HOLD_SECONDS", "60")))
        return _write_text(self, target, text)
    fileio.OutputSet.write_text = _held
if os.environ.get("LEANBAKE_TEST_SIGNAL_AT_SPAWN"):
    from leanbake import workers
    _init = workers._Worker.__init__
    def _signalled(self, *args):
        _init(self, *args)
        if os.environ.pop("LEANBAKE_TEST_SIGNAL_AT_SPAWN", None):  # once, and not in later workers
            os.killpg(os.getpgrp(), int(os.environ["LEANBAKE_TEST_SIGNAL"]))
    workers._Worker.__init__ = _signalled
'''


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def run(*args, timeout: float = TIMEOUT, env=None) -> subprocess.CompletedProcess:
    """``python -m leanbake ARGS`` with a hard timeout: a hang fails the test."""
    try:
        return subprocess.run([sys.executable, "-m", "leanbake", *map(str, args)], capture_output=True,
                              text=True, errors="surrogateescape", timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail(f"leanbake {' '.join(map(str, args))} hung for {timeout} s")


def cli(*args):
    """``leanbake ARGS`` in this process (for cases that cannot hang): .returncode, .stdout, .stderr."""
    from click.testing import CliRunner
    from leanbake.cli import main
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        r = CliRunner().invoke(main, [str(a) for a in args])
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return subprocess.CompletedProcess(args, r.exit_code, r.stdout, r.stderr)


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.strip()]


def assert_one_line(p, code: int, *fragments):
    lines = error_lines(p.stderr)
    assert p.returncode == code, p.stderr
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for f in fragments:
        assert f.lower() in lines[0].lower(), lines[0]
    return lines[0]


def temps(d: Path) -> list[str]:
    """Every hidden ``.tmp`` file under ``d`` (a rule of its own, wider than the code's recognizer)."""
    return sorted(p.relative_to(d).as_posix() for p in d.rglob("*")
                  if p.name.startswith(".") and ".tmp" in p.name and p.is_file() and not p.is_symlink())


def snapshot(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in d.rglob("*") if p.is_file()}


def write_scene(tmp_path: Path, names=("a", "b", "c", "d"), size=16, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    lines = ['[scene]\nname = "s"\ntargets = ["exr"]\n']
    for n in names:
        height_png(tmp_path / f"{n}.png", rng.random((size, size)))
        lines.append(f'[materials.{n}]\nlayers = [{{ source = "{n}.png", height_scale = 4 }}]\n')
    s = tmp_path / "scene.toml"
    s.write_text("\n".join(lines))
    return s


@pytest.fixture
def held(tmp_path):
    """(env, pid dir): jobs that stage their textures, record their pid, then sleep 60 s."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    pids = tmp_path / "pids"
    pids.mkdir()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")]),
               LEANBAKE_TEST_HOLD=str(pids))
    return env, pids


def assert_interrupted(proc: subprocess.Popen, err: str, out: Path) -> None:
    """Ended as an interrupt must: exit 130, its one line, no temporary file under ``out``."""
    assert proc.returncode == 130, err
    assert error_lines(err) == ["leanbake: interrupted; earlier outputs are untouched"], err
    assert temps(out) == []


def as_from_a_terminal() -> None:
    """In a child before exec: SIGINT, SIGTERM and SIGHUP at their defaults, as a command typed
    at a terminal starts.  The test run itself may have them ignored (``nohup``, a background
    job of a shell without job control), and leanbake keeps a signal it starts with ignored."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


def start_bake(src, out, env, *extra, **popen) -> subprocess.Popen:
    """``leanbake bake SRC -o OUT -q EXTRA`` in its own process group, started as from a terminal
    (:func:`as_from_a_terminal`, unless ``preexec_fn`` is given)."""
    popen.setdefault("preexec_fn", as_from_a_terminal)
    return subprocess.Popen([sys.executable, "-m", "leanbake", "bake", str(src), "-o", str(out), "-q", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, **popen)


def start_build(scene, out, env, *extra) -> subprocess.Popen:
    """A build in its own process group (as a shell job is), for group signals, started as from a
    terminal (:func:`as_from_a_terminal`)."""
    return subprocess.Popen([sys.executable, "-m", "leanbake", "build", str(scene), "-o", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=as_from_a_terminal)


def wait_for(cond, what: str, timeout: float = TIMEOUT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.02)
    pytest.fail(f"timed out waiting for {what}")


def finish(proc: subprocess.Popen, timeout: float = TIMEOUT) -> tuple[str, str]:
    """communicate() with a hard timeout; on a hang kill the whole group and fail."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        proc.kill()
        proc.communicate(timeout=10)
        pytest.fail(f"process did not end within {timeout} s (or its workers kept its pipes open)")


def readline_within(stream, timeout: float = TIMEOUT) -> str:
    """One line from a subprocess pipe, or fail after ``timeout`` seconds (never block forever)."""
    import select
    ready, _, _ = select.select([stream], [], [], timeout)
    if not ready:
        pytest.fail(f"no line within {timeout} s")
    return stream.readline()


def kill_group(proc):
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def png16(path: Path, pixels: np.ndarray) -> Path:
    """A 16-bit grey, grey+alpha, RGB or RGBA PNG written byte by byte (no image library), so
    the stored values are exactly ``pixels`` (uint16, (H, W, C)), alpha unassociated."""
    h, w, c = pixels.shape
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    raw = b"".join(b"\0" + pixels[y].astype(">u2").tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour_type, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    return path


def read_exr_levels(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        return np.asarray(inp.read_image(0, 0, 0, inp.spec().nchannels, oiio.FLOAT))
    finally:
        inp.close()


# --------------------------------------------------------------------------
# Disk full
# --------------------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs (as root); skipped, saying why, where mounting is impossible."""
    d = tmp_path / "disk"
    d.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a 3 MiB tmpfs needs root")
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(d)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
    yield d
    subprocess.run(["umount", "-l", str(d)], check=False)


def test_disk_full_during_exr_bake_fails_in_one_line(tmp_path, small_disk):
    """A 512^2 EXR bake on a 3 MiB disk: exit 1, one line naming the file and the cause, no
    temporary files, the earlier outputs of the same name byte-identical (and no hang)."""
    out = small_disk / "out"
    rng = np.random.default_rng(5)
    small = height_png(tmp_path / "small.png", rng.random((16, 16)))
    assert cli("bake", small, "-o", out, "--name", "tex", "--format", "exr", "-q").returncode == 0
    before = snapshot(out)
    big = height_png(tmp_path / "big.png", rng.random((512, 512)))
    p = run("bake", big, "-o", out, "--name", "tex", "--format", "exr", "--exr-type", "float", "-q")
    line = assert_one_line(p, 1, "no space left on device", "tex.lean")
    assert ".tmp" not in line  # names the output, not its temporary file
    assert temps(out) == []
    assert snapshot(out) == before


def fill(disk: Path) -> None:
    """Write zeros to ``disk`` until it is full."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while True:
            os.write(fd, bytes(1 << 16))
    except OSError as e:
        assert e.errno == errno.ENOSPC, e
    finally:
        os.close(fd)


def test_disk_already_full_names_the_cause_and_the_output(tmp_path, small_disk):
    """A bake onto a disk full before its first texture is opened: the EXR writer fails at its
    header, and the one line says so (not that a level is incomplete) and names the output, not
    its temporary file; nothing is left behind."""
    src = height_png(tmp_path / "src.png", np.random.default_rng(7).random((64, 64)))
    out = small_disk / "out"
    out.mkdir()
    fill(small_disk)
    p = run("bake", src, "-o", out, "--name", "tex", "--format", "exr", "-q")
    line = assert_one_line(p, 1, "no space left on device", "tex.lean1.exr", "cannot write exr")
    assert ".tmp" not in line and "incomplete" not in line
    assert temps(out) == []


def test_a_preview_that_does_not_fit_on_the_disk_fails_and_keeps_the_earlier_one(tmp_path, small_disk):
    """A preview PNG written onto a full disk (OpenImageIO's PNG writer fails only when it is
    closed): one line naming the PNG, exit 1, the earlier preview byte-identical, no temporary
    file. It used to say "wrote" and leave a 0-byte PNG."""
    src = height_png(tmp_path / "src.png", np.random.default_rng(9).random((64, 64)))
    png = small_disk / "p.png"
    args = ("preview", src, "-o", png, "-q", "--width", "256", "--height", "256", "--supersample", "1")
    assert run(*args[:-6], "--width", "16", "--height", "16", "--supersample", "1").returncode == 0
    before = png.read_bytes()
    fill(small_disk)
    assert_one_line(run(*args), 1, f"{png}: cannot write", "space")
    assert png.read_bytes() == before and temps(small_disk) == []


def test_raw_exr_writer_on_a_full_disk_raises_the_write_error(small_disk):
    """The uncompressed EXR stream writer, opened where its header cannot be written, raises the
    write's own error and closes its file."""
    from leanbake.errors import OutputError
    from leanbake.formats.exr_raw import RawExrStream

    fill(small_disk)
    path = small_disk / "t.exr"
    with pytest.raises(OutputError, match="cannot write EXR: No space left on device"):
        RawExrStream(path, [(64, 64), (32, 32)], ("R", "G", "B", "A"), "half", "mipmap", {})
    assert not [f for f in os.listdir("/proc/self/fd") if os.path.realpath(f"/proc/self/fd/{f}") == str(path)]


def test_disk_full_during_parallel_build_ends_and_closes_pipes(tmp_path, small_disk):
    """build -j2 on a full disk: one line, exit 1, every worker gone (the pipes close), no temp files."""
    scene = write_scene(tmp_path, names=("a", "b"), size=512, seed=6)
    out = small_disk / "out"
    proc = start_build(scene, out, None, "-j", "2", "-q")
    _, err = finish(proc)
    assert proc.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1 and "no space left on device" in lines[0].lower(), err
    assert temps(out) == []


# --------------------------------------------------------------------------
# Signals, dead workers, a dead parent
# --------------------------------------------------------------------------

@pytest.mark.parametrize("sig, count, group", [(signal.SIGINT, 1, True), (signal.SIGINT, 2, True),
                                               (signal.SIGTERM, 1, True), (signal.SIGINT, 1, False),
                                               (signal.SIGHUP, 1, True)],
                         ids=["ctrl-c", "ctrl-c-twice", "sigterm-group", "sigint-parent-only", "sighup-group"])
def test_interrupted_parallel_build_exits_130_with_one_line(tmp_path, held, sig, count, group):
    """Ctrl-C (once, or twice 0.1 s apart), SIGTERM or SIGHUP (a closed terminal) to the build's
    process group, or SIGINT to the parent alone (``timeout -s INT``), while two workers hold
    staged textures: exit 130 promptly, one line, no worker tracebacks, no temp files."""
    env, pids = held
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    proc = start_build(scene, out, env, "-j", "2", "-q")
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 2 and len(temps(out)) >= 2, "two jobs to stage textures")
        for i in range(count):
            (os.killpg if group else os.kill)(proc.pid, sig)
            time.sleep(0.1)
        _, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert_interrupted(proc, err, out)


@pytest.mark.parametrize("delay", [0.3, 0.7])
def test_interrupt_while_starting_exits_130_with_one_line(tmp_path, delay, held):
    """Ctrl-C while the command line is still importing (its first second; the interpreter's own
    first few milliseconds are out of reach): one line and exit 130, no traceback.  The job is
    held, so on a fast machine the build cannot have finished before the interrupt arrives."""
    env, _pids = held
    scene = write_scene(tmp_path, names=("a",))
    proc = start_build(scene, tmp_path / "out", env, "-q")
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = finish(proc, timeout=30)
    assert proc.returncode == 130, err
    assert error_lines(err) == ["leanbake: interrupted; earlier outputs are untouched"], err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["ctrl-c", "sigterm", "sighup"])
def test_interrupt_while_workers_are_spawned_exits_130_with_one_line(tmp_path, held, sig):
    """A signal to the group of a ``-j 2`` build once its first worker is spawned (and with it
    multiprocessing's resource tracker), the second not yet: exit 130, one line, no temp files.
    The jobs are held only 1 s, so a lost signal shows as a build that ends normally."""
    env, _pids = held
    env = dict(env, LEANBAKE_TEST_HOLD_SECONDS="1", LEANBAKE_TEST_SIGNAL_AT_SPAWN="1",
               LEANBAKE_TEST_SIGNAL=str(int(sig)))
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    proc = start_build(scene, out, env, "-j", "2", "-q")
    try:
        _, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert_interrupted(proc, err, out)


def test_workers_exit_when_the_parent_is_killed(tmp_path, held):
    """SIGKILL to the build process alone: its workers end (so its stderr pipe reaches EOF) and
    remove their temporary files."""
    env, pids = held
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    proc = start_build(scene, out, env, "-j", "2", "-q")
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 2 and len(temps(out)) >= 2, "two jobs to stage textures")
        workers = [int(p.name) for p in pids.iterdir()]
        os.kill(proc.pid, signal.SIGKILL)
        finish(proc, timeout=20)  # EOF only once every worker holding the pipe has exited
        for pid in workers:
            wait_for(lambda: not Path(f"/proc/{pid}").exists() or
                     Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] == "Z", f"worker {pid} to exit", 20)
    finally:
        kill_group(proc)
    assert temps(out) == []


def test_worker_killed_mid_job_fails_in_one_line_naming_it(tmp_path, held):
    """A worker SIGKILLed mid-job (as the OOM killer does): one line naming that job, exit 1,
    the other job cancelled, no temporary files, no BrokenProcessPool traceback."""
    env, pids = held
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    proc = start_build(scene, out, env, "-j", "2", "-q")
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 2 and len(temps(out)) >= 2, "two jobs to stage textures")
        victim = sorted(pids.iterdir())[0]
        material = Path(victim.read_text()).name.split(".")[0]
        os.kill(int(victim.name), signal.SIGKILL)
        _, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert proc.returncode == 1, err
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert f"job exr/{material}:" in lines[0] and "SIGKILL" in lines[0], lines[0]
    assert "BrokenProcessPool" not in err and "Traceback" not in err
    assert temps(out) == []


def test_commit_over_earlier_outputs_replaces_them_whole_and_leaves_nothing_behind(tmp_path, monkeypatch):
    """Committing over existing outputs (which exchanges the names, then unlinks the old file):
    each target holds the new bytes as a new file, the old file is gone, no temporary name is
    left; a symbolic link in the way is replaced, never followed; a directory in the way fails
    as os.replace does, and stays."""
    outside = tmp_path / "outside.txt"
    outside.write_text("outside")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    (out_dir / "a.txt").write_text("old a")
    (out_dir / "b.txt").symlink_to(outside)
    held_open = open(out_dir / "a.txt")
    old_a = os.fstat(held_open.fileno())
    replaced = []
    real_replace = os.replace
    monkeypatch.setattr(fileio.os, "replace", lambda a, b: (replaced.append(Path(b).name), real_replace(a, b)))
    with fileio.OutputSet() as out:
        for name in ("a.txt", "b.txt", "c.txt"):
            out.write_text(out_dir / name, f"new {name}")
    assert sorted(os.listdir(out_dir)) == ["a.txt", "b.txt", "c.txt"]
    assert replaced == ["c.txt"]          # the two that existed were exchanged (Linux renameat2)
    for name in ("a.txt", "b.txt", "c.txt"):
        assert not (out_dir / name).is_symlink()
        assert (out_dir / name).read_text() == f"new {name}"
    assert outside.read_text() == "outside"
    assert os.fstat(held_open.fileno()).st_nlink == 0          # the old a.txt was unlinked
    assert os.stat(out_dir / "a.txt").st_ino != old_a.st_ino
    assert held_open.read() == "old a"                         # and was never written
    held_open.close()
    (out_dir / "d.txt").mkdir()
    out = fileio.OutputSet()
    out.write_text(out_dir / "d.txt", "new d")
    with pytest.raises(fileio.OutputError, match="d.txt"):
        out.commit()
    out.abort()
    assert (out_dir / "d.txt").is_dir() and not any(fileio.is_temp_name(n) for n in os.listdir(out_dir))


# --------------------------------------------------------------------------
# Stale temporary files
# --------------------------------------------------------------------------

def test_temp_name_recognizer_matches_what_output_sets_stage(tmp_path):
    """is_temp_name is true for every name OutputSet.stage makes, false for outputs and the lock."""
    out = fileio.OutputSet()
    staged = [Path(out.stage(tmp_path / n)).name
              for n in ("r.lean1.exr", "r.lean2.dds", "r.lean.json", "leanbake-scene.json", "noext")]
    out.abort()
    assert all(fileio.is_temp_name(n) for n in staged), staged
    for name in ("r.lean1.exr", "r.lean.json", ".leanbake.lock", "leanbake-scene.json", ".notes.tmp",
                 ".r.lean1.exr.abcd1234.tmp.dds", ".r.lean1.exr.ABCD1234.tmp.exr", ".r.exr.abc.tmp.exr"):
        assert not fileio.is_temp_name(name), name


def test_stale_temps_of_a_killed_build_are_reported_by_check_and_removed_by_build(tmp_path, held):
    """After a SIGKILLed build: `check` reports each stale temporary file (category temp, never the
    lock file); the next build removes only regular files with temporary names, inside OUTDIR."""
    env, pids = held
    scene = write_scene(tmp_path, names=("a", "b"))
    out = tmp_path / "out"
    assert cli("build", scene, "-o", out, "-j", 1, "-q").returncode == 0
    (tmp_path / "b.png").write_bytes((tmp_path / "a.png").read_bytes())  # b must be rebuilt
    proc = start_build(scene, out, dict(env), "-j", "1", "-q")
    try:
        wait_for(lambda: len(temps(out)) >= 2, "the job to stage textures")
        os.killpg(proc.pid, signal.SIGKILL)
        finish(proc)
    finally:
        kill_group(proc)
    stale = temps(out)
    assert stale
    # Decoys with temporary names that are no regular file inside OUTDIR must survive.
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (out / "exr" / ".x.lean1.exr.abcd1234.tmp.exr").symlink_to(victim)
    (out / "exr" / ".y.lean1.exr.abcd1234.tmp.exr").mkdir()
    (out / "exr" / ".notes.tmp").write_text("not ours")
    p = cli("check", out, "--json")
    rep = json.loads(p.stdout)
    flagged = sorted(Path(q["file"]).relative_to(out).as_posix() for q in rep["problems"] if q["category"] == "temp")
    assert flagged == stale and p.returncode == 1
    assert not any(".leanbake.lock" in q["file"] for q in rep["problems"])
    b = cli("build", scene, "-o", out, "-j", 1, "-q", "--json")
    assert b.returncode == 0, b.stderr
    assert sorted(json.loads(b.stdout)["stale_temps_removed"]) == stale
    assert [t for t in temps(out) if t in stale] == []
    assert victim.read_text() == "keep" and (out / "exr" / ".x.lean1.exr.abcd1234.tmp.exr").is_symlink()
    assert (out / "exr" / ".y.lean1.exr.abcd1234.tmp.exr").is_dir() and (out / "exr" / ".notes.tmp").exists()
    (out / "exr" / ".x.lean1.exr.abcd1234.tmp.exr").unlink()
    (out / "exr" / ".y.lean1.exr.abcd1234.tmp.exr").rmdir()
    (out / "exr" / ".notes.tmp").unlink()
    assert cli("check", out).returncode == 0


# --------------------------------------------------------------------------
# The output lock
# --------------------------------------------------------------------------

def hold_lock(out: Path) -> subprocess.Popen:
    """A process holding ``output_lock(out)`` (it has once it printed ``held``) until a line on
    its stdin: ``ok`` ends the block normally, anything else fails it (SystemExit 1)."""
    return subprocess.Popen([sys.executable, "-c", "import sys\nfrom leanbake import fileio\n"
                             "with fileio.output_lock(sys.argv[1]):\n print('held', flush=True)\n"
                             " if sys.stdin.readline().strip() != 'ok': sys.exit(1)", str(out)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def release(holder: subprocess.Popen, how: str) -> None:
    """End :func:`hold_lock`'s block: ``how`` is ``ok`` or ``fail``."""
    holder.stdin.write(how + "\n")
    holder.stdin.flush()


def start_waiting(*args) -> subprocess.Popen:
    """``leanbake ARGS``, once it said it waits for OUTDIR's lock (and is still running)."""
    w = subprocess.Popen([sys.executable, "-m", "leanbake", *map(str, args)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert "waiting for another leanbake process" in readline_within(w.stderr)
        assert w.poll() is None
    except BaseException:
        w.kill()
        w.communicate()
        raise
    return w


def end_all(*procs: subprocess.Popen) -> None:
    """Kill what still runs of ``procs`` (after a failed test) and reap them."""
    for w in procs:
        if w.poll() is None:
            w.kill()
        w.communicate(timeout=10)


def test_second_writer_waits_for_the_lock_or_refuses_with_no_wait(tmp_path):
    """While another process holds OUTDIR's lock, `build --no-wait` exits 75 in one line; `build`
    and `bake` say they wait, and go on once the lock is released."""
    scene = write_scene(tmp_path, names=("a",))
    out = tmp_path / "out"
    assert cli("build", scene, "-o", out, "-j", 1, "-q").returncode == 0
    holder = hold_lock(out)
    waiting = []
    try:
        assert readline_within(holder.stdout).strip() == "held"
        p = run("build", scene, "-o", out, "--no-wait", "-q")
        assert_one_line(p, 75, "another leanbake process", str(out))
        for args in (["build", scene, "-o", out, "-j", "1", "-q"], ["bake", tmp_path / "a.png", "-o", out, "-q"]):
            waiting.append(start_waiting(*args))
        release(holder, "ok")
        for w in waiting:
            _, err = finish(w)
            assert w.returncode == 0, err
    finally:
        end_all(holder, *waiting)
    assert (out / fileio.LOCK_NAME).is_file() and cli("check", out).returncode == 0


def test_a_directory_that_goes_while_the_lock_is_taken_is_made_again_and_counted(tmp_path, monkeypatch):
    """Two moments of a failed holder removing what it made, played in one process: the new
    parent goes just before OUTDIR's ``mkdir``, then OUTDIR goes just before the lock file's
    ``open``. The writer makes both again, takes the lock, and when its own block fails it
    removes them, as it made them."""
    top, out = tmp_path / "p", tmp_path / "p" / "out"
    real_mkdir, real_open = os.mkdir, os.open
    gone = []

    def mkdir(path, *args, **kwargs):
        if Path(path) == out and "parent" not in gone:
            gone.append("parent")
            shutil.rmtree(top)
        return real_mkdir(path, *args, **kwargs)

    def open_(path, flags, *args, **kwargs):
        if str(path) == str(out / fileio.LOCK_NAME) and "outdir" not in gone:
            gone.append("outdir")
            shutil.rmtree(top)
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(os, "open", open_)
    with pytest.raises(RuntimeError):
        with fileio.output_lock(out):
            assert (out / fileio.LOCK_NAME).is_file()
            raise RuntimeError("the run fails")
    assert gone == ["parent", "outdir"] and not top.exists()


def test_a_waiting_writer_makes_again_the_directory_a_failed_holder_removed(tmp_path):
    """The holder a writer waits for fails and removes the OUTDIR it made (and its new parents):
    the waiting `build` and `bake` make them again and succeed; a waiting writer that then fails
    itself removes what it made, so nothing is left."""
    scene = write_scene(tmp_path, names=("a",))
    out = tmp_path / "new" / "deeper" / "out"
    holder = hold_lock(out)
    waiting = []
    try:
        assert readline_within(holder.stdout).strip() == "held"
        for args in (["build", scene, "-o", out, "-j", "1", "-q"], ["bake", tmp_path / "a.png", "-o", out, "-q"]):
            waiting.append(start_waiting(*args))
        release(holder, "fail")
        for w in waiting:
            _, err = finish(w)
            assert w.returncode == 0, err
        finish(holder)
        assert holder.returncode == 1
        assert cli("check", out).returncode == 0

        shutil.rmtree(tmp_path / "new")
        holder = hold_lock(out)
        assert readline_within(holder.stdout).strip() == "held"
        failing = start_waiting("bake", tmp_path / "a.png", "-o", out, "--height-scale", "1e6", "-q")
        waiting.append(failing)
        release(holder, "fail")
        _, err = finish(failing)
        lines = error_lines(err)  # after the waiting line: the bake's own error, not the lock's
        assert failing.returncode == 1 and len(lines) == 1 and "clamped" in lines[0], err
        assert not (tmp_path / "new").exists()
    finally:
        end_all(holder, *waiting)


def test_output_lock_is_exclusive_across_processes(tmp_path):
    """output_lock: a second holder in another process is refused with wait=False (LockBusy,
    exit code 75); once released, the lock can be taken again."""
    out = tmp_path / "o"
    with fileio.output_lock(out):
        p = subprocess.run([sys.executable, "-c", "import sys\nfrom leanbake import fileio\ntry:\n"
                            " with fileio.output_lock(sys.argv[1], wait=False): print('got it')\n"
                            "except fileio.LockBusy as e: print('busy', e.exit_code)", str(out)],
                           capture_output=True, text=True, timeout=TIMEOUT)
        assert p.stdout.strip() == "busy 75", p.stderr
    with fileio.output_lock(out, wait=False):
        pass


# --------------------------------------------------------------------------
# Inputs that are not regular files
# --------------------------------------------------------------------------

def test_fifos_and_devices_are_refused_before_opening(tmp_path):
    """A FIFO (or /dev/zero) as a bake, info, scene-source or scene-file input: one line that
    says what it is, exit 1, promptly; `info` never says "no such file"."""
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    assert_one_line(run("bake", fifo, "-o", out, "-q"), 1, "fifo", str(fifo))
    assert_one_line(run("bake", "/dev/zero", "-o", out, "-q"), 1, "character device")
    line = assert_one_line(run("info", fifo), 1, "fifo")
    assert "no such file" not in line
    scene = tmp_path / "scene.toml"
    scene.write_text('[materials.m]\nlayers = [{ source = "pipe.png" }]\n')
    assert_one_line(run("build", scene, "-o", out, "-q"), 1, "scene.toml:2", "fifo")
    scene_fifo = tmp_path / "fifo.toml"
    os.mkfifo(scene_fifo)
    assert_one_line(run("build", scene_fifo, "-o", out, "-q"), 1, "fifo")
    assert not out.exists()


def test_directories_as_inputs_are_refused_in_one_line(tmp_path):
    """A directory given where a command reads a file (image, manifest, scene, precision map):
    the project's own one line, as for a directory a scene names, exit 1 (``check --scene``: 3,
    an unreadable scene), not click's usage error (exit 2)."""
    dirs = {ext: tmp_path / f"adir.{ext}" for ext in ("png", "json", "toml", "exr")}
    for d in dirs.values():
        d.mkdir()
    src = height_png(tmp_path / "h.png", np.random.default_rng(7).random((16, 16)))
    baked = tmp_path / "baked"
    assert cli("bake", src, "-o", baked, "-q").returncode == 0
    out = tmp_path / "out"
    png, scene = dirs["png"], dirs["toml"]
    refused = "is a directory, not a regular file; leanbake reads only regular files"
    cases = [("bake", png, "-o", out, "-q"), ("bake", png, src, "-o", out, "-q"),
             ("bake", src, png, "-o", out, "-q"), ("info", png),
             ("shader", dirs["json"], "--lang", "glsl"),
             ("mix", png, src, "-o", out, "-q"), ("mix", src, png, "-o", out, "-q"),
             ("combine", src, png, "--weights", "1,1", "-o", out, "-q"),
             ("report", png, "-q", "--gpu-timing", "off"),
             ("preview", png, "-o", tmp_path / "p.png", "-q"),
             ("preview", src, "-o", tmp_path / "p.png", "-q", "--precision-map", dirs["exr"]),
             ("plan", scene), ("build", scene, "-o", out, "-q"), ("check", baked, "--scene", scene)]
    for argv in cases:
        d = next(a for a in argv if a in dirs.values())
        assert_one_line(cli(*argv), 3 if argv[0] == "check" else 1, f"{d}: {refused}")
    named = tmp_path / "scene.toml"
    named.write_text('[materials.m]\nlayers = [{ source = "adir.png" }]\n')
    assert_one_line(cli("build", named, "-o", out, "-q"), 1, "scene.toml:2", f"'adir.png': {refused}")
    assert not out.exists() and not (tmp_path / "p.png").exists()  # bake SRC DIR: nothing baked first


# --------------------------------------------------------------------------
# Alpha, multi-part and deep inputs
# --------------------------------------------------------------------------

N_TILT = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])


@pytest.mark.parametrize("alpha", [0.9, 0.5, 0.0])
def test_alpha_does_not_change_a_flat_normal_map(tmp_path, alpha):
    """A flat RGBA normal map bakes to the analytic answer whatever its alpha: N is the decoded
    normal, B = (n.x/n.z, n.y/n.z), Sigma = 0 (alpha read unassociated, then ignored)."""
    c = np.rint((N_TILT * 0.5 + 0.5) * 65535)
    pix = np.empty((8, 8, 4))
    pix[..., :3] = c
    pix[..., 3] = np.rint(alpha * 65535)
    src = png16(tmp_path / "n.png", pix.astype(np.uint16))
    out = tmp_path / "out"
    p = cli("bake", src, "-o", out, "--format", "exr", "--exr-type", "float", "-q")
    assert p.returncode == 0, p.stderr
    v = 2.0 * c / 65535 - 1.0  # the stored normal, decoded and renormalized independently
    n = v / np.linalg.norm(v)
    b = n[:2] / n[2]
    lean1, lean2 = read_exr_levels(out / "n.lean1.exr"), read_exr_levels(out / "n.lean2.exr")
    np.testing.assert_allclose(lean1[..., :3], np.broadcast_to(n, (8, 8, 3)), atol=1e-6)
    np.testing.assert_allclose(lean2[..., :2], np.broadcast_to(b, (8, 8, 2)), atol=1e-6)
    np.testing.assert_allclose(lean2[..., 2:], np.broadcast_to(b ** 2, (8, 8, 2)), atol=1e-6)  # M = B B^T
    np.testing.assert_allclose(lean1[..., 3], b[0] * b[1], atol=1e-6)


@pytest.mark.parametrize("channels", [2, 4], ids=["grey+alpha", "rgba"])
def test_height_map_with_alpha_uses_its_first_channel(tmp_path, channels):
    """Grey+alpha and RGBA (R = G = B) height maps bake exactly like the grey map alone."""
    rng = np.random.default_rng(3)
    h = rng.integers(0, 65536, (16, 16))
    alpha = rng.integers(0, 65536, (16, 16))
    pix = np.stack([h] * (channels - 1) + [alpha], axis=-1).astype(np.uint16)
    with_alpha = png16(tmp_path / "ha.png", pix)
    grey = png16(tmp_path / "h.png", h[..., None].astype(np.uint16))
    for src in (with_alpha, grey):
        p = cli("bake", src, "-o", tmp_path / "out", "--format", "exr", "--exr-type", "float",
                "--height-scale", "4", "-q", "--json")
        assert p.returncode == 0, p.stderr
        assert '"kind": "height"' in p.stdout
    for role in ("lean1", "lean2"):
        np.testing.assert_array_equal(read_exr_levels(tmp_path / "out" / f"ha.{role}.exr"),
                                      read_exr_levels(tmp_path / "out" / f"h.{role}.exr"))


def test_multi_part_and_deep_exr_inputs_are_refused(tmp_path):
    """Two-part EXR and deep EXR inputs: one line saying why, exit 1."""
    multi = tmp_path / "multi.exr"
    specs = []
    for name in ("a", "b"):
        spec = oiio.ImageSpec(8, 8, 1, oiio.FLOAT)
        spec.channelnames = ("Y",)
        spec.attribute("name", name)
        specs.append(spec)
    o = oiio.ImageOutput.create(str(multi))
    assert o.open(str(multi), specs), o.geterror()
    assert o.write_image(np.zeros((8, 8, 1), np.float32))
    assert o.open(str(multi), specs[1], "AppendSubimage"), o.geterror()
    assert o.write_image(np.ones((8, 8, 1), np.float32))
    o.close()
    assert_one_line(cli("bake", multi, "-o", tmp_path / "out", "-q"), 1, "holds 2 images")

    deep = tmp_path / "deep.exr"
    spec = oiio.ImageSpec(4, 4, 2, oiio.FLOAT)
    spec.channelnames = ("Z", "A")
    spec.deep = True
    buf = oiio.ImageBuf(spec)
    for y in range(4):
        for x in range(4):
            buf.set_deep_samples(x, y, 0, 1)
            buf.set_deep_value(x, y, 0, 0, 0, 1.0)
            buf.set_deep_value(x, y, 0, 1, 0, 1.0)
    assert buf.write(str(deep)), buf.geterror()
    assert_one_line(cli("bake", deep, "-o", tmp_path / "out", "-q"), 1, "deep")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------
# Hostile file names and OpenImageIO error messages
# --------------------------------------------------------------------------

def _every_reader(src: Path, out: Path) -> dict:
    """{command: argv} of every command that reads ``src`` (directly, or as the source of a scene
    beside it), writing into ``out`` (made here, holding the second layer ``out/other.png``)."""
    out.mkdir(exist_ok=True)
    other = height_png(out / "other.png", np.random.default_rng(4).random((16, 16)))
    scene = src.parent / "scene.toml"
    scene.write_text('[scene]\nname = "s"\ntargets = ["exr"]\n[materials.m]\n'
                     f'layers = [{{ source = {json.dumps(src.name)} }}]\n')
    return {"bake": ("bake", src, "-o", out / "b", "-q"),
            "info": ("info", src),
            "mix": ("mix", src, other, "-o", out / "m", "-q"),
            "combine": ("combine", src, other, "--weights", "1,1", "-o", out / "c", "-q"),
            "preview": ("preview", src, "-o", out / "p.png", "-q", "--width", "32", "--height", "16",
                        "--supersample", "1"),
            "report": ("report", src, "-q", "--gpu-timing", "off"),
            "plan": ("plan", scene),
            "build": ("build", scene, "-o", out / "s", "-q"),
            "check --scene": ("check", out, "--scene", scene)}


def test_an_error_message_that_is_not_utf8_is_one_line(tmp_path):
    """An EXR whose OpenImageIO error message is not UTF-8: one line, exit 1, from every command
    that reads it (``check --scene``: 3, an unreadable scene), never a traceback.  A scene
    names the source whose header it cannot read."""
    bad = undecodable_error_exr(tmp_path / "bad.exr")
    for command, argv in _every_reader(bad, tmp_path / "out").items():
        in_scene = command in ("plan", "build", "check --scene")
        assert_one_line(run(*argv), 3 if command == "check --scene" else 1, "bad.exr",
                        "cannot read image header" if in_scene else "unreadable error message (not UTF-8)")


#: A file name byte that is not UTF-8, as Python names it (a surrogate escape).
NOT_UTF8 = os.fsdecode(b"\xff")
NOT_UTF8_LINE = "file name is not valid UTF-8; OpenImageIO cannot open it"


def test_an_input_name_that_is_not_utf8_is_one_line(tmp_path):
    """A source whose name (or directory) is not UTF-8, which OpenImageIO's binding cannot take:
    one line naming it (the byte shown as \\xff), exit 1, from every command that reads it."""
    folder = tmp_path / f"in{NOT_UTF8}"
    folder.mkdir()
    src = height_png(tmp_path / "h.png", np.random.default_rng(5).random((16, 16))).rename(folder / "h.png")
    out = tmp_path / "out"
    for command, argv in _every_reader(src, out).items():
        if command == "info":  # no image reader: info refuses the format itself
            continue
        assert_one_line(run(*argv), 3 if command == "check --scene" else 1, "in\\xff/h.png", NOT_UTF8_LINE)
    bad_name = folder / f"h{NOT_UTF8}.png"
    bad_name.write_bytes(src.read_bytes())
    assert_one_line(run("bake", bad_name, "-o", out / "b", "-q"), 1, "in\\xff/h\\xff.png", NOT_UTF8_LINE)
    assert [p.name for p in out.rglob("*")] == ["other.png"]


def test_an_output_name_that_is_not_utf8_is_one_line(tmp_path):
    """An output directory that is not UTF-8: the uncompressed bake writes it; ``check`` and
    ``info`` then report each EXR in one line (check: exit 1, never 3), and a compressed bake
    (written through OpenImageIO) is refused in one line, leaving nothing; a preview PNG (written
    by leanbake itself) is written."""
    src = height_png(tmp_path / "h.png", np.random.default_rng(6).random((16, 16)))
    out = tmp_path / f"out{NOT_UTF8}"
    assert run("bake", src, "-o", out, "-q").returncode == 0
    before = snapshot(out)
    p = run("check", out)
    assert p.returncode == 1 and "Traceback" not in p.stderr and not p.stderr.strip(), p.stderr
    assert sum(NOT_UTF8_LINE in line for line in p.stdout.splitlines()) == 2, p.stdout  # lean1, lean2 .exr
    assert_one_line(run("info", out / "h.lean1.exr"), 1, "out\\xff/h.lean1.exr", NOT_UTF8_LINE)
    assert_one_line(run("bake", src, "-o", out, "-q", "--height-scale", "2", "--exr-compression", "zip"),
                    1, NOT_UTF8_LINE)
    assert snapshot(out) == before and temps(out) == []
    png = tmp_path / f"p{NOT_UTF8}.png"
    p = run("preview", src, "-o", png, "-q", "--width", "32", "--height", "16", "--supersample", "1")
    assert p.returncode == 0 and not p.stderr, p.stderr
    assert png.read_bytes().startswith(b"\x89PNG") and temps(tmp_path) == []


def test_a_mixture_builds_into_an_output_directory_that_is_not_utf8(tmp_path):
    """A scene with a mixture, built for a DDS target into ``out\\xff``: the mixture job reads its
    layers' sources through their manifests there (``out\\xff/godot/../a.png``), a name
    OpenImageIO cannot take, by the same file's resolved name. The build succeeds and checks
    clean; the plain bake of each layer is byte-identical to one in a UTF-8 directory."""
    rng = np.random.default_rng(8)
    for n in ("a", "b"):
        height_png(tmp_path / f"{n}.png", rng.random((16, 16)))
    scene = tmp_path / "scene.toml"
    scene.write_text('[scene]\nname = "s"\ntargets = ["godot"]\n[materials.w]\nruntime_weights = true\n'
                     'layers = [{ source = "a.png", height_scale = 4 }, { source = "b.png", height_scale = 2 }]\n')
    out, plain = tmp_path / f"out{NOT_UTF8}", tmp_path / "plain"
    for d in (out, plain):
        p = run("build", scene, "-o", d, "-q")
        assert p.returncode == 0 and not p.stderr, p.stderr
    assert run("check", out, "--scene", scene).returncode == 0
    assert {f for f in snapshot(out) if f.endswith(".mix.dds")} == {"godot/w.mix.dds"}
    assert snapshot(out)["godot/w_a.lean1.dds"] == snapshot(plain)["godot/w_a.lean1.dds"]


# --------------------------------------------------------------------------
# Atomic, confined outputs; scene rules
# --------------------------------------------------------------------------

def test_refused_mix_leaves_earlier_outputs_untouched(tmp_path):
    """bake g.png, then a mix that must be refused (two different layers named g): exit 1, and
    every earlier output is byte-identical (nothing was written before the refusal)."""
    g = height_png(tmp_path / "g.png", np.random.default_rng(2).random((16, 16)))
    out = tmp_path / "out"
    assert cli("bake", g, "-o", out, "-q").returncode == 0
    before = snapshot(out)
    p = cli("mix", g, g, "--height-scale-a", "4", "--height-scale-b", "2", "-o", out, "-q")
    assert_one_line(p, 1, "both be baked as g")
    assert snapshot(out) == before and temps(out) == []


def test_failed_commands_create_no_output_directory(tmp_path):
    """A failed bake, mix, combine or build (bad input or scene, or a failure once OUTDIR is locked)
    leaves no new directory behind."""
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    good = height_png(tmp_path / "g.png", np.random.default_rng(4).random((8, 8)))
    scene = tmp_path / "scene.toml"
    scene.write_text('[materials.m]\nlayers = [{ source = "missing.png" }]\n')
    for args in (["bake", bad], ["mix", good, bad], ["combine", good, bad, "--weights", "1,1"],
                 ["build", scene], ["bake", good, "--height-scale", "1e6"],
                 ["build", failing_scene(tmp_path), "-j", 1]):
        out = tmp_path / "new" / "deeper" / "out"
        p = cli(*args, "-o", out)
        assert p.returncode == 1, (args, p.stderr)
        assert not (tmp_path / "new").exists(), args


def failing_scene(tmp_path: Path) -> Path:
    """A scene whose one material fails in its job (every texel too steep), after OUTDIR is
    locked: written to ``TARGET/sub/rock`` for the targets exr and godot (two jobs)."""
    height_png(tmp_path / "steep.png", np.random.default_rng(5).random((16, 16)))
    scene = tmp_path / "fail.toml"
    scene.write_text('[scene]\nname = "f"\ntargets = ["exr", "godot"]\n[materials.rock]\noutput = "sub/rock"\n'
                     'layers = [{ source = "steep.png", height_scale = 1e6 }]\n')
    return scene


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_failed_build_removes_the_empty_directories_it_made(tmp_path, jobs):
    """A build whose job fails removes the target directories its jobs made (made in a worker
    with -j 2) and a new OUTDIR with its new parents; directories that were there before stay,
    empty or not, and so does an OUTDIR that was there."""
    scene = failing_scene(tmp_path)
    p = run("build", scene, "-o", tmp_path / "new" / "deeper" / "out", "-j", jobs, "-q")
    assert_one_line(p, 1, "clamped")
    assert not (tmp_path / "new").exists()

    out = tmp_path / "out"
    (out / "godot" / "keep").mkdir(parents=True)  # an empty target directory, not this build's
    p = run("build", scene, "-o", out, "-j", jobs, "-q")
    assert_one_line(p, 1, "clamped")
    assert sorted(f.relative_to(out).as_posix() for f in out.rglob("*")) == [fileio.LOCK_NAME, "godot", "godot/keep"]


def test_new_directories_are_removed_only_when_empty_and_never_through_a_symlink(tmp_path):
    """NewDirectories removes on failure only the noted directories that were missing when noted and
    are empty; a directory swapped for a symlink (or beneath one) is left, and so is what it points to."""
    out, victim = tmp_path / "out", tmp_path / "victim"
    (out / "old").mkdir(parents=True)
    (victim / "b").mkdir(parents=True)
    with pytest.raises(RuntimeError), fileio.NewDirectories(out) as new_dirs:
        new_dirs.note(["old", "a/b", "c/d", "e", "."])
        for d in ("a/b", "c/d", "e"):
            (out / d).mkdir(parents=True)
        (out / "c" / "d" / "f.txt").write_text("kept")
        (out / "e").rmdir()
        (out / "e").symlink_to(victim, target_is_directory=True)
        os.rename(out / "a", tmp_path / "a_moved")
        (out / "a").symlink_to(victim, target_is_directory=True)
        raise RuntimeError("the run failed")
    assert sorted(f.relative_to(out).as_posix() for f in out.rglob("*")) == ["a", "c", "c/d", "c/d/f.txt", "e",
                                                                             "old"]
    assert (out / "a").is_symlink() and (out / "e").is_symlink() and (victim / "b").is_dir()
    with fileio.NewDirectories(out) as new_dirs:  # a run that succeeds removes nothing
        new_dirs.note(["g"])
        (out / "g").mkdir()
    assert (out / "g").is_dir()


def test_relative_motion_with_three_layers_builds_every_layer(tmp_path):
    """relative_motion with three layers: three per-layer LEAN pairs, no mixture; runtime
    weights (a mixture) still need exactly two layers."""
    rng = np.random.default_rng(8)
    for n in ("x", "y", "z"):
        height_png(tmp_path / f"{n}.png", rng.random((8, 8)))
    layers = ", ".join(f'{{ source = "{n}.png" }}' for n in ("x", "y", "z"))
    scene = tmp_path / "scene.toml"
    scene.write_text(f'[scene]\ntargets = ["exr"]\n[materials.m]\nrelative_motion = true\nlayers = [{layers}]\n')
    out = tmp_path / "out"
    p = cli("build", scene, "-o", out, "-j", 1, "-q")
    assert p.returncode == 0, p.stderr
    assert sorted(q.name for q in (out / "exr").glob("*.lean.json")) == ["m_x.lean.json", "m_y.lean.json",
                                                                       "m_z.lean.json"]
    assert not list(out.rglob("*.mix*"))
    scene.write_text(scene.read_text().replace("relative_motion", "runtime_weights"))
    assert_one_line(cli("build", scene, "-o", out, "-q"), 1, "exactly two layers")


def test_invalid_toml_names_file_line_and_column(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text('[scene]\nname = "s"\ntargets = [exr]\n')
    line = assert_one_line(cli("plan", scene), 1)
    assert re.search(r"scene\.toml:3:\d+: invalid TOML: ", line), line
    scene.write_text('[scene]\nname = "s')
    line = assert_one_line(cli("plan", scene), 1)
    assert re.search(r"scene\.toml:2:\d+: invalid TOML: ", line), line


@pytest.mark.parametrize("name", ["../x", "ABSOLUTE", "sub/x", "a\\b", ".hidden"])
def test_bake_name_must_be_a_base_name(tmp_path, name):
    """--name with a separator, '..' or an absolute path: exit 2, one line, nothing written."""
    if name == "ABSOLUTE":
        name = str(tmp_path / "abs" / "x")
    g = height_png(tmp_path / "g.png", np.random.default_rng(9).random((8, 8)))
    out = tmp_path / "o"
    p = cli("bake", g, "-o", out, "--name", name, "-q")
    assert_one_line(p, 2, "--name")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["g.png"]  # nothing written, in -o or outside
    assert_one_line(cli("mix", g, g, "-o", out, "--name-a", name, "-q"), 2, "--name-a")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["g.png"]


def small_height(tmp_path: Path, name: str = "h.png") -> Path:
    return height_png(tmp_path / name, np.random.default_rng(3).random((16, 16)))


def test_a_target_no_file_may_replace_fails_before_anything_is_renamed(tmp_path):
    """A directory where a texture goes: the re-bake fails in one line, every earlier output is
    as it was (not some new, some old) and no temporary file is left."""
    src = small_height(tmp_path)
    out = tmp_path / "out"
    assert cli("bake", src, "-o", out, "-q").returncode == 0
    (out / "h.lean2.dds").unlink()
    (out / "h.lean2.dds").mkdir()
    before = snapshot(out)
    p = cli("bake", src, "-o", out, "-q", "--height-scale", "3")
    assert_one_line(p, 1, "h.lean2.dds", "is a directory, not a regular file; not replaced")
    assert snapshot(out) == before and temps(out) == []


def test_a_fifo_or_device_as_an_output_is_not_replaced(tmp_path):
    src = small_height(tmp_path)
    out = tmp_path / "out"
    assert cli("bake", src, "-o", out, "-q").returncode == 0
    fifo = tmp_path / "f.glsl"
    os.mkfifo(fifo)
    p = run("shader", out / "h.lean.json", "--lang", "glsl", "-o", fifo)
    assert_one_line(p, 1, "is a FIFO (named pipe), not a regular file; not replaced")
    assert fifo.is_fifo() and temps(tmp_path) == []


@pytest.mark.parametrize("case", ["own texture", "source", "shader over its manifest", "shader over a texture"])
def test_an_output_option_naming_an_input_or_another_output_fails_first(tmp_path, case):
    """--precision-map or shader -o naming the source, the manifest or a texture of the run: one
    line, nothing replaced (the input's bytes are kept)."""
    src = small_height(tmp_path)
    out = tmp_path / "out"
    exr_src = tmp_path / "h.exr"
    oiio.ImageBuf(np.random.default_rng(4).random((16, 16, 1)).astype(np.float32)).write(str(exr_src))
    if case == "own texture":
        args, victim, why = ("bake", src, "-o", out, "--precision-map", out / "h.lean1.exr"), None, "named twice"
    elif case == "source":
        args, victim, why = ("bake", exr_src, "-o", out, "--precision-map", exr_src), exr_src, "an input of this run"
    else:
        assert cli("bake", src, "-o", out, "-q").returncode == 0
        victim = out / ("h.lean.json" if case == "shader over its manifest" else "h.lean1.exr")
        args, why = ("shader", out / "h.lean.json", "--lang", "glsl", "-o", victim), "an input of this run"
    before = {victim: victim.read_bytes()} if victim is not None else {}
    p = cli(*args, "-q") if args[0] == "bake" else cli(*args)
    assert_one_line(p, 1, why)
    assert all(v.read_bytes() == b for v, b in before.items())
    assert temps(tmp_path) == []
    if case == "own texture":
        assert not out.exists()  # failed before the directory was made


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGTERM], ids=["sighup", "sigterm"])
def test_an_interrupted_bake_exits_130_and_leaves_no_temporary_file(tmp_path, held, sig):
    """A bake held with its textures staged, then SIGHUP (its terminal closed) or SIGTERM: one
    line, exit 130, the staged files removed."""
    env, pids = held
    src = small_height(tmp_path)
    out = tmp_path / "out"
    proc = start_bake(src, out, env)
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 1 and len(temps(out)) >= 2, "the bake to stage textures")
        os.kill(proc.pid, sig)
        _, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert_interrupted(proc, err, out)


def test_a_run_with_stderr_closed_works_and_writes_nothing_into_its_outputs(tmp_path):
    """``2>&-``: the bake runs (exit 0, its JSON result on stdout, the outputs checked clean); the
    descriptor is held by /dev/null, so no output file took its number."""
    src = small_height(tmp_path)
    out = tmp_path / "out"
    cmd = f'exec "$0" -m leanbake bake "$1" -o "$2" --json 2>&-'
    p = subprocess.run(["bash", "-c", cmd, sys.executable, str(src), str(out)], capture_output=True,
                       text=True, timeout=TIMEOUT)
    assert p.returncode == 0, p.stdout
    assert json.loads(p.stdout)["ok"] is True
    assert run("check", out).returncode == 0


def test_a_reader_that_stops_reading_stdout_is_one_line_and_exit_1(tmp_path):
    """``leanbake bake --json | true``: stdout is a pipe nobody reads. The JSON result cannot be
    printed: one (JSON) line on stderr, exit 1, and the outputs, committed before it, complete."""
    src = small_height(tmp_path)
    out = tmp_path / "out"
    r, w = os.pipe()
    os.close(r)  # the reader is gone before anything is written
    try:
        p = subprocess.run([sys.executable, "-m", "leanbake", "bake", src, "-o", out, "--json", "-q"],
                           stdout=w, stderr=subprocess.PIPE, text=True, timeout=TIMEOUT)
    finally:
        os.close(w)
    assert p.returncode == 1, p.stderr
    assert p.stderr.splitlines() == [json.dumps({"error": f"standard output or error is a closed pipe: {WHOLE}"})]
    assert run("check", out).returncode == 0


def test_a_closed_pipe_is_told_from_open_ones_on_stdout_and_stderr(tmp_path):
    """std_pipe_closed() is true only while stdout or stderr is a pipe without a reader: a broken
    pipe elsewhere (a worker's connection) keeps its own message."""
    code = ("import sys; from pathlib import Path; from leanbake.cli.util import std_pipe_closed\n"
            "Path(sys.argv[1]).write_text(str(std_pipe_closed()))")
    answer = tmp_path / "answer"

    def ask(stdout, stderr) -> str:
        subprocess.run([sys.executable, "-c", code, answer], stdout=stdout, stderr=stderr, timeout=TIMEOUT,
                       check=True)
        return answer.read_text()

    broken_r, broken_w = os.pipe()
    os.close(broken_r)
    try:
        assert ask(broken_w, subprocess.DEVNULL) == "True"
        assert ask(subprocess.DEVNULL, broken_w) == "True"
    finally:
        os.close(broken_w)
    assert ask(subprocess.PIPE, subprocess.PIPE) == "False"
    with open(tmp_path / "log", "w") as f:
        assert ask(f, subprocess.DEVNULL) == "False"


WHOLE = "the rest of the report was not printed (outputs are written only whole: each is complete or untouched)"


def test_a_closed_stdout_fails_a_command_with_a_report_and_not_one_without(tmp_path):
    """``>&-``: the JSON result cannot be printed, so the bake, its outputs committed, says so in
    one line and exits 1, as writing to a closed descriptor does in any Unix tool; the same bake
    with no report to print (no ``--json``) succeeds."""
    src = small_height(tmp_path)

    def bake_closed(out, *extra):
        cmd = 'exec "$0" -m leanbake bake "$1" -o "$2" -q "${@:3}" >&-'
        return subprocess.run(["bash", "-c", cmd, sys.executable, str(src), str(out), *extra],
                              capture_output=True, text=True, timeout=TIMEOUT)

    p = bake_closed(tmp_path / "json", "--json")
    assert p.returncode == 1, p.stderr
    assert p.stderr.splitlines() == [json.dumps({"error": f"standard output is closed: {WHOLE}"})], p.stderr
    assert run("check", tmp_path / "json").returncode == 0
    p = bake_closed(tmp_path / "plain")
    assert (p.returncode, p.stderr) == (0, "")
    assert run("check", tmp_path / "plain").returncode == 0


@pytest.mark.parametrize("args", [["--help"], ["bake", "--help"], ["build", "--help"], ["--version"]],
                         ids=["help", "bake-help", "lazy-command-help", "version"])
@pytest.mark.parametrize("stdout", ["closed pipe", "closed"])
def test_help_that_stdout_refuses_is_one_line_and_exit_1(args, stdout):
    """``leanbake --help | head -c0`` or ``>&-``: click alone exits 1 without a word; the
    command line says what was lost."""
    if stdout == "closed":
        p = subprocess.run(["bash", "-c", 'exec "$0" -m leanbake "$@" >&-', sys.executable, *args],
                           capture_output=True, text=True, timeout=TIMEOUT)
        expected = f"leanbake: error: standard output is closed: {WHOLE}"
    else:
        r, w = os.pipe()
        os.close(r)
        try:
            p = subprocess.run([sys.executable, "-m", "leanbake", *args], stdout=w, stderr=subprocess.PIPE,
                               text=True, timeout=TIMEOUT)
        finally:
            os.close(w)
        expected = f"leanbake: error: standard output or error is a closed pipe: {WHOLE}"
    assert p.returncode == 1, p.stderr
    assert p.stderr.splitlines() == [expected]


def test_a_json_run_fails_in_json_on_both_streams(tmp_path):
    """``--json``: a failure's stderr line is a JSON object like every other stderr line of
    the run, with the same message as the ``{"ok": false}`` result on stdout."""
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    p = run("bake", bad, "-o", tmp_path / "out", "--json")
    assert p.returncode == 1, p.stderr
    lines = [json.loads(line) for line in p.stderr.splitlines()]  # every line JSON
    result = json.loads(p.stdout)
    assert result["ok"] is False and "bad.png" in result["error"]
    assert lines[-1] == {"error": result["error"]}
    assert all("error" not in line for line in lines[:-1])


@pytest.mark.parametrize("args", [["bake", "SRC", "-o", "OUT", "--name", "a/b"],
                                  ["bake", "SRC", "SRC", "-o", "OUT", "--name", "n"],
                                  ["bake", "SRC", "-o", "OUT", "--precision", "texel:p5"],
                                  ["check", "SRC", "--scene", "SRC"]],
                         ids=["bad-name", "name-of-two", "bad-precision", "scene-of-a-file"])
@pytest.mark.parametrize("as_json", [False, True], ids=["plain", "json"])
def test_a_usage_error_found_by_a_command_is_one_line_exit_2_in_json_with_json(tmp_path, args, as_json):
    """Usage errors a command finds in its own body (not click's parser) are one line naming the
    command's help, exit 2, and with ``--json`` (given first) a JSON line and result."""
    src = small_height(tmp_path)
    argv = [str(src) if a == "SRC" else str(tmp_path / "out") if a == "OUT" else a for a in args]
    p = run(argv[0], *(["--json"] if as_json else []), *argv[1:])
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.splitlines()
    if as_json:
        result = json.loads(p.stdout)
        assert result["ok"] is False and json.loads(line) == {"error": result["error"]}
        line = result["error"]
    else:
        assert p.stdout == "" and line.startswith("leanbake: error: ")
    assert line.endswith(f" leanbake {argv[0]} --help)")  # python -m leanbake, as run here
    assert not (tmp_path / "out").exists()


def _stdout_closed() -> None:
    """In a child before exec: as from a terminal, then descriptor 1 closed (``>&-``)."""
    as_from_a_terminal()
    os.close(1)


@pytest.mark.parametrize("stdout", ["open", "closed"])
def test_an_interrupted_json_bake_says_so_in_json(tmp_path, held, stdout):
    """``--json`` and SIGTERM while textures are staged: stderr's one line is JSON, stdout the
    ``{"ok": false, "error": ...}`` result with the same message, exit 130, no temporary file."""
    env, pids = held
    src = small_height(tmp_path)
    out = tmp_path / "out"
    proc = start_bake(src, out, env, "--json", **({"preexec_fn": _stdout_closed} if stdout == "closed" else {}))
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 1 and len(temps(out)) >= 2, "the bake to stage textures")
        os.kill(proc.pid, signal.SIGTERM)
        result, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert proc.returncode == 130, err
    assert err.splitlines() == [json.dumps({"error": "interrupted; earlier outputs are untouched"})]
    if stdout == "open":
        assert json.loads(result) == {"ok": False, "error": "interrupted; earlier outputs are untouched"}
    else:  # the line is all there is: a closed stdout costs the result, not the line
        assert result == ""
    assert temps(out) == []


def test_signals_held_still_holds_after_a_held_interrupt_was_delivered():
    """A signal held by one block is delivered when it ends (KeyboardInterrupt there), and the
    next block holds again: unwinding an interrupt (removing staged files, stopping workers)
    cannot itself be cut short."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        for _ in range(2):
            reached_end = False
            with pytest.raises(KeyboardInterrupt):
                with fileio.signals_held():
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.05)
                    reached_end = True  # held: the block ran to its end
            assert reached_end and fileio._held_depth == 0
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_signal_the_caller_ignores_stays_ignored(tmp_path, held):
    """Started with SIGHUP ignored (``nohup``): a SIGHUP during the bake changes nothing, and the
    bake ends normally."""
    env, pids = held
    env = dict(env, LEANBAKE_TEST_HOLD_SECONDS="2")
    src = small_height(tmp_path)
    out = tmp_path / "out"
    def as_from_nohup():
        as_from_a_terminal()
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    proc = start_bake(src, out, env, preexec_fn=as_from_nohup)
    try:
        wait_for(lambda: len(list(pids.iterdir())) >= 1, "the bake to stage its textures")
        os.kill(proc.pid, signal.SIGHUP)
        _, err = finish(proc, timeout=30)
    finally:
        kill_group(proc)
    assert proc.returncode == 0 and err == "", err
    assert (out / "h.lean.json").is_file() and temps(out) == []
