"""The bake: one height or normal map in, a mipmapped LEAN texture pair out.

Library entry point: :func:`bake`.  The output set for a source named NAME:

* ``NAME.lean1.{exr,dds}`` = (N.x, N.y, N.z, M.xy)
* ``NAME.lean2.{exr,dds}`` = (B.x, B.y, M.xx, M.yy)
* ``NAME.lean.json``, the manifest (see :mod:`leanbake.formats.manifest`).

:func:`write_textures` is shared with the layer tools, which store other
4-channel quantities (mixture cross terms) the same way.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leanbake.formats import dds
from leanbake.formats import exr
from leanbake.core import inputs
from leanbake.formats import manifest
from leanbake.core import maths
from leanbake.core.encoding import ENCODINGS, Encoding, EncodedTexture, encode_levels
from leanbake.errors import BadInput
from leanbake.fileio import OutputSet, ensure_dir, sha256_file
from leanbake.progress import Progress

#: Texture roles and the semantic channel each RGBA channel holds.
LEAN_LAYOUT = {"lean1": ("N.x", "N.y", "N.z", "M.xy"),
               "lean2": ("B.x", "B.y", "M.xx", "M.yy")}
RGBA = ("R", "G", "B", "A")
CONTAINERS = ("exr", "dds")
EXR_TYPES = ("half", "float")
#: --dds-format name -> (encoding, DXGI format number)
DDS_FORMATS = {"unorm16": ("unorm16", 11), "snorm16": ("snorm16", 13), "float16": ("half", 10)}


@dataclass(frozen=True)
class BakeOptions:
    """Every option that affects the bytes of a bake.

    ``height_scale``: texels per stored height unit (unorm heights are [0, 1]).
    ``bake_roughness``: a shininess S whose 1/S is added to M.xx and M.yy, or
    None (the default: add 1/s at shading time).  ``max_clamped``: the largest
    fraction of texels that may be clamped to n.z = NZ_MIN before the bake fails.
    ``normal_y`` is the tangent-space convention of the outputs (and of the
    height-map slopes); ``input_normal_y`` that of an input normal map, when
    it differs (None: the same), in which case n.y is flipped on reading.
    """
    kind: str = "auto"
    normal_y: str = "gl"
    input_normal_y: str | None = None
    height_scale: float = 1.0
    edge: str = "wrap"
    slope_filter: str = "central"
    mip_filter: str = "box"
    bake_roughness: float | None = None
    exr_type: str = "half"
    dds_format: str = "unorm16"
    formats: tuple[str, ...] = CONTAINERS
    max_clamped: float = 0.01

    def __post_init__(self) -> None:
        choices = {"kind": inputs.KINDS, "normal_y": maths.NORMAL_Y, "edge": maths.EDGE_MODES,
                   "slope_filter": maths.SLOPE_FILTERS, "mip_filter": maths.MIP_FILTERS,
                   "exr_type": EXR_TYPES, "dds_format": tuple(DDS_FORMATS)}
        if self.input_normal_y is not None and self.input_normal_y not in maths.NORMAL_Y:
            raise BadInput(f"input_normal_y = {self.input_normal_y!r}; expected gl or dx")
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise BadInput(f"{key} = {getattr(self, key)!r}; expected one of {', '.join(allowed)}")
        if not self.formats or any(f not in CONTAINERS for f in self.formats):
            raise BadInput(f"formats = {','.join(self.formats)!r}; expected some of exr,dds")
        if not np.isfinite(self.height_scale):
            raise BadInput(f"height_scale = {self.height_scale}; must be finite")
        if self.bake_roughness is not None and not (self.bake_roughness > 0 and np.isfinite(self.bake_roughness)):
            raise BadInput(f"bake_roughness = {self.bake_roughness}; must be a positive shininess")
        if not 0 <= self.max_clamped <= 1:
            raise BadInput(f"max_clamped = {self.max_clamped}; must be a fraction in [0, 1]")

    def replace(self, **changes) -> "BakeOptions":
        return dataclasses.replace(self, **changes)

    def record(self) -> dict:
        """JSON form, for manifests and build hashes."""
        d = dataclasses.asdict(self)
        d["formats"] = list(self.formats)
        d["nz_min"] = maths.NZ_MIN
        return d

    def conventions(self) -> dict:
        return {
            "normal_y": self.normal_y,
            "tangent_y": "up (+Y, OpenGL)" if self.normal_y == "gl" else "down (-Y, DirectX)",
            "edge": self.edge, "mip_filter": self.mip_filter, "slope_filter": self.slope_filter,
            "height_scale": self.height_scale,
            "slope": "b = (n.x / n.z, n.y / n.z) = -grad(height)",
            "units": "texel-space slopes (height per texel)",
            "mip_rounding": "down",
            "baked_roughness": None if self.bake_roughness is None else 1.0 / self.bake_roughness,
        }

    def encodings(self) -> dict[str, tuple[Encoding, dict]]:
        """container -> (encoding, manifest pixel_format record), for each chosen container."""
        out = {}
        if "exr" in self.formats:
            out["exr"] = (ENCODINGS[self.exr_type], {"exr_type": self.exr_type})
        if "dds" in self.formats:
            enc, dxgi = DDS_FORMATS[self.dds_format]
            out["dds"] = (ENCODINGS[enc], {"dxgi_format": dxgi, "dxgi_name": dds.FORMAT_NAMES[dxgi]})
        return out


@dataclass
class Source:
    """A decoded input: its slopes and its manifest record."""
    path: str
    slopes: inputs.Slopes
    record: dict

    @property
    def size(self) -> tuple[int, int]:
        h, w = self.slopes.b.shape[:2]
        return w, h


def load_source(path, options: BakeOptions, base_dir) -> Source:
    """Read, classify and decode one input; fail on too much clamping.

    ``base_dir``: the manifest's directory, which the recorded path is relative to.
    """
    img = inputs.read_image(path)
    kind = inputs.detect_kind(img, options.kind)
    slopes = inputs.source_slopes(img, kind, height_scale=options.height_scale,
                                  normal_y=options.normal_y, edge=options.edge,
                                  slope_filter=options.slope_filter,
                                  input_normal_y=options.input_normal_y)
    inputs.check_clamping(str(path), slopes, options.max_clamped)
    h, w, c = img.shape
    record = {"path": manifest.relpath(path, base_dir), "sha256": sha256_file(path), "kind": kind,
              "kind_requested": options.kind, "width": w, "height": h, "channels": c,
              "pixel_type": img.pixel_type}
    return Source(str(path), slopes, record)


def lean_levels(b: np.ndarray, options: BakeOptions,
                channels: tuple[str, ...] = maths.CHANNELS) -> list[np.ndarray]:
    """The float64 LEAN mip chain of level-0 slopes ``b``: (h, w, len(channels)) per level.

    ``--bake-roughness`` S adds 1/S to the M.xx and M.yy channels.
    """
    levels = maths.mip_chain(maths.moments(b, channels), mip_filter=options.mip_filter,
                             edge=options.edge)
    if options.bake_roughness is not None:
        diagonal = [k for k, c in enumerate(channels) if c in ("M.xx", "M.yy")]
        for lv in levels:
            lv[..., diagonal] += 1.0 / options.bake_roughness
    return levels


def lean_roles(b: np.ndarray, options: BakeOptions) -> dict[str, list[np.ndarray]]:
    """The LEAN pair's float64 mip chains, role -> (h, w, 4) levels, one role per thread."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        chains = pool.map(lambda channels: lean_levels(b, options, channels), LEAN_LAYOUT.values())
        return dict(zip(LEAN_LAYOUT, chains))


