"""`leanbake check`: CI asset checks of baked outputs.

:func:`check` verifies one manifest, or every leanbake manifest under a
directory (and the scene manifest there), and returns one
:class:`Problem` per failure:

======================= ======================================================
category                meaning
======================= ======================================================
``path``                a path read from a manifest or the scene manifest breaks
                        the confinement rule (:mod:`leanbake.paths`), or a source
                        is not a regular file; it is never opened or hashed
``missing``             a manifest, texture, shader or linked layer file is absent
``hash``                a file's sha256 differs from the one recorded
``unreadable``          a manifest or texture cannot be parsed
``format``              a texture's header (container, pixel format, channels)
                        differs from its manifest; its pixels are not read
``stale``               a source changed (or vanished) since the bake, or a shader
                        is not what this leanbake generates for its manifest
``levels``              a mip level is missing, extra or of the wrong size (from
                        the header, before any pixel is read)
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

Memory: textures are streamed level by level in row bands of about
``BAND_TEXELS`` texels (both textures of a LEAN pair side by side, for the PSD
test), so the peak memory does not grow with the texture size.  Numeric
warnings are silenced: non-finite values are reported as ``invalid``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leanbake import paths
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
    """One problem ``check`` found.

    Parameters
    ----------
    file : str
        The file it is about.
    category : str
        ``missing``, ``path``, ``format``, ``levels``, ``stale`` ... (one word).
    detail : str
        One line.
    """
    file: str
    category: str
    detail: str

    def line(self) -> str:
        """The problem as one output line.

        Returns
        -------
        str
            ``FILE: CATEGORY: DETAIL``.
        """
        return f"{self.file}: {self.category}: {self.detail}"

    def record(self) -> dict:
        """The problem in ``check --json``.

        Returns
        -------
        dict
            ``file``, ``category``, ``detail``.
        """
        return {"file": self.file, "category": self.category, "detail": self.detail}


@dataclass
class Report:
    """Everything ``check`` found.

    Parameters
    ----------
    problems : list of Problem
        In the order found.
    manifests, textures : int
        How many were checked.
    """
    problems: list[Problem]
    manifests: int = 0
    textures: int = 0

    @property
    def ok(self) -> bool:
        """Whether no problem was found.

        Returns
        -------
        bool
        """
        return not self.problems

    def summary(self) -> str:
        """The last line of ``check``'s output.

        Returns
        -------
        str
            ``check: OK: ...`` or ``check: FAILED: ..., N problems``.
        """
        what = f"{self.manifests} manifests, {self.textures} textures"
        if self.ok:
            return f"check: OK: {what}, no problems"
        return f"check: FAILED: {what}, {len(self.problems)} problem{'s' if len(self.problems) != 1 else ''}"

    def record(self) -> dict:
        """The report as ``check --json`` prints it.

        Returns
        -------
        dict
            ``ok``, ``manifests``, ``textures``, ``problems`` and ``summary``.
        """
        return {"ok": self.ok, "manifests": self.manifests, "textures": self.textures,
                "problems": [p.record() for p in self.problems], "summary": self.summary()}


#: Texels per row band when streaming a texture (8 MiB per decoded texture; EXR bands are whole tile rows).
BAND_TEXELS = 1 << 18


def _check_sources(mpath: Path, doc: dict, out: list[Problem]) -> None:
    sources = [doc["source"]] if "source" in doc else [ly["source"] for ly in doc.get("layers", [])]
    for src in sources:
        p = mpath.parent / src["path"]  # a source may lie anywhere; it is only read
        why = paths.regular_source(p)
        if why == "missing":
            out.append(Problem(str(mpath), "stale", f"source {src['path']} no longer exists"))
        elif why is not None:
            out.append(Problem(str(mpath), "path", f"source {src['path']} {why}; not read"))
        elif sha256_file(p) != src["sha256"]:
            out.append(Problem(str(mpath), "stale", f"source {src['path']} changed since the bake"))


def _open_texture(mpath: Path, tex: dict, root: Path | None, out: list[Problem]):
    """Verify one texture file up to its header; returns an open reader or None."""
    try:
        path = paths.confine(mpath.parent, tex["path"], root=root)
    except paths.PathRefused as e:
        out.append(Problem(str(mpath), "path", f"texture path {e.path}: {e.reason}; not opened"))
        return None
    where = str(path)
    why = paths.regular_source(path)
    if why == "missing":
        out.append(Problem(where, "missing", f"listed in {mpath.name} but not found"))
        return None
    if why is not None:
        out.append(Problem(where, "path", f"{why}; not opened"))
        return None
    if sha256_file(path) != tex["sha256"]:
        out.append(Problem(where, "hash", f"sha256 differs from {mpath.name}; the file was modified"))
    try:
        reader = registry.open_texture(path, tex["container"])
    except LeanbakeError as e:
        out.append(Problem(where, "unreadable", _one_line(str(e).removeprefix(f"{path}: "))))
        return None
    expect = maths.level_sizes(tex["width"], tex["height"])
    if tex["levels"] != len(expect):
        out.append(Problem(where, "levels", f"manifest lists {tex['levels']} levels, a full chain has {len(expect)}"))
    found = header_problems(tex, reader.header)
    for category, detail in found:
        out.append(Problem(where, category, detail))
    if found:
        reader.close()
        return None
    return reader


def header_problems(texture: dict, header: registry.TextureHeader) -> list[tuple[str, str]]:
    """How a file's header disagrees with its manifest record ``texture``, before any pixel is read.

    Parameters
    ----------
    texture : dict
        A manifest's texture record.
    header : leanbake.formats.registry.TextureHeader
        The file's header.

    Returns
    -------
    list of (category, detail)
        ``format`` for the pixel format or the channel count; ``levels`` for
        the level count and sizes.  Empty when they agree.
    """
    out = []
    c = registry.container(texture["container"])
    want = registry.manifest_format(c.name, texture["pixel_format"])
    if want != header.pixel_format:
        named = f"{c.title} {want}" if want else f"{texture['pixel_format']} (no {c.title} format)"
        out.append(("format", f"pixel format {c.title} {header.pixel_format} in the file, {named} in the manifest"))
    if header.channels != len(texture["channels"]):
        out.append(("format", f"{header.channels} channels in the file, {len(texture['channels'])} "
                              "in the manifest"))
    if len(header.level_sizes) != texture["levels"]:
        out.append(("levels", f"{len(header.level_sizes)} levels in the file, {texture['levels']} in the manifest"))
    expect = maths.level_sizes(texture["width"], texture["height"])
    for k, (size, exp) in enumerate(zip(header.level_sizes, expect)):
        if tuple(size) != tuple(exp):
            out.append(("levels", f"level {k} is {size[0]}x{size[1]}x{header.channels}, "
                                  f"expected {exp[0]}x{exp[1]}x{len(texture['channels'])}"))
            break
    return out


def _one_line(text: str) -> str:
    return " ".join(text.split())


class _Pixels:
    """Streaming verdicts over one texture or one LEAN pair: NaN/Inf counts and the PSD test."""

    def __init__(self, mpath: Path, out: list[Problem]):
        self.mpath, self.out = mpath, out

    def scan(self, items: list[tuple[dict, object, str]], psd: tuple[str, float] | None) -> None:
        """``items``: (manifest record, open reader, file label); ``psd``: (container, tolerance) or None.

        Every reader is read level by level in row bands; with ``psd`` the
        items are lean1 and lean2 of one container, read band by band together.
        """
        bad = [0] * len(items)
        band = math.lcm(*(r.band for _, r, _ in items))
        levels = min(len(r.header.level_sizes) for _, r, _ in items)
        try:
            for lv in range(levels):
                worst, n_bad = 0.0, 0
                w, h = items[0][1].header.level_sizes[lv]
                step = max(band, (max(1, BAND_TEXELS // w) // band) * band)
                for y0 in range(0, h, step):
                    y1 = min(h, y0 + step)
                    decoded = []
                    for i, (tex, reader, _label) in enumerate(items):
                        d = manifest.decode_levels(tex, [reader.rows(lv, y0, y1)])[0]
                        bad[i] += int(d.size - np.count_nonzero(np.isfinite(d)))
                        decoded.append((tex, [d]))
                    if psd is not None:
                        ch = manifest.semantic_levels(decoded)[0]
                        v = maths.psd_violation(maths.sigma(np.stack([ch[c] for c in maths.CHANNELS], axis=-1)))
                        finite = v[np.isfinite(v)]
                        if finite.size:
                            worst = max(worst, float(finite.max()))
                            n_bad += int(np.count_nonzero(finite > psd[1]))
                if psd is not None and worst > psd[1]:
                    self.out.append(Problem(str(self.mpath), "psd",
                                            f"{psd[0]} level {lv}: Sigma not PSD at {n_bad} texels, by up to "
                                            f"{worst:.3g} (quantization allows {psd[1]:.3g})"))
        except LeanbakeError as e:
            label = items[0][2] if len(items) == 1 else str(self.mpath)
            self.out.append(Problem(label, "unreadable", _one_line(str(e))))
        for (_tex, _reader, label), n in zip(items, bad):
            if n:
                self.out.append(Problem(label, "invalid", f"{n} texel values decode to NaN or Inf"))


def _psd_tolerance(mpath: Path, doc: dict, container: str, by_role: dict, out: list[Problem]) -> float | None:
    """2 eps_V for a container's LEAN pair, or None when the PSD test does not apply."""
    if doc["kind"] not in ("lean", "combined") or set(by_role) != {"lean1", "lean2"}:
        return None
    bound = doc["precision"].get(container, {}).get("variance_error_bound")
    if bound is None:
        return None
    have = {ch["semantic"] for tex, _ in by_role.values() for ch in tex["channels"]}
    missing = [c for c in maths.CHANNELS if c not in have]
    if missing:
        out.append(Problem(str(mpath), "unreadable", f"{container} textures do not hold {', '.join(missing)}"))
        return None
    sizes = {tuple(map(tuple, r.header.level_sizes)) for _, r in by_role.values()}
    if len(sizes) > 1:
        out.append(Problem(str(mpath), "levels", f"{container}: lean1 and lean2 differ in size"))
        return None
    return 2.0 * bound + 1e-12


