"""Shader generation: every language compiles for every manifest kind; one API; CLI and bake outputs.

Compilers: glslangValidator + spirv-val for GLSL 330 (OpenGL SPIR-V), GLSL 450
(Vulkan) and HLSL (``-D``); naga (through wgpu) for WGSL; the Godot include's
body as GLSL 330 through a thin wrapper, and the ready ``.gdshader`` material
through a wrapper that declares Godot's built-ins (Godot itself cannot be
installed here).
"""

from __future__ import annotations

import hashlib
import json
import re

import numpy as np
import pytest

import gpu
from conftest import height_png, run_cli
from leanbake import shaders
from leanbake.core import pipeline
from leanbake.core.pipeline import BakeOptions
from leanbake.formats import manifest
from leanbake.layers import mixture as layers_mod
from leanbake.errors import BadInput

KINDS = ("lean", "combined", "mixture")
PUBLIC = ("leanbake_moments", "leanbake_ndf", "leanbake_ndf_lod", "leanbake_specular", "leanbake_specular_lod",
          "leanbake_lobe_ndf", "leanbake_lobe_specular")


def _height(seed, n=32):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:n, 0:n] / n
    return 0.5 + 0.2 * np.sin(2 * np.pi * (x + 2 * y)) + 0.05 * rng.random((n, n))


@pytest.fixture(scope="module")
def kinds(tmp_path_factory):
    """kind -> manifest path of a small bake of that kind (EXR half + DDS unorm16)."""
    root = tmp_path_factory.mktemp("shader_bakes")
    f, g = height_png(root / "f.png", _height(1)), height_png(root / "g.png", _height(2))
    opt = BakeOptions(height_scale=4.0)
    pipeline.bake(f, root, opt, name="f")
    lay = [layers_mod.Layer(str(f), opt, "f"), layers_mod.Layer(str(g), opt, "g")]
    layers_mod.combine(lay, [0.7, 0.3], root, opt, name="fg_combined")
    layers_mod.mix(lay, root, opt, name="fg_mix")
    return {"lean": root / "f.lean.json", "combined": root / "fg_combined.lean.json",
            "mixture": root / "fg_mix.mix.json"}


def _samplers(kind):
    return ["f_lean1", "f_lean2", "g_lean1", "g_lean2", "mix"] if kind == "mixture" else ["lean1", "lean2"]


def _weights(kind):
    return ", 0.6, -0.4" if kind == "mixture" else ""


def _calls(kind, tex, vec2, vec3, out_moments):
    """Calls of every public function, as one expression list (GLSL/HLSL spelling via the types)."""
    a = tex + _weights(kind)
    return (f"{out_moments}"
            f"leanbake_ndf({a}, uv, {vec3}(0.1, 0.2, 1.0), 300.0) + "
            f"leanbake_ndf_lod({a}, uv, 2.5, {vec3}(0.1, 0.2, 1.0), 300.0) + "
            f"leanbake_specular({a}, uv, {vec3}(0.3, 0.0, 1.0), {vec3}(-0.2, 0.1, 1.0), 300.0, 0.04) + "
            f"leanbake_specular_lod({a}, uv, 1.5, {vec3}(0.3, 0.0, 1.0), {vec3}(-0.2, 0.1, 1.0), 300.0, 0.04)")


def glsl_program(include: str, kind: str, version: str) -> str:
    s = _samplers(kind)
    if version == "450":
        decl = [f"layout(binding = {i}) uniform sampler2D {n};" for i, n in enumerate(s)]
        io = "layout(location = 0) in vec2 uv;\nlayout(location = 0) out vec4 color;"
    else:
        decl = [f"uniform sampler2D {n};" for n in s]
        io = "in vec2 uv;\nlayout(location = 0) out vec4 color;"
    calls = _calls(kind, ", ".join(s), "vec2", "vec3", "")
    return "\n".join([f"#version {version}", *decl, include, io, "void main() {", "    vec2 B;", "    mat2 Sigma;",
                      f"    leanbake_moments({', '.join(s)}{_weights(kind)}, uv, B, Sigma);",
                      f"    color = vec4({calls}, B.x, Sigma[0][0], Sigma[1][1]);", "}", ""])


