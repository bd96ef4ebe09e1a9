"""The per-process thread budget: parallel jobs share the cores, and the budget never changes bytes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import OpenImageIO as oiio
import pytest

from conftest import height_png
from leanbake import workers


def _budget_seen() -> tuple[int, int, int, str | None]:
    """In a worker: its budget, OpenImageIO's two thread attributes and the environment variable."""
    return (workers.thread_budget(), oiio.get_int_attribute("threads"), oiio.get_int_attribute("exr_threads"),
            os.environ.get(workers.THREADS_ENV))


@pytest.mark.parametrize("size", [1, 2, 3])
def test_pool_workers_get_a_fair_share_of_the_cores(size, monkeypatch):
    monkeypatch.delenv(workers.THREADS_ENV, raising=False)
    cores = len(os.sched_getaffinity(0))
    share = max(1, cores // size)
    with workers.WorkerPool(size) as pool:
        seen = pool.run([(f"job{i}", _budget_seen, ()) for i in range(size)])
    assert set(seen.values()) == {(share, share, share, str(share))}


def test_pool_budget_divides_the_callers_budget(monkeypatch):
    monkeypatch.setenv(workers.THREADS_ENV, "6")
    assert workers.share_of_cores(2) == 3 and workers.share_of_cores(4) == 1 and workers.share_of_cores(12) == 1
    with workers.WorkerPool(1) as pool:
        assert pool.run([("j", _budget_seen, ())])["j"][:3] == (6, 6, 6)


def _loaded(module: str) -> bool:
    """In a worker: whether ``module`` is imported."""
    return module in sys.modules


def test_pool_workers_import_their_preload_before_the_first_call():
    with workers.WorkerPool(1, preload=("colorsys",)) as pool:
        assert pool.run([("j", _loaded, ("colorsys",))]) == {"j": True}
    with workers.WorkerPool(1) as pool:  # the control: nothing else imports it
        assert pool.run([("j", _loaded, ("colorsys",))]) == {"j": False}


def test_closed_pool_workers_exit_by_themselves_and_terminate_stops_them_now():
    with workers.WorkerPool(2) as pool:
        assert pool.run([("a", _loaded, ("os",)), ("b", _loaded, ("os",))]) == {"a": True, "b": True}
        pool.close()
        for w in pool.workers:
            w.proc.join(60)
        assert [w.proc.exitcode for w in pool.workers] == [0, 0]
    with workers.WorkerPool(2, preload=("leanbake.scene.build",)) as pool:
        pool.terminate()  # perhaps still starting, or mid-import: stopped, and waited for
        assert not any(w.proc.is_alive() for w in pool.workers)
        # 130: stopped by its SIGTERM handler; -15: ended by SIGTERM before it had installed one
        # (before any job, so nothing to clean up); never a traceback's 1
        assert {w.proc.exitcode for w in pool.workers} <= {130, -signal.SIGTERM}


@pytest.mark.parametrize("value", ["", "0", "-2", "many"])
def test_unusable_budget_variable_means_every_core(value, monkeypatch):
    monkeypatch.setenv(workers.THREADS_ENV, value)
    assert workers.thread_budget() == len(os.sched_getaffinity(0))


def test_budget_of_one_runs_inline_in_the_calling_thread(monkeypatch):
    monkeypatch.setenv(workers.THREADS_ENV, "1")
    with workers.thread_pool() as pool:
        assert pool.submit(threading.get_ident).result() == threading.get_ident()
        assert list(pool.map(lambda x: x * x, range(4))) == [0, 1, 4, 9]
        with pytest.raises(ZeroDivisionError):  # raised by result(), as from a thread pool
            pool.submit(lambda: 1 / 0).result()
    monkeypatch.setenv(workers.THREADS_ENV, "2")
    with workers.thread_pool() as pool:
        assert pool.submit(threading.get_ident).result() != threading.get_ident()


def test_thread_budget_never_changes_the_bytes(tmp_path, rng):
    """The same bake with budgets 1 (inline) and 3 (three sink threads): identical files.
    1100 x 1024 texels: more than one band of the banded pipeline."""
    src = height_png(tmp_path / "h.png", rng.random((1100, 1024)))
    outs = {}
    for n in ("1", "3"):
        out = tmp_path / f"t{n}"
        p = subprocess.run([sys.executable, "-m", "leanbake", "bake", str(src), "-o", str(out), "-q"],
                           capture_output=True, text=True, timeout=300,
                           env={**os.environ, workers.THREADS_ENV: n})
        assert p.returncode == 0, p.stderr
        outs[n] = {f.name: f.read_bytes() for f in sorted(out.iterdir())}
    assert len(outs["1"]) >= 5 and outs["1"] == outs["3"]


@pytest.mark.parametrize("threads", ["1", "2", "3"])
def test_serial_chains_keep_each_chains_order_and_share_the_pool(threads, monkeypatch):
    """Calls of one chain run one at a time in the order submitted; calls of different chains
    overlap on a pool of several threads (no barrier between rounds); with a budget of 1 every
    call runs at once, inline."""
    import time as _time
    monkeypatch.setenv(workers.THREADS_ENV, threads)
    log, lock = [], threading.Lock()
    active = {"now": 0, "most": 0}

    def call(chain, k):
        with lock:
            active["now"] += 1
            active["most"] = max(active["most"], active["now"])
            log.append((chain, k, "start"))
        _time.sleep(0.005 * (1 + (chain + k) % 3))
        with lock:
            active["now"] -= 1
            log.append((chain, k, "end"))
        return chain, k

    with workers.thread_pool() as pool:
        chains = [workers.SerialChain(pool, call) for _ in range(3)]
        futures = [[c.submit(i, k) for i, c in enumerate(chains)] for k in range(6)]
        assert [[f.result() for f in row] for row in futures] == [[(i, k) for i in range(3)] for k in range(6)]
    for i in range(3):
        events = [(k, what) for c, k, what in log if c == i]
        assert events == [(k, what) for k in range(6) for what in ("start", "end")]  # one at a time, in order
    assert active["most"] == min(int(threads), 3)


def test_a_failed_call_fails_the_later_calls_of_its_chain_and_stop_skips_the_rest(monkeypatch):
    """After a call raises, the chain's later calls fail with that exception without running;
    stop() makes calls not yet started fail with ChainStopped; other chains go on."""
    monkeypatch.setenv(workers.THREADS_ENV, "2")
    ran = []

    def call(k):
        ran.append(k)
        if k == 1:
            raise ValueError("bad band")
        return k

    with workers.thread_pool() as pool:
        chain, other = workers.SerialChain(pool, call), workers.SerialChain(pool, lambda k: k)
        futures = [chain.submit(k) for k in range(4)]
        assert other.submit(7).result() == 7
        assert futures[0].result() == 0
        for f in futures[1:]:
            with pytest.raises(ValueError, match="bad band"):
                f.result()
    assert ran == [0, 1]
    with workers.thread_pool() as pool:
        gate = threading.Event()
        chain = workers.SerialChain(pool, lambda k: gate.wait(5) and k)
        first, second = chain.submit(0), chain.submit(1)
        chain.stop()
        gate.set()
        assert first.result() == 0
        with pytest.raises(workers.ChainStopped):
            second.result()


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_helping_pool_computes_on_its_threads_and_the_waiting_caller(threads):
    """A HelpingPool of N threads has N - 1 pool threads; the caller runs queued calls while it
    waits, so calls run on N threads in all (the caller among them), never more at once."""
    import time as _time
    lock, seen, active = threading.Lock(), set(), {"now": 0, "most": 0}

    def call(k):
        with lock:
            seen.add(threading.get_ident())
            active["now"] += 1
            active["most"] = max(active["most"], active["now"])
        _time.sleep(0.01)
        with lock:
            active["now"] -= 1
        return k

    with workers.HelpingPool(threads) as pool:
        futures = [pool.submit(call, k) for k in range(24)]
        pool.wait(futures)
        assert [f.result() for f in futures] == list(range(24))
    assert len(seen) == threads and threading.get_ident() in seen
    assert active["most"] == threads


def test_helping_pool_shutdown_cancels_waiting_calls_and_chains_end_quietly(capsys):
    """Leaving the pool cancels calls not yet started: a SerialChain's later calls then fail with
    ChainStopped (no callback errors on stderr), and the pool threads are joined."""
    gate, started = threading.Event(), threading.Event()

    def held(k):
        started.set()
        return gate.wait(5) and k

    with workers.HelpingPool(2) as pool:
        chain = workers.SerialChain(pool, held)
        first = chain.submit(0)
        assert started.wait(5)    # running on the pool thread
        blocked = [pool.submit(lambda: 1) for _ in range(3)]   # behind the running call
        later = chain.submit(1)
        pool.shutdown(wait=False)
        gate.set()
    assert first.result() == 0
    assert all(f.cancelled() for f in blocked)
    with pytest.raises(workers.ChainStopped):
        later.result(timeout=5)
    assert capsys.readouterr().err == ""
    assert not any(t.name.startswith("leanbake-pool") for t in threading.enumerate())


def test_an_interrupt_in_a_call_the_caller_runs_reaches_the_caller():
    """KeyboardInterrupt raised in a call the waiting caller runs goes on to the caller (an
    interrupted bake stops), and the call's future holds it."""
    def interrupted():
        raise KeyboardInterrupt

    with workers.HelpingPool(1) as pool:
        fut = pool.submit(interrupted)
        with pytest.raises(KeyboardInterrupt):
            pool.wait([fut])
    assert isinstance(fut.exception(), KeyboardInterrupt)


_THREADS_AT_EXIT = """
import atexit, os, sys
atexit.register(lambda: print(len(os.listdir('/proc/self/task')), file=sys.stderr))
sys.argv = ['leanbake', '--version']
from leanbake.__main__ import run
run()
"""


def _threads_with_numpy() -> int:
    """In a worker: its threads once numpy is loaded."""
    import numpy  # noqa: F401 - loaded already by the worker's start-up

    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
@pytest.mark.parametrize("setting, threads", [(None, 1), ("2", 2)])
def test_pool_workers_load_numpy_without_blas_helper_threads_unless_told(setting, threads, monkeypatch):
    monkeypatch.delenv(workers.BLAS_THREADS_ENV, raising=False)
    if setting is not None:
        monkeypatch.setenv(workers.BLAS_THREADS_ENV, setting)
    with workers.WorkerPool(1, threads=1) as pool:  # a budget of 1: OpenImageIO starts no pool thread
        assert pool.run([("j", _threads_with_numpy, ())]) == {"j": threads}


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
@pytest.mark.parametrize("setting, threads", [(None, 1), ("2", 2)])
def test_the_command_starts_numpy_without_blas_helper_threads_unless_told(setting, threads):
    """The command's process has no OpenBLAS helper thread (they busy-wait, taking CPU from the
    bake's threads), unless OPENBLAS_NUM_THREADS asks for them: with 2 it has one (2 in all)."""
    env = {k: v for k, v in os.environ.items() if k != workers.BLAS_THREADS_ENV}
    if setting is not None:
        env[workers.BLAS_THREADS_ENV] = setting
    done = subprocess.run([sys.executable, "-c", _THREADS_AT_EXIT], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert int(done.stderr.split()[-1]) == threads


_EXIT_PROBE = """
import atexit, sys, threading, time
class Teardown:
    def __del__(self):  # runs in the interpreter's teardown of __main__
        sys.stderr.write("module teardown\\n")
probe = Teardown()
atexit.register(lambda: sys.stderr.write("atexit ran\\n"))
if sys.argv[1] == "--thread":  # a non-daemon thread still running when the command ends
    del sys.argv[1]
    threading.Thread(target=lambda: (time.sleep(0.5), sys.stderr.write("thread done\\n"))).start()
sys.argv = ['leanbake', *sys.argv[1:]]
from leanbake.__main__ import run
run()
"""


@pytest.mark.parametrize("args, status, out", [
    (["--version"], 0, "leanbake, version"),
    (["bake", "/nonexistent/rock.png", "-o", "/nonexistent/out", "--quiet"], 1, ""),
    (["bake", "--no-such-option"], 2, ""),
])
def test_the_command_exits_with_its_status_after_atexit_handlers_without_module_teardown(args, status, out):
    """The command's process ends without freeing every module's objects (numpy's, OpenImageIO's,
    click's), but keeps what a normal exit does first: its status, its atexit handlers, and
    stdout (a pipe here, so buffered) flushed."""
    done = subprocess.run([sys.executable, "-c", _EXIT_PROBE, *args], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == status, done.stderr
    assert done.stdout.startswith(out)
    assert "atexit ran" in done.stderr
    assert "module teardown" not in done.stderr
    if status:
        assert [line for line in done.stderr.splitlines() if line.startswith("leanbake: error:")] != []


def test_the_command_takes_the_normal_exit_while_a_non_daemon_thread_runs():
    """A non-daemon thread still running is waited for, as a normal exit does, before atexit."""
    done = subprocess.run([sys.executable, "-c", _EXIT_PROBE, "--thread", "--version"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines()[:2] == ["thread done", "atexit ran"]
    assert done.stdout.startswith("leanbake, version")


def _ignored(pid: int) -> int:
    """The SigIgn mask of process ``pid`` (/proc/PID/status), as an int: bit s-1 for signal s."""
    line = next(x for x in open(f"/proc/{pid}/status") if x.startswith("SigIgn:"))
    return int(line.split()[1], 16)


def test_workers_ignore_the_terminals_signals_from_their_first_instant():
    """SIGINT and SIGHUP are ignored through exec, before the worker's interpreter has imported
    anything (a Ctrl-C to the process group during that start-up cannot raise there), and the
    parent's own handlers are as they were."""
    before = {s: signal.getsignal(s) for s in workers.TERMINAL_SIGNALS}
    pool = workers.WorkerPool(1, preload=())
    with pool:
        pid = pool.workers[0].proc.pid
        mask = _ignored(pid)  # read at once: the worker may not have reached its own code yet
        for s in workers.TERMINAL_SIGNALS:
            assert mask >> (s - 1) & 1, f"{signal.Signals(s).name} not ignored in the new worker"
        assert not mask >> (signal.SIGTERM - 1) & 1  # SIGTERM stops it
    assert {s: signal.getsignal(s) for s in workers.TERMINAL_SIGNALS} == before


SLOW_IMPORT = '''
import time
try:
    time.sleep(30)
except BaseException as e:  # as numpy's import does: whatever interrupts it becomes an ImportError
    raise ImportError("interrupted import") from e
'''


def test_a_worker_stopped_while_it_imports_exits_130_quietly(tmp_path, monkeypatch):
    """SIGTERM before the first job, during an import that wraps whatever interrupts it (numpy's
    does): the worker exits 130 and prints nothing, instead of a traceback from the import."""
    (tmp_path / "leanbake_slow_import.py").write_text(SLOW_IMPORT)
    monkeypatch.syspath_prepend(str(tmp_path))
    code = ("import sys, time; sys.path.insert(0, sys.argv[1])\n"
            "from leanbake import workers\n"
            "pool = workers.WorkerPool(1, preload=['leanbake_slow_import'])\n"
            "with pool:\n"
            "    time.sleep(3)\n"  # the worker is well inside the slow import
            "    w = pool.workers[0].proc\n"
            "    w.terminate(); w.join(20)\n"
            "    print(w.exitcode)\n"
            "    pool.terminate()\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.stdout.strip() == "130", (p.stdout, p.stderr)
    assert p.stderr == ""


SLOW_UNWIND = '''
import pathlib, time

def job(marker):
    try:
        time.sleep(30)
    finally:  # unwinding that takes a while, as removing staged files can
        time.sleep(1.0)
        pathlib.Path(marker).write_text("unwound")
'''


def test_a_second_sigterm_does_not_cut_a_workers_unwinding_short(tmp_path):
    """SIGTERM to the process group and then the parent's own SIGTERM: the worker unwinds its
    job to the end once, exits 130 and prints nothing."""
    (tmp_path / "leanbake_slow_unwind.py").write_text(SLOW_UNWIND)
    marker = tmp_path / "marker"
    code = ("import os, signal, sys, threading, time; sys.path.insert(0, sys.argv[1])\n"
            "from leanbake import workers\n"
            "import leanbake_slow_unwind as m\n"
            "pool = workers.WorkerPool(1, preload=['leanbake_slow_unwind'])\n"
            "with pool:\n"
            "    def run():\n"
            "        try:\n"
            "            pool.run([('j', m.job, (sys.argv[2],))])\n"
            "        except workers.WorkerDied:\n"  # the job's worker was stopped: expected here
            "            pass\n"
            "    t = threading.Thread(target=run, daemon=True)\n"
            "    t.start(); time.sleep(3)\n"
            "    w = pool.workers[0].proc\n"
            "    os.kill(w.pid, signal.SIGTERM); time.sleep(0.3); os.kill(w.pid, signal.SIGTERM)\n"
            # the pool's thread reaps the worker when it sees it end: wait for that thread, not
            # for the process alongside it (two threads reaping one child race: one gets None)
            "    t.join(20); w.join(20)\n"
            "    print(w.exitcode)\n"
            "    pool.terminate()\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(marker)], capture_output=True, text=True,
                       timeout=60)
    assert p.stdout.strip() == "130", (p.stdout, p.stderr)
    assert p.stderr == "" and marker.read_text() == "unwound"
