"""`leanbake build`: incremental by hashes, parallel, scene manifest, pruning."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jsonschema
import numpy as np

from conftest import height_png, run_cli
from leanbake.scene import build as build_mod
from leanbake.formats import manifest
from leanbake.fileio import sha256_file
from test_scene import SCENE, write_scene

#: The shipped schema, read from the file itself (not through the package's loader).
SCENE_SCHEMA = Path(build_mod.__file__).parents[1] / "data" / "schemas" / "scene.schema.json"


def snapshot(out):
    return {p.relative_to(out).as_posix(): sha256_file(p) for p in out.rglob("*") if p.is_file()}


def test_build_incremental_parallel_and_manifest(tmp_path):
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    p = run_cli("build", s, "-o", out, "-j", 2, "--json", check=True)
    res = json.loads(p.stdout)
    assert len(res["built"]) == 9 and res["up_to_date"] == [] and res["jobs"] == 2
    progress = [json.loads(line) for line in p.stderr.splitlines()]  # --json: JSON lines on stderr
    assert any(r.get("item") == 9 and r.get("total") == 9 for r in progress)  # one overall progress count
    doc = json.loads((out / build_mod.SCENE_MANIFEST).read_text())
    jsonschema.validate(doc, json.loads(SCENE_SCHEMA.read_text()))
    assert {o["id"] for o in doc["outputs"]} == {b["id"] for b in res["built"]}
    for o in doc["outputs"]:
        assert sha256_file(out / o["manifest"]) == o["sha256"]
        assert manifest.load(out / o["manifest"])["build"]["key"] == o["key"]
        for t in o["textures"]:
            assert sha256_file(out / t["path"]) == t["sha256"]
    assert (out / "dds" / "terrain" / "ground.lean1.dds").is_file()
    before = snapshot(out)

    # second build: nothing to do, says so, touches nothing
    p = run_cli("build", s, "-o", out, check=True)
    assert "nothing to do" in p.stderr
    assert snapshot(out) == before

    # current outputs without their scene manifest: the workers a first build starts before
    # planning are stopped unused, nothing is rebuilt, and the same scene manifest is written
    (out / build_mod.SCENE_MANIFEST).unlink()
    res = json.loads(run_cli("build", s, "-o", out, "-j", 2, "--json", check=True).stdout)
    assert res["built"] == [] and snapshot(out) == before

    # timestamps do not matter: a touched source is not a changed source
    os.utime(tmp_path / "b.png", (1, 1))
    res = json.loads(run_cli("build", s, "-o", out, "--json", check=True).stdout)
    assert res["built"] == []

    # changed bytes of b.png: exactly the outputs that use it
    height_png(tmp_path / "b.png", np.random.default_rng(3).uniform(0, 1, (16, 16)))
    res = json.loads(run_cli("build", s, "-o", out, "-j", 1, "--json", check=True).stdout)
    assert sorted(b["id"] for b in res["built"]) == ["dds/river_q", "dds/terrain/ground"]

    # changed option of one layer: that layer and the mixture linking it
    s.write_text(SCENE.format(targets='["dds"]').replace("height_scale = 0.5", "height_scale = 0.25"))
    res = json.loads(run_cli("build", s, "-o", out, "--json", check=True).stdout)
    assert sorted(b["id"] for b in res["built"]) == ["dds/water.mix", "dds/water_two"]

    # a modified output is rebuilt
    (out / "dds" / "rock.lean2.dds").write_bytes(b"broken")
    res = json.loads(run_cli("build", s, "-o", out, "--json", check=True).stdout)
    assert [b["id"] for b in res["built"]] == ["dds/rock"]


def test_prune(tmp_path):
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    run_cli("build", s, "-o", out, "-q", check=True)
    text = SCENE.format(targets='["dds"]')
    start = text.index("[materials.river]")
    s.write_text(text[:start] + text[text.index("[materials.cloth]"):])
    p = run_cli("build", s, "-o", out, "--json", check=True)
    res = json.loads(p.stdout)
    gone = {"dds/river_p.lean.json", "dds/river_p.lean1.dds", "dds/river_p.lean2.dds",
            "dds/river_q.lean.json", "dds/river_q.lean1.dds", "dds/river_q.lean2.dds"}
    assert set(res["prunable"]) == gone
    assert "not in the plan: dds/river_p.lean.json" in p.stderr
    assert all((out / f).exists() for f in gone)
    res = json.loads(run_cli("build", s, "-o", out, "--prune", "--json", check=True).stdout)
    assert set(res["pruned"]) == gone and res["built"] == []
    assert not any((out / f).exists() for f in gone)
    assert (out / "dds" / "rock.lean.json").exists()
    assert run_cli("check", out, "--scene", s).returncode == 0


def test_failed_job_leaves_earlier_outputs(tmp_path):
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    run_cli("build", s, "-o", out, "-q", check=True)
    before = snapshot(out)
    (tmp_path / "b.png").write_bytes(b"not a png")  # the scene still validates its header lazily
    p = run_cli("build", s, "-o", out, "-j", 2)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert "b.png" in p.stderr
    assert snapshot(out) == before
