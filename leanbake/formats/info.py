"""``leanbake info``: what a leanbake EXR, DDS or manifest holds."""

from __future__ import annotations

from pathlib import Path

from leanbake.formats import dds
from leanbake.formats import exr
from leanbake.formats import manifest
from leanbake.errors import BadInput

EXR_MAGIC = b"\x76\x2f\x31\x01"


def describe_file(path) -> dict:
    """A JSON-serialisable description, chosen by the file's magic bytes."""
    path = Path(path)
    try:
        if path.is_file():
            with open(path, "rb") as f:
                head = f.read(4)  # only the magic, not the whole file
        else:
            head = None
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    if head is None:
        raise BadInput(f"{path}: no such file")
    if head == b"DDS ":
        # "container" is "dds" like the manifest's (dds.describe says "DDS (DX10)").
        return {"file": str(path), **dds.describe(dds.read_dds(path)), "container": "dds"}
    if head == EXR_MAGIC:
        img = exr.read_exr(path, read_pixels=False)
        return {"file": str(path), "container": "exr", "pixel_type": img.pixel_type,
                "channels": list(img.channel_names),
                "semantics": img.attributes.get("leanbake:semantics", ""), "tiled": img.tiled,
                "tile_size": list(img.tile_size), "compression": img.compression,
                "level_mode": img.level_mode, "rounding": img.rounding,
                "width": img.width, "height": img.height, "mip_count": len(img.levels),
                "level_sizes": [[lv.shape[1], lv.shape[0]] for lv in img.levels]}
    if head[:1] in (b"{", b" ", b"\n"):
        doc = manifest.load(path)
        return {"file": str(path), "container": "manifest", "manifest": doc}
    raise BadInput(f"{path}: not a DDS, EXR or leanbake manifest")


def format_text(d: dict) -> str:
    """Human-readable form of :func:`describe_file`'s result."""
    if d["container"] == "manifest":
        m = d["manifest"]
        lines = [f"{d['file']}: leanbake {m['kind']} manifest '{m['name']}' (tool {m['tool']['version']})"]
        if "source" in m:
            s = m["source"]
            lines.append(f"  source  {s['path']}  kind={s['kind']}  sha256={s['sha256'][:16]}…")
        c = m["conventions"]
        lines.append(f"  conventions  normal_y={c['normal_y']} edge={c['edge']} mip_filter={c['mip_filter']} "
                     f"slope_filter={c['slope_filter']} height_scale={c['height_scale']}")
        for t in m["textures"]:
            fmt = t["pixel_format"].get("exr_type") or t["pixel_format"].get("dxgi_name")
            lines.append(f"  {t['path']}: {t['container']} {fmt} {t['width']}x{t['height']} "
                         f"{t['levels']} levels")
            for ch in t["channels"]:
                lines.append(f"    {ch['name']} = {ch['semantic']:5s} value = stored * {ch['scale']:.9g} "
                             f"+ {ch['offset']:.9g}   (max error {ch['max_error']:.3g})")
        for cont, p in m.get("precision", {}).items():
            s = p["max_safe_shininess"]
            lines.append(f"  {cont}: stored-variance error {p['variance_error']:.3g}; "
                         f"max safe shininess {'unlimited' if s is None else f'{s:.4g}'}")
        return "\n".join(lines)
    keys = [k for k in d if k not in ("file", "level_sizes")]
    lines = [f"{d['file']}:"] + [f"  {k}: {d[k]}" for k in keys]
    lines.append("  levels: " + ", ".join(f"{w}x{h}" for w, h in d["level_sizes"]))
    return "\n".join(lines)