@dataclass
class WrittenTextures:
    """Records for a manifest, and what each container decodes to per role."""
    records: list[dict] = field(default_factory=list)
    encoded: dict[str, dict[str, EncodedTexture]] = field(default_factory=dict)


def write_textures(out: OutputSet, outdir: Path, name: str, role_levels: dict[str, list[np.ndarray]],
                   layout: dict[str, tuple[str, ...]], options: BakeOptions,
                   progress: Progress,
                   precoded: dict[tuple[str, str], EncodedTexture] | None = None) -> WrittenTextures:
    """Quantize and stage every role in every chosen container.

    ``role_levels``: role -> float64 mip chain of (h, w, 4).  Files are
    ``NAME.ROLE.CONTAINER`` in ``outdir``; sha256 is taken of the staged bytes.
    ``precoded``: (encoding name, role) -> textures already quantized (by the
    shininess check), used instead of quantizing again.
    The textures are encoded on two threads (numpy and OpenImageIO release the
    GIL); records keep a fixed order, so the output stays deterministic.
    """
    precoded = precoded or {}
    jobs = [(container, enc, pixel_format, role, out.stage(outdir / f"{name}.{role}.{container}"))
            for container, (enc, pixel_format) in options.encodings().items()
            for role in role_levels]
    wrap = "periodic" if options.edge == "wrap" else "clamp"

    def run(job) -> tuple[dict, EncodedTexture]:
        container, enc, pixel_format, role, tmp = job
        progress.step(f"{name}: {role}.{container}")
        levels = role_levels[role]
        coded = precoded.get((enc.name, role)) or encode_levels(levels, enc, keep_decoded=False)
        if container == "exr":
            exr.write_exr(tmp, coded.stored, RGBA, enc.name, wrap=wrap,
                          attributes={"leanbake:semantics": ",".join(layout[role])})
        else:
            dds.write_dds(tmp, coded.stored, pixel_format["dxgi_format"])
        h, w = levels[0].shape[:2]
        record = {
            "role": role, "path": f"{name}.{role}.{container}", "sha256": sha256_file(tmp),
            "container": container, "pixel_format": pixel_format, "encoding": enc.name,
            "width": w, "height": h, "levels": len(levels), "rounding": "down",
            "channels": [{"name": RGBA[k], "semantic": sem, "scale": float(coded.scale[k]),
                          "offset": float(coded.offset[k]), "max_error": float(coded.bound[k])}
                         for k, sem in enumerate(layout[role])],
        }
        return record, coded

    written = WrittenTextures()
    with ThreadPoolExecutor(max_workers=2) as pool:
        for job, (record, coded) in zip(jobs, pool.map(run, jobs)):
            written.records.append(record)
            written.encoded.setdefault(job[0], {})[job[3]] = coded
            coded.stored = []  # written; free the memory
    return written


