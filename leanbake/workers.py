"""Worker processes that end cleanly on every fault: interrupts, dead workers, a dead parent.

:class:`WorkerPool` runs calls in a few ``spawn``-ed worker processes, one
call per worker at a time, and knows which call each worker runs.  So:

* **A worker that dies mid-job** (the OOM killer's SIGKILL) ends the run with
  :class:`WorkerDied`, one line naming the job and the signal; the other
  workers are stopped (their jobs cancelled) before it is raised.
* **Ctrl-C / SIGTERM / SIGHUP.** Workers ignore SIGINT and SIGHUP from their first
  instant (:data:`TERMINAL_SIGNALS`: the parent owns the terminal's signals); the parent
  stops them with SIGTERM, on which a
  worker unwinds its job (an :class:`~leanbake.fileio.OutputSet` removes its
  temporary files) and exits with status 130 without a traceback.  Workers
  that do not end within :data:`STOP_SECONDS` are killed; a killed writer's
  temporary files are stale and the caller removes them
  (:func:`leanbake.fileio.remove_stale_temps`).  The stopping itself cannot
  be interrupted, so a second Ctrl-C cannot leave workers behind.
* **A dead parent.** Each worker asks the kernel for SIGTERM when its parent
  dies (``prctl(PR_SET_PDEATHSIG)``) and checks the parent is still the one
  that started it, so a SIGKILLed build never leaves workers holding its
  output pipes open.

**Thread budget.**  One bake uses threads of its own (the banded pipeline's
sink threads, OpenImageIO's and OpenEXR's pools).  N parallel jobs on C cores
must not each behave as if they had the machine, so every process has a
thread budget (:func:`thread_budget`): ``LEANBAKE_THREADS`` when set, else
the cores this process may run on.  A :class:`WorkerPool` of ``size`` workers
gives each ``max(1, cores // size)`` (:func:`share_of_cores`), set in the
worker before its first job by :func:`set_thread_budget`, which also sets
OpenImageIO's ``threads`` and ``exr_threads`` attributes.  With a budget of 1,
:func:`thread_pool` runs its calls inline: the job is one thread.
"""

from __future__ import annotations

import collections
import contextlib
import importlib
import os
import signal
import sys
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor

from leanbake.errors import LeanbakeError
from leanbake.fileio import HELD_SIGNALS, signals_held

#: Seconds stopped workers get to remove their temporary files before they are killed.
STOP_SECONDS = 10.0
PR_SET_PDEATHSIG = 1
#: Environment variable holding a process's thread budget (inherited by the processes it starts).
THREADS_ENV = "LEANBAKE_THREADS"
#: Environment variable read by numpy's OpenBLAS when it loads: its number of threads.
BLAS_THREADS_ENV = "OPENBLAS_NUM_THREADS"


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1.

    Returns
    -------
    int
        Cores.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def no_blas_threads() -> None:
    """Have numpy's OpenBLAS, once loaded, run without helper threads, unless :data:`BLAS_THREADS_ENV` is set.

    leanbake runs threads of its own and makes no BLAS calls, while OpenBLAS's
    helper threads busy-wait after they start: about 0.1 CPU s per process
    taken from the bake's threads (on 2 cores, a 2048² bake used 0.25 CPU s
    and 0.1-0.17 s of wall time less without them).  Effective only before
    numpy is first imported; processes started later inherit it.

    Returns
    -------
    None
    """
    os.environ.setdefault(BLAS_THREADS_ENV, "1")


def thread_budget() -> int:
    """Threads one job of this process may keep busy: ``LEANBAKE_THREADS``, else :func:`usable_cores`.

    Returns
    -------
    int
        At least 1 (an unreadable or non-positive ``LEANBAKE_THREADS`` counts as unset).
    """
    try:
        n = int(os.environ.get(THREADS_ENV, ""))
    except ValueError:
        n = 0
    return n if n >= 1 else usable_cores()