def hlsl_program(include: str, kind: str) -> str:
    s = _samplers(kind)
    decl = [f"Texture2D {n} : register(t{i});" for i, n in enumerate(s)] + ["SamplerState smp : register(s0);"]
    tex = ", ".join(s) + ", smp"
    calls = _calls(kind, tex, "float2", "float3", "")
    return "\n".join([*decl, include, "float4 main(float4 pos : SV_Position, float2 uv : TEXCOORD0) : SV_Target {",
                      "    float2 B;", "    float2x2 Sigma;",
                      f"    leanbake_moments({tex}{_weights(kind)}, uv, B, Sigma);",
                      f"    return float4({calls}, B.x, Sigma[0][0], Sigma[1][1]);", "}", ""])


def wgsl_program(include: str, kind: str) -> str:
    s = _samplers(kind)
    decl = [f"@group(0) @binding({i}) var {n}: texture_2d<f32>;" for i, n in enumerate(s)]
    decl.append(f"@group(0) @binding({len(s)}) var smp: sampler;")
    tex = ", ".join(s) + ", smp"
    calls = _calls(kind, tex, "vec2<f32>", "vec3<f32>", "")
    return "\n".join([include, *decl, "@fragment", "fn main(@location(0) uv: vec2<f32>) -> @location(0) vec4<f32> {",
                      f"    let m = leanbake_moments({tex}{_weights(kind)}, uv);",
                      f"    return vec4<f32>({calls}, m.B.x, m.Sigma[0][0], m.Sigma[1][1]);", "}", ""])


def _load(kinds, kind):
    return shaders.load_with_layers(kinds[kind])


# --------------------------------------------------------------------------
# Compilation
# --------------------------------------------------------------------------

@pytest.mark.gpu
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("lang,target", [("glsl330", "opengl"), ("glsl450", "vulkan"), ("godot", "opengl")])
def test_glsl_compiles_and_validates(kinds, kind, lang, target, tmp_path):
    doc, layers = _load(kinds, kind)
    src = shaders.generate(doc, lang, layers=layers)
    version = "450" if lang == "glsl450" else "330"
    gpu.compile_spirv(glsl_program(src, kind, version), "frag", tmp_path, target=target)


@pytest.mark.gpu
@pytest.mark.parametrize("kind", KINDS)
def test_hlsl_compiles_and_validates(kinds, kind, tmp_path):
    doc, layers = _load(kinds, kind)
    gpu.compile_spirv(hlsl_program(shaders.generate(doc, "hlsl", layers=layers), kind), "frag", tmp_path,
                      target="vulkan", hlsl=True)


@pytest.fixture(scope="module")
def device():
    return gpu.wgpu_device()


@pytest.mark.gpu
@pytest.mark.parametrize("kind", KINDS)
def test_wgsl_compiles_with_naga(kinds, kind, device):
    doc, layers = _load(kinds, kind)
    module = device.create_shader_module(code=wgsl_program(shaders.generate(doc, "wgsl", layers=layers), kind))
    info = module.get_compilation_info()
    assert not [m for m in info if getattr(m, "type", "") == "error"], info


#: Godot built-ins the material uses, declared for the GLSL wrapper (types as in Godot 4's docs).
GODOT_BUILTINS = """
vec3 TANGENT; vec3 BINORMAL; vec3 NORMAL; vec2 UV; vec3 ALBEDO;
vec3 LIGHT; vec3 VIEW; vec3 LIGHT_COLOR; float ATTENUATION; vec3 DIFFUSE_LIGHT; vec3 SPECULAR_LIGHT;
const float PI = 3.14159265358979;
"""


def godot_material_as_glsl(material: str, include: str) -> str:
    """The .gdshader as GLSL 330: its include inlined, hints dropped, built-ins declared."""
    lines = []
    for line in material.splitlines():
        if line.startswith(("shader_type", "render_mode")):
            continue
        if line.startswith("#include"):
            lines.append(include)
            continue
        line = re.sub(r"^uniform (\w+) (\w+) : [^=;]*", r"uniform \1 \2", line)
        line = re.sub(r"^(uniform \w+ \w+) = [^;]*;", r"\1;", line)
        line = re.sub(r"^varying ", "", line)
        lines.append(line)
    return "\n".join(["#version 330", GODOT_BUILTINS, *lines, "out vec4 color;",
                      "void main() { fragment(); light(); color = vec4(DIFFUSE_LIGHT + SPECULAR_LIGHT, 1.0); }", ""])


