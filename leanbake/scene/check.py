"""`leanbake check`: CI asset checks of baked outputs.

:func:`check` verifies one manifest, or every leanbake manifest under a
directory (and the scene manifest there), and returns one
:class:`Problem` per failure:

======================= ======================================================
category                meaning
======================= ======================================================
``missing``             a manifest, texture, shader or linked layer file is absent
``hash``                a file's sha256 differs from the one recorded
``unreadable``          a manifest or texture cannot be parsed
``stale``               a source changed (or vanished) since the bake, or a shader
                        is not what this leanbake generates for its manifest
``levels``              a mip level is missing, extra or of the wrong size
``invalid``             a texel decodes to NaN or Inf
``psd``                 Sigma = M - B B^T is not positive semi-definite by more
                        than the quantization allows: psd_violation > 2 eps_V
                        (the spectral norm of a 2x2 symmetric error whose
                        entries are bounded by eps_V is at most 2 eps_V)
``mixture``             a mixture does not belong to its linked layers
``plan``                outputs do not match what the scene plans
``temp``                a stale leanbake temporary file (its writer was killed;
                        the next ``build`` removes it).  The lock file
                        ``.leanbake.lock`` is never a problem.
======================= ======================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leanbake.scene import plan as plan_mod, scene_manifest
from leanbake.formats import registry
from leanbake.formats import manifest
from leanbake.core import maths
from leanbake import fileio
from leanbake import shaders
from leanbake.errors import BadInput, LeanbakeError
from leanbake.fileio import sha256_file


@dataclass
class Problem:
    file: str
    category: str
    detail: str

    def line(self) -> str:
        return f"{self.file}: {self.category}: {self.detail}"

    def record(self) -> dict:
        return {"file": self.file, "category": self.category, "detail": self.detail}


@dataclass
class Report:
    problems: list[Problem]
    manifests: int = 0
    textures: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        what = f"{self.manifests} manifests, {self.textures} textures"
        if self.ok:
            return f"check: OK: {what}, no problems"
        return f"check: FAILED: {what}, {len(self.problems)} problem{'s' if len(self.problems) != 1 else ''}"

    def record(self) -> dict:
        return {"ok": self.ok, "manifests": self.manifests, "textures": self.textures,
                "problems": [p.record() for p in self.problems], "summary": self.summary()}


def _check_sources(mpath: Path, doc: dict, out: list[Problem]) -> None:
    sources = [doc["source"]] if "source" in doc else [ly["source"] for ly in doc.get("layers", [])]
    for src in sources:
        p = mpath.parent / src["path"]
        if not p.is_file():
            out.append(Problem(str(mpath), "stale", f"source {src['path']} no longer exists"))
        elif sha256_file(p) != src["sha256"]:
            out.append(Problem(str(mpath), "stale", f"source {src['path']} changed since the bake"))


def _check_texture(mpath: Path, tex: dict, out: list[Problem]) -> list[np.ndarray] | None:
    """Verify one texture file; returns its decoded levels or None."""
    path = mpath.parent / tex["path"]
    where = str(path)
    if not path.is_file():
        out.append(Problem(where, "missing", f"listed in {mpath.name} but not found"))
        return None
    if sha256_file(path) != tex["sha256"]:
        out.append(Problem(where, "hash", f"sha256 differs from {mpath.name}; the file was modified"))
    try:
        stored = registry.read_levels(path, tex["container"])
    except LeanbakeError as e:
        out.append(Problem(where, "unreadable", str(e).removeprefix(f"{path}: ")))
        return None
    expect = maths.level_sizes(tex["width"], tex["height"])
    if tex["levels"] != len(expect):
        out.append(Problem(where, "levels", f"manifest lists {tex['levels']} levels, a full chain has {len(expect)}"))
    if len(stored) != tex["levels"]:
        out.append(Problem(where, "levels", f"{len(stored)} levels in the file, {tex['levels']} in the manifest"))
    for k, (lv, size) in enumerate(zip(stored, expect)):
        if (lv.shape[1], lv.shape[0]) != size or lv.shape[2] != 4:
            out.append(Problem(where, "levels", f"level {k} is {lv.shape[1]}x{lv.shape[0]}x{lv.shape[2]}, "
                                                f"expected {size[0]}x{size[1]}x4"))
            return None
    decoded = manifest.decode_levels(tex, stored)
    bad = sum(int(np.count_nonzero(~np.isfinite(d))) for d in decoded)
    if bad:
        out.append(Problem(where, "invalid", f"{bad} texel values decode to NaN or Inf"))
    return decoded


def _check_psd(mpath: Path, doc: dict, container: str, by_role: dict, out: list[Problem]) -> None:
    if set(by_role) != {"lean1", "lean2"}:
        return
    bound = doc["precision"].get(container, {}).get("variance_error_bound")
    if bound is None:
        return
    tol = 2.0 * bound + 1e-12
    levels = manifest.semantic_levels([by_role["lean1"], by_role["lean2"]])
    missing = [c for c in maths.CHANNELS if levels and c not in levels[0]]
    if missing:
        out.append(Problem(str(mpath), "unreadable", f"{container} textures do not hold {', '.join(missing)}"))
        return
    for lv, channels in enumerate(levels):
        if len({channels[c].shape for c in maths.CHANNELS}) > 1:
            out.append(Problem(str(mpath), "levels", f"{container} level {lv}: lean1 and lean2 differ in size"))
            return
        arr = np.stack([channels[c] for c in maths.CHANNELS], axis=-1)
        with np.errstate(invalid="ignore"):
            v = maths.psd_violation(maths.sigma(arr))
        worst = float(np.nanmax(v)) if v.size else 0.0
        if worst > tol:
            n = int(np.count_nonzero(v > tol))
            out.append(Problem(str(mpath), "psd", f"{container} level {lv}: Sigma not PSD at {n} texels, by up to "
                                                  f"{worst:.3g} (quantization allows {tol:.3g})"))


def _check_mixture(mpath: Path, doc: dict, out: list[Problem]) -> None:
    size = (doc["textures"][0]["width"], doc["textures"][0]["height"])
    for i, ly in enumerate(doc["layers"]):
        link = ly.get("manifest")
        if not link:
            continue
        lp = mpath.parent / link["path"]
        if not lp.is_file():
            out.append(Problem(str(mpath), "mixture", f"layer {i} manifest {link['path']} is missing"))
            continue
        if sha256_file(lp) != link["sha256"]:
            out.append(Problem(str(mpath), "mixture", f"layer {i} manifest {link['path']} changed since the "
                                                      "mixture was baked; the mixture does not belong to it"))
        try:
            ldoc = manifest.load(lp)
        except BadInput as e:
            out.append(Problem(str(mpath), "mixture", f"layer {i}: {e}"))
            continue
        if ldoc.get("source", {}).get("sha256") != ly["source"]["sha256"]:
            out.append(Problem(str(mpath), "mixture", f"layer {i} {link['path']} was baked from another source"))
        lsize = (ldoc["textures"][0]["width"], ldoc["textures"][0]["height"])
        if lsize != size:
            out.append(Problem(str(mpath), "mixture", f"layer {i} is {lsize[0]}x{lsize[1]}, "
                                                      f"the mixture {size[0]}x{size[1]}"))


def check_manifest(mpath, report: Report) -> None:
    """Append every problem of one output manifest (and its textures) to ``report``."""
    mpath = Path(mpath)
    report.manifests += 1
    if not mpath.is_file():
        report.problems.append(Problem(str(mpath), "missing", "manifest not found"))
        return
    try:
        doc = manifest.load(mpath)
    except BadInput as e:
        report.problems.append(Problem(str(mpath), "unreadable", str(e).removeprefix(f"{mpath}: ")))
        return
    _check_sources(mpath, doc, report.problems)
    containers: dict[str, dict] = {}
    for tex in doc["textures"]:
        report.textures += 1
        decoded = _check_texture(mpath, tex, report.problems)
        if decoded is not None:
            containers.setdefault(tex["container"], {})[tex["role"]] = (tex, decoded)
    if doc["kind"] in ("lean", "combined"):
        for container, by_role in containers.items():
            _check_psd(mpath, doc, container, by_role, report.problems)
    if doc["kind"] == "mixture":
        _check_mixture(mpath, doc, report.problems)
    _check_shaders(mpath, doc, report.problems)


def _check_shaders(mpath: Path, doc: dict, out: list[Problem]) -> None:
    """Each listed shader file: present, its sha256, and the text this leanbake generates for the manifest."""
    recs = doc.get("shaders", [])
    if not recs:
        return
    try:
        _, layer_docs = shaders.load_with_layers(mpath)
    except BadInput as e:
        out.append(Problem(str(mpath), "unreadable", f"cannot regenerate the shaders: {e}"))
        return
    for rec in recs:
        path = mpath.parent / rec["path"]
        if not path.is_file():
            out.append(Problem(str(mpath), "missing", f"shader {rec['path']} not found"))
            continue
        if sha256_file(path) != rec["sha256"]:
            out.append(Problem(str(path), "hash", "sha256 differs from the manifest (edited after the bake)"))
            continue
        try:
            expected = dict(shaders.sources(doc, rec["lang"], container=rec.get("container"), layers=layer_docs))
        except BadInput as e:
            out.append(Problem(str(path), "unreadable", f"cannot regenerate the shader: {e}"))
            continue
        if expected.get(Path(rec["path"]).name) != path.read_text(encoding="utf-8"):
            out.append(Problem(str(path), "stale", "differs from what this leanbake generates for the manifest "
                                                    "(another version or other decode constants); "
                                                    "regenerate it with `leanbake shader`"))


def _check_scene_manifest(outdir: Path, report: Report) -> set[str]:
    """Problems of OUTDIR's scene manifest; returns the manifests it lists."""
    path = outdir / scene_manifest.SCENE_MANIFEST
    if not path.is_file():
        return set()
    doc = scene_manifest.load_scene_manifest(outdir)
    if doc is None:
        report.problems.append(Problem(str(path), "unreadable", "not a valid leanbake scene manifest"))
        return set()
    listed = set()
    for o in doc["outputs"]:
        listed.add(o["manifest"])
        mp = outdir / o["manifest"]
        if mp.is_file() and sha256_file(mp) != o["sha256"]:
            report.problems.append(Problem(str(mp), "hash", f"sha256 differs from {scene_manifest.SCENE_MANIFEST}"))
    return listed


