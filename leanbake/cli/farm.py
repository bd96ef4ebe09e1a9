"""A scene's plan as command lines, for a render-farm scheduler (`leanbake plan --jobs`).

Every job of :func:`leanbake.scene.plan.plan` becomes one ``leanbake bake``,
``leanbake combine`` or ``leanbake mix`` command with every option spelled
out and the job's build record (``--build-record``), so its outputs are the
bytes ``leanbake build`` writes.  A last job, ``leanbake build SCENE -o OUT``,
depends on all of them: it finds every output up to date and writes the
scene manifest.  Run in dependency order (any order that respects
``depends``), the commands give the output directory of ``leanbake build``.
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path, PurePosixPath

from leanbake.cli.layers import LAYER_LETTERS
from leanbake.cli.util import option_flag, options_argv
from leanbake.options import LAYER_FIELDS
from leanbake.scene import plan as plan_mod
from leanbake.errors import BadInput
from leanbake.formats import manifest

PROGRAM = "leanbake"
#: Id of the last job, which writes the scene manifest.
INDEX_JOB = "scene-manifest"


def _out(outdir: str | None, rel: str) -> str:
    """``rel`` (posix, relative to OUTDIR) under ``outdir``, or relative to the working directory."""
    if outdir is None:
        return rel or "."
    return str(Path(outdir) / rel) if rel else str(outdir)


def _layer_argv(job: plan_mod.Job) -> list[str]:
    """Per-layer flags (``--kind-a`` ...) that turn the job's shared options into each layer's own."""
    if len(job.sources) > len(LAYER_LETTERS):
        raise BadInput(f"{job.id}: {len(job.sources)} layers; one combine command holds per-layer options "
                       f"for {len(LAYER_LETTERS)}; build this scene with `leanbake build`")
    argv = []
    for letter, opts, name in zip(LAYER_LETTERS, job.layer_options, job.layer_names):
        differ = sorted(f for f in opts.record() if getattr(opts, f, None) != getattr(job.options, f, None))
        if set(differ) - set(LAYER_FIELDS):
            raise BadInput(f"{job.id}: layer {name} differs from the shared options in {', '.join(differ)}")
        for field in differ:
            v = getattr(opts, field)
            if v is None:  # a per-layer flag cannot unset a shared value
                raise BadInput(f"{job.id}: layer {name} has no {field}, but the shared options have one")
            argv += [f"{option_flag(field)}-{letter}", repr(v) if isinstance(v, float) else str(v)]
        argv += [f"--name-{letter}", name]
    return argv


def job_argv(job: plan_mod.Job, scene_name: str, outdir: str | None = None) -> list[str]:
    """The command line of one planned job; ``outdir``: OUTDIR (None: the working directory).

    Parameters
    ----------
    job : Job
        A planned job.
    scene_name : str
        For its build record.
    outdir : str, optional
        The output directory.

    Returns
    -------
    list of str
        ``leanbake bake|combine|mix ...`` with ``--build-record``, ``--no-lock``, ``--quiet``.
    """
    target = PurePosixPath(job.name)
    parent = "" if str(target.parent) == "." else str(target.parent)
    dest = ["-o", _out(outdir, parent), "--name", target.name]
    record = manifest.format_build_record({"key": job.key, "scene": scene_name, "material": job.material,
                                           "target": job.target})
    tail = ["--build-record", record, "--no-lock", "--quiet"]  # jobs of one directory run at once
    sources = [os.path.abspath(src) for src in job.sources]  # the farm runs elsewhere
    if job.kind == "lean":  # a bake takes its one layer's own options
        return [PROGRAM, "bake", sources[0], *dest, *options_argv(job.layer_options[0]), *tail]
    if job.kind == "combined":
        weights = ",".join(repr(float(w)) for w in job.weights)
        return [PROGRAM, "combine", *sources, "--weights", weights, *dest, *options_argv(job.options),
                *_layer_argv(job), *tail]
    layers = [_out(outdir, m) for m in job.layer_manifests]
    return [PROGRAM, "mix", *layers, "--shininess", repr(float(job.shininess)), *dest,
            *options_argv(job.options), *tail]


def jobs(p: plan_mod.Plan, outdir: str | None = None, shaders=None) -> list[dict]:
    """Every job of plan ``p`` as {id, kind, stage, depends, memory, argv, command}, in plan order.

    ``stage``: 0 for jobs that depend on nothing, else one more than the
    largest stage they depend on, so running stage after stage (any order,
    in parallel, within one) respects every dependency.  ``memory``: peak
    bytes the job needs (for the farm's memory request).  ``command``:
    ``argv`` quoted for a POSIX shell.  Sources and the scene are absolute
    paths; outputs are under ``outdir`` (absolute when given).  ``shaders``:
    the shading languages the plan was made with when they replace the
    scene's (``plan --shaders``), passed on to the last job's ``build``.

    Parameters
    ----------
    p : Plan
        The plan.
    outdir : str, optional
        The output directory.
    shaders : list of str, optional
        Shading languages replacing the scene's.

    Returns
    -------
    list of dict
        One per job, then the final ``build`` index job.
    """
    out, stage = [], {}
    for j in p.jobs:  # plan order lists a mixture after its layers
        stage[j.id] = 1 + max((stage[d] for d in j.depends), default=-1)
        argv = job_argv(j, p.scene.name, outdir)
        out.append({"id": j.id, "kind": j.kind, "stage": stage[j.id], "depends": list(j.depends),
                    "memory": j.memory, "argv": argv, "command": shlex.join(argv)})
    index = [PROGRAM, "build", os.path.abspath(p.scene.path), "-o", _out(outdir, ""), "-j", "1", "--quiet"]
    if shaders is not None:
        index += ["--shaders", ",".join(shaders)]
    out.append({"id": INDEX_JOB, "kind": "index", "stage": 1 + max(stage.values(), default=-1),
                "depends": [j.id for j in p.jobs], "memory": max((j.memory for j in p.jobs), default=0),
                "argv": index, "command": shlex.join(index)})
    return out