@pytest.mark.gpu
@pytest.mark.parametrize("kind", KINDS)
def test_godot_material_compiles_through_a_wrapper(kinds, kind, tmp_path):
    doc, layers = _load(kinds, kind)
    inc = shaders.generate(doc, "godot", layers=layers)
    mat = shaders.godot_material(doc, f"{doc['name']}.leanbake.gdshaderinc", layers=layers)
    for n in _samplers(kind):
        assert re.search(rf"uniform sampler2D {n} : hint_default_black, filter_linear_mipmap_anisotropic", mat)
    code = "\n".join(line for line in mat.splitlines() if not line.startswith("//"))
    assert "source_color" not in code and "void light()" in code
    gpu.compile_spirv(godot_material_as_glsl(mat, inc), "frag", tmp_path, target="opengl")


# --------------------------------------------------------------------------
# One API in every language; constants from the manifest
# --------------------------------------------------------------------------

def _signatures(src: str, lang: str) -> dict[str, list[str]]:
    """Function name -> parameter names (sampler parameters dropped), parsed from generated source."""
    out = {}
    if lang == "wgsl":
        for name, params in re.findall(r"^fn (leanbake_\w+)\((.*?)\)", src, re.M):
            out[name] = [p.split(":")[0].strip() for p in params.split(",")
                         if p.strip() and "sampler" not in p.split(":")[1]]
    else:
        for name, params in re.findall(r"^\w+ (leanbake_\w+)\((.*?)\) \{", src, re.M):
            out[name] = [p.split()[-1] for p in params.split(",") if p.strip() and "SamplerState" not in p]
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_every_language_has_the_same_functions_and_arguments(kinds, kind):
    doc, layers = _load(kinds, kind)
    sigs = {lang: _signatures(shaders.generate(doc, lang, layers=layers), lang) for lang in shaders.LANGUAGES}
    ref = sigs["glsl330"]
    for name in PUBLIC:
        assert name in ref
    tex = _samplers(kind) + (["t", "u"] if kind == "mixture" else [])
    assert ref["leanbake_ndf_lod"] == [*tex, "uv", "lod", "h", "s"]
    assert ref["leanbake_specular"] == [*tex, "uv", "l", "v", "s", "f0"]
    assert ref["leanbake_moments"] == [*tex, "uv", "B", "Sigma"]
    for lang, sig in sigs.items():
        for name in PUBLIC:
            want = ref[name][:-2] if (lang == "wgsl" and name == "leanbake_moments") else ref[name]
            assert sig[name] == want, (lang, name)


@pytest.mark.parametrize("lang", list(shaders.LANGUAGES))
def test_decode_constants_are_the_manifest_literals(kinds, lang):
    doc = manifest.load(kinds["lean"])
    src = shaders.generate(doc, lang, container="dds")
    for tex in (t for t in doc["textures"] if t["container"] == "dds"):
        for what in ("scale", "offset"):
            m = re.search(rf"LEANBAKE_{tex['role'].upper()}_{what.upper()}\b[^=]*= *\w+(?:<f32>)?\(([^)]*)\)", src)
            got = [float(x) for x in m.group(1).split(",")]
            assert got == [c[what] for c in tex["channels"]]  # exact: shortest round-trip decimals


def test_container_choice(kinds):
    doc = manifest.load(kinds["lean"])
    assert shaders.choose_container(doc) == "dds"
    exr = shaders.generate(doc, "glsl", container="exr")
    assert "(exr, half)" in exr.splitlines()[0]
    with pytest.raises(BadInput, match="no ktx2 textures"):
        shaders.generate(doc, "glsl", container="ktx2")


def test_mixture_needs_its_layers(kinds):
    doc = manifest.load(kinds["mixture"])
    with pytest.raises(BadInput, match="layer manifests are needed"):
        shaders.generate(doc, "glsl")


# --------------------------------------------------------------------------
# CLI and outputs beside the textures
# --------------------------------------------------------------------------

