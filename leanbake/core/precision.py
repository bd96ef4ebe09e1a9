"""Precision: how far a stored LEAN pair can be trusted, and the shininess it can hold.

Olano's criterion: shading with Blinn-Phong exponent s is free of
quantization artifacts while the error of the stored variance,
eps_V = max(eps_M, 2 max|B| eps_B), stays below 1/s.  ``eps_M`` and
``eps_B`` are the largest errors of the M and B channels over every texel of
every level.  The max safe shininess of an encoding is 1 / eps_V.

This module is the one home of the shading exponent's default
(:data:`DEFAULT_SHININESS`) and of its validity check
(:func:`check_shininess_value`).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from leanbake.core.encoding import ENCODINGS, EncodedTexture, encode_levels
from leanbake.errors import BadInput
from leanbake.formats import engines, registry

#: The Blinn-Phong exponent s assumed wherever a shading exponent is needed and none is given.
DEFAULT_SHININESS = 1000.0


def check_shininess_value(s, what: str = "shininess") -> float:
    """``s`` as a float, or BadInput unless it is a positive, finite Blinn-Phong exponent.

    Parameters
    ----------
    s : float
        The exponent.
    what : str
        How the message names it (``--shininess``, a scene key).
    """
    try:
        value = float(s)
    except (TypeError, ValueError):
        raise BadInput(f"{what} {s!r}: must be a positive, finite Blinn-Phong exponent") from None
    if not (value > 0 and math.isfinite(value)):
        raise BadInput(f"{what} {s:g}: must be a positive, finite Blinn-Phong exponent")
    return value


def lean_precision(b_max: float, coded: dict[str, EncodedTexture]) -> dict:
    """Olano's stored-variance error of a LEAN pair in one container.

    Parameters
    ----------
    b_max : float
        The largest |B.x|, |B.y| over every level (slope units, height per texel).
    coded : dict
        ``lean1`` and ``lean2`` -> their :class:`EncodedTexture` (with the
        per-channel ``error`` and ``bound`` of the quantization, shape (4,)).

    Returns
    -------
    dict
        ``variance_error`` (eps_V from the actual quantization errors),
        ``variance_error_bound`` (from the encoding's bounds) and
        ``max_safe_shininess`` = 1 / variance_error (None: no error at all).
    """
    l1, l2 = coded["lean1"], coded["lean2"]

    def eps_v(err1: np.ndarray, err2: np.ndarray) -> float:
        # lean1 = (N.x, N.y, N.z, M.xy); lean2 = (B.x, B.y, M.xx, M.yy)
        return float(max(err1[3], err2[2], err2[3], 2.0 * b_max * max(err2[0], err2[1])))

    actual = eps_v(l1.error, l2.error)
    return {"variance_error": actual, "variance_error_bound": eps_v(l1.bound, l2.bound),
            "max_safe_shininess": (1.0 / actual) if actual > 0 else None}


def safe_shininess(roles: dict[str, list[np.ndarray]], b_max: float) -> dict[str, float | None]:
    """``max_safe_shininess`` of a LEAN pair in every pixel format, quantized in memory (no files).

    Parameters
    ----------
    roles : dict
        ``lean1``/``lean2`` -> float64 mip chains, (h, w, 4) per level.
    b_max : float
        The largest |B.x|, |B.y|.

    Returns
    -------
    dict
        Pixel-format label (``EXR half``) -> 1/eps_V, or None for no quantization error.
    """
    encodings = tuple(dict.fromkeys(registry.ENCODING_LABELS.values()))
    jobs = [(enc, role) for enc in encodings for role in roles]
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = dict(zip(jobs, pool.map(
            lambda job: encode_levels(roles[job[1]], ENCODINGS[job[0]], keep_decoded=False), jobs)))
    per_encoding = {}
    for enc in encodings:
        coded = {role: done[(enc, role)] for role in roles}
        per_encoding[enc] = lean_precision(b_max, coded)["max_safe_shininess"]
        for c in coded.values():
            c.stored = []  # only the limit was needed
    return {label: per_encoding[enc] for label, enc in registry.ENCODING_LABELS.items()}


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


def check_shininess(roles: dict[str, list[np.ndarray]], b_max: float, options, shininess: float,
                    allow_unsafe: bool, where: str, files: dict | None = None) -> tuple[dict, bool]:
    """The manifest's ``shininess`` record for a requested shading exponent.

    Parameters
    ----------
    roles, b_max
        As for :func:`safe_shininess`.
    options : BakeOptions
        The containers and pixel formats written (``auto`` ones included) and
        the engine, if any, whose stored form is checked too.
    shininess : float
        The Blinn-Phong exponent the map is meant for.
    allow_unsafe : bool
        Warn (the caller does) instead of failing.
    where : str
        The input, for the message.

    Returns
    -------
    (dict, bool)
        The record: ``requested``, ``allow_unsafe``, ``max_safe`` (label ->
        limit) and ``unsafe`` (the written labels, and the engine's import,
        whose limit is below ``shininess``); and ``wide``: whether ``auto``
        pixel formats become float32 (float16 does not hold ``shininess``, in
        the file or in what the engine stores).  Raises BadInput when
        ``unsafe`` is not empty, unless ``allow_unsafe``.
    """
    shininess = check_shininess_value(shininess)
    files = safe_shininess(roles, b_max) if files is None else files
    for wide in ((False, True) if options.has_auto() else (False,)):
        table = dict(files)
        unsafe = [label for label in options.labels(wide) if table[label] is not None and table[label] < shininess]
        if options.engine is not None:
            engine = engine_record(options.resolved(wide), roles, b_max, table)
            if engine["max_safe_shininess"] is not None and engine["max_safe_shininess"] < shininess:
                label = f"{options.engine} import ({engine['engine_format']})"
                table[label] = engine["max_safe_shininess"]
                unsafe.append(label)
        if not unsafe:
            break
    if unsafe and not allow_unsafe:
        # The message names the default containers' formats and those written (the record has all).
        box = {pf.label: registry.CONTAINERS[pf.container] for pf in registry.PIXEL_FORMATS}
        shown = {label: s for label, s in table.items()
                 if label not in box or box[label].written_by_default or box[label].name in options.formats}
        hint = (f"; {options.engine} re-quantizes what it imports, so a file that holds s is not enough: "
                "--dds-format auto writes the float32 it keeps" if options.engine is not None
                and unsafe[-1].startswith(f"{options.engine} import") else "")
        raise BadInput(f"{where}: {shininess_message(shininess, shown, unsafe)}{hint}; "
                       "choose another encoding or pass --allow-unsafe")
    return ({"requested": float(shininess), "allow_unsafe": bool(allow_unsafe),
             "max_safe": table, "unsafe": unsafe}, wide)


def engine_record(options, roles: dict[str, list[np.ndarray]] | None, b_max: float,
                  file_limits: dict[str, float | None]) -> dict:
    """The manifest's ``engine_precision``: what ``options.engine`` stores and the s it holds.

    Parameters
    ----------
    options : BakeOptions
        With an engine and concrete pixel formats (no ``auto``).
    roles : dict or None
        lean1/lean2 float64 mip chains, for an engine that converts on import;
        None for a texture that is not a LEAN pair (its limit is the file's).
    b_max : float
        The largest |B.x|, |B.y|.
    file_limits : dict
        Pixel-format label -> max safe shininess of the file as written.

    Returns
    -------
    dict
        See :func:`leanbake.formats.engines.engine_precision`.
    """
    formats = options.pixel_formats()
    container = engines.imported_container(options.engine, formats)
    pf = formats[container]
    return engines.engine_precision(options.engine, {c: p.name for c, p in formats.items()},
                                    {c: p.encoding for c, p in formats.items()}, roles, b_max,
                                    file_limits.get(pf.label), options.edge)


def engine_entry(options, roles: dict[str, list[np.ndarray]] | None, b_max: float,
                 precision: dict[str, dict]) -> dict:
    """``{"engine_precision": record}`` for a manifest, or ``{}`` without an engine.

    ``options``: concrete pixel formats; ``precision``: the manifest's
    per-container precision of the files written.
    """
    if options.engine is None:
        return {}
    limits = {pf.label: precision[c]["max_safe_shininess"]
              for c, pf in options.pixel_formats().items() if c in precision}
    return {"engine_precision": engine_record(options, roles, b_max, limits)}


def check_engine(options) -> None:
    """BadInput, before anything is written, if ``options.engine`` does not import what is written."""
    if options.engine is None:
        return
    formats = options.pixel_formats()
    container = engines.imported_container(options.engine, formats)
    engines.import_fact(options.engine, container, formats[container].name)


def shininess_table(coded: dict, b_max: float) -> dict[str, float | None]:
    """Pixel-format label -> max safe shininess, from (encoding, role) -> quantized lean1/lean2.

    Parameters
    ----------
    coded : dict
        (encoding name, ``lean1``/``lean2``) -> EncodedTexture (its ``error`` is used).
    b_max : float
        The largest |B.x|, |B.y|.
    """
    per_encoding = {enc: lean_precision(b_max, {role: coded[(enc, role)] for role in ("lean1", "lean2")})
                    ["max_safe_shininess"] for enc in dict.fromkeys(registry.ENCODING_LABELS.values())}
    return {label: per_encoding[enc] for label, enc in registry.ENCODING_LABELS.items()}
