"""The scene manifest ``OUTDIR/leanbake-scene.json``: its schema, reading it, and job status.

The read side of a scene build, shared by ``build`` (which writes the scene
manifest) and ``check`` (which only reads): finding the output manifests in
an output directory and telling whether a planned job is up to date.
Schema: ``leanbake/data/schemas/scene.schema.json``.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from importlib import resources
from pathlib import Path, PurePosixPath as PurePath
from typing import TYPE_CHECKING

import jsonschema

from leanbake.errors import BadInput
from leanbake.fileio import sha256_file
from leanbake.formats import manifest

if TYPE_CHECKING:
    from leanbake.scene.plan import Job, Plan

SCENE_MANIFEST = "leanbake-scene.json"
SCENE_FORMAT = "leanbake-scene"


@lru_cache(maxsize=1)
def scene_schema() -> dict:
    """The scene manifest's JSON Schema shipped in the package."""
    return json.loads(resources.files("leanbake.data.schemas").joinpath("scene.schema.json").read_text())


def load_scene_manifest(outdir) -> dict | None:
    """The scene manifest in ``outdir``, or None when there is none (or it is not valid)."""
    path = Path(outdir) / SCENE_MANIFEST
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        jsonschema.validate(doc, scene_schema())
        return doc
    except (OSError, ValueError, jsonschema.ValidationError):
        return None


def find_manifests(outdir) -> list[str]:
    """Every leanbake output manifest under ``outdir``, relative posix paths, sorted."""
    outdir = Path(outdir)
    found = []
    for root, _dirs, files in os.walk(outdir):
        for f in files:
            if f.endswith(manifest.SUFFIXES) and not f.startswith("."):
                found.append((Path(root) / f).relative_to(outdir).as_posix())
    return sorted(found)


def job_status(job: "Job", outdir: Path) -> str:
    """'up to date' or why the job must run ('missing', 'changed', ...)."""
    mpath = outdir / job.manifest
    if not mpath.is_file():
        return "missing"
    try:
        doc = manifest.load(mpath)
    except BadInput:
        return "unreadable manifest"
    if doc.get("build", {}).get("key") != job.key:
        return "sources, options or tool changed"
    for tex in doc["textures"]:
        p = mpath.parent / tex["path"]
        if not p.is_file() or sha256_file(p) != tex["sha256"]:
            return f"{tex['path']} missing or modified"
    if {t["container"] for t in doc["textures"]} != set(job.options.formats):
        return "containers changed"
    for ly in doc.get("layers", []):
        link = ly.get("manifest")
        if link:
            p = mpath.parent / link["path"]
            if not p.is_file() or sha256_file(p) != link["sha256"]:
                return f"layer {link['path']} changed"
    return "up to date"


def scene_manifest(p: "Plan", outdir: Path) -> dict:
    """The index of every output, for engine import."""
    outputs = []
    for j in p.jobs:
        mpath = outdir / j.manifest
        doc = manifest.load(mpath)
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