def lean_precision(b_max: float, coded: dict[str, EncodedTexture]) -> dict:
    """Olano's stored-variance error of a LEAN pair in one container.

    eps_V = max(eps_M, 2 max|B| eps_B), with eps_M and eps_B the largest errors
    of the M and B channels over every texel of every level and ``b_max`` the
    largest |B.x|, |B.y|: from the actual quantization errors
    (``variance_error``) and from the encoding's bounds
    (``variance_error_bound``).  ``max_safe_shininess`` is 1 / variance_error:
    shading with s above it may show artifacts.
    """
    l1, l2 = coded["lean1"], coded["lean2"]

    def eps_v(err1: np.ndarray, err2: np.ndarray) -> float:
        # lean1 = (N.x, N.y, N.z, M.xy); lean2 = (B.x, B.y, M.xx, M.yy)
        return float(max(err1[3], err2[2], err2[3], 2.0 * b_max * max(err2[0], err2[1])))

    actual = eps_v(l1.error, l2.error)
    return {"variance_error": actual, "variance_error_bound": eps_v(l1.bound, l2.bound),
            "max_safe_shininess": (1.0 / actual) if actual > 0 else None}


#: Every encoding a LEAN pair can be stored in, as named in messages -> encoding.
ENCODING_LABELS = {"EXR half": "half", "DDS float16": "half", "DDS unorm16": "unorm16",
                   "DDS snorm16": "snorm16", "EXR float": "float"}


def written_labels(options: BakeOptions) -> list[str]:
    """The ENCODING_LABELS of the containers ``options`` writes."""
    return ([f"EXR {options.exr_type}"] if "exr" in options.formats else []) + \
           ([f"DDS {options.dds_format}"] if "dds" in options.formats else [])


def safe_shininess(roles: dict[str, list[np.ndarray]], b_max: float,
                   keep: dict[tuple[str, str], EncodedTexture] | None = None,
                   keep_encodings: tuple[str, ...] = ()) -> dict[str, float | None]:
    """``max_safe_shininess`` of a LEAN pair in every encoding, quantized in memory (no files).

    ``roles``: lean1/lean2 float64 mip chains; ``b_max``: the largest |B.x|, |B.y|.
    Returns ENCODING_LABELS label -> 1/eps_V (None: no quantization error at all).
    The quantized textures of ``keep_encodings`` are put in ``keep`` as
    (encoding, role) -> EncodedTexture, for :func:`write_textures` to reuse.
    """
    jobs = [(enc, role) for enc in dict.fromkeys(ENCODING_LABELS.values()) for role in roles]
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip(jobs, pool.map(
            lambda job: encode_levels(roles[job[1]], ENCODINGS[job[0]], keep_decoded=False), jobs)))
    per_encoding = {}
    for enc in dict.fromkeys(ENCODING_LABELS.values()):
        coded = {role: done[(enc, role)] for role in roles}
        per_encoding[enc] = lean_precision(b_max, coded)["max_safe_shininess"]
        if keep is not None and enc in keep_encodings:
            keep.update({(enc, role): c for role, c in coded.items()})
        else:
            for c in coded.values():
                c.stored = []  # only the limit was needed
    return {label: per_encoding[enc] for label, enc in ENCODING_LABELS.items()}


