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

import numpy as np

from leanbake import workers
from leanbake.core.encoding import ENCODINGS, EncodedTexture, channel_extremes, encode_levels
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

    Returns
    -------
    float
        ``s`` as a positive, finite float.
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
    with workers.thread_pool() as pool:  # the process's thread budget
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
    """A safe limit for messages, rounded *down* to 2 significant digits: 690, 27,000, 10⁸.

    Parameters
    ----------
    s : float or None
        A Blinn-Phong exponent (> 0), None for unbounded.

    Returns
    -------
    str
        The rounded limit (``any s`` for None); from 10⁶ up in powers of ten.
    """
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
    """One line: which written encodings cannot hold ``shininess``, what each encoding holds.

    Parameters
    ----------
    shininess : float
        The requested Blinn-Phong exponent.
    table : dict
        Pixel-format label -> max safe shininess (None: unbounded), the first
        label being the written map's.
    unsafe : list of str
        The written labels whose limit is below ``shininess``.

    Returns
    -------
    str
        The message, without a trailing newline.
    """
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

    Parameters
    ----------
    options : BakeOptions
        With concrete pixel formats and ``engine`` (None: no record).
    roles : dict or None
        ``lean1``/``lean2`` -> float64 mip chains, (h, w, 4) per level.
    b_max : float
        The largest |B.x|, |B.y| (slope units, height per texel).
    precision : dict
        Container -> its :func:`manifest_precision` record.

    Returns
    -------
    dict
        ``{"engine_precision": ...}`` or ``{}``.
    """
    if options.engine is None:
        return {}
    limits = {pf.label: precision[c]["max_safe_shininess"]
              for c, pf in options.pixel_formats().items() if c in precision}
    return {"engine_precision": engine_record(options, roles, b_max, limits)}


def check_engine(options) -> None:
    """BadInput, before anything is written, if ``options.engine`` does not import what is written.

    Parameters
    ----------
    options : BakeOptions
        With concrete pixel formats; nothing is checked when ``engine`` is None.

    Returns
    -------
    None
    """
    if options.engine is None:
        return
    formats = options.pixel_formats()
    container = engines.imported_container(options.engine, formats)
    engines.import_fact(options.engine, container, formats[container].name)


# --------------------------------------------------------------------------
# The per-texel criterion
# --------------------------------------------------------------------------

#: Default tolerance tau of the per-texel criterion.
DEFAULT_TAU = 1.0
#: Quantiles of the per-texel safe shininess recorded in the manifest: key -> fraction.
TEXEL_QUANTILES = {"p001": 0.001, "p01": 0.01, "p50": 0.5}
#: ``--precision`` modes: Olano's global figure, or a per-texel figure (min or a quantile).
PRECISION_MODES = ("global", "texel", *(f"texel:{q}" for q in TEXEL_QUANTILES))


def texel_safe_shininess_of(exact: dict[str, np.ndarray], decoded: dict[str, np.ndarray],
                            tau: float = DEFAULT_TAU) -> np.ndarray:
    """Per-texel safe shininess s_max of LEAN texels, (...) from lean1/lean2 arrays (..., 4).

    Parameters
    ----------
    exact, decoded : dict
        ``lean1`` = (N.x, N.y, N.z, M.xy) and ``lean2`` = (B.x, B.y, M.xx,
        M.yy) per texel: the float64 values and what the written encoding
        decodes to.
    tau : float
        Tolerance (> 0).

    Returns
    -------
    numpy.ndarray
        s_max per texel (inf where unbounded).  With Sigma = M - B B^T,
        dSigma = Sigma_decoded - Sigma_exact, dB = B_decoded - B_exact and
        lam = max(0, lambda_min(Sigma_exact)), a texel is artifact-free at s when
        ||dSigma||_2 <= tau (lam + 1/s) and |dB|^2 <= tau^2 (lam + 1/s), so
        s_max = 1 / max(||dSigma||_2 / tau - lam, |dB|^2 / tau^2 - lam),
        unbounded when both terms are <= 0.
    """
    def sigma(v1, v2):
        bx, by = v2[..., 0], v2[..., 1]
        return bx, by, v2[..., 2] - bx * bx, v1[..., 3] - bx * by, v2[..., 3] - by * by

    bx, by, sxx, sxy, syy = sigma(exact["lean1"], exact["lean2"])
    qx, qy, qxx, qxy, qyy = sigma(decoded["lean1"], decoded["lean2"])
    dxx, dxy, dyy = qxx - sxx, qxy - sxy, qyy - syy
    # 2x2 symmetric: eigenvalues m +- r; spectral norm |m| + r
    norm = np.abs(0.5 * (dxx + dyy)) + np.hypot(0.5 * (dxx - dyy), dxy)
    lam = np.maximum(0.5 * (sxx + syy) - np.hypot(0.5 * (sxx - syy), sxy), 0.0)
    db2 = (qx - bx) ** 2 + (qy - by) ** 2
    worst = np.maximum(norm / tau - lam, db2 / tau ** 2 - lam)
    with np.errstate(divide="ignore"):
        return np.where(worst > 0, 1.0 / np.where(worst > 0, worst, 1.0), np.inf)


def check_tau(tau: float) -> float:
    """``tau`` as a float, or BadInput unless it is a positive, finite tolerance.

    Parameters
    ----------
    tau : float
        The per-texel criterion's tolerance.

    Returns
    -------
    float
    """
    if not (tau > 0 and math.isfinite(tau)):
        raise BadInput(f"tau = {tau}: must be a positive number")
    return float(tau)


def texel_safe_shininess(roles: dict[str, list[np.ndarray]], encoding: str,
                         tau: float = DEFAULT_TAU, rows: int = 256) -> list[np.ndarray]:
    """s_max per texel of every level of a LEAN pair stored in ``encoding``.

    Parameters
    ----------
    roles : dict
        ``lean1``/``lean2`` -> float64 mip chains, (h, w, 4) per level.
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name; the range is chosen
        over the whole chain exactly as the written texture's.
    tau : float
        Tolerance (> 0).
    rows : int
        Rows quantized at a time (bounds the temporaries).

    Returns
    -------
    list of numpy.ndarray
        Per level, (h, w) float64 s_max (inf: unbounded); see
        :func:`texel_safe_shininess_of`.
    """
    check_tau(tau)
    enc = ENCODINGS[encoding]
    # only M.xy of lean1 enters the criterion; lean2 = (B.x, B.y, M.xx, M.yy) all of it
    used = {"lean1": [3], "lean2": [0, 1, 2, 3]}
    ranges = {}
    for role, ch in used.items():
        scale, offset = enc.range_for(*channel_extremes(roles[role]))
        ranges[role] = (scale[ch], offset[ch])
    out = []
    for L in range(len(roles["lean1"])):
        h, w = roles["lean1"][L].shape[:2]
        level = np.empty((h, w))
        for r0 in range(0, h, rows):
            exact = {role: roles[role][L][r0:r0 + rows][..., ch] for role, ch in used.items()}
            decoded = {role: enc.decode(enc.quantize(v, *ranges[role]), *ranges[role])
                       for role, v in exact.items()}
            # lean1 as (.., .., .., M.xy): texel_safe_shininess_of reads its channel 3 only
            pad = lambda v: np.concatenate([np.zeros(v.shape[:-1] + (3,)), v], axis=-1)
            level[r0:r0 + rows] = texel_safe_shininess_of(
                {"lean1": pad(exact["lean1"]), "lean2": exact["lean2"]},
                {"lean1": pad(decoded["lean1"]), "lean2": decoded["lean2"]}, tau)
        out.append(level)
    return out


def texel_summary(levels: list[np.ndarray]) -> dict:
    """{"min", "p001", "p01", "p50"} of s_max over all texels of all levels (None: unbounded).

    A quantile q is the k-th smallest value with k = floor(q n) (0-based, no
    interpolation), so at most a fraction q of the texels have a smaller s_max:
    shading at s <= p001, at most 0.1% of texels may show quantization artifacts.

    Parameters
    ----------
    levels : list of ndarray
        (h, w) float64 s_max per level (inf: unbounded).

    Returns
    -------
    dict
        ``min`` and the :data:`TEXEL_QUANTILES` keys -> Blinn-Phong exponent, or
        None where the value is infinite.
    """
    flat = np.concatenate([lv.ravel() for lv in levels])
    n = len(flat)
    ks = {"min": 0, **{key: min(n - 1, int(math.floor(q * n))) for key, q in TEXEL_QUANTILES.items()}}
    part = np.partition(flat, sorted(set(ks.values())))
    return {key: (float(part[k]) if math.isfinite(part[k]) else None) for key, k in ks.items()}


def texel_precision(roles: dict[str, list[np.ndarray]], encoding: str,
                    tau: float = DEFAULT_TAU) -> tuple[dict, list[np.ndarray]]:
    """The manifest's per-texel record of one container and the s_max levels.

    Parameters
    ----------
    roles : dict
        ``lean1``/``lean2`` -> float64 mip chains, (h, w, 4) per level.
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.
    tau : float
        Tolerance (> 0).

    Returns
    -------
    (dict, list)
        ``{"tau", "texel_safe_shininess": {"min", "p001", "p01", "p50"}}`` and
        the per-level s_max arrays of :func:`texel_safe_shininess`.
    """
    levels = texel_safe_shininess(roles, encoding, tau)
    return {"tau": float(tau), "texel_safe_shininess": texel_summary(levels)}, levels


def parse_precision_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`PRECISION_MODES`, else BadInput.

    Parameters
    ----------
    mode : str
        ``global``, ``texel`` or ``texel:QUANTILE``.

    Returns
    -------
    str
        ``mode`` unchanged.
    """
    if mode not in PRECISION_MODES:
        raise BadInput(f"--precision {mode!r}: expected one of {', '.join(PRECISION_MODES)}")
    return mode


