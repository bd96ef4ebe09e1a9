"""The bake options: the only list of them.

:class:`BakeOptions` holds every option that affects the bytes of a bake.
Each field's metadata (:func:`option`) carries its command-line help, its
choices and where else it may be set, and everything else is derived from
it:

* the command-line flags of ``bake``, ``mix``, ``combine``, ``report`` and
  ``preview`` (:func:`leanbake.cli.util.bake_options`),
* the keys a preset's ``[bake]`` table accepts (:mod:`leanbake.scene.presets`),
* the per-layer flags of ``mix``/``combine`` (``--kind-a`` ...) and the keys
  of a scene file's layer tables (:data:`LAYER_FIELDS`).

Defaults are the field defaults; nothing else spells them out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

import numpy as np

from leanbake.core import inputs, maths
from leanbake.errors import BadInput
from leanbake import shaders as shaders_mod
from leanbake.formats import engines, exr, registry


def option(default, help: str, *, choices=None, metavar: str | None = None, flag: str | None = None,
           layer: bool = False, source: bool = False):
    """A :class:`BakeOptions` field with its metadata.

    Parameters
    ----------
    default
        The default value (the only place it is written).
    help : str
        Command-line help; the default is appended in brackets.
    choices : tuple of str, optional
        The allowed values.
    metavar : str, optional
        The command-line placeholder.
    flag : str, optional
        The command-line flag when it is not ``--`` + the field name with '-'.
    layer : bool
        Whether a layer of ``mix``/``combine`` or of a scene may set it on its own.
    source : bool
        Whether the option belongs to an input file rather than to a target:
        a layer that does not set it gets the default, never a preset's value.

    Returns
    -------
    dataclasses.Field
        With ``help``, ``choices``, ``metavar``, ``flag``, ``layer`` and ``source`` metadata.
    """
    return field(default=default, metadata={"help": help, "choices": choices, "metavar": metavar,
                                            "flag": flag, "layer": layer, "source": source})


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
    ``shaders``: shading languages (:data:`leanbake.shaders.LANGUAGES`) whose
    includes :func:`leanbake.shaders.stage` writes beside the textures.

    Parameters
    ----------
    kind : {"auto", "height", "normal"}
        Input kind.
    normal_y : {"gl", "dx"}
        Tangent-space Y of the outputs and of height-map slopes.
    input_normal_y : {"gl", "dx"} or None
        Y convention of input normal maps when it differs.
    height_scale : float
        Texels per stored height unit (finite).
    edge : {"wrap", "clamp"}
        Edge mode for slopes and mips.
    slope_filter : {"central", "sobel"}
        Height-map derivative.
    mip_filter : {"box", "tent"}
        Non-negative mip filter.
    bake_roughness : float or None
        Blinn-Phong exponent S whose 1/S is baked into M.xx and M.yy (> 0).
    exr_type, dds_format, ktx2_format : str
        Each container's pixel format (``auto``: chosen by the shininess).
    formats : tuple of str
        Containers to write.
    max_clamped : float
        Fraction of texels in [0, 1] that may be clamped.
    exr_compression : str
        Lossless EXR compression.
    shaders : tuple of str
        Shading languages of the includes written (canonical names).
    engine : str or None
        The engine the maps are for.

    Raises
    ------
    BadInput
        A value outside its choices or range.
    """
    kind: str = option("auto", "Input kind (auto: 1 channel or grey RGB = height, else normal).",
                       choices=inputs.KINDS, layer=True, source=True)
    normal_y: str = option("gl", "Tangent-space Y of the outputs and of height-map slopes: "
                                 "gl = +Y up, dx = -Y.", choices=maths.NORMAL_Y)
    input_normal_y: str | None = option(None, "Y convention of input normal maps when it differs "
                                              "from --normal-y.", choices=maths.NORMAL_Y,
                                        layer=True, source=True)
    height_scale: float = option(1.0, "Texels per stored height unit.", metavar="FLOAT",
                                 layer=True, source=True)
    edge: str = option("wrap", "Edge mode for slopes and mips.", choices=maths.EDGE_MODES)
    slope_filter: str = option("central", "Height-map derivative.", choices=maths.SLOPE_FILTERS,
                               layer=True)
    mip_filter: str = option("box", "Non-negative mip filter.", choices=maths.MIP_FILTERS)
    bake_roughness: float | None = option(None, "Add 1/S to M.xx and M.yy (none: add 1/s at shading time).",
                                          metavar="S")
    exr_type: str = option(registry.CONTAINERS["exr"].default_format, "EXR pixel type.",
                           choices=registry.CONTAINERS["exr"].choices)
    dds_format: str = option(registry.CONTAINERS["dds"].default_format,
                             "DDS pixel format (auto: float16, or float32 when --shininess needs it).",
                             choices=registry.CONTAINERS["dds"].choices)
    ktx2_format: str = option(registry.CONTAINERS["ktx2"].default_format,
                              "KTX2 pixel format (auto: float16, or float32 when --shininess needs it).",
                              choices=registry.CONTAINERS["ktx2"].choices)
    formats: tuple[str, ...] = option(registry.DEFAULT_FORMATS, "Containers to write, comma-separated.",
                                      choices=tuple(registry.CONTAINERS), metavar="LIST", flag="--format")
    max_clamped: float = option(0.01, f"Fail when a larger fraction of texels is clamped to "
                                      f"n.z = {maths.NZ_MIN:g}.", metavar="FRACTION")
    exr_compression: str = option("none", "Lossless EXR compression: none (fastest), zip:1 (zlib level 1, "
                                          "about half the bytes) or zip.", choices=exr.COMPRESSIONS)
    shaders: tuple[str, ...] = option((), "Also write shader includes beside the textures, listed in the "
                                          "manifest, for these shading languages, comma-separated: "
                                          f"{', '.join([*shaders_mod.LANGUAGES, *shaders_mod.ALIASES])}.",
                                      metavar="LIST")
    engine: str | None = option(None, "Engine the maps are for: the manifest records what its importer "
                                      "stores (engine_precision) and --shininess is checked against it.",
                                choices=engines.ENGINES)

    def __post_init__(self) -> None:
        # shading languages: canonical names (glsl -> glsl330), unknown ones refused
        object.__setattr__(self, "shaders", shaders_mod.parse_languages(self.shaders))
        for f in fields(self):
            allowed, value = f.metadata["choices"], getattr(self, f.name)
            if allowed is None or (value is None and f.default is None):
                continue
            values = value if isinstance(value, tuple) else (value,)
            if not values or any(v not in allowed for v in values):
                shown = ",".join(map(str, values)) if isinstance(value, tuple) else value
                raise BadInput(f"{f.name} = {shown!r}; expected "
                               f"{'some' if isinstance(value, tuple) else 'one'} of {', '.join(allowed)}")
        if not np.isfinite(self.height_scale):
            raise BadInput(f"height_scale = {self.height_scale}; must be finite")
        if self.bake_roughness is not None and not (self.bake_roughness > 0 and np.isfinite(self.bake_roughness)):
            raise BadInput(f"bake_roughness = {self.bake_roughness}; must be a positive shininess")
        if not 0 <= self.max_clamped <= 1:
            raise BadInput(f"max_clamped = {self.max_clamped}; must be a fraction in [0, 1]")

    def replace(self, **changes) -> "BakeOptions":
        """A copy with ``changes`` applied (checked again).

        Parameters
        ----------
        **changes
            Field name -> new value.

        Returns
        -------
        BakeOptions
        """
        return dataclasses.replace(self, **changes)

    def record(self) -> dict:
        """JSON form, for manifests and build hashes.

        Returns
        -------
        dict
            Field name -> value, ``shaders``, ``ktx2_format`` and ``engine`` only
            when they matter, plus ``nz_min``.
        """
        d = dataclasses.asdict(self)
        d["formats"] = list(self.formats)
        if self.shaders:  # only when asked for: a bake without shaders keeps its bytes and build key
            d["shaders"] = list(self.shaders)
        else:
            del d["shaders"]
        # Likewise the KTX2 pixel format (only when KTX2 is written) and the engine (only when named).
        if "ktx2" not in self.formats:
            del d["ktx2_format"]
        if self.engine is None:
            del d["engine"]
        d["nz_min"] = maths.NZ_MIN
        return d

    def conventions(self) -> dict:
        """The manifest's ``conventions`` record: how to read the stored values.

        Returns
        -------
        dict
            Y convention, edge, filters, height scale, slope definition, units
            (texel-space slopes), mip rounding and the baked roughness 1/S (or None).
        """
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

    def pixel_formats(self, wide: bool = False) -> dict[str, registry.PixelFormat]:
        """container name -> the registry's pixel format, for each container written.

        ``wide``: an option set to ``auto`` picks its wide format (float32), else its narrow one.

        Parameters
        ----------
        wide : bool
            Resolve ``auto`` to the wide format.

        Returns
        -------
        dict
            Container -> :class:`leanbake.formats.registry.PixelFormat`, in ``formats`` order.
        """
        return {c: registry.CONTAINERS[c].resolve(getattr(self, registry.CONTAINERS[c].option), wide)
                for c in self.formats}

    def labels(self, wide: bool = False) -> list[str]:
        """The pixel-format labels (``EXR half``, ``DDS unorm16``) of the containers written.

        Parameters
        ----------
        wide : bool
            As for :meth:`pixel_formats`.

        Returns
        -------
        list of str
        """
        return [pf.label for pf in self.pixel_formats(wide).values()]

    def has_auto(self) -> bool:
        """Whether a written container's pixel format is ``auto`` (chosen by the shininess).

        Returns
        -------
        bool
        """
        return any(getattr(self, registry.CONTAINERS[c].option) == registry.AUTO for c in self.formats)

    def resolved(self, wide: bool) -> "BakeOptions":
        """These options with every ``auto`` made concrete (float32 if ``wide``, else float16).

        Parameters
        ----------
        wide : bool
            Resolve to the wide formats.

        Returns
        -------
        BakeOptions
        """
        return self.replace(**{c.option: c.resolve(registry.AUTO, wide).name
                               for c in registry.CONTAINERS.values()
                               if c.auto and getattr(self, c.option) == registry.AUTO})


#: Option name -> its dataclass field, in declaration order.
OPTION_FIELDS = {f.name: f for f in fields(BakeOptions)}
#: Options that a layer (of mix/combine or of a scene material) may set on its own.
LAYER_FIELDS = tuple(name for name, f in OPTION_FIELDS.items() if f.metadata["layer"])
#: Layer options that belong to the source file: unset, they take the default, not a preset's.
SOURCE_FIELDS = tuple(name for name, f in OPTION_FIELDS.items() if f.metadata["source"])
DEFAULTS = BakeOptions()


def choices_text(name: str) -> str:
    """The allowed values of an option, for error messages: ``gl or dx``, ``wrap, clamp``.

    Parameters
    ----------
    name : str
        A :class:`BakeOptions` field with choices.

    Returns
    -------
    str
    """
    allowed = OPTION_FIELDS[name].metadata["choices"]
    return " or ".join(allowed) if len(allowed) == 2 else ", ".join(allowed)