def test_shader_command_writes_what_generate_returns(kinds, tmp_path):
    out = tmp_path / "m.glsl"
    p = run_cli("shader", kinds["mixture"], "--lang", "glsl", "-o", out)
    assert p.returncode == 0, p.stderr
    doc, layers = _load(kinds, "mixture")
    assert out.read_text() == shaders.generate(doc, "glsl330", layers=layers)
    p = run_cli("shader", kinds["lean"], "--lang", "wgsl")
    assert p.returncode == 0 and p.stdout == shaders.generate(manifest.load(kinds["lean"]), "wgsl")
    p = run_cli("shader", kinds["lean"], "--lang", "godot", "-o", tmp_path / "f.leanbake.gdshaderinc")
    assert p.returncode == 0, p.stderr
    assert '#include "f.leanbake.gdshaderinc"' in (tmp_path / "f.leanbake.gdshader").read_text()


def test_shader_output_may_not_name_any_file_of_the_bake_it_describes(kinds):
    """``shader MIX -o F`` for F each file the mixture describes, read from the JSON here: its own
    manifest and textures, its layers' manifests and their textures in every container (the
    include samples DDS, so the EXR ones are not even read): one line, exit 1, F unchanged."""
    mix = kinds["mixture"]
    doc = json.loads(mix.read_text())
    files = [mix] + [mix.parent / t["path"] for t in doc["textures"]]
    for layer in doc["layers"]:
        lp = mix.parent / layer["manifest"]["path"]
        files += [lp] + [lp.parent / t["path"] for t in json.loads(lp.read_text())["textures"]]
    assert {f.suffix for f in files} == {".json", ".exr", ".dds"} and len(files) == 13
    for f in files:
        before = f.read_bytes()
        p = run_cli("shader", mix, "--lang", "glsl", "-o", f)
        assert p.returncode == 1 and p.stderr.splitlines() == [
            f"leanbake: error: {f}: is an input of this run; an input is never overwritten"], p.stderr
        assert f.read_bytes() == before


def test_shader_json_result_holds_the_include_when_it_goes_to_stdout(kinds, tmp_path):
    """``--json`` without ``-o``: stdout is one JSON result whose ``code`` is the include; with
    ``-o`` it names the files instead."""
    p = run_cli("shader", kinds["lean"], "--lang", "wgsl", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout) == {"ok": True, "lang": "wgsl", "container": "dds", "files": [],
                                    "code": shaders.generate(manifest.load(kinds["lean"]), "wgsl")}
    out = tmp_path / "r.wgsl"
    p = run_cli("shader", kinds["lean"], "--lang", "wgsl", "--json", "-o", out)
    assert p.returncode == 0 and json.loads(p.stdout)["files"] == [str(out)] and "code" not in p.stdout