def texel_limit(record: dict, mode: str) -> float | None:
    """The per-texel safe shininess a ``texel`` or ``texel:QUANTILE`` mode checks against.

    Parameters
    ----------
    record : dict
        A :func:`texel_precision` record.
    mode : str
        ``texel`` (the minimum) or ``texel:p001`` / ``p01`` / ``p50``.

    Returns
    -------
    float or None
        The Blinn-Phong exponent limit, None for unbounded.
    """
    key = "min" if mode == "texel" else mode.split(":", 1)[1]
    return record["texel_safe_shininess"][key]


def texel_mode_phrase(mode: str) -> str:
    """What passing a ``--precision`` texel mode promises, for messages.

    Parameters
    ----------
    mode : str
        ``texel`` or ``texel:QUANTILE``.

    Returns
    -------
    str
        A phrase such as ``at most 0.1% of texels may show quantization artifacts``.
    """
    if mode == "texel":
        return "no texel shows quantization artifacts"
    q = TEXEL_QUANTILES[mode.split(":", 1)[1]]
    return f"at most {100 * q:g}% of texels may show quantization artifacts"


def check_texel_shininess(texel: dict[str, dict], shininess: float, mode: str, allow_unsafe: bool,
                          where: str) -> dict:
    """The manifest's ``shininess`` record for a per-texel ``--precision`` mode.

    Parameters
    ----------
    texel : dict
        Written pixel-format label -> :func:`texel_precision` record.
    shininess : float
        The requested exponent.
    mode : str
        ``texel`` (the minimum over texels) or ``texel:p001`` / ``p01`` / ``p50``.
    allow_unsafe, where
        As for :func:`check_shininess`.

    Returns
    -------
    dict
        ``requested``, ``allow_unsafe``, ``precision`` (the mode), ``max_safe``
        (label -> the per-texel limit), ``unsafe`` and ``message``.  Raises
        BadInput when a written label's limit is below ``shininess``, unless
        ``allow_unsafe``.
    """
    shininess = check_shininess_value(shininess)
    mode = parse_precision_mode(mode)
    table = {label: texel_limit(rec, mode) for label, rec in texel.items()}
    unsafe = [label for label, lim in table.items() if lim is not None and lim < shininess]
    what = "minimum over texels" if mode == "texel" else f"{mode.split(':')[1]} quantile over texels"
    holds = "; ".join(f"{label} holds s ≤ {format_shininess(lim)} ({what})" for label, lim in table.items())
    if unsafe:
        message = (f"shininess {shininess:g} is above the per-texel safe limit of {', '.join(unsafe)}: "
                   f"{holds}; below it {texel_mode_phrase(mode)}")
        if not allow_unsafe:
            raise BadInput(f"{where}: {message}; choose another encoding or pass --allow-unsafe")
    else:
        message = f"shininess {shininess:g}: {texel_mode_phrase(mode)} ({holds})"
    return {"requested": float(shininess), "allow_unsafe": bool(allow_unsafe), "precision": mode,
            "max_safe": table, "unsafe": unsafe, "message": message}