def format_shininess(s: float | None) -> str:
    """A safe limit for messages, rounded *down* to 2 significant digits: 690, 27,000, 10⁸."""
    if s is None:
        return "any s"
    e = int(np.floor(np.log10(s)))
    if s < 1e6:
        step = 10.0 ** max(e - 1, -3)
        v = np.floor(s / step) * step
        return f"{v:,.0f}" if v >= 10 else f"{v:g}"
    m = np.floor(s / 10.0**e * 10) / 10
    sup = str(e).translate(str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹"))
    return f"10{sup}" if m == 1 else f"{m:g}·10{sup}"


def shininess_message(shininess: float, table: dict[str, float | None], unsafe: list[str]) -> str:
    """One line: which written encodings cannot hold ``shininess``, what each encoding holds."""
    def key(label):
        return np.inf if table[label] is None else table[label]
    holds = "; ".join(f"{label} holds s ≤ {format_shininess(table[label])}"
                      + (" for this map" if i == 0 else "")
                      for i, label in enumerate(sorted(table, key=key)))
    enough = [label for label in sorted(table, key=key) if key(label) >= shininess]
    return (f"shininess {shininess:g} is above the safe limit of {', '.join(unsafe)}: {holds}"
            + (f"; {', '.join(enough)} would hold it" if enough else "; no encoding holds it"))


def check_shininess(roles: dict[str, list[np.ndarray]], b_max: float, options: BakeOptions,
                    shininess: float, allow_unsafe: bool, where: str,
                    keep: dict[tuple[str, str], EncodedTexture] | None = None) -> dict:
    """The manifest's ``shininess`` record for a requested shading exponent.

    Fails (BadInput) when ``shininess`` exceeds the max safe shininess of any
    encoding that ``options`` writes, unless ``allow_unsafe``; the record's
    ``unsafe`` list then names them (the caller warns).  ``keep`` receives the
    quantized textures of the written encodings (see :func:`safe_shininess`).
    """
    if not (shininess > 0 and np.isfinite(shininess)):
        raise BadInput(f"shininess = {shininess}; must be a positive number")
    written = tuple(enc.name for enc, _ in options.encodings().values())
    table = safe_shininess(roles, b_max, keep, written)
    unsafe = [label for label in written_labels(options)
              if table[label] is not None and table[label] < shininess]
    if unsafe and not allow_unsafe:
        raise BadInput(f"{where}: {shininess_message(shininess, table, unsafe)}; "
                       "choose another encoding or pass --allow-unsafe")
    return {"requested": float(shininess), "allow_unsafe": bool(allow_unsafe),
            "max_safe": table, "unsafe": unsafe}


def default_name(path) -> str:
    """Output base name of an input: its file name without extension."""
    return Path(path).name.split(".")[0] or "texture"


def manifest_path(outdir, name: str) -> Path:
    return Path(outdir) / f"{name}{manifest.SUFFIX}"


def bake(source, outdir, options: BakeOptions = BakeOptions(), *, name: str | None = None,
         progress: Progress | None = None, build: dict | None = None,
         shininess: float | None = None, allow_unsafe: bool = False,
         loaded: Source | None = None) -> dict:
    """Bake one height or normal map into ``outdir``; returns the manifest written.

    Nothing in ``outdir`` changes unless every output was written completely.
    ``build``: an optional record (e.g. a scene build's key) stored as the
    manifest's ``build`` entry.  ``shininess``: the shading exponent the map
    is meant for; above the max safe shininess of a written encoding the bake
    fails before writing anything, unless ``allow_unsafe`` (see
    :func:`check_shininess`; the manifest's ``shininess`` entry records it).
    ``loaded``: ``source`` already decoded by :func:`load_source` with these
    options and ``outdir`` as base (saves decoding it again).
    """
    progress = progress or Progress(quiet=True)
    outdir = ensure_dir(outdir)
    name = name or default_name(source)
    progress.step(f"{name}: reading {source}")
    src = loaded or load_source(source, options, outdir)
    progress.step(f"{name}: mip chain {src.size[0]}x{src.size[1]}")
    roles = lean_roles(src.slopes.b, options)
    b_max = float(np.abs(src.slopes.b).max())  # the mean slope never exceeds level 0's
    precoded: dict[tuple[str, str], EncodedTexture] = {}
    shading = None if shininess is None else check_shininess(
        roles, b_max, options, shininess, allow_unsafe, str(source), keep=precoded)
    with OutputSet() as out:
        written = write_textures(out, outdir, name, roles, LEAN_LAYOUT, options, progress, precoded)
        doc = {
            "format": manifest.FORMAT, "format_version": manifest.FORMAT_VERSION, "kind": "lean",
            "tool": manifest.tool_record(), "name": name,
            **({"build": build} if build is not None else {}), "source": src.record,
            "options": options.record(), "conventions": options.conventions(),
            "stats": {"texels": src.slopes.texels, "clamped_texels": src.slopes.clamped,
                      "invalid_texels": src.slopes.invalid},
            "textures": written.records,
            "precision": {c: lean_precision(b_max, coded) for c, coded in written.encoded.items()},
            **({"shininess": shading} if shading is not None else {}),
        }
        manifest.validate(doc, str(manifest_path(outdir, name)))
        out.write_text(manifest_path(outdir, name), manifest.dumps(doc))
    progress.step(f"{name}: done")
    return doc
