"""Engine-true outputs: DDS float32, the presets' float16/float32 choice ("auto"), and each
manifest's engine_precision (what the engine stores, and the shininess that holds), checked
against an independent re-derivation of Olano's eps_V from the files themselves."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import height_png, run_cli
from leanbake.formats import dds


@pytest.fixture
def steep(tmp_path, rng):
    """A height map steep enough (|B| near 2) that half holds only a few hundred s."""
    return height_png(tmp_path / "steep.png", rng.random((32, 32)))


def bake(src, out, *args):
    run_cli("bake", src, "-o", out, "--height-scale", "4", "-q", *args, check=True)
    return json.loads((out / "steep.lean.json").read_text())


def decoded(out, doc, container="dds"):
    """{semantic: list of (h, w) float64 levels} decoded from the files with the manifest's constants."""
    res = {}
    for t in doc["textures"]:
        if t["container"] != container:
            continue
        stored = dds.read_dds(out / t["path"]).levels
        for k, ch in enumerate(t["channels"]):
            res[ch["semantic"]] = [lv[..., k] for lv in stored], ch, t["encoding"]
    return res


def eps_v(err: dict, b_max: float) -> float:
    return max(err["M.xy"], err["M.xx"], err["M.yy"], 2 * b_max * max(err["B.x"], err["B.y"]))


def test_dds_float32_is_read_back_by_info_and_check(steep, tmp_path):
    """DDS float32 (DXGI 2) holds the moments to float32 rounding and passes info and check."""
    out = tmp_path / "f32"
    doc = bake(steep, out, "--format", "dds", "--dds-format", "float32")
    assert {t["pixel_format"]["dxgi_format"] for t in doc["textures"]} == {2}
    info = json.loads(run_cli("info", out / "steep.lean1.dds", "--json", check=True).stdout)
    assert (info["dxgi_format"], info["dtype"], info["format"]) == (2, "<f4", "R32G32B32A32_FLOAT")
    run_cli("check", out / "steep.lean.json", check=True)
    ref = bake(steep, tmp_path / "f16", "--format", "dds", "--dds-format", "float16")
    # float32's relative error is 2^-24 against half's 2^-11: 2^13 = 8192 times smaller
    assert doc["precision"]["dds"]["variance_error"] * 1000 < ref["precision"]["dds"]["variance_error"]


def test_auto_picks_float32_only_when_half_cannot_hold_s(steep, tmp_path):
    """The godot preset writes float16 below half's limit for the map and float32 above it;
    engine_precision then records what Godot keeps (the file's texels) and its limit."""
    half = bake(steep, tmp_path / "h", "--format", "dds", "--dds-format", "float16")
    limit = half["precision"]["dds"]["max_safe_shininess"]
    low = bake(steep, tmp_path / "low", "--preset", "godot", "--shininess", f"{0.5 * limit:.6g}")
    high = bake(steep, tmp_path / "high", "--preset", "godot", "--shininess", f"{2 * limit:.6g}")
    assert {t["pixel_format"]["dxgi_format"] for t in low["textures"]} == {10}
    assert {t["pixel_format"]["dxgi_format"] for t in high["textures"]} == {2}
    assert low["options"]["dds_format"] == high["options"]["dds_format"] == "auto"
    for doc, fmt in ((low, "float16"), (high, "float32")):
        e = doc["engine_precision"]
        assert (e["engine"], e["container"], e["file_format"], e["stored_as"], e["mips"]) == \
            ("godot", "dds", fmt, "file", "file")
        assert e["max_safe_shininess"] == doc["precision"]["dds"]["max_safe_shininess"]
        assert e["max_safe_shininess"] >= doc["shininess"]["requested"]
    assert low["shininess"]["unsafe"] == high["shininess"]["unsafe"] == []