def _check_plan(scene_path, outdir: Path, found: set[str], report: Report, shaders=None) -> None:
    p = plan_mod.make_plan(scene_path, outdir, shaders)  # reuses the measurements cached in the scene manifest
    planned = {j.manifest: j for j in p.jobs}
    for m, job in planned.items():
        if m not in found:
            report.problems.append(Problem(str(outdir / m), "plan", f"planned output {job.id} is missing"))
            continue
        status = scene_manifest.job_status(job, outdir)
        if status != "up to date":
            report.problems.append(Problem(str(outdir / m), "plan", f"does not match the scene's plan ({status})"))
    for m in sorted(found - set(planned)):
        report.problems.append(Problem(str(outdir / m), "plan", "not in the scene's plan (prune it with "
                                                                "`leanbake build --prune`)"))


def _check_temps(outdir: Path, report: Report) -> None:
    """One ``temp`` problem per stale temporary file under ``outdir`` (see :func:`leanbake.fileio.stale_temps`)."""
    for p in fileio.stale_temps(outdir):
        report.problems.append(Problem(str(p), "temp", "stale temporary file left by a killed leanbake run "
                                                       "(`leanbake build` removes it)"))


def check(path, scene=None, shaders=None) -> Report:
    """Check a manifest file or an output directory (optionally against a scene file).

    ``shaders``: with ``scene``, the shading languages it was built with when they
    replaced the scene's own (``build --shaders``).
    """
    path = Path(path)
    report = Report([])
    if path.is_dir():
        found = set(scene_manifest.find_manifests(path))
        listed = _check_scene_manifest(path, report)
        for m in sorted(listed - found):
            report.problems.append(Problem(str(path / m), "missing", f"listed in {scene_manifest.SCENE_MANIFEST}"))
        for m in sorted(found):
            check_manifest(path / m, report)
        _check_temps(path, report)
        if scene is not None:
            _check_plan(scene, path, found, report, shaders)
        if not found and not listed and scene is None:
            raise BadInput(f"{path}: no leanbake manifests found")
        return report
    if not path.exists():
        raise BadInput(f"{path}: no such file or directory")
    if scene is not None:
        raise BadInput("--scene needs an output directory, not a single manifest")
    check_manifest(path, report)
    return report
