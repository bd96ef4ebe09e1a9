"""Path confinement: no path read from a manifest or scene manifest reaches outside OUTDIR.

The attacks are the ones a writer of one file in a shared, cached build
directory could mount: a manifest or a scene manifest naming ``../..`` or an
absolute path, a symlink planted in OUTDIR, a FIFO or a /proc entry.  Each
test checks the victim files byte for byte afterwards.
"""

from __future__ import annotations

import json
import os
import re

import pytest

from conftest import run_cli
from leanbake import paths
from leanbake.scene import build as build_mod
from leanbake.scene import check as check_mod
from test_scene import write_scene

TIMEOUT = 60  # seconds: a check that opens a FIFO or /proc/self/pagemap would hang


@pytest.fixture
def built(tmp_path):
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    run_cli("build", s, "-o", out, "-q", check=True)
    return s, out


def victims(tmp_path):
    """Two files outside OUTDIR: one reached by '..', one by an absolute path."""
    (tmp_path / "elsewhere").mkdir(exist_ok=True)
    rel = tmp_path / "victim.txt"
    absolute = tmp_path / "elsewhere" / "victim_abs.txt"
    rel.write_text("keep me\n")
    absolute.write_text("keep me too\n")
    return rel, absolute


def run(*args):
    p = run_cli(*args)
    assert "Traceback" not in p.stderr, p.stderr
    return p


def plant_evil_manifest(out, rel_victim, abs_victim):
    """The issue's attack: a copy of a real manifest whose textures name files outside OUTDIR."""
    doc = json.loads((out / "dds" / "rock.lean.json").read_text())
    doc["textures"][0]["path"] = os.path.relpath(rel_victim, out / "dds")  # ../../victim.txt
    doc["textures"][1]["path"] = str(abs_victim)
    assert doc["textures"][0]["path"] == "../../victim.txt"
    (out / "dds" / "evil.lean.json").write_text(json.dumps(doc, indent=2))


