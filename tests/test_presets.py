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


@pytest.mark.parametrize("text,message", [
    ("bake = 5\n", "bake must be a table ([bake] and key = value lines), not an integer"),
    ("bake = [1, 2]\n", "bake must be a table ([bake] and key = value lines), not an array"),
    ("[bake]\nheight_scale = true\n", "[bake] height_scale must be a number, not a boolean"),
    ("[bake]\nshininess = true\n", "[bake] shininess must be a number, not a boolean"),
    ("[bake]\nmax_clamped = false\n", "[bake] max_clamped must be a number, not a boolean"),
    ("[bake]\nbake_roughness = \"100\"\n", "[bake] bake_roughness must be a number, not a string"),
    ("[bake]\nnormal_y = 1\n", "[bake] normal_y must be a string, not an integer"),
    ("[bake]\nformats = [1, 2]\n", "[bake] formats must be an array of strings (or one comma-separated "
                                   "string), not an array"),
    ("[bake]\nshaders = { glsl = true }\n", "[bake] shaders must be an array of strings"),
])
def test_preset_values_of_the_wrong_type_are_refused(tmp_path, text, message):
    """A [bake] that is not a table, or a value of the wrong TOML type, is one BadInput naming the
    file and the key; a boolean is not a number."""
    p = tmp_path / "hostile.toml"
    p.write_text(text)
    with pytest.raises(BadInput) as e:
        presets.resolve(str(p), {})
    assert str(e.value).startswith(f"{p}: {message}"), str(e.value)


def test_preset_lists_may_be_comma_separated_strings_like_the_flags(tmp_path):
    """formats and shaders take an array or, as --format and --shaders do, a comma-separated string;
    integer numbers are numbers."""
    p = tmp_path / "p.toml"
    p.write_text('[bake]\nformats = "exr"\nshaders = "glsl, hlsl"\nheight_scale = 3\nshininess = 500\n')
    opts, extra = presets.resolve(str(p), {})
    assert (opts.formats, opts.shaders, opts.height_scale, extra) == \
        (("exr",), presets.resolve("default", {"shaders": ("glsl", "hlsl")})[0].shaders, 3.0, {"shininess": 500.0})
    p.write_text('[bake]\nformats = "exr, dds"\n')
    assert presets.resolve(str(p), {})[0].formats == ("exr", "dds")
    p.write_text('[bake]\nformats = "exr,png"\n')
    with pytest.raises(BadInput, match="formats = 'exr,png'"):
        presets.resolve(str(p), {})


def test_hostile_preset_is_one_line_on_the_command_line(tmp_path):
    from conftest import height_png, run_cli
    import numpy as np
    src = height_png(tmp_path / "h.png", np.random.default_rng(0).random((8, 8)))
    p = tmp_path / "p1.toml"
    for text in ("bake = 5\n", "bake = [1, 2]\n", '[bake]\nformats = ["exr", 5]\n'):
        p.write_text(text)
        r = run_cli("bake", src, "-o", tmp_path / "o", "-q", "--preset", p)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"leanbake: error: {p}: ")
