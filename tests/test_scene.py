"""Scene files: strict validation with file and line, and the planner's decisions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import height_png, run_cli
from leanbake.scene import plan as plan_mod
from leanbake.scene import scenefile as scene_mod
from leanbake.errors import BadInput


def make_sources(d, n=16):
    """Height PNGs: two correlated random fields, an x-only and a y-only sinusoid, one odd size."""
    rng = np.random.default_rng(7)
    y, x = np.mgrid[0:n, 0:n].astype(np.float64)
    height_png(d / "a.png", rng.uniform(0, 1, (n, n)))
    height_png(d / "b.png", rng.uniform(0, 1, (n, n)))
    height_png(d / "sx.png", 0.5 + 0.4 * np.sin(2 * np.pi * 2 * x / n))
    height_png(d / "sy.png", 0.5 + 0.4 * np.sin(2 * np.pi * 3 * y / n))
    height_png(d / "small.png", rng.uniform(0, 1, (n // 2, n)))


SCENE = """\
[scene]
name = "t"
targets = {targets}
tolerance = 0.01

[materials.rock]
layers = [{{ source = "a.png", height_scale = 2 }}]

[materials.water]
runtime_weights = true
[[materials.water.layers]]
name = "one"
source = "a.png"
[[materials.water.layers]]
name = "two"
source = "a.png"
height_scale = 0.5

[materials.ground]
weights = [1.0, -0.5]
output = "terrain/ground"
layers = [{{ name = "x", source = "a.png" }}, {{ name = "y", source = "b.png" }}]

[materials.river]
relative_motion = true
layers = [{{ name = "p", source = "a.png" }}, {{ name = "q", source = "b.png" }}]