def test_prune_refuses_manifest_paths_outside_outdir(built, tmp_path):
    s, out = built
    rel, absolute = victims(tmp_path)
    plant_evil_manifest(out, rel, absolute)
    p = run("build", s, "-o", out, "--prune", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert rel.read_text() == "keep me\n" and absolute.read_text() == "keep me too\n"
    assert not any("victim" in f for f in res["pruned"])
    assert "dds/evil.lean.json" in res["pruned"]  # the planted manifest itself lies in OUTDIR
    refused = {r["path"] for r in res["refused"]}
    assert {"../../victim.txt", str(absolute)} <= refused
    assert "path refused, not touched: ../../victim.txt" in p.stderr


def test_prune_refuses_scene_manifest_paths_outside_outdir(built, tmp_path):
    s, out = built
    rel, absolute = victims(tmp_path)
    sm = out / build_mod.SCENE_MANIFEST
    doc = json.loads(sm.read_text())
    doc["outputs"][0]["files"] += ["../victim.txt", str(absolute), "dds/../../victim.txt"]
    doc["outputs"][0]["id"] = doc["outputs"][0]["id"] + "_gone"  # an output the plan no longer has
    doc["outputs"][0]["manifest"] = "../victim.txt"
    sm.write_text(json.dumps(doc, indent=2))
    p = run("build", s, "-o", out, "--prune", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert rel.read_text() == "keep me\n" and absolute.read_text() == "keep me too\n"
    assert res["pruned"] == []
    assert {"../victim.txt", str(absolute), "dds/../../victim.txt"} <= {r["path"] for r in res["refused"]}


def test_prune_never_follows_symlinks_or_removes_directories(built, tmp_path):
    s, out = built
    rel, absolute = victims(tmp_path)
    (out / "dds" / "link.lean1.dds").symlink_to(rel)  # a symlink out of OUTDIR
    (out / "dds" / "outside").symlink_to(absolute.parent, target_is_directory=True)
    (out / "dds" / "alias.lean2.dds").symlink_to(out / "dds" / "rock.lean2.dds")  # a symlink inside
    (out / "dds" / "subdir").mkdir()
    (out / "dds" / "subdir" / "keep.txt").write_text("x")
    doc = json.loads((out / "dds" / "rock.lean.json").read_text())
    doc["textures"][0]["path"] = "link.lean1.dds"
    doc["textures"][1]["path"] = "outside/victim_abs.txt"
    (out / "dds" / "evil.lean.json").write_text(json.dumps(doc))
    doc["textures"][0]["path"] = "alias.lean2.dds"
    doc["textures"][1]["path"] = "subdir"
    (out / "dds" / "evil2.lean.json").write_text(json.dumps(doc))
    res = json.loads(run("build", s, "-o", out, "--prune", "--json").stdout)
    assert rel.read_text() == "keep me\n" and absolute.read_text() == "keep me too\n"
    assert (out / "dds" / "link.lean1.dds").is_symlink() and (out / "dds" / "alias.lean2.dds").is_symlink()
    assert (out / "dds" / "rock.lean2.dds").is_file() and (out / "dds" / "subdir" / "keep.txt").is_file()
    assert set(res["pruned"]) == {"dds/evil.lean.json", "dds/evil2.lean.json"}
    assert {"link.lean1.dds", "outside/victim_abs.txt", "dds/alias.lean2.dds"} <= {r["path"] for r in res["refused"]}


def test_remove_output_swapped_directory_symlink(tmp_path):
    """Even a directory swapped for a symlink after the check cannot redirect a deletion."""
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)
    (tmp_path / "victim").mkdir()
    (tmp_path / "victim" / "f.dds").write_text("keep")
    (out / "a" / "f.dds").write_text("mine")
    assert paths.remove_output(out, "a/f.dds") is True
    os.rmdir(out / "a")
    (out / "a").symlink_to(tmp_path / "victim", target_is_directory=True)
    with pytest.raises(paths.PathRefused, match="symlink"):
        paths.remove_output(out, "a/f.dds")
    assert (tmp_path / "victim" / "f.dds").read_text() == "keep"
    assert paths.remove_output(out, "b/missing.dds") is False  # already gone: nothing to do


@pytest.mark.parametrize("rel, reason", [
    ("../x", "'..'"), ("a/../../x", "'..'"), ("/etc/passwd", "absolute"), ("a\\..\\x", "backslash"),
    ("", "non-empty"), ("a\0b", "NUL"),
])
def test_confine_rule(tmp_path, rel, reason):
    with pytest.raises(paths.PathRefused, match=reason):
        paths.confine(tmp_path, rel)


def test_confine_resolves_symlinks(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "in.dds").write_text("x")
    (tmp_path / "m" / "ok").symlink_to(tmp_path / "m" / "in.dds")
    (tmp_path / "m" / "out").symlink_to(tmp_path)
    assert paths.confine(tmp_path / "m", "ok") == tmp_path / "m" / "ok"
    (tmp_path / "secret").write_text("x")
    with pytest.raises(paths.PathRefused, match="outside"):
        paths.confine(tmp_path / "m", "out/secret")
    with pytest.raises(paths.PathRefused, match="outside"):  # inside the manifest's tree, outside OUTDIR
        paths.confine(tmp_path / "m", "in.dds", root=tmp_path / "other")


def test_check_reports_path_problems_and_opens_nothing(built, tmp_path):
    _s, out = built
    rel, absolute = victims(tmp_path)
    plant_evil_manifest(out, rel, absolute)
    doc = json.loads((out / "dds" / "evil.lean.json").read_text())
    doc["textures"][1]["path"] = "/proc/self/pagemap"  # hangs a reader that opens it
    (out / "dds" / "evil.lean.json").write_text(json.dumps(doc))
    p = run_cli("check", out, "--json")
    assert p.returncode == 1
    rep = json.loads(p.stdout)
    mine = [x for x in rep["problems"] if x["file"].endswith("evil.lean.json")]
    assert {x["category"] for x in mine} == {"path"}
    assert any("../../victim.txt" in x["detail"] for x in mine)
    assert any("/proc/self/pagemap" in x["detail"] and "absolute" in x["detail"] for x in mine)


def test_check_scene_manifest_paths(built, tmp_path):
    _s, out = built
    sm = out / build_mod.SCENE_MANIFEST
    doc = json.loads(sm.read_text())
    doc["outputs"][0]["manifest"] = "../../etc/passwd.lean.json"
    doc["outputs"][1]["files"].append("/proc/self/pagemap")
    doc["outputs"][1]["textures"][0]["path"] = "../x.dds"
    sm.write_text(json.dumps(doc))
    rep = check_mod.check(out)
    lines = [p.line() for p in rep.problems if p.category == "path"]
    assert len(lines) == 3, lines
    assert all(x.startswith(str(sm)) for x in lines)


def test_check_sources_only_when_regular(built, tmp_path):
    """A source that is a FIFO or a /proc entry is reported, never opened (which would hang)."""
    _s, out = built
    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)
    m = out / "dds" / "rock.lean.json"
    doc = json.loads(m.read_text())
    doc["source"]["path"] = os.path.relpath(fifo, m.parent)
    m.write_text(json.dumps(doc, indent=2))
    fifo_rel = doc["source"]["path"]
    m2 = out / "dds" / "river_p.lean.json"
    doc = json.loads(m2.read_text())
    doc["source"]["path"] = "/proc/self/pagemap"
    m2.write_text(json.dumps(doc, indent=2))
    p = run_cli("check", out)  # run_cli has a timeout: a hang fails instead of blocking
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert f"rock.lean.json: path: source {fifo_rel} is a FIFO (named pipe)" in p.stdout
    assert "river_p.lean.json: path: source /proc/self/pagemap is a pseudo-file" in p.stdout


