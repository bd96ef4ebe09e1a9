"""`leanbake plan --jobs`: the plan as farm command lines, run one by one in a shell."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import run_cli
from leanbake import fileio
from test_build import snapshot
from test_scene import SCENE, make_sources


def test_plan_jobs_commands_run_in_a_shell_give_the_build(tmp_path):
    make_sources(tmp_path, 32)
    s = tmp_path / "scene.toml"
    s.write_text(SCENE.format(targets='["unreal"]'))
    out, ref = tmp_path / "out", tmp_path / "ref"
    p = run_cli("plan", s, "--jobs", check=True)
    assert run_cli("plan", s, "--jobs", check=True).stdout == p.stdout  # deterministic
    doc = json.loads(p.stdout)
    jobs = doc["jobs"]
    assert doc["outdir"] is None
    assert [j["kind"] for j in jobs].count("mixture") == 1 and jobs[-1]["id"] == "scene-manifest"
    assert {j["argv"][1] for j in jobs} == {"bake", "combine", "mix", "build"}
    seen = set()
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    out.mkdir()
    assert [j["stage"] for j in jobs if j["kind"] in ("lean", "combined")] == [0] * (len(jobs) - 2)
    assert [j["stage"] for j in jobs if j["kind"] in ("mixture", "index")] == [1, 2]
    for j in jobs:  # in the listed order, each after its dependencies
        assert set(j["depends"]) <= seen
        r = subprocess.run(j["command"], shell=True, cwd=out, env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, f"{j['command']}\n{r.stderr}"
        seen.add(j["id"])
    run_cli("build", s, "-o", ref, "-j", 1, "-q", check=True)
    def outputs(d):  # lock files are no outputs: each job locks nothing (--no-lock), the build locks OUTDIR
        return {k: v for k, v in snapshot(d).items() if os.path.basename(k) != fileio.LOCK_NAME}
    assert outputs(out) == outputs(ref)
    assert all("--no-lock" in j["argv"] for j in jobs if j["kind"] != "index")
    assert run_cli("check", out, "--scene", s).returncode == 0


def test_plan_jobs_with_outdir_uses_absolute_paths(tmp_path):
    make_sources(tmp_path, 16)
    s = tmp_path / "scene.toml"
    s.write_text(SCENE.format(targets='["godot"]'))
    p = subprocess.run([sys.executable, "-m", "leanbake", "plan", "scene.toml", "--jobs", "-o", "out"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)  # relative paths given
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["outdir"] == str((tmp_path / "out").resolve())
    for j in doc["jobs"]:
        dest = j["argv"][j["argv"].index("-o") + 1]
        assert dest.startswith(doc["outdir"]), j["command"]
        assert j["memory"] > 0
        if j["kind"] in ("lean", "combined"):
            assert all(os.path.isabs(a) for a in j["argv"][2:4] if a.endswith(".png")), j["command"]
    mix = next(j for j in doc["jobs"] if j["kind"] == "mixture")
    assert all(a.startswith(doc["outdir"]) for a in mix["argv"][2:4])


def test_build_record_is_validated(tmp_path):
    make_sources(tmp_path, 16)
    p = run_cli("bake", tmp_path / "a.png", "-o", tmp_path / "o", "--build-record", "key=x,scene=s")
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "--build-record: not a build record" in p.stderr
    p = run_cli("bake", tmp_path / "a.png", "-o", tmp_path / "o", "--build-record", "{")
    assert p.returncode == 1 and "expected key=SHA256" in p.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_plan_jobs_refuses_a_combine_it_cannot_write(tmp_path):
    """Per-layer flags exist for two layers; a three-layer combined material is refused in one line."""
    make_sources(tmp_path, 16)
    s = tmp_path / "scene.toml"
    s.write_text('[scene]\nname = "t"\ntargets = ["dds"]\n[materials.m]\nweights = [1, 1, 1]\nlayers = ['
                 '{ name = "x", source = "a.png", height_scale = 2 }, { name = "y", source = "b.png" }, '
                 '{ name = "z", source = "sx.png" }]\n')
    assert run_cli("plan", s).returncode == 0
    p = run_cli("plan", s, "--jobs")
    assert p.returncode == 1 and p.stderr.count("\n") == 1
    assert "dds/m: 3 layers; one combine command holds per-layer options for 2" in p.stderr