[materials.cloth]
runtime_weights = true
layers = [{{ name = "warp", source = "sx.png", height_scale = 3 }}, {{ name = "weft", source = "sy.png" }}]
"""


def write_scene(d, text=None, targets='["dds"]'):
    make_sources(d)
    (d / "hostile.toml").write_text("bake = 5\n")   # a preset whose [bake] is not a table
    p = d / "scene.toml"
    p.write_text(text if text is not None else SCENE.format(targets=targets))
    return p


def test_plan_decisions(tmp_path):
    p = plan_mod.plan(scene_mod.load(write_scene(tmp_path, targets='["godot", "unreal"]')))
    ids = {j.id: j for j in p.jobs}
    for t in ("godot", "unreal"):
        assert ids[f"{t}/rock"].kind == "lean"
        assert {f"{t}/water_one", f"{t}/water_two", f"{t}/water.mix"} <= set(ids)
        assert ids[f"{t}/water.mix"].kind == "mixture"  # a layer with itself: far from uncorrelated
        assert ids[f"{t}/terrain/ground"].kind == "combined"
        assert ids[f"{t}/terrain/ground"].weights == [1.0, -0.5]
        assert {f"{t}/river_p", f"{t}/river_q"} <= set(ids) and f"{t}/river.mix" not in ids
        assert {f"{t}/cloth_warp", f"{t}/cloth_weft"} <= set(ids) and f"{t}/cloth.mix" not in ids
    assert ids["godot/rock"].options.formats == ("dds",)
    assert ids["unreal/rock"].options.normal_y == "dx"
    reasons = [(x.target, x.material, x.reason) for x in p.left_out]
    assert ("godot", "river", "mixture left out: layers move relative to each other") in reasons
    assert ("godot", "ground", "per-layer LEAN maps left out: weights fixed, pre-combined") in reasons
    assert ("godot", "*", "EXR left out: target godot uses DDS") in reasons
    assert ("unreal", "*", "EXR left out: target unreal uses DDS") in reasons
    cloth = [r for t, m, r in reasons if m == "cloth" and "mixture" in r]
    assert cloth and all("below the 1% tolerance" in r for r in cloth)
    # nothing that no material needs: no per-layer maps for the pre-combined ground
    assert not any("ground_" in j.id for j in p.jobs)


def test_a_source_shared_by_many_materials_is_hashed_once(tmp_path, monkeypatch):
    """The sample scene's rock.png is the source of several layers (a layer with itself, two
    targets): planning reads each distinct file once, so a scene of thousands of materials on a
    few sources costs thousands of lookups, not thousands of hashes."""
    scene = scene_mod.load(write_scene(tmp_path, targets='["godot", "unreal"]'))
    hashed = []
    real = plan_mod.sha256_file
    monkeypatch.setattr(plan_mod, "sha256_file", lambda path: hashed.append(str(path)) or real(path))
    plan_mod.plan(scene)
    distinct = {str(d.source) for m in scene.materials for d in m.layers}
    assert sum(len(m.layers) for m in scene.materials) > len(distinct)  # some source is shared
    assert sorted(hashed) == sorted(distinct)


def test_plan_cli_table_and_json(tmp_path):
    s = write_scene(tmp_path)
    out = run_cli("plan", s, check=True).stdout
    assert "mixture left out: layers move relative to each other" in out
    assert "left out" in out and "water.mix.dds" in out
    doc = json.loads(run_cli("plan", s, "--json", check=True).stdout)
    assert doc["ok"] and {o["kind"] for o in doc["outputs"]} == {"lean", "combined", "mixture"}
    assert any(x["reason"].startswith("mixture left out: approximation error") for x in doc["left_out"])


def test_keys_change_with_options_and_sources(tmp_path):
    s = write_scene(tmp_path)
    k1 = {j.id: j.key for j in plan_mod.plan(scene_mod.load(s)).jobs}
    s.write_text(SCENE.format(targets='["dds"]').replace("height_scale = 2", "height_scale = 3"))
    k2 = {j.id: j.key for j in plan_mod.plan(scene_mod.load(s)).jobs}
    assert k1["dds/rock"] != k2["dds/rock"]
    assert k1["dds/water.mix"] == k2["dds/water.mix"]
    height_png(tmp_path / "b.png", np.zeros((16, 16)))
    k3 = {j.id: j.key for j in plan_mod.plan(scene_mod.load(s)).jobs}
    assert k3["dds/river_q"] != k2["dds/river_q"] and k3["dds/river_p"] == k2["dds/river_p"]


BAD = [
    # (replace this, with this, expected message parts, line)
    ("height_scale = 2", "hieght_scale = 2", ["unknown key 'hieght_scale'"], 7),
    ("tolerance = 0.01", "tolerance = \"small\"", ["scene.tolerance", "expected a number"], 4),
    ("runtime_weights = true", "runtime_weights = 1", ["expected true or false"], 10),
    ('source = "sx.png"', 'source = "nope.png"', ["does not exist"], 30),
    ('output = "terrain/ground"', 'output = "../ground"', ["escape the output directory"], 21),
    ('output = "terrain/ground"', 'output = "/tmp/ground"', ["absolute"], 21),
    ('output = "terrain/ground"', 'output = "rock"', ["rock", "writes too"], None),
    ('{ name = "y", source = "b.png" }', '{ name = "y", source = "small.png" }', ["different sizes"], 22),
    ("weights = [1.0, -0.5]", "weights = [1.0]", ["expected 2 numbers"], 20),
    ("relative_motion = true", "", ["exactly one of"], None),
    ('targets = ["dds"]', 'targets = ["playstation"]', ["unknown target"], 3),
    ('targets = ["dds"]', 'targets = ["hostile.toml"]', ["hostile.toml: bake must be a table"], 3),
    ("[materials.rock]", "[materials.rock", ["invalid TOML"], None),
    ("tolerance = 0.01", "tolerance = 0.01\nshininess = inf", ["scene.shininess", "finite"], 5),
    ("weights = [1.0, -0.5]", "weights = [nan, -0.5]", ["expected 2 numbers"], 20),
]


@pytest.mark.parametrize("old,new,parts,line", BAD, ids=[b[1][:24] or "no-mode" for b in BAD])
def test_bad_scenes(tmp_path, old, new, parts, line):
    text = SCENE.format(targets='["dds"]')
    assert old in text
    s = write_scene(tmp_path, text.replace(old, new, 1))
    with pytest.raises(BadInput) as e:
        plan_mod.plan(scene_mod.load(s))
    msg = str(e.value)
    for part in parts:
        assert part in msg, msg
    assert msg.startswith(str(s))
    if line is not None:
        assert msg.startswith(f"{s}:{line}:"), msg


def test_bad_scene_cli_one_line(tmp_path):
    s = write_scene(tmp_path, SCENE.format(targets='["dds"]').replace("height_scale = 2", "colour = 2"))
    p = run_cli("build", s, "-o", tmp_path / "out")
    assert p.returncode == 1
    assert p.stderr.count("\n") == 1 and "unknown key 'colour'" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.json"))


@pytest.mark.parametrize("where", ["scene", "preset"])
def test_toml_nested_deeper_than_the_parser_recurses_is_one_line(tmp_path, where):
    """``x = [[[[...]]]]`` 2,000 deep (the standard parser recurses per level): a scene file, or a
    preset a scene target names, is refused as invalid TOML in one line, not a RecursionError."""
    deep = "x = " + "[" * 2000 + "]" * 2000 + "\n"
    if where == "scene":
        s = write_scene(tmp_path, "[materials]\n" + deep)
        bad = s
    else:
        s = write_scene(tmp_path, SCENE.format(targets='["deep.toml"]'))
        bad = tmp_path / "deep.toml"
        bad.write_text("[bake]\n" + deep)
    p = run_cli("plan", s)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    (line,) = p.stderr.splitlines()
    assert line.startswith(f"leanbake: error: {s}") and str(bad) in line and line.endswith(
        "invalid TOML: arrays or inline tables nested too deeply"), line


def test_sample_scene_plans_every_case():
    p = run_cli("plan", "sample_assets/scene.toml", "--json", check=True)
    doc = json.loads(p.stdout)
    reasons = " | ".join(x["reason"] for x in doc["left_out"])
    kinds = {o["kind"] for o in doc["outputs"]}
    assert kinds == {"lean", "combined", "mixture"}
    assert "layers move relative to each other" in reasons
    assert "below the 1% tolerance" in reasons
    assert "weights fixed, pre-combined" in reasons
    assert "EXR left out: target godot uses DDS" in reasons