def test_unreal_from_unorm16_is_limited_to_what_half_keeps(steep, tmp_path):
    """TC_HDR stores half floats: a unorm16 DDS is re-quantized on import.  The recorded
    max_safe_shininess is re-derived here from the DDS texels (q / 65535 rounded to half,
    decoded with the manifest's scale and offset) against a float32 bake of the same map."""
    out = tmp_path / "ue"
    doc = bake(steep, out, "--preset", "unreal", "--dds-format", "unorm16")
    e = doc["engine_precision"]
    assert (e["engine"], e["stored_as"], e["settings"]["compression_settings"]) == ("unreal", "half", "TC_HDR")
    assert e["settings"]["mip_gen_settings"] == "TMGS_LEAVE_EXISTING_MIPS" and e["settings"]["srgb"] is False
    exact_doc = bake(steep, tmp_path / "ref", "--preset", "unreal", "--dds-format", "float32")
    exact = decoded(tmp_path / "ref", exact_doc)
    got = decoded(out, doc)
    err = {}
    for sem, (levels, ch, _) in got.items():
        worst = 0.0
        for q, ref in zip(levels, exact[sem][0]):
            half = (q.astype(np.float64) / 65535).astype(np.float16).astype(np.float64)
            worst = max(worst, float(np.abs(half * ch["scale"] + ch["offset"] - ref).max()))
        err[sem] = worst
    b_max = max(float(np.abs(lv).max()) for sem in ("B.x", "B.y") for lv in exact[sem][0])
    expect = 1.0 / eps_v(err, b_max)
    assert e["max_safe_shininess"] == pytest.approx(expect, rel=0.02)
    file_limit = doc["precision"]["dds"]["max_safe_shininess"]
    assert e["max_safe_shininess"] < file_limit / 4  # the unorm16 file itself holds far more
    # --shininess between the two: the file would hold it, what Unreal stores does not
    s = (e["max_safe_shininess"] * file_limit) ** 0.5
    p = run_cli("bake", steep, "-o", tmp_path / "no", "--height-scale", "4", "-q", "--preset", "unreal",
                "--dds-format", "unorm16", "--shininess", f"{s:.6g}")
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert "unreal import (TSF_RGBA16 / TC_HDR (PF_FloatRGBA))" in p.stderr
    assert "DDS unorm16 holds s ≤" in p.stderr
    # the preset's own choice (auto) holds the same s by writing float32 with TC_HDR_F32
    ok = bake(steep, tmp_path / "ok", "--preset", "unreal", "--shininess", f"{s:.6g}")
    assert ok["engine_precision"]["settings"]["compression_settings"] == "TC_HDR_F32"
    assert {t["pixel_format"]["dxgi_format"] for t in ok["textures"]} == {2}


def test_engine_rejections_are_one_line(steep, tmp_path):
    """A texel format the engine's importer does not take, or no container it imports: exit 1."""
    for args, msg in [(("--preset", "godot", "--dds-format", "snorm16"), "engine godot does not import DDS snorm16"),
                      (("--preset", "unreal", "--format", "ktx2"), "engine unreal imports none of the written"),
                      (("--engine", "unity", "--format", "ktx2"), "engine unity imports none")]:
        p = run_cli("bake", steep, "-o", tmp_path / "x", "-q", *args)
        assert p.returncode == 1 and p.stderr.count("\n") == 1 and msg in p.stderr, p.stderr
        assert "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


def test_every_engine_preset_records_engine_precision(steep, tmp_path):
    """Each engine preset's manifest names the engine, what it stores, and the address mode."""
    for engine in ("godot", "unreal", "unity"):
        doc = bake(steep, tmp_path / engine, "--preset", engine)
        e = doc["engine_precision"]
        assert e["engine"] == engine and e["container"] == "dds" and e["file_format"] == "float16"
        assert e["settings"]["address"] == "wrap"
        assert e["max_safe_shininess"] == doc["precision"]["dds"]["max_safe_shininess"]


def test_mix_and_combine_record_engine_precision(steep, tmp_path):
    """Mixtures and combined bakes record the engine's stored form too; info names it."""
    out = tmp_path / "layers"
    run_cli("mix", steep, steep, "-o", out, "--preset", "unreal", "--name", "m", "-q", check=True)
    run_cli("combine", steep, steep, "-o", out, "--preset", "unreal", "--weights", "1,0.5", "--name", "c",
            "-q", check=True)
    mix = json.loads((out / "m.mix.json").read_text())
    comb = json.loads((out / "c.lean.json").read_text())
    for doc in (mix, comb):
        e = doc["engine_precision"]
        assert (e["engine"], e["file_format"], e["settings"]["compression_settings"]) == ("unreal", "float16", "TC_HDR")
        assert e["max_safe_shininess"] == doc["precision"]["dds"]["max_safe_shininess"]
    text = run_cli("info", out / "c.lean.json", check=True).stdout
    assert "engine unreal: imports dds float16 as TSF_RGBA16F / TC_HDR (PF_FloatRGBA)" in text
