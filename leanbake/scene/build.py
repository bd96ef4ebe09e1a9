"""`leanbake build`: carry out a scene's plan, incrementally and in parallel.

* **Incremental.** A job is up to date when its manifest exists, records the
  job's build key (see :mod:`leanbake.scene.plan`) and every texture it lists is
  present with the recorded sha256; a mixture also needs its layer manifests
  to still have the sha256 it links.  Timestamps are never consulted.
* **Parallel.** Jobs run in worker processes (``jobs``, default: the number
  of cores); layer and single bakes first, mixtures (which link their layers'
  manifests) after them.  One progress display on stderr counts jobs.  A
  first build (no scene manifest in OUTDIR: every job runs) starts the
  workers before planning, so their imports (:data:`WORKER_MODULES`) overlap
  the hashing of the sources.
* **Distributed.** With ``scheduler`` (``tcp://HOST:PORT`` or ``local:N``)
  the same jobs run as tasks on a Dask cluster instead (see
  :mod:`leanbake.scene.distributed`), inside the same lock; everything else
  here is the same.
* **Scene manifest.** ``OUTDIR/leanbake-scene.json`` indexes every output
  (schema ``leanbake/data/schemas/scene.schema.json``, see :mod:`leanbake.scene.scene_manifest`), and caches the
  approximation errors the planner measured.
* **One writer.** A build holds OUTDIR's advisory lock from start to end
  (a second build waits, or refuses with ``wait=False``) and removes the
  stale temporary files killed runs left there.  Workers are a
  :class:`leanbake.workers.WorkerPool`: a worker that dies, an interrupt or
  a dead parent ends the build in one line with no temporary files left.
* **Pruning.** Outputs of leanbake manifests in OUTDIR that the plan no
  longer contains are listed; ``prune=True`` removes them.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path, PurePosixPath as PurePath

from leanbake import paths
from leanbake.core import pipeline
from leanbake.layers import mixture as layers_mod
from leanbake.formats import manifest
from leanbake.scene import plan as plan_mod
from leanbake.scene import scenefile as scene_mod
from leanbake.scene.scene_manifest import (SCENE_MANIFEST, find_manifests, job_status, load_scene_manifest,
                                           scene_manifest)
from leanbake import fileio
from leanbake.errors import BadInput
from leanbake.fileio import OutputSet, ensure_dir
from leanbake.progress import Progress
from leanbake.workers import WorkerPool, share_of_cores

#: What a build worker imports when it starts (see :class:`leanbake.workers.WorkerPool`): this
#: module, whose :func:`run_job` it runs, and the bake pipeline behind it.
WORKER_MODULES = (__name__,)


def run_job(job: plan_mod.Job, outdir: str, scene_name: str) -> dict:
    """Bake one planned job (in a worker process); returns its manifest as written.

    Parameters
    ----------
    job : Job
        A planned job.
    outdir : str
        The output directory.
    scene_name : str
        For the manifest's ``build`` record.

    Returns
    -------
    dict
        The job's manifest as written (``job.manifest`` in ``outdir``).
    """
    outdir = Path(outdir)
    target = outdir / job.name
    build = {"key": job.key, "scene": scene_name, "material": job.material, "target": job.target}
    quiet = Progress(quiet=True)
    # root: every file is written through real directories of outdir (a symlinked target
    # directory, planted or swapped in, is refused: see leanbake.fileio.OutputSet)
    if job.kind == "lean":
        return pipeline.bake(job.sources[0], target.parent, job.layer_options[0], name=target.name,
                             progress=quiet, build=build, root=outdir)
    if job.kind == "combined":
        lay = [layers_mod.Layer(s, o, n) for s, o, n in zip(job.sources, job.layer_options, job.layer_names)]
        return layers_mod.combine(lay, job.weights, target.parent, job.options, name=target.name,
                                  progress=quiet, build=build, root=outdir)
    lay = [layers_mod.Layer(str(outdir / d), job.options) for d in job.layer_manifests]
    return layers_mod.mix(lay, target.parent, job.options, name=target.name, shininess=job.shininess,
                          progress=quiet, build=build, root=outdir)


def _run_wave(batch: list[plan_mod.Job], outdir: Path, scene_name: str, progress: Progress,
              pool: WorkerPool | None) -> dict:
    """Run ``batch`` here (``pool`` None) or in ``pool``; returns {job id: its manifest as written}."""
    if pool is None:
        written = {}
        for job in batch:
            progress.step(f"building {job.id}")
            written[job.id] = run_job(job, str(outdir), scene_name)
            progress.advance(f"built {job.id}")
        return written
    return pool.run([(job.id, run_job, (job, str(outdir), scene_name)) for job in batch],
                    on_start=lambda jid: progress.step(f"building {jid}"),
                    on_done=lambda jid: progress.advance(f"built {jid}"))


def prunable(p: plan_mod.Plan, outdir: Path, old: dict | None) -> tuple[list[str], list[dict]]:
    """Files of leanbake outputs in ``outdir`` that the plan no longer contains.

    Every path comes from a manifest or the scene manifest and must pass
    :func:`leanbake.paths.confine` (inside its manifest's directory and inside
    ``outdir``) and be a regular file; a lock file (:data:`leanbake.fileio.LOCK_NAME`,
    in any directory) and the scene manifest are refused, whoever lists them.

    Parameters
    ----------
    p : Plan
        The current plan.
    outdir : Path
        The output directory.
    old : dict or None
        The previous scene manifest.

    Returns
    -------
    (list of str, list of dict)
        The prunable files (posix paths relative to ``outdir``, sorted), and
        the refused paths as ``{"path", "in", "reason"}`` records.
    """
    planned = {f for j in p.jobs for f in j.files()}
    refused: list[dict] = []

    def accept(base_rel: PurePath, rel, where: str) -> str | None:
        try:
            paths.confine(outdir / base_rel, rel, root=outdir)
            full = (base_rel / paths.check_relative(rel)).as_posix()
        except paths.PathRefused as e:
            refused.append({"path": str(rel), "in": where, "reason": e.reason})
            return None
        if PurePath(full).name == fileio.LOCK_NAME or full == SCENE_MANIFEST:
            refused.append({"path": str(rel), "in": where,
                            "reason": "is a lock file or the scene manifest, never an output"})
            return None
        return full

    manifests = set()
    for m in find_manifests(outdir):
        if accept(PurePath("."), m, str(outdir)) is not None:
            manifests.add(m)
    old_outputs = old["outputs"] if old else []
    for o in old_outputs:
        m = accept(PurePath("."), o["manifest"], SCENE_MANIFEST)
        if m is not None and paths.regular_source(outdir / m) is None:
            manifests.add(m)
    files = set()
    for m in manifests - planned:
        files.add(m)
        try:
            doc = manifest.load(outdir / m)
        except BadInput:
            continue
        base = PurePath(m).parent
        for t in [*doc["textures"], *doc.get("shaders", [])]:
            f = accept(base, t["path"], m)
            if f is not None:
                files.add(f)
    for o in old_outputs:
        for f in o["files"]:
            f = accept(PurePath("."), f, SCENE_MANIFEST)
            if f is not None:
                files.add(f)
    keep = sorted(f for f in files - planned if paths.regular_source(outdir / f) is None)
    return keep, refused


def build(scene_path, outdir, *, jobs: int | None = None, prune: bool = False,
          progress: Progress | None = None, wait: bool = True, on_wait=None, shaders=None,
          scheduler: str | None = None, worker_timeout: float | None = None) -> dict:
    """Build a scene into ``outdir``; returns a summary (built, up_to_date, prunable, pruned, seconds).

    Every build, whatever runs its jobs, goes through here: the scene is
    validated before anything is created, then the whole build holds
    ``outdir``'s lock (:func:`leanbake.fileio.output_lock`) and first removes
    the stale temporary files a killed earlier run left
    (:func:`leanbake.fileio.remove_stale_temps`).

    Parameters
    ----------
    scene_path : str or Path
        The scene file.
    outdir : str or Path
        The output directory; created when missing.  When the build fails,
        the directories it made (this one, the target directories) are
        removed again if they hold nothing.
    jobs : int, optional
        Worker processes (default: the number of cores).
    prune : bool
        Remove outputs the plan no longer contains.
    progress : Progress, optional
        Where progress goes (default: nowhere).
    wait : bool
        When another process holds the lock: wait (True) or raise
        :class:`leanbake.fileio.LockBusy` (False).
    on_wait : callable(Path), optional
        Called once before waiting for the lock.
    shaders : sequence of str, optional
        Shading languages replacing the scene's ``shaders`` key (None: the scene's).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler, or ``local:N`` for a
        LocalCluster of N processes (see :mod:`leanbake.scene.distributed`);
        None (the default) runs the jobs in local worker processes.
    worker_timeout : float, optional
        With ``scheduler``: seconds to wait while no Dask worker is connected
        before failing with :class:`leanbake.scene.distributed.ClusterUnavailable`
        (default :data:`leanbake.scene.distributed.WORKER_TIMEOUT`).

    Returns
    -------
    dict
        ``built`` (id, why), ``up_to_date``, ``prunable``, ``pruned``,
        ``left_out``, ``seconds``, ``jobs``, ``scheduler``, ``stale_temps_removed``.
    """
    if scheduler is not None:
        from leanbake.scene import distributed
        distributed.parse_scheduler(scheduler)  # a bad address fails before any work
    scene = scene_mod.load(scene_path, shaders)  # a bad scene fails before OUTDIR exists
    # On failure: stale temporary files first, then the empty directories the jobs made,
    # then OUTDIR itself if the lock made it (the blocks end in that order).
    with fileio.output_lock(outdir, wait=wait, on_wait=on_wait), fileio.NewDirectories(outdir) as new_dirs:
        removed = fileio.remove_stale_temps(outdir)
        try:
            res = _build_locked(scene, outdir, new_dirs, jobs=jobs, prune=prune, progress=progress,
                                scheduler=scheduler, worker_timeout=worker_timeout)
        finally:
            fileio.remove_stale_temps(outdir)  # those of workers killed by this run
    res["stale_temps_removed"] = [Path(p).relative_to(outdir).as_posix() for p in removed]
    return res


def _build_locked(scene: scene_mod.Scene, outdir, new_dirs: fileio.NewDirectories, *, jobs: int | None = None,
                  prune: bool = False, progress: Progress | None = None, scheduler: str | None = None,
                  worker_timeout: float | None = None) -> dict:
    """:func:`build`'s work, while holding the output lock; the directories its jobs will make are
    noted in ``new_dirs``."""
    start = time.monotonic()
    progress = progress or Progress(quiet=True)
    outdir = ensure_dir(outdir)
    jobs = max(1, jobs or os.cpu_count() or 1)
    with contextlib.ExitStack() as stack:
        old = load_scene_manifest(outdir)
        pool = None
        early = min(jobs, len(scene.materials) * len(scene.targets))
        if scheduler is None and early > 1 and not os.path.lexists(outdir / SCENE_MANIFEST):
            # A first build runs every job: start the workers now, so that their
            # imports overlap the planning (which hashes every source).
            pool = stack.enter_context(WorkerPool(early, preload=WORKER_MODULES))
        p = plan_mod.plan(scene, (old or {}).get("analysis"))
        stale_ids = set()
        status = {}
        for j in p.jobs:  # in plan order, so a mixture sees its layers' verdicts
            s = job_status(j, outdir)
            if s == "up to date" and any(d in stale_ids for d in j.depends):
                s = "layer rebuilt"
            status[j.id] = s
            if s != "up to date":
                stale_ids.add(j.id)
        todo = [j for j in p.jobs if j.id in stale_ids]
        new_dirs.note({PurePath(f).parent for j in todo for f in j.files()})
        extra, refused = prunable(p, outdir, old)
        written: dict = {}  # job id -> its manifest, as the bake returned it
        if todo and scheduler is not None:
            from leanbake.scene import distributed
            progress.total = len(todo)
            kind, n = distributed.parse_scheduler(scheduler)
            with distributed.connect(scheduler) as client:
                distributed.run_jobs(client, todo, outdir, p.scene.name, progress, where=scheduler,
                                     worker_timeout=worker_timeout or distributed.WORKER_TIMEOUT,
                                     threads=share_of_cores(n) if kind == "local" else None)
        elif todo:
            progress.total = len(todo)
            waves = [[j for j in todo if j.kind != "mixture"], [j for j in todo if j.kind == "mixture"]]
            workers = min(jobs, max(len(w) for w in waves))
            if pool is None and workers > 1:
                pool = stack.enter_context(WorkerPool(workers, preload=WORKER_MODULES))
            for wave in waves:
                if wave:
                    written.update(_run_wave(wave, outdir, p.scene.name, progress, pool))
        if pool is not None and todo:
            pool.close()  # the workers exit while the scene manifest is written
        elif pool is not None:
            pool.terminate()  # started for a first build that found its outputs all there
        pruned = []
        if prune:
            for f in extra:
                try:
                    if paths.remove_output(outdir, f):
                        pruned.append(f)
                except paths.PathRefused as e:
                    refused.append({"path": f, "in": str(outdir), "reason": e.reason})
        doc = scene_manifest(p, outdir, written)
        if todo or pruned or old != doc:
            with OutputSet(outdir) as out:  # valid by construction (tests validate it), so not validated here
                out.write_text(outdir / SCENE_MANIFEST, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    progress.finish()
    return {"ok": True, "scene": p.scene.name, "outdir": str(outdir),
            "built": [{"id": j.id, "why": status[j.id]} for j in todo],
            "up_to_date": [j.id for j in p.jobs if j.id not in stale_ids],
            "prunable": [] if prune else extra, "pruned": pruned, "refused": refused,
            "left_out": [x.record() for x in p.left_out],
            "seconds": round(time.monotonic() - start, 3), "jobs": jobs, "scheduler": scheduler}
