"""Scene builds on a Dask distributed cluster (the optional extra ``leanbake[dask]``).

:func:`leanbake.scene.build.build` hands its stale jobs here when given a
``scheduler``:

* ``tcp://HOST:PORT`` (or ``tls://``): a running Dask scheduler, whose workers
  see the output directory and the scene's sources at the same absolute paths
  (a shared file system) and have the same leanbake installed.
* ``local:N``: a :class:`distributed.LocalCluster` of N worker processes on
  this machine (loopback only, no dashboard), closed when the build ends.

Every job is one Dask task calling :func:`leanbake.scene.build.run_job`, so workers
stage and rename their files exactly as a local build does.  A mixture's task
takes its layer jobs' futures as arguments: Dask runs it only after them.
Each task asks for ``resources={"MEMORY": job.memory}`` (bytes, leanbake's
own estimate, see :func:`leanbake.scene.plan.job_memory`); workers must be started
with a ``MEMORY`` resource (``dask worker ADDRESS --resources MEMORY=8e9``),
and Dask never runs more tasks on a worker than its ``MEMORY`` holds.

A worker that dies mid-job (killed, out of memory) loses the task; the
scheduler runs it again on another worker, and the build, which holds the
output lock throughout, removes the dead worker's staged files when it ends
(:func:`leanbake.fileio.remove_stale_temps`: no live writer holds them).  A job
whose workers die ``distributed.scheduler.allowed-failures`` + 1 times (Dask's
default: 4) fails the build with one line.

**No build waits forever on a cluster.**  Dask itself would keep tasks
waiting for a worker indefinitely, so the build watches the cluster
(:data:`POLL_SECONDS`): when no worker offering ``MEMORY`` has been connected
for ``worker_timeout`` seconds (:data:`WORKER_TIMEOUT` by default; ``build
--worker-timeout``), whether none ever joined or every one died, or the
scheduler stops answering, the build ends with :class:`ClusterUnavailable`:
one line, exit status 69 (``EX_UNAVAILABLE``), and no temporary files.

**Thread budget.**  Each task first sets its worker process's thread budget
(:func:`leanbake.workers.set_thread_budget`): for ``local:N`` the cores shared
by the N processes; on a remote worker ``LEANBAKE_THREADS`` when the worker
was started with it, else the host's cores shared by the worker's threads.
"""

from __future__ import annotations

import contextlib
import logging
import time
import uuid
from concurrent.futures import CancelledError
from pathlib import Path

from leanbake import workers as workers_mod
from leanbake.core import inputs
from leanbake.scene import build as build_mod, plan as plan_mod
from leanbake.errors import BadInput, LeanbakeError
from leanbake.progress import Progress

#: The Dask worker resource every job declares, in bytes.
MEMORY = "MEMORY"
#: Dask's own setting (env DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT, default 30s) bounds the wait
#: for the scheduler to answer and for a first worker to join.
TIMEOUT_KEY = "distributed.comm.timeouts.connect"
INSTALL_HINT = "pip install 'leanbake[dask]'"
#: Default seconds a build waits while no worker offering MEMORY is connected (``--worker-timeout``).
WORKER_TIMEOUT = 60.0
#: Seconds between two looks at the cluster while jobs run.
POLL_SECONDS = 1.0
#: Exit status of :class:`ClusterUnavailable` (``EX_UNAVAILABLE`` of sysexits.h).
EXIT_UNAVAILABLE = 69


class ClusterUnavailable(LeanbakeError):
    """The Dask cluster cannot run the build: no scheduler answers, or no worker for too long.

    The CLI exits with :attr:`exit_code` 69 (``EX_UNAVAILABLE``).

    Parameters
    ----------
    message : str
        One line for stderr.
    """

    exit_code = EXIT_UNAVAILABLE


def parse_scheduler(spec: str) -> tuple[str, str | int]:
    """``("local", N)`` for ``local:N``, ``("remote", address)`` for ``tcp://`` / ``tls://`` addresses.

    Parameters
    ----------
    spec : str
        The ``--scheduler`` value.

    Returns
    -------
    tuple
        ``("local", int)`` or ``("remote", str)``; BadInput otherwise.
    """
    if spec.startswith("local:"):
        try:
            n = int(spec[len("local:"):])
        except ValueError:
            n = 0
        if n < 1:
            raise BadInput(f"--scheduler {spec}: expected local:N with N >= 1 worker processes")
        return "local", n
    if spec.startswith(("tcp://", "tls://")) and len(spec) > len("tcp://"):
        return "remote", spec
    raise BadInput(f"--scheduler {spec}: expected tcp://HOST:PORT (a running Dask scheduler) or local:N")


