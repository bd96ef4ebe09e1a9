"""`leanbake plan`, `build` and `check`: scenes and asset checks.

Exit codes of plan and build: 0 success; 1 bad input or failed build; 2 usage
error; 69 (build --scheduler) the Dask cluster is unavailable: its scheduler
cannot be reached or was lost, or no worker was connected for
--worker-timeout seconds; 75 (build --no-wait) another process holds the
output directory's lock; 130 interrupted.  Of check: 0 no problems; 1 problems found; 2 usage error;
3 unreadable input or a failed run; 130 interrupted.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from leanbake.scene import build as build_mod, scene_manifest
from leanbake.scene import check as check_mod
from leanbake.scene import plan as plan_mod
from leanbake.cli.util import INPUT_FILE, emit_json, json_option, lock_wait_message, quiet_option, user_errors
from leanbake.progress import Progress
from leanbake.scene.distributed import WORKER_TIMEOUT  # that module imports Dask only when used


def _langs(text: str | None):
    """``--shaders a,b`` as a tuple; None when the flag was not given."""
    return None if text is None else tuple(x.strip() for x in text.split(",") if x.strip())


@click.command()
@click.argument("scene", type=INPUT_FILE)
@click.option("-o", "--outdir", type=click.Path(file_okay=False),
              help="Also show which outputs in OUTDIR are up to date (and reuse its cached measurements).")
@click.option("--shaders", metavar="LIST",
              help="Shading languages for every output, replacing the scene's shaders key (see docs/shaders.md).")
@click.option("--jobs", "as_jobs", is_flag=True,
              help="Print the job list as JSON: one leanbake bake|mix|combine command per job with its "
                   "dependencies, for a farm scheduler (outputs under OUTDIR, else the working directory).")
@json_option
@user_errors
def plan(scene, outdir, shaders, as_jobs, as_json):
    """Print the bake plan of SCENE: every output and every left-out output, with reasons."""
    p = plan_mod.make_plan(scene, outdir, _langs(shaders))
    if as_jobs:
        from pathlib import Path
        from leanbake.cli import farm
        where = None if outdir is None else str(Path(outdir).resolve())
        emit_json({"ok": True, "scene": p.scene.name, "outdir": where,
                   "jobs": farm.jobs(p, where, _langs(shaders))})
        return
    status = None
    if outdir is not None:
        from pathlib import Path
        status = {j.id: scene_manifest.job_status(j, Path(outdir)) for j in p.jobs}
    if as_json:
        doc = {"ok": True, **p.record()}
        if status:
            for o in doc["outputs"]:
                o["status"] = status[o["id"]]
        emit_json(doc)
    else:
        click.echo(plan_mod.format_table(p, status))


@click.command()
@click.argument("scene", type=INPUT_FILE)
@click.option("-o", "--outdir", required=True, type=click.Path(file_okay=False), help="Output directory.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), help="Parallel worker processes [number of cores].")
@click.option("--prune", is_flag=True, help="Remove outputs the plan no longer contains.")
@click.option("--no-wait", is_flag=True,
              help="When another leanbake process is writing OUTDIR, fail at once (exit 75) instead of waiting.")
@click.option("--shaders", metavar="LIST",
              help="Shading languages for every output, replacing the scene's shaders key (see docs/shaders.md).")
@click.option("--scheduler", metavar="tcp://HOST:PORT|local:N",
              help="Run the jobs on a Dask cluster: a running scheduler, or a LocalCluster of N processes "
                   "(needs leanbake[dask]).")
@click.option("--worker-timeout", type=click.FloatRange(min=0, min_open=True), metavar="SECONDS",
              help="With --scheduler: fail (exit 69) when no Dask worker has been connected for SECONDS, "
                   f"whether none joined or all died [{WORKER_TIMEOUT:g}].")
@quiet_option
@json_option
@user_errors
def build(scene, outdir, jobs, prune, no_wait, shaders, scheduler, worker_timeout, quiet, as_json):
    """Build SCENE into OUTDIR incrementally: only outputs whose sources, options or tool changed."""
    if jobs is not None and scheduler is not None:
        raise click.UsageError("-j and --scheduler exclude each other (the cluster's workers set the parallelism)")
    if worker_timeout is not None and scheduler is None:
        raise click.UsageError("--worker-timeout needs --scheduler")
    progress = Progress(quiet=quiet, json_lines=as_json)
    res = build_mod.build(scene, outdir, jobs=jobs, prune=prune, progress=progress,
                          wait=not no_wait, on_wait=lock_wait_message, shaders=_langs(shaders),
                          scheduler=scheduler, worker_timeout=worker_timeout)
    if not res["built"]:
        progress.message(f"leanbake: nothing to do: all {len(res['up_to_date'])} outputs of scene "
                         f"{res['scene']} in {outdir} are up to date ({res['seconds']:.2f}s)")
    else:
        progress.message(f"leanbake: built {len(res['built'])} outputs, {len(res['up_to_date'])} up to date, "
                         f"in {res['seconds']:.2f}s " + (f"on {scheduler}" if scheduler else f"with {res['jobs']} jobs"))
    for f in res["prunable"]:
        progress.message(f"leanbake: not in the plan: {f} (remove with --prune)")
    for r in res["refused"]:  # a warning is shown even with --quiet
        progress.warning(f"path refused, not touched: {r['path']} (in {r['in']}): {r['reason']}")
    for f in res["pruned"]:
        progress.message(f"leanbake: pruned {f}")
    for f in res["stale_temps_removed"]:
        progress.message(f"leanbake: removed stale temporary file {f} (left by a killed run)")
    if as_json:
        emit_json(res)


#: ``leanbake check`` exit statuses.
CHECK_CLEAN, CHECK_PROBLEMS, CHECK_USAGE, CHECK_FAILED = 0, 1, 2, 3


@click.command()
@click.argument("target", type=click.Path())
@click.option("--scene", type=INPUT_FILE, help="Also check OUTDIR against this scene's plan.")
@click.option("--shaders", metavar="LIST",
              help="Shading languages with --scene: the ones `build --shaders` was given (see docs/shaders.md).")
@json_option
@user_errors(code=CHECK_FAILED, internal=True)
def check(target, scene, shaders, as_json):
    """Check OUTDIR_OR_MANIFEST: paths, hashes, headers, readability, staleness, levels, NaN/Inf, PSD,
    mixtures, shaders, plan.

    Exit status: 0 no problems; 1 problems found (one line each, then a
    summary); 2 usage error; 3 the check could not run (a missing or
    unreadable target or scene file, or an internal failure).
    """
    if scene is not None and not Path(target).is_dir():
        raise click.UsageError("--scene needs an output directory, not a single manifest")
    report = check_mod.check(target, scene, _langs(shaders))
    if as_json:
        emit_json(report.record())
    else:
        for p in report.problems:
            click.echo(p.line())
        click.echo(report.summary())
    if not report.ok:
        sys.exit(CHECK_PROBLEMS)