def test_shader_command_bad_input_is_one_line(kinds, tmp_path):
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "something-else", "textures": []}))
    doc = json.loads(kinds["lean"].read_text())
    broken = kinds["lean"].parent / "broken.lean.json"
    doc["textures"][2]["path"] = "missing.lean1.dds"
    broken.write_text(json.dumps(doc))
    cases = [(other, "glsl", "invalid manifest"), (tmp_path / "nope.lean.json", "glsl", "no such file"),
             (kinds["lean"], "cobol", "unknown shader language"), (broken, "glsl", "missing")]
    for path, lang, words in cases:
        p = run_cli("shader", path, "--lang", lang)
        assert p.returncode == 1, (path, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and words in p.stderr, p.stderr
        assert "Traceback" not in p.stderr


def test_bake_writes_shaders_beside_the_textures(tmp_path):
    src = height_png(tmp_path / "h.png", _height(3))
    p = run_cli("bake", src, "-o", tmp_path / "out", "--shaders", "glsl,hlsl,wgsl,godot,glsl450", "-q")
    assert p.returncode == 0, p.stderr
    doc = manifest.load(tmp_path / "out" / "h.lean.json")
    names = sorted(r["path"] for r in doc["shaders"])
    assert names == sorted(["h.leanbake.glsl", "h.leanbake.450.glsl", "h.leanbake.hlsl", "h.leanbake.ush",
                            "h.leanbake.wgsl", "h.leanbake.gdshaderinc", "h.leanbake.gdshader"])
    for r in doc["shaders"]:
        data = (tmp_path / "out" / r["path"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == r["sha256"]
    assert (tmp_path / "out" / "h.leanbake.wgsl").read_text() == shaders.generate(doc, "wgsl")
    assert doc["options"]["shaders"] == ["glsl330", "hlsl", "wgsl", "godot", "glsl450"]
    p = run_cli("bake", src, "-o", tmp_path / "bad", "--shaders", "glsl,cobol", "-q")
    assert p.returncode == 1 and "unknown shader language 'cobol'" in p.stderr
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())


def test_preset_and_scene_key_shaders(tmp_path):
    preset = tmp_path / "p.toml"
    preset.write_text('[bake]\nformats = ["dds"]\ndds_format = "float16"\nshaders = ["hlsl"]\n')
    src = height_png(tmp_path / "h.png", _height(4))
    p = run_cli("bake", src, "-o", tmp_path / "o", "--preset", preset, "-q")
    assert p.returncode == 0, p.stderr
    assert [r["path"] for r in manifest.load(tmp_path / "o" / "h.lean.json")["shaders"]] == \
        ["h.leanbake.hlsl", "h.leanbake.ush"]
    scene = tmp_path / "scene.toml"
    scene.write_text('[scene]\ntargets = ["dds"]\nshaders = ["wgsl", "glsl"]\n\n'
                     '[materials.h]\nlayers = [{ source = "h.png", kind = "height" }]\n')
    p = run_cli("build", scene, "-o", tmp_path / "build", "-q")
    assert p.returncode == 0, p.stderr
    doc = manifest.load(tmp_path / "build" / "dds" / "h.lean.json")
    assert [r["lang"] for r in doc["shaders"]] == ["wgsl", "glsl330"]
    assert (tmp_path / "build" / "dds" / "h.leanbake.wgsl").is_file()
    index = json.loads((tmp_path / "build" / "leanbake-scene.json").read_text())
    assert "dds/h.leanbake.wgsl" in index["outputs"][0]["files"]
    p = run_cli("build", scene, "-o", tmp_path / "build", "-q", "--json")  # incremental: nothing rebuilt
    assert p.returncode == 0, p.stderr


def test_check_verifies_the_shaders(tmp_path):
    src = height_png(tmp_path / "h.png", _height(5))
    run_cli("bake", src, "-o", tmp_path / "o", "--shaders", "glsl,godot", "-q", check=True)
    p = run_cli("check", tmp_path / "o")
    assert p.returncode == 0, p.stdout + p.stderr
    inc = tmp_path / "o" / "h.leanbake.glsl"
    inc.write_text(inc.read_text().replace("leanbake_ndf", "other_ndf"))
    (tmp_path / "o" / "h.leanbake.gdshader").unlink()
    p = run_cli("check", tmp_path / "o")
    assert p.returncode != 0
    assert "h.leanbake.glsl: hash" in p.stdout + p.stderr and "shader h.leanbake.gdshader not found" in p.stdout + p.stderr
    # a shader whose recorded sha256 matches but whose text is not what the manifest generates
    mpath = tmp_path / "o" / "h.lean.json"
    doc = json.loads(mpath.read_text())
    rec = next(r for r in doc["shaders"] if r["path"] == "h.leanbake.glsl")
    rec["sha256"] = hashlib.sha256(inc.read_bytes()).hexdigest()
    mpath.write_text(json.dumps(doc))
    p = run_cli("check", tmp_path / "o")
    assert "h.leanbake.glsl: stale" in p.stdout + p.stderr, p.stdout + p.stderr


def test_build_shaders_flag_replaces_the_scene_key(tmp_path):
    height_png(tmp_path / "h.png", _height(6))
    scene = tmp_path / "scene.toml"
    scene.write_text('[scene]\ntargets = ["exr"]\nshaders = ["glsl"]\n\n'
                     '[materials.h]\nlayers = [{ source = "h.png", kind = "height" }]\n')
    out = tmp_path / "build"
    run_cli("build", scene, "-o", out, "--shaders", "hlsl", "-q", check=True)
    doc = manifest.load(out / "exr" / "h.lean.json")
    assert [r["path"] for r in doc["shaders"]] == ["h.leanbake.hlsl", "h.leanbake.ush"]
    assert not (out / "exr" / "h.leanbake.glsl").exists()
    p = run_cli("check", out, "--scene", scene, "--shaders", "hlsl")
    assert p.returncode == 0, p.stdout + p.stderr
    p = run_cli("check", out, "--scene", scene)  # the scene's own key plans other outputs
    assert p.returncode == 1 and "plan" in p.stdout + p.stderr
    p = run_cli("build", scene, "-o", out, "--shaders", "cobol", "-q")
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "cobol" in p.stderr