def test_check_texture_fifo_is_not_opened(built):
    _s, out = built
    t = out / "dds" / "rock.lean1.dds"
    t.unlink()
    os.mkfifo(t)
    p = run_cli("check", out)
    assert p.returncode == 1
    assert "rock.lean1.dds: path: is a FIFO (named pipe), not a regular file; not opened" in p.stdout


def test_check_manifest_symlinked_out_of_outdir(built, tmp_path):
    _s, out = built
    (tmp_path / "x.lean.json").write_text((out / "dds" / "rock.lean.json").read_text())
    (out / "dds" / "x.lean.json").symlink_to(tmp_path / "x.lean.json")
    rep = check_mod.check(out)
    assert [p.category for p in rep.problems if p.file.endswith("x.lean.json")] == ["path"]


def test_a_scene_manifest_symlinked_out_of_outdir_is_not_read(built, tmp_path):
    """OUTDIR's scene manifest replaced by a symlink to a file outside, which lists one more
    output: check calls the path a problem and does not read what it lists (no "missing" for
    the extra output); a build does not take it as the last build's record, replaces the
    symlink with its own scene manifest and leaves the outside file as it was."""
    s, out = built
    sm = out / "leanbake-scene.json"
    doc = json.loads(sm.read_text())
    doc["outputs"].append(dict(doc["outputs"][0], manifest="dds/ghost.lean.json"))
    outside = tmp_path / "elsewhere-scene.json"
    outside.write_text(json.dumps(doc))
    before = outside.read_bytes()
    sm.unlink()
    sm.symlink_to(outside)
    rep = check_mod.check(out)
    mine = [(p.category, p.detail) for p in rep.problems if p.file == str(sm)]
    assert len(mine) == 1 and mine[0][0] == "path" and "outside" in mine[0][1] and mine[0][1].endswith("not read")
    assert not [p for p in rep.problems if "ghost" in p.file]
    run("build", s, "-o", out, "-q", "--prune")
    assert not sm.is_symlink() and "ghost" not in sm.read_text()
    assert outside.read_bytes() == before
    assert run_cli("check", out).returncode == 0