def _distributed():
    try:
        import distributed
    except ImportError:
        raise LeanbakeError(f"--scheduler needs Dask distributed: {INSTALL_HINT}") from None
    return distributed


def connect_timeout() -> float:
    """Seconds to wait for the scheduler and for a first worker (Dask's ``comm.timeouts.connect``).

    Returns
    -------
    float
        Seconds.
    """
    import dask
    from dask.utils import parse_timedelta
    return parse_timedelta(dask.config.get(TIMEOUT_KEY), default="s")


def local_worker_memory(n: int) -> int:
    """Bytes of ``MEMORY`` each of ``n`` local workers offers: the memory available now, shared out.

    Parameters
    ----------
    n : int
        Local worker processes (>= 1).

    Returns
    -------
    int
        Bytes per worker, at least 1.
    """
    have = inputs.available_memory()
    if have is None:
        import os
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return max(1, have // n)


def _silence_dask_logs() -> dict[str, int]:
    """Mute this process's Dask loggers (they log lost connections with tracebacks; leanbake says it
    in one line).  Returns the levels to restore."""
    names = ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]
    levels = {}
    for name in names:
        log = logging.getLogger(name)
        levels[name] = log.level
        log.setLevel(logging.CRITICAL + 1)
    return levels


def _restore_levels(levels: dict[str, int]) -> None:
    for name, level in levels.items():
        logging.getLogger(name).setLevel(level)


@contextlib.contextmanager
def connect(spec: str):
    """A :class:`distributed.Client` for ``spec`` (see :func:`parse_scheduler`), closed on exit.

    Parameters
    ----------
    spec : str
        ``local:N`` or a ``tcp://`` / ``tls://`` scheduler address.

    Yields
    ------
    distributed.Client
        LeanbakeError in one line when the scheduler cannot be reached.
    """
    kind, where = parse_scheduler(spec)
    distributed = _distributed()
    cluster = None
    levels = _silence_dask_logs()
    try:
        if kind == "local":
            memory = local_worker_memory(where)
            cluster = distributed.LocalCluster(
                n_workers=where, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, resources={MEMORY: memory}, memory_limit=memory,
                silence_logs=logging.ERROR)
            client = distributed.Client(cluster, timeout=connect_timeout())
        else:
            client = distributed.Client(where, timeout=connect_timeout())
    except OSError as e:  # distributed raises OSError (or TimeoutError) when nobody answers
        if cluster is not None:
            cluster.close()
        _restore_levels(levels)
        raise ClusterUnavailable(f"--scheduler {spec}: cannot reach the Dask scheduler: {e}") from None
    try:
        yield client
    finally:
        try:
            client.close()
            if cluster is not None:
                cluster.close()
        finally:
            _restore_levels(levels)


def _scheduler_resources(dask_scheduler) -> dict[str, dict]:
    return {addr: dict(ws.resources) for addr, ws in dask_scheduler.workers.items()}


def worker_memory(client) -> dict[str, float]:
    """Worker address -> the ``MEMORY`` resource it offers (bytes); workers without one are left out.

    Parameters
    ----------
    client : distributed.Client
        A connected client.

    Returns
    -------
    dict
        Address -> bytes.
    """
    return {addr: res[MEMORY] for addr, res in client.run_on_scheduler(_scheduler_resources).items()
            if MEMORY in res}