def _check_mixture(mpath: Path, doc: dict, out: list[Problem]) -> None:
    size = (doc["textures"][0]["width"], doc["textures"][0]["height"])
    for i, ly in enumerate(doc["layers"]):
        link = ly.get("manifest")
        if not link:
            continue
        lp = mpath.parent / link["path"]  # a linked layer may lie anywhere; it is only read
        why = paths.regular_source(lp)
        if why == "missing":
            out.append(Problem(str(mpath), "mixture", f"layer {i} manifest {link['path']} is missing"))
            continue
        if why is not None:
            out.append(Problem(str(mpath), "path", f"layer {i} manifest {link['path']} {why}; not read"))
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


def check_manifest(mpath, report: Report, root=None) -> None:
    """Append every problem of one output manifest (and its textures) to ``report``.

    Parameters
    ----------
    mpath : path-like
        The manifest.
    report : Report
        Receives the problems and the counts.
    root : path-like, optional
        The output directory being checked: texture paths must stay inside it
        too (they always must stay inside the manifest's own directory).

    Returns
    -------
    None
    """
    mpath = Path(mpath)
    report.manifests += 1
    why = paths.regular_source(mpath)
    if why == "missing":
        report.problems.append(Problem(str(mpath), "missing", "manifest not found"))
        return
    if why is not None:
        report.problems.append(Problem(str(mpath), "path", f"{why}; not read"))
        return
    try:
        doc = manifest.load(mpath)
    except BadInput as e:
        report.problems.append(Problem(str(mpath), "unreadable", _one_line(str(e).removeprefix(f"{mpath}: "))))
        return
    with np.errstate(all="ignore"):  # non-finite values are reported as `invalid`
        _check_sources(mpath, doc, report.problems)
        containers: dict[str, dict] = {}
        try:
            for tex in doc["textures"]:
                report.textures += 1
                reader = _open_texture(mpath, tex, root, report.problems)
                if reader is not None:
                    where = str(mpath.parent / tex["path"])
                    containers.setdefault(tex["container"], {})[tex["role"]] = (tex, reader, where)
            pixels = _Pixels(mpath, report.problems)
            for container, by_role in containers.items():
                tol = _psd_tolerance(mpath, doc, container, {k: v[:2] for k, v in by_role.items()},
                                     report.problems)
                if tol is not None:
                    pixels.scan([by_role["lean1"], by_role["lean2"]], (container, tol))
                    rest = [v for k, v in by_role.items() if k not in ("lean1", "lean2")]
                else:
                    rest = list(by_role.values())
                for item in rest:
                    pixels.scan([item], None)
        finally:
            for by_role in containers.values():
                for _tex, reader, _where in by_role.values():
                    reader.close()
    if doc["kind"] == "mixture":
        _check_mixture(mpath, doc, report.problems)
    _check_shaders(mpath, doc, report.problems, root)