def test_build_rebuilds_a_job_whose_manifest_names_outside_paths(built, tmp_path):
    """job_status refuses the planted path (so the job is rebuilt) and never hashes the victim."""
    s, out = built
    rel, _ = victims(tmp_path)
    m = out / "dds" / "rock.lean.json"
    doc = json.loads(m.read_text())
    doc["textures"][0]["path"] = "../../victim.txt"
    m.write_text(json.dumps(doc, indent=2))
    res = json.loads(run("build", s, "-o", out, "--json").stdout)
    assert [b["id"] for b in res["built"]] == ["dds/rock"]
    assert "texture path refused" in res["built"][0]["why"]
    assert rel.read_text() == "keep me\n"
    assert run_cli("check", out).returncode == 0


def test_info_flags_refused_paths(built, tmp_path):
    _s, out = built
    rel, absolute = victims(tmp_path)
    plant_evil_manifest(out, rel, absolute)
    p = run("info", out / "dds" / "evil.lean.json")
    assert p.returncode == 0
    assert "../../victim.txt: dds" in p.stdout and "path refused" in p.stdout
    d = json.loads(run("info", out / "dds" / "evil.lean.json", "--json").stdout)
    assert {x["path"] for x in d["path_problems"]} == {"../../victim.txt", str(absolute)}


def test_mix_refuses_a_layer_whose_source_is_not_a_regular_file(built, tmp_path):
    _s, out = built
    fifo = tmp_path / "src_fifo.png"
    os.mkfifo(fifo)
    m = out / "dds" / "water_one.lean.json"
    doc = json.loads(m.read_text())
    doc["source"]["path"] = os.path.relpath(fifo, m.parent)
    m.write_text(json.dumps(doc, indent=2))
    p = run_cli("mix", m, out / "dds" / "water_two.lean.json", "-o", tmp_path / "mixout")
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert "is a FIFO (named pipe), not a regular file" in p.stderr


def test_decode_texture_refuses_paths_outside(built, tmp_path):
    """The public API's decoder follows the same rule as the commands."""
    from leanbake.formats import manifest
    _s, out = built
    m = out / "dds" / "rock.lean.json"
    tex = dict(manifest.load(m)["textures"][0], path="../../victim.txt")
    victims(tmp_path)
    with pytest.raises(paths.PathRefused, match="'..'"):
        manifest.decode_texture(m, tex)


def test_shader_paths_are_confined_too(built, tmp_path):
    """A manifest's shader records name files like its textures do: prune and check refuse escapes."""
    s, out = built
    victim = tmp_path / "victim.leanbake.glsl"
    victim.write_text("keep me\n")
    doc = json.loads((out / "dds" / "rock.lean.json").read_text())
    doc["shaders"] = [{"lang": "glsl450", "path": "../../victim.leanbake.glsl", "sha256": "0" * 64}]
    (out / "dds" / "evil.lean.json").write_text(json.dumps(doc, indent=2))
    rep = check_mod.check(out)
    assert any(p.category == "path" and "shader path ../../victim.leanbake.glsl" in p.detail for p in rep.problems)
    res = json.loads(run("build", s, "-o", out, "--prune", "--json").stdout)
    assert victim.read_text() == "keep me\n"
    assert "../../victim.leanbake.glsl" in {r["path"] for r in res["refused"]}


def tree(d):
    """Every file under ``d`` with its bytes (symlinks not followed)."""
    return {p.relative_to(d).as_posix(): (p.read_bytes() if p.is_file() and not p.is_symlink() else None)
            for p in sorted(d.rglob("*"))}


