"""Presets: the shipped files, their precedence (defaults < preset < explicit flags), and the
extra keys (shininess) handed back to the caller."""

from __future__ import annotations

import pytest

from leanbake.scene import presets
from leanbake.options import BakeOptions
from leanbake.errors import BadInput


def test_shipped_presets():
    """default, unreal (DDS, -Y), unity (DDS, +Y) and godot (DDS, +Y) all load; the engine
    presets write DDS float16/float32 ("auto") and name their engine."""
    assert {"default", "unreal", "unity", "godot"} <= set(presets.available())
    expect = {"unreal": (("dds",), "dx", "auto", "unreal"), "unity": (("dds",), "gl", "auto", "unity"),
              "godot": (("dds",), "gl", "auto", "godot"), "default": (("exr", "dds"), "gl", "unorm16", None)}
    for name, (formats, normal_y, dds_format, engine) in expect.items():
        opts, extra = presets.resolve(name, {})
        assert (opts.formats, opts.normal_y, opts.dds_format, opts.engine, extra) == \
            (formats, normal_y, dds_format, engine, {}), name


def test_default_preset_matches_the_library_defaults():
    """The default preset changes nothing: a bake with it equals BakeOptions()."""
    assert presets.resolve("default", {})[0] == BakeOptions()


def test_flags_override_preset_and_extras_are_returned(tmp_path):
    """Explicit values beat the preset; shininess comes back as an extra, not an option."""
    p = tmp_path / "p.toml"
    p.write_text('[bake]\nformats = ["dds"]\nnormal_y = "dx"\nheight_scale = 4.0\nshininess = 2000\n')
    opts, extra = presets.resolve(str(p), {"normal_y": "gl"})
    assert (opts.formats, opts.normal_y, opts.height_scale) == (("dds",), "gl", 4.0)
    assert extra == {"shininess": 2000}
    opts, extra = presets.resolve(str(p), {"shininess": 10.0})
    assert extra == {"shininess": 10.0}


def test_bad_preset_values(tmp_path):
    """Invalid values and TOML are one clear BadInput naming the problem."""
    p = tmp_path / "bad.toml"
    p.write_text('[bake]\nedge = "mirror"\n')
    with pytest.raises(BadInput, match="edge = 'mirror'"):
        presets.resolve(str(p), {})
    p.write_text("[bake\n")
    with pytest.raises(BadInput, match="bad.toml: invalid TOML"):
        presets.resolve(str(p), {})


def test_shipped_preset_name_is_not_a_path(tmp_path, monkeypatch):
    """A folder or file named like a shipped preset in the working directory does not hide it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "unreal").mkdir()
    (tmp_path / "godot").write_text("[bake]\nnormal_y = 'dx'\n")
    assert presets.resolve("unreal", {})[0].normal_y == "dx"
    assert presets.resolve("godot", {})[0].normal_y == "gl"
