"""The manifest: a JSON file next to every bake that says how to decode it.

Schema: ``leanbake/data/schemas/manifest.schema.json`` (JSON Schema 2020-12).
Paths inside a manifest are relative to the manifest's own directory.  With
the manifest alone another program can find, verify (sha256) and decode every
output: each channel is ``value = stored * scale + offset``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import sys
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from leanbake import __version__
from leanbake.formats import registry
from leanbake.core.encoding import ENCODINGS
from leanbake.errors import BadInput
from leanbake.fileio import open_regular
from leanbake.paths import confine

FORMAT = "leanbake-manifest"
FORMAT_VERSION = 1
SUFFIX = ".lean.json"
#: The file name suffix of a mixture manifest.
MIX_SUFFIX = ".mix.json"
#: Every manifest suffix.
SUFFIXES = (SUFFIX, MIX_SUFFIX)


@lru_cache(maxsize=None)
def load_schema(name: str = "manifest.schema.json") -> dict:
    """A JSON Schema shipped in the package (``leanbake/data/schemas/NAME``), parsed and cached.

    Parameters
    ----------
    name : str
        The schema's file name.

    Returns
    -------
    dict
    """
    return json.loads(resources.files("leanbake.data.schemas").joinpath(name).read_text())


def schema() -> dict:
    """The manifest JSON Schema shipped in the package.

    Returns
    -------
    dict
        The parsed ``manifest.schema.json`` (Draft 2020-12), cached.
    """
    return load_schema("manifest.schema.json")


@lru_cache(maxsize=None)
def _validator(name: str):
    """The Draft 2020-12 validator of the shipped schema ``name``, made on first use.

    jsonschema is imported here, not with this module: a bake only writes
    manifests, and importing jsonschema takes about as long as importing numpy.
    """
    import jsonschema

    return jsonschema.Draft202012Validator(load_schema(name))


#: How many schema violations :func:`schema_error` collects before it names the first of them by
#: location: enough for a stable message on real mistakes, and a bounded cost on a hostile file
#: (collecting all of a 1 MB manifest's 500,000 violations took 28 s and 1.8 GB).
SCHEMA_ERRORS_LOOKED_AT = 32


def schema_error(doc, name: str = "manifest.schema.json") -> str | None:
    """``at LOCATION: MESSAGE`` for the first violation (by location, among the first
    :data:`SCHEMA_ERRORS_LOOKED_AT` found) of the shipped schema ``name`` in ``doc``, or None
    when ``doc`` is valid.

    Parameters
    ----------
    doc : object
        A parsed JSON document.
    name : str
        The schema's file name (``manifest.schema.json``, ``scene.schema.json``).

    Returns
    -------
    str or None
    """
    # the first few found, not all: a hostile document can hold millions of violations
    first = itertools.islice(_validator(name).iter_errors(doc), SCHEMA_ERRORS_LOOKED_AT)
    errors = sorted(first, key=lambda e: list(e.absolute_path))
    if not errors:
        return None
    e = errors[0]
    return f"at {'/'.join(str(p) for p in e.absolute_path) or '(top level)'}: {e.message}"


def validate(doc: dict, where: str = "manifest") -> None:
    """Raise BadInput naming the first schema violation of ``doc``.

    Parameters
    ----------
    doc : dict
        A manifest.
    where : str
        What the message names (usually the manifest's path).

    Returns
    -------
    None
    """
    error = schema_error(doc)
    if error:
        raise BadInput(f"{where}: invalid manifest {error}")


def tool_record() -> dict:
    """The manifest's ``tool`` entry.

    Returns
    -------
    dict
        ``{"name": "leanbake", "version": __version__}``.
    """
    return {"name": "leanbake", "version": __version__}


def header(kind: str, name: str, build: dict | None = None) -> dict:
    """The first entries of every manifest: format, version, ``kind``, tool, ``name``, ``build``.

    ``kind``: lean | combined | mixture.  ``build``: a scene build's record
    (its key, scene, material, target), or None outside a scene build.

    Parameters
    ----------
    kind : str
        ``lean``, ``combined`` or ``mixture``.
    name : str
        The output base name.
    build : dict, optional
        A scene build's record.

    Returns
    -------
    dict
        The header entries, in manifest order.
    """
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind,
           "tool": tool_record(), "name": name}
    if build is not None:
        doc["build"] = build
    return doc


def stage(out, path, doc: dict) -> dict:
    """Stage ``doc`` as the manifest ``path`` in the OutputSet ``out``.

    It is not validated here.  Manifests are validated where they are read
    (:func:`load`: ``check``, ``info``, linked layers, scene builds), and the
    tests validate every kind the writers make against the schema.

    Parameters
    ----------
    out : leanbake.fileio.OutputSet
        The staged outputs.
    path : str or Path
        The manifest's final path.
    doc : dict
        The manifest.

    Returns
    -------
    dict
        ``doc`` unchanged.
    """
    out.write_text(path, dumps(doc))
    return doc


def relpath(target, base_dir) -> str:
    """``target`` relative to ``base_dir``, with '/' separators.

    Parameters
    ----------
    target, base_dir : str or Path
        Made absolute first.

    Returns
    -------
    str
        A POSIX relative path (may start with ``..``).
    """
    return Path(os.path.relpath(os.path.abspath(target), os.path.abspath(base_dir))).as_posix()


def dumps(doc: dict) -> str:
    """Canonical text of a manifest (stable key order as built, 2-space indent).

    Parameters
    ----------
    doc : dict
        The manifest (no NaN or infinity).

    Returns
    -------
    str
        JSON text ending in a newline.
    """
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


#: The fields of a manifest's ``build`` record, in the order ``--build-record`` writes them.
BUILD_FIELDS = ("key", "scene", "material", "target")


def format_build_record(record: dict) -> str:
    """``key=HEX,scene=NAME,material=NAME,target=NAME``: a build record with no shell-special characters.

    Scene, material and target names are letters, digits, '_' and '-' (the
    scene file checks them), so the text needs no quoting on any command line.

    Parameters
    ----------
    record : dict
        A ``build`` record (:data:`BUILD_FIELDS` keys).

    Returns
    -------
    str
    """
    return ",".join(f"{k}={record[k]}" for k in BUILD_FIELDS if k in record)


def parse_build_record(text: str, where: str = "--build-record") -> dict:
    """The ``build`` record written as :func:`format_build_record` does, validated against the schema.

    Parameters
    ----------
    text : str
        ``key=SHA256[,scene=NAME][,material=NAME][,target=NAME]``.
    where : str
        What the message names.

    Returns
    -------
    dict
        The record; BadInput if the text or the record is not valid.
    """
    doc = {}
    for item in text.split(","):
        k, eq, v = item.partition("=")
        if not eq or k not in BUILD_FIELDS or k in doc:
            raise BadInput(f"{where} {text!r}: expected key=SHA256[,scene=NAME][,material=NAME][,target=NAME]")
        doc[k] = v
    import jsonschema  # see _validator

    sub = {"$defs": schema()["$defs"], **schema()["properties"]["build"]}
    error = jsonschema.exceptions.best_match(jsonschema.Draft202012Validator(sub).iter_errors(doc))
    if error is not None:
        raise BadInput(f"{where}: not a build record: {error.message}")
    return doc


#: Refuse JSON files (manifests, scene manifests) larger than this, in bytes.
MAX_JSON_BYTES = 16 << 20
#: Refuse JSON nested deeper than this (leanbake's own files nest about 6 deep).
MAX_JSON_DEPTH = 64
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def json_depth(data: bytes) -> int:
    """The deepest nesting of ``[`` and ``{`` in JSON text, ignoring brackets inside strings.

    Parameters
    ----------
    data : bytes
        JSON text.

    Returns
    -------
    int
        0 for a scalar document.
    """
    stripped = _JSON_STRING.sub(b'""', data)
    b = np.frombuffer(stripped, np.uint8)
    step = (b == ord("[")).astype(np.int64) + (b == ord("{")) - (b == ord("]")) - (b == ord("}"))
    return int(np.cumsum(step).max()) if step.size else 0


def read_json(path, what: str = "manifest"):
    """Parse a JSON file that may be hostile: a regular file of at most MAX_JSON_BYTES, nested
    at most MAX_JSON_DEPTH deep, UTF-8.

    Parameters
    ----------
    path : path-like
        The file.
    what : str
        What the file is, for messages.

    Returns
    -------
    object
        The parsed JSON value.

    Raises
    ------
    BadInput
        One line naming the file: missing, not a regular file, too large, too
        deep, not UTF-8, not valid JSON, or a number no float64 or Python int holds
        (``NaN``, ``Infinity``, ``1e999``, an integer of over 4300 digits).
    """
    try:
        with open_regular(path) as f:  # BadInput for a missing or non-regular file
            data = f.read(MAX_JSON_BYTES + 1)
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    if len(data) > MAX_JSON_BYTES:
        raise BadInput(f"{path}: {what} larger than {MAX_JSON_BYTES >> 20} MiB; refused")
    depth = json_depth(data)
    if depth > MAX_JSON_DEPTH:
        raise BadInput(f"{path}: {what} nested {depth} deep, more than {MAX_JSON_DEPTH}; refused")
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_not_json, parse_float=_finite_float,
                          parse_int=_int)
    except UnicodeDecodeError as e:
        raise BadInput(f"{path}: {what} is not UTF-8 text (byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise BadInput(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except ValueError as e:  # from the three below
        raise BadInput(f"{path}: {what} refused: {e}") from None
    except RecursionError:  # cannot happen below MAX_JSON_DEPTH; kept as a last guard
        raise BadInput(f"{path}: {what} nested too deep; refused") from None


def _not_json(name: str):
    """``NaN``, ``Infinity`` and ``-Infinity``, which Python's parser accepts but JSON does not have."""
    raise ValueError(f"{name} is not a JSON number")


def _int(text: str) -> int:
    """A JSON integer, refused above the digits Python converts (``sys.get_int_max_str_digits``)."""
    limit = sys.get_int_max_str_digits()
    if limit and len(text.lstrip("-")) > limit:
        raise ValueError(f"an integer of {len(text.lstrip('-'))} digits, more than {limit}")
    return int(text)


def _finite_float(text: str) -> float:
    """A JSON number with a fraction or exponent, refused when it overflows float64 (1e999)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:40]} is out of float64's range")
    return value


def load(path) -> dict:
    """Read and validate a manifest (see :func:`read_json` for the limits).

    Parameters
    ----------
    path : str or Path
        The ``.lean.json`` or ``.mix.json`` file.

    Returns
    -------
    dict
        The manifest; BadInput if it is not a valid one.
    """
    path = str(path)
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise BadInput(f"{path}: not a leanbake manifest")
    validate(doc, path)
    return doc


def decode_levels(texture: dict, stored: list[np.ndarray]) -> list[np.ndarray]:
    """float64 values of a texture's stored levels: ``stored * scale + offset`` per channel,
    with the encoding, scales and offsets of its manifest record ``texture``.

    Parameters
    ----------
    texture : dict
        A manifest's texture record.
    stored : list of ndarray
        (h, w, 4) stored texels per level.

    Returns
    -------
    list of ndarray
        (h, w, 4) float64 per level.
    """
    enc = ENCODINGS[texture["encoding"]]
    scale = np.array([c["scale"] for c in texture["channels"]])
    offset = np.array([c["offset"] for c in texture["channels"]])
    return [enc.decode(lv, scale, offset) for lv in stored]


def decode_texture(manifest_path, texture: dict) -> list[np.ndarray]:
    """Decode a manifest's texture to float64 values, one (h, w, 4) array per level.

    Uses only the manifest: the file named by ``texture["path"]``, its
    encoding and each channel's scale and offset.

    Parameters
    ----------
    manifest_path : str or Path
        The manifest; ``texture["path"]`` is confined to its directory.
    texture : dict
        One of its texture records.

    Returns
    -------
    list of ndarray
        (h, w, 4) float64 per level, level 0 first.
    """
    path = confine(Path(manifest_path).parent, texture["path"])  # PathRefused (BadInput) if it escapes
    return decode_levels(texture, registry.read_levels(path, texture["container"]))


def semantic_levels(textures: list[tuple[dict, list[np.ndarray]]]) -> list[dict[str, np.ndarray]]:
    """Decoded levels of several textures, merged per level as {semantic name: (h, w) float64}.

    ``textures``: (manifest texture record, its decoded (h, w, 4) levels) pairs.
    Only levels that every texture has are returned.

    Parameters
    ----------
    textures : list of (dict, list of ndarray)
        Texture records and their decoded levels.

    Returns
    -------
    list of dict
        Per level, semantic (``N.x``, ``M.xx`` ...) -> (h, w) float64 view.
    """
    if not textures:
        return []
    count = min(len(levels) for _, levels in textures)
    out: list[dict[str, np.ndarray]] = [{} for _ in range(count)]
    for tex, levels in textures:
        for i in range(count):
            for k, ch in enumerate(tex["channels"]):
                out[i][ch["semantic"]] = levels[i][..., k]
    return out


def decoded_channels(manifest_path, doc: dict, container: str) -> list[dict[str, np.ndarray]]:
    """Every level of a container's textures as {semantic name: (h, w) float64}.

    Parameters
    ----------
    manifest_path : str or Path
        The manifest file.
    doc : dict
        Its loaded contents.
    container : str
        ``exr``, ``dds`` ...

    Returns
    -------
    list of dict
        As :func:`semantic_levels`.
    """
    return semantic_levels([(tex, decode_texture(manifest_path, tex))
                            for tex in doc["textures"] if tex["container"] == container])