def _check_shaders(mpath: Path, doc: dict, out: list[Problem], root=None) -> None:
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
        try:
            path = paths.confine(mpath.parent, rec["path"], root=root)
        except paths.PathRefused as e:
            out.append(Problem(str(mpath), "path", f"shader path {e.path}: {e.reason}; not opened"))
            continue
        why = paths.regular_source(path)
        if why == "missing":
            out.append(Problem(str(mpath), "missing", f"shader {rec['path']} not found"))
            continue
        if why is not None:
            out.append(Problem(str(path), "path", f"{why}; not opened"))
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
    """Problems of OUTDIR's scene manifest; returns the manifests it lists (those with acceptable paths)."""
    path = outdir / scene_manifest.SCENE_MANIFEST
    if not os.path.lexists(path):
        return set()
    try:
        doc = scene_manifest.read_scene_manifest(outdir)
    except paths.PathRefused as e:
        report.problems.append(Problem(str(path), "path", f"{e.reason}; not read"))
        return set()
    except BadInput as e:
        report.problems.append(Problem(str(path), "unreadable", _one_line(str(e).removeprefix(f"{path}: "))))
        return set()
    listed = set()

    def confined(rel, what: str) -> Path | None:
        try:
            return paths.confine(outdir, rel, root=outdir)
        except paths.PathRefused as e:
            report.problems.append(Problem(str(path), "path", f"{what} {e.path}: {e.reason}; not opened"))
            return None

    for o in doc["outputs"]:
        for f in o["files"]:
            confined(f, "file")
        for t in o["textures"]:
            confined(t["path"], "texture")
        mp = confined(o["manifest"], "manifest")
        if mp is None:
            continue
        listed.add(o["manifest"])
        if paths.regular_source(mp) is None and sha256_file(mp) != o["sha256"]:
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

    Parameters
    ----------
    path : str or Path
        A manifest or an output directory.
    scene : str or Path, optional
        The scene file the directory was built from.
    shaders : list of str, optional
        The shading languages of ``build --shaders``.

    Returns
    -------
    Report
    """
    path = Path(path)
    report = Report([])
    if path.is_dir():
        found = set(scene_manifest.find_manifests(path))
        listed = _check_scene_manifest(path, report)
        for m in sorted(listed - found):
            report.problems.append(Problem(str(path / m), "missing", f"listed in {scene_manifest.SCENE_MANIFEST}"))
        for m in sorted(found):
            try:
                paths.confine(path, m, root=path)  # a manifest symlinked out of OUTDIR is not read
            except paths.PathRefused as e:
                report.manifests += 1
                report.problems.append(Problem(str(path / m), "path", f"{e.reason}; not read"))
                continue
            check_manifest(path / m, report, root=path)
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
