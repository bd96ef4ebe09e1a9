"""What each game engine's importer does with a leanbake texture, and the precision it keeps.

One table, :data:`IMPORTS`, holds the facts per (engine, container, texel
format); docs/engines.md gives the source of each (engine loader source or
documentation, by file or page).  ``stored_as`` is what the engine keeps
after import:

* ``"file"``: the texels as written (the file's own mips, no conversion);
* ``"half"``: the engine converts every sampled value to half floats; for a
  unorm16/snorm16 file that is half(q / 65535) (or q / 32767), the value a
  sampler returns, so the 16-bit steps are rounded again to half;
* ``"rejected"``: the importer does not load this texel format.

:func:`engine_precision` turns that into the manifest's ``engine_precision``
record: Olano's stored-variance error of what the engine stores, and its
max safe shininess, which is what ``--shininess`` is checked against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from leanbake.core.encoding import ENCODINGS
from leanbake.errors import BadInput


@dataclass(frozen=True)
class Import:
    """One importer fact: what ``engine`` stores for a (container, texel format) file.

    ``stored_as``: file | half | rejected.  ``engine_format``: the engine's own
    name of what it stores.  ``mips``: "file" (the file's chain is kept) or
    "regenerated" (from level 0).  ``settings``: import settings the helpers
    in integrations/ apply.  ``note``: a caveat (e.g. a version limit).

    Parameters
    ----------
    stored_as : str
        ``file``, ``half`` or ``rejected``.
    engine_format : str
        The engine's name of what it stores.
    mips : str
        ``file`` or ``regenerated``.
    settings : dict
        Import settings.
    note : str
        A caveat, or empty.
    """
    stored_as: str
    engine_format: str
    mips: str = "file"
    settings: dict = field(default_factory=dict)
    note: str = ""


#: Godot's texture importer for an EXR: Lossless (0), mips generated, normal-map handling Disabled (2).
_GODOT_EXR = {"compress/mode": 0, "mipmaps/generate": True, "compress/normal_map": 2,
              "process/hdr_as_srgb": False}
_GODOT_DDS_NOTE = ("use power-of-two sizes: the Godot 4 DDS loader sums uncompressed mip sizes with "
                   "(d + 1) >> 1 (texture_loader_dds.cpp)")
_UE_KEEP = {"mip_gen_settings": "TMGS_LEAVE_EXISTING_MIPS", "srgb": False}
_UE_EXR = {"mip_gen_settings": "TMGS_FROM_TEXTURE_GROUP", "srgb": False}

#: engine -> {(container, texel format): Import}.  Texel formats are those of
#: :meth:`leanbake.bake.BakeOptions.texel_formats` (half/float for EXR).
IMPORTS: dict[str, dict[tuple[str, str], Import]] = {
    "godot": {
        ("dds", "float16"): Import("file", "Image.FORMAT_RGBAH", note=_GODOT_DDS_NOTE),
        ("dds", "float32"): Import("file", "Image.FORMAT_RGBAF", note=_GODOT_DDS_NOTE),
        ("dds", "unorm16"): Import(
            "file", "Image.FORMAT_RGBA16",
            note="only Godot builds whose DDS loader maps DXGI 11 (R16G16B16A16_UNORM) to FORMAT_RGBA16; "
                 "older 4.x loaders reject the file (see docs/engines.md)"),
        ("dds", "snorm16"): Import("rejected", "", note="Godot's DDS loader has no DXGI 13 (R16G16B16A16_SNORM)"),
        ("ktx2", "float16"): Import("file", "Image.FORMAT_RGBAH"),
        ("ktx2", "float32"): Import("file", "Image.FORMAT_RGBAF"),
        ("ktx2", "unorm16"): Import(
            "file", "Image.FORMAT_RGBA16",
            note="only Godot builds whose KTX loader maps VK_FORMAT_R16G16B16A16_UNORM to FORMAT_RGBA16 "
                 "(see docs/engines.md)"),
        ("ktx2", "snorm16"): Import("rejected", "", note="not among the KTX2 formats Godot's loader maps"),
        ("exr", "half"): Import("file", "Image.FORMAT_RGBAH", mips="regenerated",
                                settings=_GODOT_EXR,
                                note="the texture importer regenerates mips from level 0"),
        ("exr", "float"): Import("file", "Image.FORMAT_RGBAF", mips="regenerated",
                                 settings=_GODOT_EXR,
                                 note="the texture importer regenerates mips from level 0"),
    },
    "unreal": {
        ("dds", "float16"): Import("file", "TSF_RGBA16F / TC_HDR (PF_FloatRGBA)",
                                   settings={**_UE_KEEP, "compression_settings": "TC_HDR"}),
        ("dds", "float32"): Import("file", "TSF_RGBA32F / TC_HDR_F32 (PF_A32B32G32R32F)",
                                   settings={**_UE_KEEP, "compression_settings": "TC_HDR_F32"},
                                   note="TC_HDR_F32 exists from UE 5.1 on"),
        ("dds", "unorm16"): Import("half", "TSF_RGBA16 / TC_HDR (PF_FloatRGBA)",
                                   settings={**_UE_KEEP, "compression_settings": "TC_HDR"},
                                   note="TC_HDR stores half floats: the unorm16 texels are re-quantized to half"),
        ("dds", "snorm16"): Import("rejected", "", note="Unreal has no signed 16-bit texture source format"),
        ("exr", "half"): Import("file", "TSF_RGBA16F / TC_HDR (PF_FloatRGBA)", mips="regenerated",
                                settings={**_UE_EXR, "compression_settings": "TC_HDR"},
                                note="an EXR's mip levels are not imported; Unreal builds mips from level 0"),
        ("exr", "float"): Import("file", "TSF_RGBA32F / TC_HDR_F32 (PF_A32B32G32R32F)", mips="regenerated",
                                 settings={**_UE_EXR, "compression_settings": "TC_HDR_F32"},
                                 note="an EXR's mip levels are not imported; Unreal builds mips from level 0"),
        ("ktx2", "float16"): Import("rejected", "", note="the stock Unreal editor has no KTX2 importer"),
        ("ktx2", "float32"): Import("rejected", "", note="the stock Unreal editor has no KTX2 importer"),
        ("ktx2", "unorm16"): Import("rejected", "", note="the stock Unreal editor has no KTX2 importer"),
        ("ktx2", "snorm16"): Import("rejected", "", note="the stock Unreal editor has no KTX2 importer"),
    },
    "unity": {
        ("dds", "float16"): Import("file", "TextureFormat.RGBAHalf",
                                   settings={"importer": "IHVImageFormatImporter", "isReadable": False,
                                             "streamingMipmaps": False}),
        ("dds", "float32"): Import("file", "TextureFormat.RGBAFloat",
                                   settings={"importer": "IHVImageFormatImporter", "isReadable": False,
                                             "streamingMipmaps": False}),
        ("dds", "unorm16"): Import("file", "TextureFormat.RGBA64",
                                   settings={"importer": "IHVImageFormatImporter"},
                                   note="unverified: the IHVImageFormatImporter DXGI table could not be read; "
                                        "prefer float16/float32"),
        ("dds", "snorm16"): Import("file", "TextureFormat.RGBA64_SIGNED",
                                   settings={"importer": "IHVImageFormatImporter"},
                                   note="unverified: the IHVImageFormatImporter DXGI table could not be read; "
                                        "prefer float16/float32"),
        ("exr", "half"): Import("file", "TextureFormat.RGBAHalf", mips="regenerated",
                                settings={"importer": "TextureImporter", "sRGBTexture": False},
                                note="the TextureImporter regenerates mips from level 0"),
        ("exr", "float"): Import("half", "TextureFormat.RGBAHalf", mips="regenerated",
                                 settings={"importer": "TextureImporter", "sRGBTexture": False},
                                 note="HDR textures default to RGBAHalf; set the platform format to RGBAFloat "
                                      "to keep float"),
        ("ktx2", "float16"): Import("rejected", "", note="IHVImageFormatImporter documents .ktx (KTX 1), not .ktx2"),
        ("ktx2", "float32"): Import("rejected", "", note="IHVImageFormatImporter documents .ktx (KTX 1), not .ktx2"),
        ("ktx2", "unorm16"): Import("rejected", "", note="IHVImageFormatImporter documents .ktx (KTX 1), not .ktx2"),
        ("ktx2", "snorm16"): Import("rejected", "", note="IHVImageFormatImporter documents .ktx (KTX 1), not .ktx2"),
    },
}
ENGINES = tuple(IMPORTS)
#: The container each engine's helper imports, in order of preference.
PREFERRED = {"godot": ("dds", "ktx2", "exr"), "unreal": ("dds", "exr"), "unity": ("dds", "exr")}


def imported_container(engine: str, formats) -> str:
    """The container ``engine`` imports among the written ``formats``.

    Raises BadInput when the engine imports none of them.

    Parameters
    ----------
    engine : str
        ``godot``, ``unreal`` or ``unity``.
    formats : iterable of str
        The written containers (a dict keyed by container will do).

    Returns
    -------
    str
        The first container of :data:`PREFERRED` that is written.
    """
    for c in PREFERRED[engine]:
        if c in formats:
            return c
    raise BadInput(f"engine {engine} imports none of the written containers ({', '.join(formats)}); "
                   f"write one of {', '.join(PREFERRED[engine])}")


def import_fact(engine: str, container: str, texel_format: str) -> Import:
    """The :class:`Import` of a file; BadInput if the engine rejects it.

    Parameters
    ----------
    engine : str
        An engine of :data:`IMPORTS`.
    container : str
        ``dds``, ``ktx2`` or ``exr``.
    texel_format : str
        The texel format written (``float16``, ``unorm16`` ...; half/float for EXR).

    Returns
    -------
    Import
    """
    fact = IMPORTS[engine][(container, texel_format)]
    if fact.stored_as == "rejected":
        raise BadInput(f"engine {engine} does not import {container.upper()} {texel_format}: {fact.note}")
    return fact


def converted_error(levels: list[np.ndarray], encoding_name: str) -> np.ndarray:
    """Largest |value - what the engine samples| per channel (C,) when a chain stored in
    ``encoding_name`` is converted to half floats on import.

    ``levels``: the exact float64 chain, (h, w, C) per level.  The stored
    texels q become the sampler value q / levels (unorm/snorm) or the float
    value, are rounded to half, and decode with the file's scale and offset.

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) float64 per level.
    encoding_name : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.

    Returns
    -------
    ndarray
        (C,) float64, in value units.
    """
    from leanbake.core.encoding import encode_levels  # the encoder the files are written with
    enc = ENCODINGS[encoding_name]
    coded = encode_levels(levels, enc, keep_decoded=False)
    err = np.zeros(levels[0].shape[-1])
    for exact, q in zip(levels, coded.stored):
        sampled = q.astype(np.float64)
        if not enc.is_float:
            sampled /= enc.levels
            np.maximum(sampled, -1.0, out=sampled)
        half = sampled.astype(np.float16).astype(np.float64)
        value = half * coded.scale + coded.offset
        err = np.maximum(err, np.abs(value - exact).reshape(-1, exact.shape[-1]).max(axis=0))
    return err


def variance_error(err1: np.ndarray, err2: np.ndarray, b_max: float) -> float:
    """Olano's eps_V = max(eps_M, 2 max|B| eps_B) of a LEAN pair's per-channel errors.

    lean1 = (N.x, N.y, N.z, M.xy); lean2 = (B.x, B.y, M.xx, M.yy).

    Parameters
    ----------
    err1, err2 : ndarray
        (4,) per-channel errors of lean1 and lean2, value units.
    b_max : float
        Largest |B.x|, |B.y| (slope units, height per texel).

    Returns
    -------
    float
        eps_V in slope units squared; 1 / eps_V is the max safe Blinn-Phong exponent.
    """
    return float(max(err1[3], err2[2], err2[3], 2.0 * b_max * max(err2[0], err2[1])))


def engine_precision(engine: str, texel_formats: dict[str, str], encodings: dict[str, str],
                     roles: dict | None, b_max: float, file_max_safe: float | None, edge: str) -> dict:
    """The manifest's ``engine_precision`` record.

    Parameters
    ----------
    engine : str
        One of ENGINES.
    texel_formats : dict
        container -> texel format written (no "auto"), for every container written.
    encodings : dict
        container -> encoding name (half, float, unorm16, snorm16).
    roles : dict or None
        lean1/lean2 float64 mip chains (needed when the engine converts; None
        for a texture that is not a LEAN pair, whose engine limit is then the file's).
    b_max : float
        Largest |B.x|, |B.y| of the map.
    file_max_safe : float or None
        The max safe shininess of the imported container's file as written.
    edge : str
        wrap | clamp, for the address mode.

    Returns
    -------
    dict
        engine, container, file_format, stored_as, engine_format, mips,
        settings (with the address mode), note, variance_error (None when the
        file's), max_safe_shininess (None: no limit).
    """
    container = imported_container(engine, texel_formats)
    fmt = texel_formats[container]
    fact = import_fact(engine, container, fmt)
    record = {"engine": engine, "container": container, "file_format": fmt, "stored_as": fact.stored_as,
              "engine_format": fact.engine_format, "mips": fact.mips,
              "settings": {**fact.settings, "address": "wrap" if edge == "wrap" else "clamp"},
              "note": fact.note}
    enc = encodings[container]
    if fact.stored_as == "half" and enc != "half" and roles is not None:
        eps = variance_error(converted_error(roles["lean1"], enc), converted_error(roles["lean2"], enc), b_max)
        safe = (1.0 / eps) if eps > 0 else None
        # Converting can never make the data better than the file was.
        if file_max_safe is not None and (safe is None or safe > file_max_safe):
            safe = file_max_safe
        record.update(variance_error=eps, max_safe_shininess=safe)
    else:
        record.update(variance_error=None, max_safe_shininess=file_max_safe)
    return record

