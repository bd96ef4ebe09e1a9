"""The bake: one height or normal map in, a mipmapped LEAN texture pair out.

Library entry point: :func:`bake`.  The output set for a source named NAME:

* ``NAME.lean1.{exr,dds,ktx2}`` = (N.x, N.y, N.z, M.xy)
* ``NAME.lean2.{exr,dds,ktx2}`` = (B.x, B.y, M.xx, M.yy)
* ``NAME.lean.json``, the manifest (see :mod:`leanbake.formats.manifest`).

:func:`write_textures` is shared with the layer tools, which store other
4-channel quantities (mixture cross terms) the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from leanbake import workers
from leanbake.core import banded, inputs, maths, precision
from leanbake.core.banded import LEAN_LAYOUT
from leanbake import shaders as shaders_mod
from leanbake.core.encoding import ENCODINGS, EncodedTexture, encode_levels
from leanbake.errors import BadInput, LeanbakeError, OutputError
from leanbake.fileio import OutputSet, base_name_problem, ensure_dir, sha256_file
from leanbake.formats import exr, manifest, registry
from leanbake.options import BakeOptions
from leanbake.progress import Progress

@dataclass
class Source:
    """A decoded input: the image in its file's type, its kind and its manifest record.

    ``slopes`` (float64, the whole map) are made on first use, by the
    in-memory tools (layers, reports); a bake streams them in bands instead.

    Parameters
    ----------
    path : str
        The input file.
    image : leanbake.core.inputs.SourceImage
        The decoded image, (H, W, C) in the file's type.
    kind : str
        ``height`` or ``normal``.
    record : dict
        The manifest's ``source`` entry (path, sha256, kind, size, pixel type).
    options : BakeOptions
        The options the slopes are made with.
    """
    path: str
    image: inputs.SourceImage
    kind: str
    record: dict
    options: BakeOptions

    @property
    def size(self) -> tuple[int, int]:
        """The image size.

        Returns
        -------
        tuple of int
            (width, height) in texels.
        """
        h, w = self.image.shape[:2]
        return w, h

    @cached_property
    def slopes(self) -> inputs.Slopes:
        """The level-0 slopes, decoded once; BadInput on too much clamping.

        Returns
        -------
        leanbake.core.inputs.Slopes
            (H, W, 2) float64 texel-space slopes in the ``options.normal_y`` frame.
        """
        o = self.options
        slopes = inputs.source_slopes(self.image, self.kind, height_scale=o.height_scale,
                                      normal_y=o.normal_y, edge=o.edge, slope_filter=o.slope_filter,
                                      input_normal_y=o.input_normal_y)
        inputs.check_clamping(self.path, slopes, o.max_clamped)
        return slopes


def memory_need(options: BakeOptions) -> inputs.MemoryNeed:
    """The peak-memory estimate of a bake with ``options``, for the refusal check.

    The box filter runs the banded pipeline (:func:`banded.memory_need`: the
    decoded map, a few bands, what the EXR writers hold); the tent filter the
    in-memory float64 one.

    Parameters
    ----------
    options : BakeOptions
        The bake's options (mip filter, formats, EXR pixel type).

    Returns
    -------
    leanbake.core.inputs.MemoryNeed
        ``need(width, height, channels, bytes per channel) -> bytes``.
    """
    if options.mip_filter != "box":
        return inputs.in_memory_need
    def need(w: int, h: int, c: int, channel_bytes: int) -> int:
        held = exr.kept_bytes(w, h, 4, options.exr_type, options.exr_compression) \
            if "exr" in options.formats else 0
        return banded.memory_need(w, h, c, channel_bytes, writer_bytes=held)
    return need


def load_source(path, options: BakeOptions, base_dir, *, slopes: bool = True) -> Source:
    """Read and classify one input; with ``slopes``, decode them and fail on too much clamping.

    ``base_dir``: the manifest's directory, which the recorded path is relative to.
    ``slopes=False`` (a bake): the memory check is the bake's own
    (:func:`memory_need`), slopes and clamping are left to the bake, and a
    one-channel integer map is decoded as the bake reads it
    (:meth:`leanbake.core.inputs.SourceImage.decoding`).

    Parameters
    ----------
    path : str or Path
        The height or normal map.
    options : BakeOptions
        Kind, slope and clamping options.
    base_dir : str or Path
        The directory the recorded path is made relative to.
    slopes : bool
        Decode the slopes now.

    Returns
    -------
    Source
        The decoded input and its manifest record.
    """
    # a bake (no slopes now) decodes a one-channel map's rows beside its statistics pass
    img = inputs.read_image(path, inputs.in_memory_need if slopes else memory_need(options), progressive=not slopes)
    kind = inputs.detect_kind(img, options.kind)
    if kind == "height":
        inputs.check_height_range(img, options.height_scale, path)
    h, w, c = img.shape
    record = {"path": manifest.relpath(path, base_dir), "sha256": sha256_file(path), "kind": kind,
              "kind_requested": options.kind, "width": w, "height": h, "channels": c,
              "pixel_type": img.pixel_type}
    src = Source(str(path), img, kind, record, options)
    if slopes:
        src.slopes  # noqa: B018  (decode now: fail early on clamping)
    return src


def lean_levels(b: np.ndarray, options: BakeOptions,
                channels: tuple[str, ...] = maths.CHANNELS) -> list[np.ndarray]:
    """The float64 LEAN mip chain of level-0 slopes ``b``: (h, w, len(channels)) per level.

    ``--bake-roughness`` S adds 1/S to the M.xx and M.yy channels.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes.
    options : BakeOptions
        Mip filter, edge mode and ``bake_roughness`` (a Blinn-Phong exponent S).
    channels : tuple of str
        Names from :data:`leanbake.core.maths.CHANNELS`.

    Returns
    -------
    list of ndarray
        (h, w, len(channels)) float64 per level, level 0 first, down to 1x1.
    """
    levels = maths.mip_chain(maths.moments(b, channels), mip_filter=options.mip_filter,
                             edge=options.edge)
    if options.bake_roughness is not None:
        diagonal = [k for k, c in enumerate(channels) if c in ("M.xx", "M.yy")]
        for lv in levels:
            lv[..., diagonal] += 1.0 / options.bake_roughness
    return levels


def lean_roles(b: np.ndarray, options: BakeOptions) -> dict[str, list[np.ndarray]]:
    """The LEAN pair's float64 mip chains, role -> (h, w, 4) levels, one role per thread.

    Parameters
    ----------
    b : ndarray
        (H, W, 2) texel-space slopes.
    options : BakeOptions
        As for :func:`lean_levels`.

    Returns
    -------
    dict
        ``lean1`` (N.x, N.y, N.z, M.xy) and ``lean2`` (B.x, B.y, M.xx, M.yy) ->
        (h, w, 4) float64 per level.
    """
    with workers.thread_pool() as pool:  # the process's thread budget
        chains = pool.map(lambda channels: lean_levels(b, options, channels), LEAN_LAYOUT.values())
        return dict(zip(LEAN_LAYOUT, chains))


@dataclass
class WrittenTextures:
    """Records for a manifest, and what each container decodes to per role.

    Parameters
    ----------
    records : list of dict
        The manifest's texture records, in write order.
    encoded : dict
        Container -> role -> :class:`EncodedTexture` (``stored`` freed once written).
    """
    records: list[dict] = field(default_factory=list)
    encoded: dict[str, dict[str, EncodedTexture]] = field(default_factory=dict)


def write_textures(out: OutputSet, outdir: Path, name: str, role_levels: dict[str, list[np.ndarray]],
                   layout: dict[str, tuple[str, ...]], options: BakeOptions,
                   progress: Progress) -> WrittenTextures:
    """Quantize and stage every role in every chosen container.

    Parameters
    ----------
    out : OutputSet
        Where the files are staged.
    outdir : Path
        The output directory; files are ``NAME.ROLE.CONTAINER`` in it.
    name : str
        The output base name.
    role_levels : dict
        role -> float64 mip chain, (h, w, 4) per level, largest first.
    layout : dict
        role -> the 4 channel semantics (``N.x`` ...).
    options : BakeOptions
        The containers, pixel formats and edge mode.
    progress : Progress
        Progress lines.

    Returns
    -------
    WrittenTextures
        The manifest's texture records (sha256 of the staged bytes) and the
        encoded textures per container and role.  The textures are encoded on
        two threads (numpy and OpenImageIO release the GIL); records keep a
        fixed order, so the output stays deterministic.
    """
    jobs = [(pf, role, out.stage(outdir / f"{name}.{role}.{pf.container}"))
            for pf in options.pixel_formats().values() for role in role_levels]
    wrap = "periodic" if options.edge == "wrap" else "clamp"

    def run(job) -> tuple[dict, EncodedTexture]:
        pf, role, tmp = job
        progress.step(f"{name}: {role}.{pf.container}")
        levels = role_levels[role]
        coded = encode_levels(levels, ENCODINGS[pf.encoding], keep_decoded=False)
        try:
            registry.CONTAINERS[pf.container].write(tmp, coded.stored, pf, layout[role], wrap,
                                                    **registry.write_options(pf.container, options))
        except LeanbakeError as e:
            raise OutputError(out.name_targets(str(e))) from None
        h, w = levels[0].shape[:2]
        record = {
            "role": role, "path": f"{name}.{role}.{pf.container}", "sha256": sha256_file(tmp),
            "container": pf.container, "pixel_format": pf.record(), "encoding": pf.encoding,
            "width": w, "height": h, "levels": len(levels), "rounding": "down",
            "channels": [{"name": registry.RGBA[k], "semantic": sem, "scale": float(coded.scale[k]),
                          "offset": float(coded.offset[k]), "max_error": float(coded.bound[k])}
                         for k, sem in enumerate(layout[role])],
        }
        return record, coded

    written = WrittenTextures()
    with workers.thread_pool() as pool:  # the process's thread budget
        for (pf, role, _), (record, coded) in zip(jobs, pool.map(run, jobs)):
            written.records.append(record)
            written.encoded.setdefault(pf.container, {})[role] = coded
            coded.stored = []  # written; free the memory
    return written


def takes_banded_path(options: BakeOptions) -> bool:
    """Whether a bake with ``options`` runs the banded pipeline (:mod:`leanbake.core.banded`).

    The banded pipeline keeps no whole chain, so the features that need one take the
    in-memory float64 path: the tent filter, an engine's import, ``auto`` formats.  Both
    count the per-texel criterion.  (Mixtures and combined bakes are always in memory.)

    Parameters
    ----------
    options : BakeOptions
        The bake's options.

    Returns
    -------
    bool
    """
    return options.mip_filter == "box" and options.engine is None and not options.has_auto()


def default_name(path) -> str:
    """Output base name of an input: its file name without extension.

    Parameters
    ----------
    path : str or Path
        The input file.

    Returns
    -------
    str
        The name up to its first ``.``, or ``texture`` if that is empty.
    """
    return Path(path).name.split(".")[0] or "texture"


def manifest_path(outdir, name: str) -> Path:
    """Where the manifest of ``name`` goes in ``outdir``.

    Parameters
    ----------
    outdir : str or Path
        The output directory.
    name : str
        The output base name.

    Returns
    -------
    Path
        ``outdir / (name + manifest.SUFFIX)``.
    """
    return Path(outdir) / f"{name}{manifest.SUFFIX}"


def bake(source, outdir, options: BakeOptions = BakeOptions(), *, name: str | None = None,
         progress: Progress | None = None, build: dict | None = None,
         shininess: float | None = None, allow_unsafe: bool = False,
         loaded: Source | None = None, precision_mode: str = "global",
         tau: float = precision.DEFAULT_TAU, precision_map=None,
         precision_map_levels: bool = False, root=None) -> dict:
    """Bake one height or normal map into ``outdir``; returns the manifest written.

    Nothing in ``outdir`` changes unless every output was written completely,
    and ``outdir`` is created only once the source is decoded.
    ``build``: an optional record (e.g. a scene build's key) stored as the
    manifest's ``build`` entry.  ``shininess``: the shading exponent the map
    is meant for; above the max safe shininess of a written encoding the bake
    fails before writing anything, unless ``allow_unsafe`` (see
    :func:`leanbake.core.precision.check_shininess`; the manifest's ``shininess`` entry records it).
    ``loaded``: ``source`` already decoded by :func:`load_source` with these
    options and ``outdir`` as base (saves decoding it again).
    ``precision_mode``: what ``shininess`` is checked against: ``global``
    (Olano's eps_V), ``texel`` (the per-texel minimum) or ``texel:p001`` /
    ``p01`` / ``p50`` (a quantile over texels); ``tau``: the per-texel
    criterion's tolerance (see :func:`leanbake.core.precision.texel_safe_shininess_of`).
    ``precision_map``: an EXR path to write s_max per texel of level 0 to
    (every level as a mip chain with ``precision_map_levels``).

    Parameters
    ----------
    source : str or Path
        The height or normal map.
    outdir : str or Path
        The output directory.
    options : BakeOptions
        Bake options.
    name : str, optional
        Output base name (default :func:`default_name` of ``source``).
    progress : Progress, optional
        Progress lines on stderr (default quiet).
    build : dict, optional
        Stored as the manifest's ``build`` entry.
    shininess : float, optional
        Blinn-Phong exponent to check the written encodings against.
    allow_unsafe : bool
        Write even above the safe limit (recorded).
    loaded : Source, optional
        ``source`` already decoded.
    precision_mode : str
        ``global``, ``texel`` or ``texel:QUANTILE``.
    tau : float
        Per-texel tolerance (> 0).
    precision_map : str or Path, optional
        An ``.exr`` for s_max per texel.
    precision_map_levels : bool
        Write every level of the precision map.
    root : str or Path, optional
        A directory ``outdir`` lies in, reached from it through real directories only: every
        file is written and renamed through them (a scene build's OUTDIR; see
        :class:`leanbake.fileio.OutputSet`).

    Returns
    -------
    dict
        The manifest as written (``NAME.lean.json`` in ``outdir``).
    """
    with OutputSet(root) as out:
        return stage_bake(out, source, outdir, options, name=name, progress=progress, build=build,
                          shininess=shininess, allow_unsafe=allow_unsafe, loaded=loaded,
                          precision_mode=precision_mode, tau=tau, precision_map=precision_map,
                          precision_map_levels=precision_map_levels)


def stage_bake(out: OutputSet, source, outdir, options: BakeOptions = BakeOptions(), *,
               name: str | None = None, progress: Progress | None = None, build: dict | None = None,
               shininess: float | None = None, allow_unsafe: bool = False,
               loaded: Source | None = None, precision_mode: str = "global",
               tau: float = precision.DEFAULT_TAU, precision_map=None,
               precision_map_levels: bool = False) -> dict:
    """:func:`bake`, staging every file in ``out`` (the caller commits it with the rest of its set).

    Parameters
    ----------
    out : OutputSet
        Where every file is staged; nothing is committed here.
    source, outdir, options
        As for :func:`bake`.
    name, progress, build, shininess, allow_unsafe, loaded, precision_mode, tau, precision_map, precision_map_levels
        As for :func:`bake`.

    Returns
    -------
    dict
        The manifest staged.
    """
    progress = progress or Progress(quiet=True)
    out.read_only(source)  # no output option may name the source
    name = name or default_name(source)
    why = base_name_problem(name)
    if why:
        raise BadInput(f"output name {name!r} {why}")
    precision.check_engine(options.resolved(False))  # before anything is read or made
    progress.step(f"{name}: reading {source}")
    precision_mode = precision.parse_precision_mode(precision_mode)
    tau = precision.check_tau(tau)
    if precision_map is not None:
        precision.check_precision_map_path(precision_map)
    is_banded = takes_banded_path(options)
    src = loaded or load_source(source, options, outdir, slopes=not is_banded)
    outdir = ensure_dir(outdir, out.root)
    if is_banded:
        written, stats, b_max, texel = _banded_textures(
            out, outdir, name, src, options, progress, tau,
            None if precision_map is None else (precision_map, precision_map_levels))
        shading = None
        if shininess is not None and precision_mode == "global":
            progress.step(f"{name}: max safe shininess of every pixel format")
            shading = _banded_shininess(src, options, written.stats, shininess, allow_unsafe, str(source),
                                        written.coded)
        elif shininess is not None:
            shading = precision.check_texel_shininess(
                {pf.label: texel[c] for c, pf in options.pixel_formats().items()}, shininess,
                precision_mode, allow_unsafe, str(source))
        progress.step(f"{name}: manifest and commit")
        doc = {
            **manifest.header("lean", name, build), "source": src.record,
            "options": options.record(), "conventions": options.conventions(),
            "stats": stats,
            "textures": written.records,
            "precision": precision.manifest_precision(b_max, written.encoded, texel),
            **({"shininess": shading} if shading is not None else {}),
        }
        shaders_mod.stage(out, outdir, doc, options.shaders)
        manifest.stage(out, manifest_path(outdir, name), doc)
        progress.step(f"{name}: done")
        return doc
    progress.step(f"{name}: mip chain {src.size[0]}x{src.size[1]}")
    roles = lean_roles(src.slopes.b, options)
    b_max = float(np.abs(src.slopes.b).max())  # the mean slope never exceeds level 0's
    if shininess is None or precision_mode != "global":
        shading, wide = None, False
    else:
        shading, wide = precision.check_shininess(roles, b_max, options, shininess, allow_unsafe, str(source))
    written_options = options.resolved(wide)  # "auto" pixel formats made concrete
    precision.check_engine(written_options)
    progress.step(f"{name}: per-texel precision")
    texel, texel_levels = precision.texel_records(roles, written_options.pixel_formats(), tau)
    if shininess is not None and precision_mode != "global":
        shading = precision.check_texel_shininess(
            {pf.label: texel[c] for c, pf in written_options.pixel_formats().items()}, shininess,
            precision_mode, allow_unsafe, str(source))
    if precision_map is not None:
        precision.write_precision_map(out, precision_map, texel_levels, precision_map_levels)
    written = write_textures(out, outdir, name, roles, LEAN_LAYOUT, written_options, progress)
    doc = {
        **manifest.header("lean", name, build), "source": src.record,
        "options": options.record(), "conventions": options.conventions(),
        "stats": {"texels": src.slopes.texels, "clamped_texels": src.slopes.clamped,
                  "invalid_texels": src.slopes.invalid},
        "textures": written.records,
        "precision": precision.manifest_precision(b_max, written.encoded, texel),
        **({"shininess": shading} if shading is not None else {}),
    }
    doc.update(precision.engine_entry(written_options, roles, b_max, doc["precision"]))
    shaders_mod.stage(out, outdir, doc, options.shaders)
    manifest.stage(out, manifest_path(outdir, name), doc)
    progress.step(f"{name}: done")
    return doc


@dataclass
class _BandedWritten(WrittenTextures):
    """:class:`WrittenTextures` of a banded bake, with what its shininess table needs."""
    stats: object = None
    coded: dict = field(default_factory=dict)
    bands: object = None


def _banded_textures(out, outdir, name, src, options, progress, tau, precision_map):
    """The banded pipeline: (written textures, stats record, b_max, container -> per-texel record).

    Every file is staged in ``out`` and written band by band by its
    container's stream writer; the per-texel criterion is counted as the
    texels are quantized.  ``precision_map``: None or (path, every level).
    """
    w, h = src.size
    written_pf = list(options.pixel_formats().values())
    bands = banded.ImageBands(src.image, src.kind, options)
    progress.step(f"{name}: statistics {w}x{h}")
    with src.image.decoding():   # a progressively read map: its rows are decoded as this pass reads them
        stats = banded.plan(bands, options, [ENCODINGS[pf.encoding] for pf in written_pf])
    if stats.complete:  # else the write pass counts, and the check runs before anything is committed
        inputs.check_clamp_counts(src.path, stats.texels, stats.clamped, stats.invalid, options.max_clamped)
    levels = len(maths.level_sizes(w, h))
    wrap = "periodic" if options.edge == "wrap" else "clamp"
    files, targets, smap = [], [], None
    try:
        for pf in written_pf:
            for role in LEAN_LAYOUT:
                tmp = out.stage(outdir / f"{name}.{role}.{pf.container}")
                writer = registry.open_stream(tmp, w, h, levels, pf, LEAN_LAYOUT[role], wrap, options)
                files.append((pf, role, tmp, writer))
                targets.append(banded.Target(ENCODINGS[pf.encoding], role, writer))
        if precision_map is not None:
            smap = precision.open_precision_map(out, precision_map[0], w, h, levels if precision_map[1] else 1)
        progress.step(f"{name}: {levels} levels, {stats.dtype} pipeline, {len(targets)} textures, "
                      "per-texel precision")
        result = banded.run(bands, options, stats, targets,
                            progress=lambda text: progress.step(f"{name}: {text}"), texel=True, tau=tau,
                            texel_map=smap)
        progress.step(f"{name}: closing and hashing {len(files)} files")
        inputs.check_clamp_counts(src.path, stats.texels, stats.clamped, stats.invalid, options.max_clamped)

        def finish(f):
            writer = f[3]
            if hasattr(writer, "sha256"):   # hashed as written, only the out-of-order part read back
                digest = writer.sha256()
                writer.close()
                return digest
            writer.close()
            return sha256_file(f[2])
        with workers.thread_pool() as pool:  # the process's thread budget
            hashes = list(pool.map(finish, files))
        if smap is not None:
            smap.close()
    except LeanbakeError as e:
        for f in files:
            f[3].abort()
        if smap is not None:
            smap.abort()
        if isinstance(e, BadInput):
            raise
        # every file staged so far, a writer that failed while opening its file included
        raise OutputError(out.name_targets(str(e))) from None
    except BaseException:
        for f in files:
            f[3].abort()
        if smap is not None:
            smap.abort()
        raise
    written = _BandedWritten(stats=stats, coded=result.coded, bands=bands)
    for (pf, role, tmp, _), digest in zip(files, hashes):
        coded = result.coded[(pf.encoding, role)]
        written.records.append({
            "role": role, "path": f"{name}.{role}.{pf.container}", "sha256": digest,
            "container": pf.container, "pixel_format": pf.record(), "encoding": pf.encoding,
            "width": w, "height": h, "levels": levels, "rounding": "down",
            "channels": [{"name": registry.RGBA[k], "semantic": sem, "scale": float(coded.scale[k]),
                          "offset": float(coded.offset[k]), "max_error": float(coded.bound[k])}
                         for k, sem in enumerate(LEAN_LAYOUT[role])],
        })
        written.encoded.setdefault(pf.container, {})[role] = coded
    texel = {pf.container: result.texel[pf.encoding] for pf in written_pf}
    stats_record = {"texels": stats.texels, "clamped_texels": stats.clamped, "invalid_texels": stats.invalid}
    return written, stats_record, stats.b_max, texel


def _banded_shininess(src, options, stats, shininess, allow_unsafe, where, coded):
    """The manifest's global ``shininess`` record of a banded bake: the pixel formats that are not
    written are measured too (a second pass over the bands, no texels kept)."""
    bands = banded.ImageBands(src.image, src.kind, options)
    every = [ENCODINGS[e] for e in dict.fromkeys(registry.ENCODING_LABELS.values())]
    coded = banded.measure(bands, options, stats, every, coded)
    shading, _ = precision.check_shininess(None, stats.b_max, options, shininess, allow_unsafe, where,
                                           files=precision.shininess_table(coded, stats.b_max))
    return shading