@pytest.mark.parametrize("linked", ["dds", "dds/terrain"])
def test_build_never_writes_through_a_symlinked_target_directory(tmp_path, linked):
    """A symlink planted in OUTDIR where a target directory goes (a whole target, or a
    subdirectory a job writes into) is refused in one line, by the job that would write there,
    in a worker process as in this one; the directory it points to is left as it was."""
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "rock.lean1.dds").write_text("keep me\n")
    (victim / "ground.lean1.dds").write_text("keep me too\n")
    before = tree(victim)
    (out / linked).parent.mkdir(parents=True, exist_ok=True)
    (out / linked).symlink_to(victim, target_is_directory=True)
    for jobs in ("1", "2"):
        p = run("build", s, "-o", out, "-j", jobs, "-q")
        assert p.returncode == 1, p.stderr
        assert p.stderr.count("\n") == 1, p.stderr
        assert f"{linked.split('/')[-1]} is a symlink or not a directory" in p.stderr
        assert tree(victim) == before
        assert not [f for f in tree(out) if "tmp" in f]


def test_staged_outputs_stay_in_a_directory_swapped_for_a_symlink(tmp_path):
    """With a root, a file is created, written and renamed through its directory's descriptor:
    swapping the directory for a symlink out of the root after staging changes nothing."""
    from leanbake.fileio import OutputSet

    out, victim = tmp_path / "out", tmp_path / "victim"
    victim.mkdir()
    with OutputSet(out) as staged:
        tmp = staged.stage(out / "a" / "f.dds")
        os.rename(out / "a", out / "a_moved")
        (out / "a").symlink_to(victim, target_is_directory=True)
        with open(tmp, "wb") as f:
            f.write(b"bytes")
        assert staged.path_of(out / "a" / "f.dds") == __import__("pathlib").Path(tmp)
    assert list(victim.iterdir()) == []
    assert (out / "a_moved" / "f.dds").read_bytes() == b"bytes"
    assert os.listdir(out / "a_moved") == ["f.dds"]


def test_staging_with_a_root_refuses_symlinked_and_outside_directories(tmp_path):
    from leanbake.errors import OutputError
    from leanbake.fileio import OutputSet, ensure_dir

    out, victim = tmp_path / "out", tmp_path / "victim"
    (out / "real").mkdir(parents=True)
    victim.mkdir()
    (out / "link").symlink_to(victim, target_is_directory=True)
    with pytest.raises(OutputError, match="link is a symlink or not a directory"):
        with OutputSet(out) as staged:
            staged.stage(out / "link" / "sub" / "f.dds")
    with pytest.raises(OutputError, match="outside the output directory"):
        with OutputSet(out) as staged:
            staged.stage(tmp_path / "f.dds")
    with pytest.raises(OutputError, match="link is a symlink"):
        ensure_dir(out / "link" / "deeper", out)
    assert list(victim.iterdir()) == [] and list((out / "real").iterdir()) == []
    assert ensure_dir(out / "real" / "x" / "y", out).is_dir()


def test_prune_never_removes_a_lock_file_or_the_scene_manifest(built):
    """Listed by a hostile scene manifest or a stale manifest, neither is an output."""
    s, out = built
    sm = out / build_mod.SCENE_MANIFEST
    doc = json.loads(sm.read_text())
    (out / "dds" / ".leanbake.lock").write_text("")
    doc["outputs"][0]["files"] += [".leanbake.lock", build_mod.SCENE_MANIFEST, "dds/.leanbake.lock"]
    sm.write_text(json.dumps(doc, indent=2))
    stale = json.loads((out / "dds" / "rock.lean.json").read_text())
    stale["textures"][0]["path"] = ".leanbake.lock"
    stale["textures"][1]["path"] = "../leanbake-scene.json"
    (out / "dds" / "stale.lean.json").write_text(json.dumps(stale, indent=2))
    res = json.loads(run("build", s, "-o", out, "--prune", "--json").stdout)
    assert (out / ".leanbake.lock").is_file() and (out / "dds" / ".leanbake.lock").is_file() and sm.is_file()
    assert res["pruned"] == ["dds/stale.lean.json"]
    refused = {(r["path"], r["reason"]) for r in res["refused"]}
    for path in (".leanbake.lock", build_mod.SCENE_MANIFEST, "dds/.leanbake.lock"):
        assert (path, "is a lock file or the scene manifest, never an output") in refused, refused
    assert "../leanbake-scene.json" in {r["path"] for r in res["refused"]}  # by the '..' rule, first


