"""The bake plan of a scene: every output it produces and every one it leaves out, with reasons.

For each target (``OUTDIR/TARGET/``) and material with output path ``O``:

======================= ==========================================================
material                outputs
======================= ==========================================================
one layer               ``O.lean1/.lean2`` + ``O.lean.json``
``weights = [t, u]``    ``O.lean*`` of kind combined; no per-layer maps, no mixture
``runtime_weights``     ``O_LAYER.lean*`` per layer, and ``O.mix`` + ``O.mix.json``
                        unless the approximation error is below the tolerance
``relative_motion``     ``O_LAYER.lean*`` per layer; no mixture (it would be stale)
======================= ==========================================================

Each job carries a build key: the sha256 of the tool version, the job kind,
every option and every source's sha256 (and, for a mixture, its layers' keys),
so :mod:`leanbake.scene.build` can tell from the manifests alone what is up to date.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import PurePosixPath

from leanbake import __version__
from leanbake.core import inputs, pipeline
from leanbake.layers import mixture as layers_mod
from leanbake.formats import manifest
from leanbake.options import BakeOptions
from leanbake.core import precision
from leanbake.formats import registry
from leanbake import shaders as shaders_mod
from leanbake.errors import BadInput
from leanbake.fileio import sha256_file
from leanbake.scene.scene_manifest import load_scene_manifest
from leanbake.scene.scenefile import Material, Scene, Target, error_at, load as load_scene



@dataclass
class Job:
    """One bake: ``kind`` lean | combined | mixture, written as ``target/name`` (posix, relative).

    Parameters
    ----------
    id : str
        ``TARGET/OUTPUT`` (``_LAYER`` for a layer, ``.mix`` for a mixture).
    target, material : str
        The scene's target and material names.
    kind : str
        ``lean``, ``combined`` or ``mixture``.
    name : str
        Base path relative to OUTDIR, e.g. ``godot/water_swell``.
    options : BakeOptions
        The shared options of the outputs.
    sources : list of str
        Absolute source paths (lean, combined) in layer order.
    layer_options : list of BakeOptions
        Per source, its options.
    layer_names : list of str
        Per source, its layer name.
    weights : list of float
        A combined bake's layer weights.
    depends : list of str
        Ids of the layer jobs of a mixture.
    layer_manifests : list of str
        Their manifests, relative to OUTDIR.
    shininess : float
        The scene's Blinn-Phong exponent.
    key : str
        sha256 hex of everything the outputs depend on.
    reason : str
        Why the job is planned.
    memory : int
        Peak bytes the job needs (:func:`job_memory`).
    """
    id: str
    target: str
    material: str
    kind: str
    name: str                   # base path relative to OUTDIR, e.g. "godot/water_swell"
    options: BakeOptions        # the shared options of the outputs
    sources: list[str]          # absolute source paths (lean, combined) in layer order
    layer_options: list[BakeOptions]
    layer_names: list[str]
    weights: list[float] = field(default_factory=list)
    depends: list[str] = field(default_factory=list)  # ids of the layer jobs of a mixture
    layer_manifests: list[str] = field(default_factory=list)  # their manifests, relative to OUTDIR
    shininess: float = precision.DEFAULT_SHININESS
    key: str = ""
    reason: str = ""
    memory: int = 0             # peak bytes the job needs (see job_memory)

    @property
    def manifest(self) -> str:
        """The job's manifest, relative to OUTDIR.

        Returns
        -------
        str
            ``name`` + ``.mix.json`` (mixture) or ``.lean.json``.
        """
        suffix = manifest.MIX_SUFFIX if self.kind == "mixture" else manifest.SUFFIX
        return self.name + suffix

    @property
    def roles(self) -> tuple[str, ...]:
        """The texture roles the job writes.

        Returns
        -------
        tuple of str
            ``("mix",)`` or ``("lean1", "lean2")``.
        """
        return ("mix",) if self.kind == "mixture" else ("lean1", "lean2")

    def files(self) -> list[str]:
        """Every file this job writes, relative to OUTDIR, manifest last.

        Returns
        -------
        list of str
            POSIX relative paths: textures per container and role, shaders, manifest.
        """
        folder, _, base = self.name.rpartition("/")
        shader_files = [f"{folder}/{f}" if folder else f for lang in self.options.shaders
                        for f in shaders_mod.file_names(base, lang)]
        return ([f"{self.name}.{r}.{c}" for c in self.options.formats for r in self.roles] + shader_files
                + [self.manifest])

    def record(self) -> dict:
        """The job's entry in ``plan --json`` and the scene manifest.

        Returns
        -------
        dict
            ``id``, ``target``, ``material``, ``kind``, ``manifest``, ``files``, ``key``, ``reason``.
        """
        return {"id": self.id, "target": self.target, "material": self.material, "kind": self.kind,
                "manifest": self.manifest, "files": self.files(), "key": self.key, "reason": self.reason}


@dataclass
class LeftOut:
    """An output the plan leaves out, and why.

    Parameters
    ----------
    target, material : str
        The target and material (``*`` for every material).
    output : str
        The output left out, relative to OUTDIR.
    reason : str
        One line.
    """
    target: str
    material: str
    output: str
    reason: str

    def record(self) -> dict:
        """The entry in ``plan --json``.

        Returns
        -------
        dict
            ``target``, ``material``, ``output``, ``reason``.
        """
        return {"target": self.target, "material": self.material, "output": self.output, "reason": self.reason}


@dataclass
class Plan:
    """A planned scene: the jobs, what is left out, and the measured approximation errors.

    Parameters
    ----------
    scene : Scene
        The loaded scene.
    jobs : list of Job
        In dependency order (layer jobs before their mixture).
    left_out : list of LeftOut
        Outputs not built.
    analysis : dict
        Approximation-error cache: key -> summary.
    """
    scene: Scene
    jobs: list[Job]
    left_out: list[LeftOut]
    analysis: dict            # approximation-error cache: key -> summary

    def record(self) -> dict:
        """The plan as ``plan --json`` prints it.

        Returns
        -------
        dict
            ``scene``, ``targets``, ``outputs`` (job records) and ``left_out``.
        """
        return {"scene": self.scene.name, "targets": [t.name for t in self.scene.targets],
                "outputs": [j.record() for j in self.jobs], "left_out": [x.record() for x in self.left_out]}


#: Extra bytes per texel for each layer a combined bake holds beyond the first (its slopes), measured.
LAYER_BYTES_PER_TEXEL = 64


def job_memory(kind: str, size: tuple[int, int], layers: int = 1, *, options: BakeOptions | None = None,
               channels: int = 1, itemsize: int = 2) -> int:
    """Peak bytes of memory a job needs, from leanbake's own estimate of a bake.

    A single bake (``lean``) that takes the banded pipeline
    (:func:`leanbake.core.pipeline.takes_banded_path`) needs what that pipeline's memory model says
    (:func:`leanbake.core.pipeline.memory_need`, i.e. :func:`leanbake.core.banded.memory_need`:
    the decoded map, the EXR levels kept until level 0 is written, a few
    bands), the same figure the bake checks before it reads pixels.  Other
    bakes hold whole float64 chains (:func:`leanbake.core.inputs.bake_memory`);
    a combined bake holds every layer's slopes besides; a mixture holds both
    layers' LEAN chains: two bakes' worth.

    Parameters
    ----------
    kind : str
        ``lean``, ``combined`` or ``mixture``.
    size : tuple of int
        (width, height) in texels.
    layers : int
        Sources a combined bake reads.
    options : BakeOptions, optional
        A ``lean`` job's bake options (None: the in-memory estimate).
    channels, itemsize : int
        The source's channels and bytes per channel, as decoded.

    Returns
    -------
    int
        Bytes.
    """
    w, h = size
    if kind == "mixture":
        return 2 * inputs.bake_memory(w, h)
    if kind == "lean" and options is not None and pipeline.takes_banded_path(options):
        return pipeline.memory_need(options)(w, h, channels, itemsize)
    return inputs.bake_memory(w, h) + max(0, layers - 1) * w * h * LAYER_BYTES_PER_TEXEL


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, allow_nan=False).encode()).hexdigest()


def _key(job: Job, source_sha: dict[str, str], dep_keys: list[str]) -> str:
    return _digest({"tool": __version__, "kind": job.kind, "name": job.name, "options": job.options.record(),
                    "layers": [{"sha256": source_sha[s], "options": o.record(), "name": n}
                               for s, o, n in zip(job.sources, job.layer_options, job.layer_names)],
                    "weights": job.weights, "depends": dep_keys, "shininess": job.shininess})


def _pct(x: float) -> str:
    return f"{100 * x:.3g}%"


def plan(scene: Scene, cache: dict | None = None) -> Plan:
    """Plan ``scene``; ``cache`` holds approximation errors from an earlier build (key -> summary).

    Parameters
    ----------
    scene : Scene
        The loaded scene.
    cache : dict, optional
        Approximation-error cache of an earlier build.

    Returns
    -------
    Plan
        BadInput (at the scene's material) when two materials write one file.
    """
    cache = dict(cache or {})
    jobs: list[Job] = []
    left: list[LeftOut] = []
    sources = {str(d.source): d.source for m in scene.materials for d in m.layers}  # a shared one once
    sha = {key: sha256_file(path) for key, path in sources.items()}
    layout = {str(d.source): lay for m in scene.materials for d, lay in zip(m.layers, m.layouts)}
    owners: dict[str, str] = {}
    by_name = {m.name: m for m in scene.materials}  # a lookup per job: a scan would be quadratic

    def add(job: Job, dep_keys: list[str] = ()) -> Job:
        mat = by_name[job.material]
        for f in job.files():
            if f in owners:
                raise error_at(scene, ("materials", mat.name),
                               f"writes {f}, which material {owners[f]!r} writes too; give one of them "
                               "another output = \"...\"")
            owners[f] = job.material
        job.key = _key(job, sha, list(dep_keys))
        channels, itemsize = layout.get(job.sources[0], (1, 2)) if job.sources else (1, 2)
        job.memory = job_memory(job.kind, mat.size, len(job.sources),
                                options=job.layer_options[0] if job.layer_options else None,
                                channels=channels, itemsize=itemsize)
        jobs.append(job)
        return job

    for target in scene.targets:
        for mat in scene.materials:
            _plan_material(scene, target, mat, add, left, sha, cache)
        for container in registry.CONTAINERS.values():  # a default container a target leaves out
            if container.written_by_default and container.name not in target.options.formats:
                used = " and ".join(registry.CONTAINERS[c].title for c in target.options.formats)
                left.append(LeftOut(target.name, "*", f"{container.title} textures",
                                    f"{container.title} left out: target {target.name} uses {used}"))
    return Plan(scene, jobs, left, cache)


def _plan_material(scene: Scene, target: Target, mat: Material, add, left: list, sha: dict, cache: dict) -> None:
    base = mat.options(target.options)
    out = str(PurePosixPath(target.name) / mat.output)
    jid = f"{target.name}/{mat.output}"

    def lean_job(job_id, name, decls, kind, reason, weights=()):
        return add(Job(job_id, target.name, mat.name, kind, name, base, [str(d.source) for d in decls],
                       [d.options(base) for d in decls], [d.name for d in decls], list(weights),
                       shininess=scene.shininess, reason=reason))

    if mat.mode == "single":
        lean_job(jid, out, mat.layers, "lean", "single layer")
        return
    if mat.mode == "weights":
        w = ", ".join(f"{x:g}" for x in mat.weights)
        lean_job(jid, out, mat.layers, "combined", f"weights fixed at [{w}]: pre-combined", mat.weights)
        for d in mat.layers:
            left.append(LeftOut(target.name, mat.name, f"{out}_{d.name}.lean*",
                                "per-layer LEAN maps left out: weights fixed, pre-combined"))
        left.append(LeftOut(target.name, mat.name, f"{out}.mix", "mixture left out: weights fixed, pre-combined"))
        return
    why = ("layers move relative to each other" if mat.mode == "relative_motion"
           else "weights chosen at run time")
    layer_jobs = [lean_job(f"{jid}_{d.name}", f"{out}_{d.name}", [d], "lean", f"layer of {mat.name}: {why}")
                  for d in mat.layers]
    left.append(LeftOut(target.name, mat.name, f"{out}.lean*", f"combined LEAN left out: {why}"))
    if mat.mode == "relative_motion":
        left.append(LeftOut(target.name, mat.name, f"{out}.mix",
                            "mixture left out: layers move relative to each other"))
        return
    err = approximation_error(scene, mat, base, sha, cache)
    if err < mat.tolerance:
        left.append(LeftOut(target.name, mat.name, f"{out}.mix",
                            f"mixture left out: approximation error {_pct(err)} below the "
                            f"{_pct(mat.tolerance)} tolerance"))
        return
    add(Job(f"{jid}.mix", target.name, mat.name, "mixture", out, base.replace(bake_roughness=None), [], [], [],
            depends=[j.id for j in layer_jobs], layer_manifests=[j.manifest for j in layer_jobs],
            shininess=scene.shininess,
            reason=f"approximation error {_pct(err)} above the {_pct(mat.tolerance)} tolerance"),
        [j.key for j in layer_jobs])


def approximation_error(scene: Scene, mat: Material, options: BakeOptions, sha: dict, cache: dict) -> float:
    """Largest sigma_rel (see :func:`leanbake.layers.mixture.approximation_error`) of a material's layer pair.

    Measured at weights (1, 1) and the scene's shininess; cached by a key of
    the sources' sha256 and every option that changes it.

    Parameters
    ----------
    scene : Scene
        The scene (its shininess, and for messages).
    mat : Material
        A two-layer material.
    options : BakeOptions
        The target's options for the material.
    sha : dict
        Source path -> sha256 hex.
    cache : dict
        key -> summary; updated in place.

    Returns
    -------
    float
        sigma_rel, dimensionless.
    """
    key = _digest({"tool": __version__, "sources": [sha[str(d.source)] for d in mat.layers],
                   "options": [d.options(options).record() for d in mat.layers],
                   "shininess": scene.shininess})
    if key not in cache:
        lay = [layers_mod.Layer(str(d.source), d.options(options), d.name) for d in mat.layers]
        try:
            rep = layers_mod.report(lay, options, shininess=scene.shininess)
        except BadInput as e:
            raise error_at(scene, ("materials", mat.name, "layers"), str(e)) from None
        cache[key] = {"max_sigma_rel": rep["max_sigma_rel"], "max_peak_rel": rep["max_peak_rel"],
                      "material": mat.name}
    return cache[key]["max_sigma_rel"]


def _in_target(path: str) -> str:
    """A path relative to OUTDIR shown relative to its target's directory."""
    parts = PurePosixPath(path).parts
    return PurePosixPath(*parts[1:]).as_posix() if len(parts) > 1 else path


def format_table(p: Plan, status: dict[str, str] | None = None) -> str:
    """The plan as a text table; ``status``: job id -> 'up to date' / 'build' (optional).

    Parameters
    ----------
    p : Plan
        The plan.
    status : dict, optional
        Job id -> status text (default ``planned``).

    Returns
    -------
    str
        Lines, the last a count of outputs planned and left out.
    """
    rows = [("TARGET", "MATERIAL", "OUTPUT", "KIND", "STATUS", "REASON")]
    for j in p.jobs:
        files = ", ".join(_in_target(f) for f in j.files()[:-1])
        rows.append((j.target, j.material, files, j.kind, (status or {}).get(j.id, "planned"), j.reason))
    for x in p.left_out:
        rows.append((x.target, x.material, _in_target(x.output), "-", "left out", x.reason))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:5], widths)) + "  " + r[5] for r in rows]
    lines.append(f"{len(p.jobs)} outputs planned, {len(p.left_out)} left out")
    return "\n".join(line.rstrip() for line in lines)


def make_plan(scene_path, outdir=None, shaders=None) -> Plan:
    """Load and plan a scene, reusing the measured errors cached in ``outdir``'s scene manifest.

    ``shaders``: shading languages replacing the scene's own (see :func:`~leanbake.scene.scenefile.load`).

    Parameters
    ----------
    scene_path : str or Path
        The scene TOML file.
    outdir : str or Path, optional
        The output directory whose scene manifest holds the cache.
    shaders : list of str, optional
        Shading languages replacing the scene's own.

    Returns
    -------
    Plan
    """
    old = load_scene_manifest(outdir) if outdir is not None else None
    return plan(load_scene(scene_path, shaders), (old or {}).get("analysis"))
