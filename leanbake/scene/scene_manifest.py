"""The scene manifest ``OUTDIR/leanbake-scene.json``: its schema, reading it, and job status.

The read side of a scene build, shared by ``build`` (which writes the scene
manifest) and ``check`` (which only reads): finding the output manifests in
an output directory and telling whether a planned job is up to date.
Schema: ``leanbake/data/schemas/scene.schema.json``.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath as PurePath
from typing import TYPE_CHECKING

from leanbake import paths
from leanbake.errors import BadInput
from leanbake.fileio import sha256_file
from leanbake.formats import manifest

if TYPE_CHECKING:
    from leanbake.scene.plan import Job, Plan

SCENE_MANIFEST = "leanbake-scene.json"
SCENE_FORMAT = "leanbake-scene"


#: The scene manifest's JSON Schema, shipped in the package (leanbake/data/schemas/).
SCENE_SCHEMA = "scene.schema.json"


def read_scene_manifest(outdir) -> dict:
    """The scene manifest in ``outdir``, schema-validated.

    Parameters
    ----------
    outdir : str or Path
        The output directory.

    Returns
    -------
    dict
        The scene manifest.

    Raises
    ------
    BadInput
        One line: a symlink out of ``outdir`` (:class:`leanbake.paths.PathRefused`: not
        read, as no output manifest there is), missing, not a regular file, too large or too
        deeply nested (see :func:`leanbake.formats.manifest.read_json`), not JSON or not valid.
    """
    path = paths.confine(outdir, SCENE_MANIFEST)
    doc = manifest.read_json(path, "scene manifest")
    error = manifest.schema_error(doc, SCENE_SCHEMA)
    if error:
        raise BadInput(f"{path}: not a valid leanbake scene manifest {error}")
    return doc


def load_scene_manifest(outdir) -> dict | None:
    """The scene manifest in ``outdir``, or None when there is none (or it is not valid).

    Parameters
    ----------
    outdir : str or Path
        The output directory.

    Returns
    -------
    dict or None
    """
    try:
        return read_scene_manifest(outdir)
    except BadInput:
        return None


def find_manifests(outdir) -> list[str]:
    """Every leanbake output manifest under ``outdir``, relative posix paths, sorted.

    Parameters
    ----------
    outdir : str or Path
        The output directory (hidden files are skipped).

    Returns
    -------
    list of str
    """
    outdir = Path(outdir)
    found = []
    for root, _dirs, files in os.walk(outdir):
        for f in files:
            if f.endswith(manifest.SUFFIXES) and not f.startswith("."):
                found.append((Path(root) / f).relative_to(outdir).as_posix())
    return sorted(found)


def job_status(job: "Job", outdir: Path) -> str:
    """'up to date' or why the job must run ('missing', 'changed', ...).

    Every path read from the manifest must pass :func:`leanbake.paths.confine`
    (inside ``outdir``); a refused one makes the job run again, and nothing
    it names is opened.

    Parameters
    ----------
    job : Job
        A planned job.
    outdir : Path
        The output directory.

    Returns
    -------
    str
        ``up to date`` or a one-line reason.
    """
    try:
        mpath = paths.confine(outdir, job.manifest, root=outdir)
    except paths.PathRefused as e:
        return f"manifest path refused ({e.reason})"
    if not mpath.is_file():
        return "missing"
    try:
        doc = manifest.load(mpath)
    except BadInput:
        return "unreadable manifest"
    if doc.get("build", {}).get("key") != job.key:
        return "sources, options or tool changed"
    for tex in doc["textures"]:
        try:
            p = paths.confine(mpath.parent, tex["path"], root=outdir)
        except paths.PathRefused as e:
            return f"texture path refused ({e.reason})"
        if paths.regular_source(p) is not None or sha256_file(p) != tex["sha256"]:
            return f"{tex['path']} missing or modified"
    if {t["container"] for t in doc["textures"]} != set(job.options.formats):
        return "containers changed"
    for ly in doc.get("layers", []):
        link = ly.get("manifest")
        if link:
            p = mpath.parent / link["path"]  # a linked layer is only read
            if paths.regular_source(p) is not None or sha256_file(p) != link["sha256"]:
                return f"layer {link['path']} changed"
    return "up to date"


def scene_manifest(p: "Plan", outdir: Path, written: dict | None = None) -> dict:
    """The index of every output, for engine import.

    Parameters
    ----------
    p : Plan
        The plan built (every job's manifest exists in ``outdir``).
    outdir : Path
        The output directory.
    written : dict, optional
        Job id -> the manifest its bake returned, for jobs this build ran:
        those are not read back (and schema-validated) again.  Every other
        job's manifest is loaded from ``outdir``.

    Returns
    -------
    dict
        The scene manifest: scene, targets, outputs (with texture paths
        relative to ``outdir`` and sha256), left_out and the analysis cache.
    """
    outputs = []
    for j in p.jobs:
        mpath = outdir / j.manifest
        doc = (written or {}).get(j.id) or manifest.load(mpath)
        outputs.append({**j.record(), "sha256": sha256_file(mpath),
                        "textures": [{"path": (PurePath(j.manifest).parent / t["path"]).as_posix(),
                                      "role": t["role"], "container": t["container"], "sha256": t["sha256"]}
                                     for t in doc["textures"]]})
    return {"format": SCENE_FORMAT, "format_version": 1, "tool": manifest.tool_record(),
            "scene": {"name": p.scene.name, "path": manifest.relpath(p.scene.path, outdir),
                      "sha256": p.scene.sha256},
            "targets": [{"name": t.name, "spec": t.spec, "formats": list(t.options.formats),
                         "normal_y": t.options.normal_y} for t in p.scene.targets],
            "outputs": outputs, "left_out": [x.record() for x in p.left_out], "analysis": p.analysis}