@pytest.mark.parametrize("number, why", [("NaN", "NaN is not a JSON number"),
                                         ("Infinity", "Infinity is not a JSON number"),
                                         ("-Infinity", "-Infinity is not a JSON number"),
                                         ("1e999", "out of float64's range"),
                                         ("1" * 5000, "an integer of 5000 digits, more than 4300")])
def test_json_numbers_no_float64_or_int_holds_are_refused_by_the_reader(tmp_path, number, why):
    """Python's parser takes NaN and Infinity (JSON has neither), makes 1e999 inf and fails on a
    5000-digit integer with a ValueError: the reader refuses each in one BadInput line."""
    from leanbake.errors import BadInput
    from leanbake.formats import manifest
    f = tmp_path / "m.json"
    f.write_text(f'{{"a": [1, {number}]}}')
    with pytest.raises(BadInput, match=re.escape(why)):
        manifest.read_json(f)
    f.write_text('{"a": [1e-320, -0.0, 18446744073709551616, 1.7976931348623157e308]}')  # all in range
    assert manifest.read_json(f)["a"][2] == 2 ** 64


def test_json_numbers_no_float64_holds_are_one_line_in_every_command(built):
    """Such a number in a manifest or the scene manifest: one line from info, a problem line and
    the summary from check, a rebuild from build."""
    s, out = built
    m = out / "dds" / "rock.lean.json"
    m.write_text(m.read_text().replace('"format_version": 1', '"format_version": NaN', 1))
    p = run("info", m)
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "refused" in p.stderr, p.stderr
    p = run("check", out)
    assert p.returncode == 1 and "dds/rock.lean.json" in p.stdout and "problems" in p.stdout.splitlines()[-1]
    sm = out / build_mod.SCENE_MANIFEST
    sm.write_text(sm.read_text().replace('"format_version": 1', '"format_version": ' + "1" * 5000, 1))
    p = run("build", s, "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    assert "dds/rock" in {b["id"] for b in json.loads(p.stdout)["built"]}
    assert run("check", out, "--scene", s).returncode == 0


@pytest.mark.parametrize("value", ['"abc"', "-1", "null"])
def test_analysis_cache_entries_are_checked_like_the_rest(built, value):
    """The scene manifest's cached measurements are untrusted too: a bad entry invalidates the
    cache (measured again), never a traceback."""
    s, out = built
    sm = out / build_mod.SCENE_MANIFEST
    doc = json.loads(sm.read_text())
    assert doc["analysis"], "the test scene caches measurements"
    text = sm.read_text()
    key = next(iter(doc["analysis"]))
    doc["analysis"][key]["max_sigma_rel"] = json.loads(value)
    sm.write_text(json.dumps(doc, indent=2))
    for args in (("plan", s, "-o", out), ("build", s, "-o", out, "-q")):
        p = run(*args)
        assert p.returncode == 0, p.stderr
    assert json.loads(sm.read_text())["analysis"] == json.loads(text)["analysis"]


def test_a_nul_byte_in_a_scene_path_is_one_line(tmp_path):
    s = write_scene(tmp_path)
    s.write_text(s.read_text().replace('targets = ["dds"]', 'targets = ["x\\u0000.toml"]'))
    assert 'x\\u0000.toml' in s.read_text()
    for cmd in ("plan", "build"):
        p = run(cmd, s, *(("-o", tmp_path / "out") if cmd == "build" else ()))
        assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
        assert "NUL" in p.stderr


def test_a_linked_layer_manifest_in_proc_is_not_read_for_shaders(built):
    _s, out = built
    mix = out / "dds" / "water.mix.json"
    doc = json.loads(mix.read_text())
    doc["layers"][0]["manifest"]["path"] = "/proc/self/environ"
    mix.write_text(json.dumps(doc, indent=2))
    p = run("shader", mix, "--lang", "glsl")
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert "is a pseudo-file" in p.stderr and "not read" in p.stderr
