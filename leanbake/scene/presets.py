"""Presets: TOML files of bake options, shipped in ``presets/``.

A preset's ``[bake]`` table holds :class:`leanbake.options.BakeOptions` fields.
Selection is by name (``default``, ``unreal``, ``unity``, ``godot``) or by a
path to a ``.toml`` file.  Explicit command-line flags override the preset.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from leanbake.options import OPTION_FIELDS, BakeOptions
from leanbake.errors import BadInput
from leanbake.fileio import open_regular

OPTION_NAMES = set(OPTION_FIELDS)
#: Preset keys that are not bake options but are understood elsewhere.
EXTRA_KEYS = {"shininess"}
#: The TOML type names of the values tomllib gives, for messages.
_TOML_TYPES = ((bool, "a boolean"), (int, "an integer"), (float, "a float"), (str, "a string"),
               (list, "an array"), (dict, "a table"))


def _toml_type(value) -> str:
    """``value``'s TOML type for a message: ``a boolean``, ``an array`` (bool before int: a bool is an int)."""
    return next((name for t, name in _TOML_TYPES if isinstance(value, t)), "a date or time")


def value_kind(key: str) -> str:
    """What a ``[bake]`` key holds, from its :class:`BakeOptions` annotation.

    Parameters
    ----------
    key : str
        An option name or an extra key (``shininess``).

    Returns
    -------
    str
        ``number`` (a float field or ``shininess``), ``list`` (a tuple of names) or ``string``.
    """
    if key in EXTRA_KEYS:
        return "number"
    annotation = str(OPTION_FIELDS[key].type)
    return "list" if annotation.startswith("tuple") else "number" if "float" in annotation else "string"


def _checked_value(where: str, key: str, value):
    """A ``[bake]`` value of the right TOML type, in its Python form; BadInput naming the file and key.

    A number is an integer or float, never a boolean (``true`` is not 1); a list is an array of
    strings or, as ``--format`` and ``--shaders`` take them, one comma-separated string.

    Parameters
    ----------
    where : str
        The preset, for the message.
    key : str
        The key.
    value
        Its value as tomllib read it.

    Returns
    -------
    float, str or tuple of str
    """
    kind = value_kind(key)
    if kind == "number" and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind == "string" and isinstance(value, str):
        return value
    if kind == "list":
        if isinstance(value, str):
            return tuple(x.strip() for x in value.split(",") if x.strip())
        if isinstance(value, list) and all(isinstance(x, str) for x in value):
            return tuple(value)
        expected = "an array of strings (or one comma-separated string)"
    else:
        expected = "a number" if kind == "number" else "a string"
    raise BadInput(f"{where}: [bake] {key} must be {expected}, not {_toml_type(value)}")


def available() -> list[str]:
    """Names of the presets shipped with leanbake.

    Returns
    -------
    list of str
        Sorted, without ``.toml``.
    """
    return sorted(p.name[:-5] for p in resources.files("leanbake.data.presets").iterdir()
                  if p.name.endswith(".toml"))


def _read(name_or_path: str) -> tuple[str, str]:
    path = Path(name_or_path)
    shipped = path.suffix != ".toml" and name_or_path in available()
    # A shipped name is never a path: a folder ``unreal/`` in the working directory
    # (a scene's output target, say) does not hide the ``unreal`` preset.
    if not shipped and (path.suffix == ".toml" or path.exists()):
        try:
            with open_regular(path, "preset") as f:  # a FIFO or device is refused, never opened blocking
                return str(path), f.read().decode("utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise BadInput(f"{path}: cannot read preset: {e.strerror or e}") from None
    res = resources.files("leanbake.data.presets").joinpath(f"{name_or_path}.toml")
    if not res.is_file():
        raise BadInput(f"unknown preset {name_or_path!r}; available: {', '.join(available())}")
    return f"preset {name_or_path}", res.read_text(encoding="utf-8")


def parse_toml(text: str) -> dict:
    """``tomllib.loads(text)``, with nesting too deep for the parser raised as its own error.

    The standard parser recurses once per nested array or inline table, so a hostile file
    of a few hundred ``[`` ends in RecursionError; here that is a :class:`tomllib.TOMLDecodeError`
    like any other invalid TOML.

    Parameters
    ----------
    text : str
        The TOML document.

    Returns
    -------
    dict
    """
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise tomllib.TOMLDecodeError("arrays or inline tables nested too deeply") from None


def load(name_or_path: str) -> dict:
    """The ``[bake]`` table of a preset, checked for unknown keys.

    Returns a dict of option name -> value (lists become tuples).

    Parameters
    ----------
    name_or_path : str
        A shipped preset's name, or a ``.toml`` file.

    Returns
    -------
    dict
        Option name -> value (numbers as float, lists as tuples of str); BadInput for
        unreadable TOML, a ``bake`` that is not a table, unknown keys or a value of the
        wrong type (see :func:`_checked_value`).
    """
    where, text = _read(name_or_path)
    try:
        doc = parse_toml(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"{where}: invalid TOML: {e}") from None
    table = doc.get("bake", {})
    if not isinstance(table, dict):
        raise BadInput(f"{where}: bake must be a table ([bake] and key = value lines), not {_toml_type(table)}")
    unknown = set(table) - OPTION_NAMES - EXTRA_KEYS
    if unknown:
        raise BadInput(f"{where}: unknown key(s) in [bake]: {', '.join(sorted(unknown))}")
    return {k: _checked_value(where, k, v) for k, v in table.items()}


def resolve(preset: str | None, overrides: dict) -> tuple[BakeOptions, dict]:
    """Options from the defaults, then the preset, then explicit ``overrides``.

    ``overrides`` holds only the flags the user gave (no None values).
    Returns the options and the preset's extra keys (e.g. shininess).

    Parameters
    ----------
    preset : str or None
        A preset name or file.
    overrides : dict
        Option name -> value given explicitly.

    Returns
    -------
    options : BakeOptions
    extra : dict
        The preset's extra keys (``shininess``).
    """
    values = load(preset) if preset else {}
    values.update(overrides)
    extra = {k: values.pop(k) for k in list(values) if k in EXTRA_KEYS}
    try:
        return BakeOptions(**values), extra
    except TypeError as e:
        raise BadInput(f"bad preset value: {e}") from None