def precision_map_levels(texel_levels: dict[str, list[np.ndarray]]) -> list[np.ndarray]:
    """Per level, s_max per texel safe in every written container: the minimum over them.

    Parameters
    ----------
    texel_levels : dict
        Container -> per-level (h, w) s_max arrays (:func:`texel_safe_shininess`).

    Returns
    -------
    list of ndarray
        (h, w) float64 per level, the element-wise minimum (inf: unbounded).
    """
    chains = list(texel_levels.values())
    return [np.minimum.reduce([chain[L] for chain in chains]) for L in range(len(chains[0]))]


def check_precision_map_path(path) -> None:
    """BadInput unless ``path`` names an ``.exr`` file (the precision map's container).

    Parameters
    ----------
    path : str or Path
        The ``--precision-map`` path.

    Returns
    -------
    None
    """
    if not str(path).lower().endswith(".exr"):
        raise BadInput(f"--precision-map {path}: must be an .exr file")


#: The precision map is written uncompressed: in place, band by band, with no level held in
#: memory (:func:`leanbake.formats.exr.kept_bytes`: two tile rows) and at the EXR writer's speed.
PRECISION_MAP_COMPRESSION = "none"


def write_precision_map(out, path, texel_levels: dict[str, list[np.ndarray]], all_levels: bool = False) -> None:
    """Stage an EXR of s_max per texel (float, channel ``Y``; +inf where unbounded).

    Parameters
    ----------
    out : leanbake.fileio.OutputSet
        The bake's staged outputs (the file appears only if the bake succeeds).
    path : str or Path
        The ``.exr`` to write.
    texel_levels : dict
        container -> per-level s_max arrays (:func:`texel_safe_shininess`); the
        map holds their minimum, the limit every written file meets.
    all_levels : bool
        Write every level as a mip chain, not just level 0.

    Returns
    -------
    None
    """
    from leanbake.formats import exr

    check_precision_map_path(path)
    levels = precision_map_levels(texel_levels)
    levels = levels if all_levels else levels[:1]
    tmp = out.stage(path)
    exr.write_exr(tmp, [lv.astype(np.float32)[..., None] for lv in levels], ("Y",), "float",
                  attributes={"leanbake:semantics": "texel_safe_shininess"}, compression=PRECISION_MAP_COMPRESSION)