def _run(job: plan_mod.Job, outdir: str, scene_name: str, threads: int | None, *_layers_done: dict) -> dict:
    """The task of one job, returning its manifest as written; ``_layers_done`` are its layer jobs'
    results, so Dask runs it after them.
    ``threads``: the worker process's thread budget (None: see the module docstring)."""
    if threads is None:
        import os
        if workers_mod.THREADS_ENV in os.environ:
            threads = workers_mod.thread_budget()
        else:
            from distributed import get_worker
            threads = max(1, workers_mod.usable_cores() // max(1, get_worker().state.nthreads))
    workers_mod.set_thread_budget(threads)
    return build_mod.run_job(job, outdir, scene_name)


def memory_workers(client) -> int:
    """How many workers offering ``MEMORY`` the scheduler knows now (asks it afresh).

    Parameters
    ----------
    client : distributed.Client
        A connected (synchronous) client.

    Returns
    -------
    int
        Workers; ClusterUnavailable when the scheduler does not answer.
    """
    try:
        try:
            info = client.scheduler_info(n_workers=-1)  # every worker (newer Dask lists only some by default)
        except TypeError:  # a Dask without n_workers, which lists them all
            info = client.scheduler_info()
    except Exception as e:  # noqa: BLE001 - a lost scheduler raises comm errors of several kinds
        raise ClusterUnavailable(f"the Dask scheduler stopped answering: {type(e).__name__}: {e}") from None
    return sum(1 for w in info.get("workers", {}).values() if MEMORY in (w.get("resources") or {}))


def run_jobs(client, jobs: list[plan_mod.Job], outdir: Path, scene_name: str,
             progress: Progress | None = None, where: str = "", *,
             worker_timeout: float = WORKER_TIMEOUT, threads: int | None = None) -> None:
    """Run ``jobs`` (in plan order: layers before their mixtures) on ``client``'s cluster.

    Raises LeanbakeError with one line when no worker offers ``MEMORY``, when
    a job needs more than any worker offers, or when a job fails (its own
    error) or keeps killing its workers; :class:`ClusterUnavailable` when no
    worker joins, or every worker is gone, for ``worker_timeout`` seconds, or
    the scheduler is lost.  Returns when every job is done.

    Parameters
    ----------
    client : distributed.Client
        A connected client.
    jobs : list of Job
        The jobs to run, in plan order.
    outdir : Path
        The output directory (as the workers see it).
    scene_name : str
        For the manifests' ``build`` records.
    progress : Progress, optional
        Progress lines.
    where : str
        A prefix for messages.
    worker_timeout : float
        Seconds to wait while no worker offering ``MEMORY`` is connected (> 0).
    threads : int, optional
        Each worker process's thread budget (None: decided on the worker).

    Returns
    -------
    None
    """
    distributed = _distributed()
    progress = progress or Progress(quiet=True)
    where = where or "the Dask scheduler"
    try:
        client.wait_for_workers(1, timeout=worker_timeout)
    except (TimeoutError, OSError):
        raise ClusterUnavailable(f"{where}: no worker joined within {worker_timeout:g}s "
                                 "(--worker-timeout)") from None
    offered = worker_memory(client)
    if not offered:
        raise LeanbakeError(f"{where}: no worker offers a {MEMORY} resource; start "
                            f"workers with: dask worker ADDRESS --resources {MEMORY}=BYTES")
    largest = max(offered.values())
    for job in jobs:
        if job.memory > largest:
            raise LeanbakeError(f"{job.id}: needs about {job.memory / 2**30:.2f} GiB of memory; the largest "
                                f"{MEMORY} a worker offers is {largest / 2**30:.2f} GiB")
    token = uuid.uuid4().hex[:8]
    futures: dict[str, object] = {}
    for job in jobs:
        deps = [futures[d] for d in job.depends if d in futures]
        futures[job.id] = client.submit(_run, job, str(Path(outdir).resolve()), scene_name, threads, *deps,
                                        key=f"leanbake-{job.id}-{token}", pure=False,
                                        resources={MEMORY: job.memory}, retries=0)
    progress.step(f"{len(jobs)} jobs sent to {where}")
    order = {f.key: i for i, f in enumerate(futures.values())}
    by_key = {f.key: job_id for job_id, f in futures.items()}
    pending = list(futures.values())
    alone_since = None  # when the cluster was last seen without a worker
    try:
        while pending:
            try:
                done, left = distributed.wait(pending, timeout=POLL_SECONDS, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done, left = set(), pending
            except CancelledError:  # Dask's FuturesCancelledError: the scheduler was lost
                raise ClusterUnavailable(f"{where}: the Dask scheduler was lost (its tasks were cancelled) "
                                         f"with {len(pending)} of {len(jobs)} jobs left") from None
            for fut in sorted(done, key=lambda f: order[f.key]):
                _finished(fut, by_key[fut.key], progress)
            pending = sorted(left, key=lambda f: order[f.key])
            if not pending:
                break
            if memory_workers(client):
                alone_since = None
                continue
            alone_since = alone_since or time.monotonic()
            if time.monotonic() - alone_since >= worker_timeout:
                raise ClusterUnavailable(
                    f"{where}: no worker for {worker_timeout:g}s (all gone) with {len(pending)} of "
                    f"{len(jobs)} jobs left; nothing partial was kept (--worker-timeout)")
    finally:
        with contextlib.suppress(Exception):  # a lost scheduler cannot cancel; the build still ends
            client.cancel([f for f in futures.values() if not f.done()])


def _finished(fut, job_id: str, progress: Progress) -> None:
    """Report one finished task; raise its failure in one line."""
    if fut.status == "error":
        exc = fut.exception()
        if isinstance(exc, LeanbakeError):
            raise exc
        if type(exc).__name__ == "KilledWorker":
            raise LeanbakeError(f"{job_id}: its worker died every time it ran it (out of memory or "
                                "killed); see the Dask worker logs") from None
        raise LeanbakeError(f"{job_id}: failed on a Dask worker: {type(exc).__name__}: {exc}") from None
    if fut.status == "cancelled":
        raise ClusterUnavailable(f"{job_id}: cancelled by the Dask scheduler (lost or restarted)")
    progress.advance(f"built {job_id}")