def share_of_cores(jobs: int) -> int:
    """The thread budget of each of ``jobs`` processes sharing this process's budget.

    Parameters
    ----------
    jobs : int
        Parallel jobs (>= 1).

    Returns
    -------
    int
        ``max(1, thread_budget() // jobs)``.
    """
    return max(1, thread_budget() // max(1, jobs))


def set_thread_budget(threads: int) -> None:
    """Make ``threads`` this process's budget: ``LEANBAKE_THREADS`` and OpenImageIO's thread pools.

    Parameters
    ----------
    threads : int
        Threads (>= 1).

    Returns
    -------
    None
    """
    threads = max(1, int(threads))
    os.environ[THREADS_ENV] = str(threads)
    import OpenImageIO as oiio  # here, so that importing this module stays cheap
    oiio.attribute("threads", threads)
    oiio.attribute("exr_threads", threads)


class _Inline(Executor):
    """An executor that runs each call at once, in the caller's thread (a budget of one thread)."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 - delivered by result(), as a thread pool would
            fut.set_exception(e)
        return fut


class SerialChain:
    """Calls of one function on a pool that run one at a time, in the order submitted.

    Each call starts as soon as the one before it has finished and a pool
    thread is free, so several chains share a pool without a barrier between
    rounds (the banded pipeline's sinks: each writes its file's rows in order,
    the sinks run side by side).  After a call fails, the later ones fail with
    the same exception without running; :meth:`stop`, or a pool shut down
    first, makes calls not yet started fail with :class:`ChainStopped`.

    Parameters
    ----------
    pool : concurrent.futures.Executor
        From :func:`thread_pool` (inline pools run each call at once) or :func:`helping_pool`.
    fn : callable
        Called with each submitted argument tuple.
    """

    def __init__(self, pool: Executor, fn) -> None:
        self.pool, self.fn, self.last, self.stopped = pool, fn, None, False

    def submit(self, *args) -> Future:
        """Queue ``fn(*args)`` after the calls submitted before.

        Returns
        -------
        concurrent.futures.Future
            Its result or exception.
        """
        out: Future = Future()

        def finish(f: Future) -> None:
            if f.cancelled():          # the pool shut down before it ran
                out.set_exception(ChainStopped())
            elif f.exception() is not None:
                out.set_exception(f.exception())
            else:
                out.set_result(f.result())

        def start(before: Future | None = None) -> None:
            if before is not None and before.exception() is not None:
                out.set_exception(before.exception())
                return
            if self.stopped:
                out.set_exception(ChainStopped())
                return
            try:
                running = self.pool.submit(self.fn, *args)
            except RuntimeError:   # the pool is shutting down
                out.set_exception(ChainStopped())
                return
            running.add_done_callback(finish)

        before, self.last = self.last, out
        if before is None:
            start()
        else:
            before.add_done_callback(start)
        return out

    def stop(self) -> None:
        """Calls not yet started fail with :class:`ChainStopped` instead of running.

        Returns
        -------
        None
        """
        self.stopped = True


class ChainStopped(Exception):
    """A :class:`SerialChain` call that did not run because the chain was stopped."""


class HelpingPool(Executor):
    """A thread pool whose caller is its last thread: ``threads - 1`` pool threads, and the
    caller runs queued calls while it waits (:meth:`wait`).

    So a loop that makes work and waits for it (the banded write pass: each band's values
    on the caller, the sinks on the pool) keeps exactly ``threads`` threads computing: one
    more would oversubscribe the cores, and on CPython a thread preempted while it holds
    the interpreter lock stalls the others.  With ``threads`` 1 every call runs in
    :meth:`wait`.  Use as a context manager; leaving it cancels calls not yet started and
    joins the pool threads.

    Parameters
    ----------
    threads : int
        Computing threads in all, the caller included (>= 1).
    """

    def __init__(self, threads: int) -> None:
        self._tasks: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"leanbake-pool-{k}", daemon=True)
                         for k in range(max(1, threads) - 1)]
        for t in self._threads:
            t.start()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        """Queue ``fn(*args, **kwargs)``.

        Returns
        -------
        concurrent.futures.Future
            RuntimeError once the pool is shut down.
        """
        fut: Future = Future()
        with self._cv:
            if self._closed:
                raise RuntimeError("cannot schedule new futures after shutdown")
            self._tasks.append((fut, fn, args, kwargs))
            self._cv.notify()
        return fut

    def _run(self, task, caller: bool) -> None:
        fut, fn, args, kwargs = task
        if fut.set_running_or_notify_cancel():
            try:
                result = fn(*args, **kwargs)
            except BaseException as e:  # noqa: BLE001 - delivered by result(); the caller's interrupt goes on
                fut.set_exception(e)
                if caller and not isinstance(e, Exception):
                    raise
            else:
                fut.set_result(result)
        with self._cv:
            self._cv.notify_all()

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._tasks and not self._closed:
                    self._cv.wait()
                if not self._tasks:
                    return
                task = self._tasks.popleft()
            self._run(task, caller=False)

    def wait(self, futures) -> None:
        """Run queued calls in this thread until every one of ``futures`` is done.

        Parameters
        ----------
        futures : iterable of Future
            Futures of this pool's calls (or of calls they lead to).

        Returns
        -------
        None
        """
        futures = list(futures)
        while True:
            with self._cv:
                if all(f.done() for f in futures):
                    return
                task = self._tasks.popleft() if self._tasks else None
                if task is None:
                    self._cv.wait(0.05)   # a call ends (notify_all), or look again
            if task is not None:
                self._run(task, caller=True)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = True) -> None:
        """Cancel the calls not yet started, then (``wait``) join the pool threads.

        Returns
        -------
        None
        """
        with self._cv:
            self._closed = True
            if cancel_futures:
                for fut, *_ in self._tasks:
                    fut.cancel()
                self._tasks.clear()
            self._cv.notify_all()
        if wait:
            for t in self._threads:
                t.join()


def helping_pool() -> HelpingPool:
    """A :class:`HelpingPool` of the process's thread budget (:func:`thread_budget`), caller included.

    Returns
    -------
    HelpingPool
    """
    return HelpingPool(thread_budget())


def thread_pool() -> Executor:
    """An executor for a job's parallel parts, sized by :func:`thread_budget`.

    Returns
    -------
    concurrent.futures.Executor
        A ThreadPoolExecutor of ``thread_budget()`` threads, or one that runs
        every call inline when the budget is 1.  Use as a context manager.
    """
    n = thread_budget()
    return ThreadPoolExecutor(max_workers=n) if n > 1 else _Inline()


class WorkerDied(LeanbakeError):
    """A worker process ended while it ran a job.

    Parameters
    ----------
    message : str
        One line naming the job.
    """


class _Stopped(BaseException):
    """Raised in a worker by SIGTERM: unwind the job (removing its temporary files) and exit."""


def _on_sigterm(signum, frame):
    # once: a second SIGTERM (a group's, then the parent's) must not cut the unwinding short,
    # nor raise again in the exit's own handler; a worker that does not end is killed
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise _Stopped


def _exit_at_once(signum, frame):
    os._exit(130)


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """Ask Linux to send ``sig`` to this process when its parent dies; False where unsupported.

    Parameters
    ----------
    sig : int
        The signal number.

    Returns
    -------
    bool
        True when ``prctl(PR_SET_PDEATHSIG)`` succeeded.
    """
    import ctypes   # here: only worker processes need it

    try:
        libc = ctypes.CDLL(None, use_errno=True)   # the process's own symbols, libc's among them
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _worker_main(conn, parent_pid: int, threads: int, preload: tuple[str, ...] = ()) -> None:
    """A worker's loop: import ``preload``, then receive (fn, args), send ("ok", result) or ("error", exception).

    A ``None`` message (the parent is done) ends the worker at once, without the
    interpreter's teardown: it holds no state worth tearing down, and the
    parent waits for its exit.
    """
    for sig in TERMINAL_SIGNALS:  # ignored since exec already (see WorkerPool); for any other start
        signal.signal(sig, signal.SIG_IGN)
    try:
        # Until the first job a SIGTERM ends the worker at once, quietly, with 130: it has
        # written nothing, and an exception raised inside an import would reach the
        # libraries being imported (numpy turns it into an ImportError, a class body into a
        # RuntimeError), not this block.  (Before this line the default action ends it.)
        signal.signal(signal.SIGTERM, _exit_at_once)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD_SIGNALS)  # in case a start held them back
        set_parent_death_signal(signal.SIGTERM)
        if os.getppid() != parent_pid:  # the parent died before the death signal was set
            raise _Stopped
        no_blas_threads()  # before set_thread_budget imports OpenImageIO, and with it numpy
        set_thread_budget(threads)
        for name in preload:
            importlib.import_module(name)
        signal.signal(signal.SIGTERM, _on_sigterm)  # from here: unwind the job, then exit 130
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the parent closed its end
                return
            if msg is None:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(0)
            fn, args = msg
            try:
                reply = ("ok", fn(*args))
            except _Stopped:
                raise
            except Exception as e:  # noqa: BLE001 - sent to the parent, which raises it
                reply = ("error", e)
            try:
                conn.send(reply)
            except Exception as e:  # noqa: BLE001 - e.g. an exception that does not pickle
                conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]} ({e})")))
    except _Stopped:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    except (BrokenPipeError, ConnectionResetError):
        os._exit(1)


def _death(exitcode: int | None) -> str:
    if exitcode is None:
        return "ended"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (out of memory?)" if -exitcode == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited with status {exitcode}"


#: The terminal's signals, which the parent owns (it stops its workers with SIGTERM): a worker
#: ignores them from its first instant.
TERMINAL_SIGNALS = (signal.SIGINT, signal.SIGHUP)


@contextlib.contextmanager
def _ignored_by_children():
    """Ignore :data:`TERMINAL_SIGNALS` while workers are spawned, so that they start ignoring them.

    An ignored signal stays ignored through ``exec``, and Python then leaves it so; a Ctrl-C
    to the process group while a worker's interpreter is still starting (its ``site``
    imports) therefore cannot print a KeyboardInterrupt traceback there.  Ignoring a signal
    discards one pending in this process, so a pending one is raised again afterwards (inside
    :func:`leanbake.fileio.signals_held` it then takes effect when that block ends).

    Only while they stay blocked (that block) does one arriving meanwhile wait instead of being
    discarded.  multiprocessing's resource tracker unblocks SIGINT and SIGTERM after starting
    its process (on a process's first spawn), which would lose a Ctrl-C here, so
    :class:`WorkerPool` starts it before.

    Yields
    ------
    None
    """
    sigs = [s for s in TERMINAL_SIGNALS if signal.getsignal(s) is not None]  # None: not Python's to set
    pending = signal.sigpending() & set(sigs)
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in sigs}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in sorted(pending):
            signal.raise_signal(s)


class _Worker:
    def __init__(self, ctx, parent_pid: int, threads: int, preload: tuple[str, ...]) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, parent_pid, threads, preload), daemon=True)
        self.proc.start()
        child.close()
        self.job: str | None = None


class WorkerPool:
    """``size`` worker processes; use as a context manager, then :meth:`run` batches of calls.

    Leaving the block normally lets the workers finish and exit; leaving it
    with an exception (a failed job, an interrupt) stops them first (SIGTERM,
    then SIGKILL after :data:`STOP_SECONDS`).

    Parameters
    ----------
    size : int
        Worker processes (spawned on entry).
    threads : int, optional
        Each worker's thread budget (default: :func:`share_of_cores` of ``size``).
    preload : sequence of str
        Modules each worker imports as soon as it starts, before its first
        call arrives: a pool started early does its imports while the caller
        is still preparing the calls.
    """

    def __init__(self, size: int, threads: int | None = None, preload=()) -> None:
        self.size = size
        self.threads = threads or share_of_cores(size)
        self.preload = tuple(preload)
        self.workers: list[_Worker] = []
        self.closed = False

    def __enter__(self) -> "WorkerPool":
        from multiprocessing import get_context, resource_tracker  # only pools need them: not imported by a bake

        ctx = get_context("spawn")
        # Before the workers (see _ignored_by_children). Python's ensure_running unblocks
        # SIGINT and SIGTERM itself, so the block cannot hold them there: a signal in that
        # window reaches signals_held's recording handler, which keeps it until the block ends.
        with signals_held():
            resource_tracker.ensure_running()
        with signals_held(), _ignored_by_children():
            try:
                for _ in range(self.size):
                    self.workers.append(_Worker(ctx, os.getpid(), self.threads, self.preload))
            except BaseException:
                self._stop()
                raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._finish()
        else:
            self._stop()

    def run(self, calls, on_start=None, on_done=None) -> dict:
        """Run ``calls``, a list of (job id, fn, args); returns {job id: result}.

        ``on_start(job_id)`` and ``on_done(job_id)`` are called in this process.
        The first failure is raised: the job's own exception (a
        :class:`~leanbake.errors.LeanbakeError` stays one line), or
        :class:`WorkerDied` naming the job whose worker died.

        Parameters
        ----------
        calls : list of (str, callable, tuple)
            Job id, a picklable function and its arguments.
        on_start, on_done : callable, optional
            Called with the job id.

        Returns
        -------
        dict
            Job id -> the function's return value.
        """
        from multiprocessing.connection import wait as wait_ready

        queue = list(calls)
        results: dict = {}
        idle = list(self.workers)
        running = 0
        while queue or running:
            while queue and idle:
                w = idle.pop(0)
                job_id, fn, args = queue.pop(0)
                w.job = job_id
                w.conn.send((fn, args))
                running += 1
                if on_start:
                    on_start(job_id)
            ready = wait_ready([w.conn for w in self.workers] + [w.proc.sentinel for w in self.workers])
            for w in self.workers:
                if w.conn in ready and w.job is not None:
                    try:
                        status, value = w.conn.recv()
                    except (EOFError, OSError):
                        w.proc.join(1.0)
                        raise WorkerDied(f"job {w.job}: its worker process {w.proc.pid} "
                                         f"{_death(w.proc.exitcode)}; the other jobs were cancelled") from None
                    job_id, w.job = w.job, None
                    running -= 1
                    idle.append(w)
                    if status == "error":
                        raise value
                    results[job_id] = value
                    if on_done:
                        on_done(job_id)
                elif w.proc.sentinel in ready and not w.conn.poll():
                    w.proc.join(1.0)
                    what = f"job {w.job}: its worker process" if w.job else "a worker process"
                    raise WorkerDied(f"{what} {w.proc.pid} {_death(w.proc.exitcode)}; "
                                     "the other jobs were cancelled")
        return results

    def close(self) -> None:
        """Tell every worker to exit once idle, without waiting (leaving the block waits).

        No call may be run after it.
        """
        if not self.closed:
            self.closed = True
            for w in self.workers:
                with contextlib.suppress(OSError):
                    w.conn.send(None)

    def terminate(self) -> None:
        """Stop every worker now (SIGTERM, then SIGKILL after :data:`STOP_SECONDS`), and wait."""
        self.closed = True
        self._stop()

    def _finish(self) -> None:
        self.close()
        for w in self.workers:
            w.proc.join(STOP_SECONDS)
        self._stop()

    def _stop(self) -> None:
        """Stop every live worker: SIGTERM, wait, SIGKILL; cannot be interrupted."""
        with signals_held():
            live = [w for w in self.workers if w.proc.is_alive()]
            for w in live:
                with contextlib.suppress(OSError):
                    w.proc.terminate()
            for w in live:
                w.proc.join(STOP_SECONDS)
                if w.proc.is_alive():
                    w.proc.kill()
                    w.proc.join(STOP_SECONDS)
            for w in self.workers:
                w.conn.close()