def open_precision_map(out, path, width: int, height: int, levels: int):
    """Stage the precision map of a banded bake and open it for rows: the file of
    :func:`write_precision_map`, written band by band.

    Parameters
    ----------
    out : leanbake.fileio.OutputSet
        The bake's staged outputs.
    path : str or Path
        The ``.exr`` to write.
    width, height : int
        Level-0 size in texels.
    levels : int
        Levels to write: 1 (level 0 only) or the whole chain.

    Returns
    -------
    object
        :func:`leanbake.formats.exr.open_stream` (uncompressed: written in place): takes (n, w, 1) float32 s_max rows per level (``write_rows``), ``close``, ``abort``.
    """
    from leanbake.formats import exr

    check_precision_map_path(path)
    tmp = out.stage(path)
    return exr.open_stream(tmp, width, height, levels, ("Y",), "float",
                           attributes={"leanbake:semantics": "texel_safe_shininess"},
                           compression=PRECISION_MAP_COMPRESSION)


def texel_records(roles: dict[str, list[np.ndarray]], pixel_formats: dict, tau: float = DEFAULT_TAU
                  ) -> tuple[dict[str, dict], dict[str, list[np.ndarray]]]:
    """:func:`texel_precision` of every written container: (container -> record, container -> levels).

    ``pixel_formats``: container -> :class:`leanbake.formats.registry.PixelFormat`
    (``BakeOptions.pixel_formats()``).

    Parameters
    ----------
    roles : dict
        ``lean1``/``lean2`` -> float64 mip chains, (h, w, 4) per level.
    pixel_formats : dict
        Container -> :class:`leanbake.formats.registry.PixelFormat`.
    tau : float
        Tolerance (> 0).

    Returns
    -------
    records : dict
        Container -> :func:`texel_precision` record.
    levels : dict
        Container -> per-level (h, w) s_max arrays.
    """
    items = list(pixel_formats.items())
    with workers.thread_pool() as pool:   # the thread budget; numpy releases the GIL
        done = list(pool.map(lambda item: texel_precision(roles, item[1].encoding, tau), items))
    return ({c: d[0] for (c, _), d in zip(items, done)}, {c: d[1] for (c, _), d in zip(items, done)})


def manifest_precision(b_max: float, encoded: dict[str, dict[str, EncodedTexture]],
                       texel: dict[str, dict]) -> dict:
    """The manifest's ``precision``: per container Olano's record (:func:`lean_precision`)
    and the per-texel one (:func:`texel_precision`).

    Parameters
    ----------
    b_max : float
        The largest |B.x|, |B.y| (slope units, height per texel).
    encoded : dict
        Container -> {``lean1``/``lean2`` -> :class:`EncodedTexture`}.
    texel : dict
        Container -> :func:`texel_precision` record.

    Returns
    -------
    dict
        Container -> the two records merged.
    """
    return {c: {**lean_precision(b_max, coded), **texel[c]} for c, coded in encoded.items()}


def shininess_table(coded: dict, b_max: float) -> dict[str, float | None]:
    """Pixel-format label -> max safe shininess, from (encoding, role) -> quantized lean1/lean2.

    Parameters
    ----------
    coded : dict
        (encoding name, ``lean1``/``lean2``) -> EncodedTexture (its ``error`` is used).
    b_max : float
        The largest |B.x|, |B.y|.

    Returns
    -------
    dict
        Pixel-format label (:data:`leanbake.formats.registry.ENCODING_LABELS`) ->
        1 / eps_V as a Blinn-Phong exponent, None for no quantization error.
    """
    per_encoding = {enc: lean_precision(b_max, {role: coded[(enc, role)] for role in ("lean1", "lean2")})
                    ["max_safe_shininess"] for enc in dict.fromkeys(registry.ENCODING_LABELS.values())}
    return {label: per_encoding[enc] for label, enc in registry.ENCODING_LABELS.items()}
