"""leanbake: bake LEAN-mapping slope-moment textures from height and normal maps.

The public API, importable from ``leanbake`` directly (loaded on first use,
so ``import leanbake`` stays cheap)::

    import leanbake
    doc = leanbake.bake("rock_height.png", "out", leanbake.BakeOptions(height_scale=8))

=====================  =====================================================
name                   what it is
=====================  =====================================================
``BakeOptions``        every option that affects the bytes of a bake
``bake``               one height or normal map -> a LEAN pair + manifest
``Layer``              a layer of ``mix``/``combine``: an image or a manifest
``mix``                the mixture texture of two layers (run-time weights)
``combine``            one LEAN pair of a weighted sum of layers
``load_scene``         parse and validate a scene file
``make_plan``          the jobs of a scene (what is built, what is left out)
``build``              the incremental, parallel scene build
``check``              the asset check of an output directory or manifest
``read_manifest``      read and validate a manifest
``decode_texture``     a manifest's texture decoded to float64 levels
``describe_file``      header facts of an EXR, DDS or manifest
``generate_shader``    a bake's shader include (GLSL, HLSL, WGSL, Godot)
``CONTAINERS``         the registry of containers
``PIXEL_FORMATS``      the registry of pixel formats
``DEFAULT_SHININESS``  the Blinn-Phong exponent assumed when none is given
``LeanbakeError``      base of every user-facing error (``BadInput``, ``OutputError``)
=====================  =====================================================
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_API = {
    "BakeOptions": ("leanbake.options", "BakeOptions"),
    "bake": ("leanbake.core.pipeline", "bake"),
    "Layer": ("leanbake.layers.mixture", "Layer"),
    "mix": ("leanbake.layers.mixture", "mix"),
    "combine": ("leanbake.layers.mixture", "combine"),
    "load_scene": ("leanbake.scene.scenefile", "load"),
    "make_plan": ("leanbake.scene.plan", "make_plan"),
    "build": ("leanbake.scene.build", "build"),
    "check": ("leanbake.scene.check", "check"),
    "read_manifest": ("leanbake.formats.manifest", "load"),
    "decode_texture": ("leanbake.formats.manifest", "decode_texture"),
    "describe_file": ("leanbake.formats.info", "describe_file"),
    "generate_shader": ("leanbake.shaders", "generate"),
    "CONTAINERS": ("leanbake.formats.registry", "CONTAINERS"),
    "PIXEL_FORMATS": ("leanbake.formats.registry", "PIXEL_FORMATS"),
    "DEFAULT_SHININESS": ("leanbake.core.precision", "DEFAULT_SHININESS"),
    "LeanbakeError": ("leanbake.errors", "LeanbakeError"),
    "BadInput": ("leanbake.errors", "BadInput"),
    "OutputError": ("leanbake.errors", "OutputError"),
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'leanbake' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), attr)


def __dir__() -> list[str]:
    return sorted(__all__)
