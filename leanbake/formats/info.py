"""``leanbake info``: what a leanbake EXR, DDS, KTX2 or manifest holds."""

from __future__ import annotations

from pathlib import Path

from leanbake.formats import manifest, registry
from leanbake.errors import BadInput
from leanbake.fileio import open_regular
from leanbake.paths import PathRefused, confine


def describe_file(path) -> dict:
    """A JSON-serialisable description of a texture or manifest, chosen by the file's magic bytes.

    Reads headers only (see each container's ``describe`` in the registry);
    ``container`` is the registry's name (``exr``, ``dds``) or ``manifest``.

    Parameters
    ----------
    path : str or Path
        A regular file.

    Returns
    -------
    dict
        ``file``, ``container`` and the container's description, or for a
        manifest ``manifest`` (the document) and ``path_problems``.
    """
    path = Path(path)
    try:
        with open_regular(path) as f:  # a FIFO or device is refused, never opened blocking
            head = f.read(1)
        found = registry.sniff(path)
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    if found is not None:
        return {"file": str(path), **found.describe(path), "container": found.name}
    if head in (b"{", b"[", b" ", b"\t", b"\r", b"\n"):
        doc = manifest.load(path)
        return {"file": str(path), "container": "manifest", "manifest": doc,
                "path_problems": path_problems(path, doc)}
    names = ", ".join(sorted(c.title for c in registry.CONTAINERS.values()))
    raise BadInput(f"{path}: not a {names} or leanbake manifest")


def path_problems(mpath, doc: dict) -> list[dict]:
    """The texture paths of a manifest that break the confinement rule, as {"path", "reason"}.

    Nothing is opened: ``info`` only shows a manifest.

    Parameters
    ----------
    mpath : str or Path
        The manifest file (its directory confines the paths).
    doc : dict
        The loaded manifest.

    Returns
    -------
    list of dict
        ``{"path", "reason"}`` per refused texture path, empty when all are fine.
    """
    out = []
    for t in doc["textures"]:
        try:
            confine(Path(mpath).parent, t["path"])
        except PathRefused as e:
            out.append({"path": t["path"], "reason": e.reason})
    return out


def format_text(d: dict) -> str:
    """Human-readable form of :func:`describe_file`'s result.

    Parameters
    ----------
    d : dict
        A :func:`describe_file` result.

    Returns
    -------
    str
        Lines of text.
    """
    if d["container"] == "manifest":
        m = d["manifest"]
        lines = [f"{d['file']}: leanbake {m['kind']} manifest '{m['name']}' (tool {m['tool']['version']})"]
        if "source" in m:
            s = m["source"]
            lines.append(f"  source  {s['path']}  kind={s['kind']}  sha256={s['sha256'][:16]}…")
        c = m["conventions"]
        lines.append(f"  conventions  normal_y={c['normal_y']} edge={c['edge']} mip_filter={c['mip_filter']} "
                     f"slope_filter={c['slope_filter']} height_scale={c['height_scale']}")
        refused = {x["path"]: x["reason"] for x in d.get("path_problems", [])}
        for t in m["textures"]:
            fmt = " ".join(v for v in t["pixel_format"].values() if isinstance(v, str))
            note = f"  (path refused: {refused[t['path']]})" if t["path"] in refused else ""
            lines.append(f"  {t['path']}: {t['container']} {fmt} {t['width']}x{t['height']} "
                         f"{t['levels']} levels{note}")
            for ch in t["channels"]:
                lines.append(f"    {ch['name']} = {ch['semantic']:5s} value = stored * {ch['scale']:.9g} "
                             f"+ {ch['offset']:.9g}   (max error {ch['max_error']:.3g})")
        for cont, p in m.get("precision", {}).items():
            s = p["max_safe_shininess"]
            lines.append(f"  {cont}: stored-variance error {p['variance_error']:.3g}; "
                         f"max safe shininess {'unlimited' if s is None else f'{s:.4g}'} (global, Olano)")
            if "texel_safe_shininess" in p:
                t = p["texel_safe_shininess"]
                g = lambda v: "unbounded" if v is None else f"{v:.4g}"
                lines.append(f"  {cont}: per-texel safe shininess (tau {p['tau']:g}): min {g(t['min'])}, "
                             f"0.1% {g(t['p001'])}, 1% {g(t['p01'])}, median {g(t['p50'])}")
        e = m.get("engine_precision")
        if e:
            s = e["max_safe_shininess"]
            lines.append(f"  engine {e['engine']}: imports {e['container']} {e['file_format']} as "
                         f"{e['engine_format']} (stored as {e['stored_as']}, mips {e['mips']}); "
                         f"max safe shininess {'unlimited' if s is None else f'{s:.4g}'}")
        return "\n".join(lines)
    keys = [k for k in d if k not in ("file", "level_sizes")]
    lines = [f"{d['file']}:"] + [f"  {k}: {d[k]}" for k in keys]
    lines.append("  levels: " + ", ".join(f"{w}x{h}" for w, h in d["level_sizes"]))
    return "\n".join(lines)


