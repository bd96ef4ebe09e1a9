"""Scene files (TOML): what a scene uses, strictly validated.

A scene declares materials made of one or more layers, how layered materials
are used at run time, and the targets to bake for::

    [scene]
    name = "samples"                 # default: the file's stem
    targets = ["godot", "unreal"]    # preset names, "exr"/"dds", or preset .toml paths
    tolerance = 0.01                 # largest approximation error that leaves a mixture out
    shininess = 1000                 # reference shininess of that error metric

    [materials.rock]
    layers = [{ source = "rock_height.png", height_scale = 8 }]

    [materials.water]
    runtime_weights = true           # or weights = [t, u], or relative_motion = true
    [[materials.water.layers]]
    name = "swell"
    source = "water_a_height.png"
    height_scale = 16

Sources are relative to the scene file.  Every error names the file and, where
it can be found, the line.  The planner (:mod:`leanbake.scene.plan`) turns a
:class:`Scene` into outputs.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import OpenImageIO as oiio

from leanbake.core import pipeline
from leanbake.scene import presets
from leanbake.core import precision
from leanbake.formats import registry
from leanbake.formats.oiio_text import oiio_error, oiio_path
from leanbake import shaders as shaders_mod
from leanbake.options import DEFAULTS, LAYER_FIELDS, OPTION_FIELDS, SOURCE_FIELDS, BakeOptions, choices_text
from leanbake.errors import BadInput
from leanbake.fileio import open_regular, require_regular_file, sha256_file

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
DEFAULT_TOLERANCE = 0.01

_NUMBER = (int, float)
#: table -> key -> (python types, description for errors)
SCENE_KEYS = {"name": (str, "a string"), "targets": (list, "a list of target names"),
              "tolerance": (_NUMBER, "a number"), "shininess": (_NUMBER, "a number"),
              "shaders": (list, "a list of shading languages")}
MATERIAL_KEYS = {"layers": (list, "a list of layer tables"), "weights": (list, "a list of numbers"),
                 "runtime_weights": (bool, "true or false"), "relative_motion": (bool, "true or false"),
                 "output": (str, "a relative path"), "tolerance": (_NUMBER, "a number"),
                 **{f: (str, "one of " + choices_text(f)) for f in ("edge", "mip_filter")}}
#: A layer table's keys: its name and source, and the bake options a layer may set
#: (:data:`leanbake.options.LAYER_FIELDS`).  ``normal_y`` is the older spelling
#: of ``input_normal_y`` (the source normal map's convention) and still read.
LAYER_KEYS = {"name": (str, "a name"), "source": (str, "a path"),
              **{f: ((str, "one of " + choices_text(f)) if OPTION_FIELDS[f].metadata["choices"]
                     else (_NUMBER, "a number")) for f in LAYER_FIELDS}}
LAYER_KEYS["normal_y"] = LAYER_KEYS["input_normal_y"]


# --------------------------------------------------------------------------
# Line numbers for errors
# --------------------------------------------------------------------------

def _split_key(key: str) -> list[str]:
    return [p.strip().strip('"').strip("'") for p in key.split(".")]


class _Lines:
    """Best-effort map from a key path, e.g. ('materials', 'water', 'layers', 0, 'source'), to a line."""

    def __init__(self, text: str) -> None:
        self.index: dict[tuple, int] = {}
        current: tuple = ()
        counters: dict[tuple, int] = {}
        array: tuple | None = None  # path of an inline array of tables being read
        depth = element = 0
        for no, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip() if '"' not in raw else raw.strip()
            if array is not None:
                depth, element = self._scan_array(array, line, no, depth, element)
                if depth <= 0:
                    array = None
                continue
            if line.startswith("[["):
                name = tuple(_split_key(line[2:line.find("]]")]))
                counters[name] = counters.get(name, -1) + 1
                current = name + (counters[name],)
                self.index.setdefault(name, no)
                self.index.setdefault(current, no)
            elif line.startswith("["):
                current = tuple(_split_key(line[1:line.find("]")]))
                self.index.setdefault(current, no)
            elif "=" in line:
                key, value = line.split("=", 1)
                path = current + tuple(_split_key(key))
                self.index.setdefault(path, no)
                value = value.strip()
                if value.startswith("["):
                    array = path
                    depth, element = self._scan_array(array, value, no, 0, 0)
                    if depth <= 0:
                        array = None

    def _scan_array(self, array: tuple, text: str, no: int, depth: int, element: int) -> tuple[int, int]:
        """Record the line of each inline table ``{...}`` of an array; returns (depth, element)."""
        for ch in text:
            if ch == "{" and depth == 1:
                self.index.setdefault(array + (element,), no)
                element += 1
            depth += {"[": 1, "{": 1, "]": -1, "}": -1}.get(ch, 0)
        return depth, element

    def find(self, path: tuple) -> int | None:
        for n in range(len(path), 0, -1):
            if path[:n] in self.index:
                return self.index[path[:n]]
        return None


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


class _Checker:
    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = _Lines(text)

    def error(self, where: tuple, message: str) -> BadInput:
        line = self.lines.find(where)
        loc = f"{self.path}:{line}" if line else str(self.path)
        return BadInput(f"{loc}: {_dotted(where)}: {message}" if where else f"{loc}: {message}")

    def table(self, where: tuple, value, keys: dict, required=()) -> dict:
        if not isinstance(value, dict):
            raise self.error(where, f"expected a table, got {type(value).__name__}")
        for k, v in value.items():
            if k not in keys:
                raise self.error(where + (k,), f"unknown key {k!r}; expected one of {', '.join(keys)}")
            types, desc = keys[k]
            if isinstance(v, bool) and types is not bool or not isinstance(v, types):
                raise self.error(where + (k,), f"expected {desc}, got {v!r}")
        for k in required:
            if k not in value:
                raise self.error(where, f"missing required key {k!r}")
        return value

    def name(self, where: tuple, value: str) -> str:
        if not NAME_RE.match(value):
            raise self.error(where, f"{value!r} is not a valid name (letters, digits, '_' and '-')")
        return value


# --------------------------------------------------------------------------
# The scene model
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class LayerDecl:
    """One layer: ``source`` (absolute path) and its own options.

    ``overrides``: the layer's own bake options (keys of
    :data:`leanbake.options.LAYER_FIELDS`), as a sorted tuple of pairs.

    Parameters
    ----------
    name : str
        The layer's name in its material.
    source : Path
        Absolute path of its height or normal map.
    overrides : tuple of (str, object)
        The layer's own bake options, sorted by key.
    """
    name: str
    source: Path
    overrides: tuple = ()

    def options(self, base: BakeOptions) -> BakeOptions:
        """``base`` (the material's options for one target) with this layer's own settings.

        The options that belong to a source (kind, height scale, input Y
        convention) take their defaults when the layer does not set them,
        never a target preset's values.

        Parameters
        ----------
        base : BakeOptions
            The material's options for one target.

        Returns
        -------
        BakeOptions
        """
        over = {f: getattr(DEFAULTS, f) for f in SOURCE_FIELDS}
        over.update(self.overrides)
        return base.replace(**over)


#: How a material's layers are used at run time.
MODES = ("single", "weights", "runtime_weights", "relative_motion")


@dataclass(frozen=True)
class Material:
    """One material of a scene: its layers and how they are used at run time.

    Parameters
    ----------
    name : str
        The material's table name.
    layers : tuple of LayerDecl
        One layer (``single``) or more.
    mode : str
        One of :data:`MODES`.
    output : str
        Output base path relative to each target's directory.
    weights : tuple of float
        Fixed layer weights (mode ``weights``).
    tolerance : float
        sigma_rel below which a mixture is left out (dimensionless).
    edge, mip_filter : str or None
        The material's own edge mode and mip filter (None: the target's).
    size : tuple of int
        (width, height) of its sources in texels.
    layouts : tuple of (int, int)
        Per layer, (channels, bytes per channel) of its source as decoded.
    """
    name: str
    layers: tuple[LayerDecl, ...]
    mode: str
    output: str
    weights: tuple[float, ...] = ()
    tolerance: float = DEFAULT_TOLERANCE
    edge: str | None = None
    mip_filter: str | None = None
    size: tuple[int, int] = (0, 0)
    layouts: tuple[tuple[int, int], ...] = ()

    def options(self, target_options: BakeOptions) -> BakeOptions:
        """``target_options`` with the material's own edge mode and mip filter.

        Parameters
        ----------
        target_options : BakeOptions
            A target's options.

        Returns
        -------
        BakeOptions
        """
        over = {k: getattr(self, k) for k in ("edge", "mip_filter") if getattr(self, k) is not None}
        return target_options.replace(**over)


@dataclass(frozen=True)
class Target:
    """A preset (or container) to bake for; outputs go to ``OUTDIR/name``.

    Parameters
    ----------
    name : str
        The target's directory name.
    spec : str
        As written in the scene (a preset name or file).
    options : BakeOptions
        The target's bake options.
    """
    name: str
    spec: str
    options: BakeOptions


@dataclass(frozen=True)
class Scene:
    """A loaded, validated scene file.

    Parameters
    ----------
    path : Path
        The scene file.
    sha256 : str
        Hex digest of its bytes.
    name : str
        The scene's name.
    targets : tuple of Target
        What to bake for.
    materials : tuple of Material
        What to bake.
    shininess : float
        The Blinn-Phong exponent the outputs are checked and measured at.
    """
    path: Path
    sha256: str
    name: str
    targets: tuple[Target, ...]
    materials: tuple[Material, ...]
    shininess: float


def _image_header(path: Path) -> tuple[int, int, int, int] | None:
    """(width, height, channels, bytes per channel) of an image file, from its header; None if unreadable.

    BadInput for a file name OpenImageIO cannot take (not valid UTF-8).
    """
    inp = oiio.ImageInput.open(oiio_path(path))
    if inp is None:
        oiio_error()  # discard it: the caller reports the file as unreadable
        return None
    try:
        spec = inp.spec()
        return spec.width, spec.height, spec.nchannels, spec.format.size()
    finally:
        inp.close()


def check_output_path(value: str) -> str | None:
    """Why ``value`` may not be an output path inside the output directory (None: it may).

    Parameters
    ----------
    value : str
        A material's ``output``.

    Returns
    -------
    str or None
        The reason (absolute, ``..``, empty ...), None when it is fine.
    """
    if value.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", value):
        return "is absolute; outputs must stay inside the output directory"
    parts = PurePosixPath(value.replace("\\", "/")).parts
    if ".." in parts:
        return "contains '..' and would escape the output directory"
    if not parts or any(not NAME_RE.match(p) for p in parts):
        return "must be '/'-separated names of letters, digits, '_' and '-'"
    return None


def _target(ck: _Checker, where: tuple, spec: str, base_dir: Path) -> Target:
    if not isinstance(spec, str):
        raise ck.error(where, f"expected a target name, got {spec!r}")
    try:
        if spec in registry.CONTAINERS:  # a bare container name: the default preset, that container only
            options, _ = presets.resolve("default", {"formats": (spec,)})
            return Target(spec, spec, options)
        if spec.endswith(".toml"):
            path = base_dir / spec
            options, _ = presets.resolve(str(path), {})
            return Target(ck.name(where, path.stem), spec, options)
        if spec not in presets.available():
            raise ck.error(where, f"unknown target {spec!r}; expected a preset "
                                  f"({', '.join(presets.available())}), exr, dds or a preset .toml path")
        options, _ = presets.resolve(spec, {})
        return Target(spec, spec, options)
    except BadInput as e:
        if str(e).startswith(str(ck.path)):
            raise
        raise ck.error(where, str(e)) from None


def _layer(ck: _Checker, where: tuple, value, index: int, base_dir: Path) -> LayerDecl:
    t = ck.table(where, value, LAYER_KEYS, required=("source",))
    src = base_dir / t["source"]
    if not src.exists():
        raise ck.error(where + ("source",), f"source {t['source']!r} does not exist ({src})")
    try:
        require_regular_file(src)  # a FIFO or device would block the header read
    except BadInput as e:
        raise ck.error(where + ("source",), f"source {t['source']!r}: {str(e).removeprefix(f'{src}: ')}") from None
    name = ck.name(where + ("name",), t.get("name", pipeline.default_name(src)))
    if "normal_y" in t:
        if "input_normal_y" in t:
            raise ck.error(where + ("normal_y",), "give input_normal_y only (normal_y is its older name)")
        t["input_normal_y"] = t.pop("normal_y")
    over = {}
    for key in LAYER_FIELDS:
        if key not in t:
            continue
        allowed = OPTION_FIELDS[key].metadata["choices"]
        if allowed is not None and t[key] not in allowed:
            raise ck.error(where + (key,), f"{t[key]!r}; expected one of {', '.join(allowed)}")
        over[key] = float(t[key]) if isinstance(OPTION_FIELDS[key].default, float) else t[key]
    decl = LayerDecl(name, src, tuple(sorted(over.items())))
    try:
        decl.options(BakeOptions())
    except BadInput as e:
        raise ck.error(where, str(e)) from None
    return decl


def _material(ck: _Checker, name: str, value, base_dir: Path, tolerance: float) -> Material:
    where = ("materials", name)
    ck.name(where, name)
    t = ck.table(where, value, MATERIAL_KEYS, required=("layers",))
    if not t["layers"]:
        raise ck.error(where + ("layers",), "needs at least one layer")
    decls = tuple(_layer(ck, where + ("layers", i), v, i, base_dir) for i, v in enumerate(t["layers"]))
    names = [d.name for d in decls]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ck.error(where + ("layers",), f"two layers are named {dupes[0]!r}; give them distinct names")
    modes = [m for m in ("weights", "runtime_weights", "relative_motion")
             if m in t and t[m] is not False]
    if len(decls) == 1:
        if modes:
            raise ck.error(where + (modes[0],), "a single-layer material has no layer weights or motion")
        mode = "single"
    elif len(modes) != 1:
        raise ck.error(where, f"{len(decls)} layers need exactly one of weights = [..], runtime_weights = true "
                              f"or relative_motion = true" + (f" (got {', '.join(modes)})" if modes else ""))
    else:
        mode = modes[0]
    weights: tuple[float, ...] = ()
    if mode == "weights":
        w = t["weights"]
        if len(w) != len(decls) or not all(isinstance(x, _NUMBER) and not isinstance(x, bool)
                                           and math.isfinite(x) for x in w):
            raise ck.error(where + ("weights",), f"expected {len(decls)} numbers, one per layer, got {w!r}")
        weights = tuple(float(x) for x in w)
    elif mode == "runtime_weights" and len(decls) != 2:  # a mixture texture pairs two layers
        raise ck.error(where + ("layers",), f"runtime weights need exactly two layers (a mixture pairs two), "
                                            f"got {len(decls)}")
    output = t.get("output", name)
    why = check_output_path(output)
    if why:
        raise ck.error(where + ("output",), f"output {output!r} {why}")
    for key in ("edge", "mip_filter"):
        allowed = OPTION_FIELDS[key].metadata["choices"]
        if key in t and t[key] not in allowed:
            raise ck.error(where + (key,), f"{t[key]!r}; expected one of {', '.join(allowed)}")
    headers = [_image_header(d.source) for d in decls]
    for i, (d, head) in enumerate(zip(decls, headers)):
        if head is None:
            raise ck.error(where + ("layers", i, "source"), f"{d.source}: cannot read image header")
    sizes = [(d, head[:2]) for d, head in zip(decls, headers)]
    if len({s for _, s in sizes}) > 1:
        desc = ", ".join(f"{d.name} is {s[0]}x{s[1]}" for d, s in sizes)
        raise ck.error(where + ("layers",), f"layers of different sizes: {desc}")
    tol = float(t.get("tolerance", tolerance))
    if not tol >= 0:
        raise ck.error(where + ("tolerance",), f"{tol}; must be >= 0")
    return Material(name, decls, mode, output, weights, tol, t.get("edge"), t.get("mip_filter"), sizes[0][1],
                    tuple(head[2:] for head in headers))


_TOML_AT = re.compile(r"\s*\(at line (\d+), column (\d+)\)$|\s*\(at end of document\)$")


def toml_error(path: Path, text: str, e: tomllib.TOMLDecodeError) -> BadInput:
    """``PATH:LINE:COL: invalid TOML: ...``, the position the other scene errors use.

    Parameters
    ----------
    path : Path
        The scene file.
    text : str
        Its contents.
    e : tomllib.TOMLDecodeError
        The parser's error.

    Returns
    -------
    BadInput
        To raise.
    """
    msg = str(e)
    m = _TOML_AT.search(msg)
    if m and m.group(1):
        line, col = int(m.group(1)), int(m.group(2))
    else:  # at the end of the document (or a message without a position)
        lines = text.split("\n")
        line, col = len(lines), len(lines[-1]) + 1
    return BadInput(f"{path}:{line}:{col}: invalid TOML: {msg[:m.start()] if m else msg}")


def load(path, shaders=None) -> Scene:
    """Read and validate a scene file; every error names the file and line where possible.

    ``shaders``: shading languages that replace the scene's ``shaders`` key
    (``build --shaders``); None keeps the file's.

    Parameters
    ----------
    path : str or Path
        The scene TOML file (a regular file).
    shaders : list of str, optional
        Shading languages replacing the scene's own.

    Returns
    -------
    Scene
    """
    path = Path(path)
    try:
        with open_regular(path, "scene file") as f:  # a FIFO or device is refused, never opened blocking
            text = f.read().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise BadInput(f"{path}: cannot read scene file: {e}") from None
    try:
        doc = presets.parse_toml(text)
    except tomllib.TOMLDecodeError as e:
        raise toml_error(path, text, e) from None
    ck = _Checker(path, text)
    ck.table((), doc, {"scene": (dict, "a table"), "materials": (dict, "a table of materials")},
             required=("materials",))
    head = ck.table(("scene",), doc.get("scene", {}), SCENE_KEYS)
    base_dir = path.parent
    targets_spec = head.get("targets", ["default"])
    if not targets_spec:
        raise ck.error(("scene", "targets"), "needs at least one target")
    targets = tuple(_target(ck, ("scene", "targets"), s, base_dir) for s in targets_spec)
    if "shaders" in head:  # the scene's shading languages replace the targets' (presets') own
        try:
            langs = shaders_mod.parse_languages([str(x) for x in head["shaders"]])
        except BadInput as e:
            raise ck.error(("scene", "shaders"), str(e)) from None
        targets = tuple(Target(t.name, t.spec, t.options.replace(shaders=langs)) for t in targets)
    if shaders is not None:  # and the command line's replace both
        langs = shaders_mod.parse_languages(shaders)
        targets = tuple(Target(t.name, t.spec, t.options.replace(shaders=langs)) for t in targets)
    tnames = [t.name for t in targets]
    if len(set(tnames)) != len(tnames):
        raise ck.error(("scene", "targets"), f"a target is listed twice: {tnames}")
    tolerance = float(head.get("tolerance", DEFAULT_TOLERANCE))
    try:
        shininess = precision.check_shininess_value(head.get("shininess", precision.DEFAULT_SHININESS), "shininess")
    except BadInput as e:
        raise ck.error(("scene", "shininess"), str(e)) from None
    if not tolerance >= 0:
        raise ck.error(("scene", "tolerance"), f"{tolerance}; must be >= 0")
    if not doc["materials"]:
        raise ck.error(("materials",), "no materials")
    materials = tuple(_material(ck, n, v, base_dir, tolerance) for n, v in doc["materials"].items())
    name = ck.name(("scene", "name"), head.get("name", path.stem.split(".")[0]))
    return Scene(path, sha256_file(path), name, targets, materials, shininess)


def error_at(scene: Scene, where: tuple, message: str) -> BadInput:
    """A BadInput for ``scene`` pointing at the line of ``where`` (re-reads the file).

    Parameters
    ----------
    scene : Scene
        The scene.
    where : tuple of str
        Key path in the TOML document, e.g. ``("materials", NAME)``.
    message : str
        The problem.

    Returns
    -------
    BadInput
        ``PATH:LINE:COL: ...``, to raise.
    """
    return _Checker(scene.path, scene.path.read_text(encoding="utf-8")).error(where, message)
