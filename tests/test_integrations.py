"""The engine import helpers in integrations/: the Unreal Editor script run against a stub
``unreal`` module that records every call (tests/unreal_stub.py holds exactly the UE 5.1
Python API names the script uses), and the Unity AssetPostprocessor compiled with mono's
mcs against stubs of the UnityEngine/UnityEditor types it uses.  Neither was run in the
engine itself here."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import gpu

import unreal_stub
from conftest import height_png, run_cli

REPO = Path(__file__).resolve().parent.parent
UNREAL_SCRIPT = REPO / "integrations" / "unreal" / "import_leanbake.py"
UNITY = REPO / "integrations" / "unity"


def load_unreal_script(monkeypatch, recorder):
    monkeypatch.setitem(sys.modules, "unreal", unreal_stub.make(recorder))
    spec = importlib.util.spec_from_file_location("import_leanbake", UNREAL_SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def bakes(tmp_path, rng):
    """Two unreal-preset bakes (DDS float16 with its HLSL includes, and float32 for a high
    --shininess), a mixture, and a file that is not a leanbake manifest."""
    src = height_png(tmp_path / "rock.png", rng.random((16, 16)))
    out = tmp_path / "out"
    run_cli("bake", src, "-o", out, "--preset", "unreal", "--height-scale", "4", "--shaders", "hlsl", "-q",
            check=True)
    run_cli("bake", src, "-o", out, "--preset", "unreal", "--height-scale", "4", "--name", "wide",
            "--shininess", "100000", "-q", check=True)
    run_cli("mix", out / "rock.lean.json", out / "wide.lean.json", "-o", out, "--preset", "unreal",
            "--name", "self", "-q", check=True)
    assert (out / "rock.leanbake.ush").is_file()  # the HLSL include the material's Custom node uses
    (out / "other.lean.json").write_text('{"format": "something-else"}')
    return out


def test_unreal_import_sets_what_keeps_the_lean_data(monkeypatch, bakes):
    rec = unreal_stub.Recorder()
    script = load_unreal_script(monkeypatch, rec)
    done = script.import_folder(str(bakes), "/Game/Leanbake")
    assert set(done) == {"rock", "wide", "self"}
    tex = rec.imported
    assert set(tex) == {"/Game/Leanbake/rock_lean1", "/Game/Leanbake/rock_lean2", "/Game/Leanbake/wide_lean1",
                        "/Game/Leanbake/wide_lean2", "/Game/Leanbake/self_mix"}
    for path, t in tex.items():
        p = t.props
        assert p["srgb"] is False
        assert p["mip_gen_settings"].name == "TMGS_LEAVE_EXISTING_MIPS"
        assert p["address_x"].name == p["address_y"].name == "TA_WRAP"
        # float32 (written because half cannot hold s = 100000 here) keeps float: TC_HDR_F32
        assert p["compression_settings"].name == ("TC_HDR_F32" if "wide" in path else "TC_HDR")
    wide = json.loads((bakes / "wide.lean.json").read_text())
    assert {t["pixel_format"]["dxgi_format"] for t in wide["textures"]} == {2}
    assert ("warning", f"leanbake: {bakes / 'other.lean.json'}: not a leanbake manifest, skipped") in rec.calls
    # the material: only for the bake whose manifest lists an .ush include
    assert done["rock"]["material"] is not None and done["wide"]["material"] is None
    mat = done["rock"]["material"]
    (custom,) = [e for e in mat.expressions if e.kind == "MaterialExpressionCustom"]
    assert custom.props["include_file_paths"] == ["/Project/Leanbake/rock.leanbake.ush"]
    assert custom.props["code"] == "return leanbake_ndf(lean1, lean2, lean1Sampler, uv, h.xyz, s);"
    assert [ci.props["input_name"] for ci in custom.props["inputs"]] == ["lean1", "lean2", "uv", "h", "s"]
    objs = [e for e in mat.expressions if e.kind == "MaterialExpressionTextureObject"]
    assert [o.props["texture"].path for o in objs] == ["/Game/Leanbake/rock_lean1", "/Game/Leanbake/rock_lean2"]
    assert ("connect_property", "MaterialExpressionCustom", "MP_EMISSIVE_COLOR") in rec.calls
    assert ("recompile", "M_rock") in rec.calls


def test_unreal_script_skips_paths_outside_the_folder(monkeypatch, bakes, tmp_path):
    """A manifest naming a texture outside its folder (or missing) imports nothing for it."""
    doc = json.loads((bakes / "rock.lean.json").read_text())
    doc["textures"][0]["path"] = "../../etc/passwd"
    (bakes / "rock.lean.json").write_text(json.dumps(doc))
    rec = unreal_stub.Recorder()
    script = load_unreal_script(monkeypatch, rec)
    script.import_folder(str(bakes))
    assert not any("passwd" in t.path for t in rec.imported.values())
    assert any(c[0] == "warning" and "outside the folder" in c[1] for c in rec.calls)


def _mcs() -> str:
    mcs = shutil.which("mcs")
    if mcs is None:
        msg = "mcs not on PATH (apt-get install mono-mcs; .ci/run installs it)"
        gpu.unavailable(msg)  # fails on CI (LEANBAKE_REQUIRE_GPU=1) instead of skipping
    return mcs


def _compile(tmp_path, stubs: str) -> subprocess.CompletedProcess:
    stub = tmp_path / "UnityStubs.cs"
    stub.write_text(stubs)
    return subprocess.run([_mcs(), "-target:library", "-warnaserror", f"-out:{tmp_path / 'lb.dll'}",
                           str(UNITY / "LeanbakeImporter.cs"), str(stub)],
                          capture_output=True, text=True, timeout=120)


def test_unity_postprocessor_compiles_against_the_unity_api_stubs(tmp_path):
    stubs = (REPO / "tests" / "unity_stubs" / "UnityStubs.cs").read_text()
    p = _compile(tmp_path, stubs)
    assert p.returncode == 0, p.stdout + p.stderr
    assert (tmp_path / "lb.dll").stat().st_size > 0
    # The compile really checks the names: without TextureImporter.sRGBTexture it fails.
    broken = stubs.replace("public bool sRGBTexture { get; set; }", "")
    assert broken != stubs
    p = _compile(tmp_path, broken)
    assert p.returncode != 0 and "sRGBTexture" in p.stdout + p.stderr
