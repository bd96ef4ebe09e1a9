"""`check` and `info` on hostile inputs: header check, exit codes, JSON limits, numeric
warnings, and memory that does not grow with the texture size."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import height_png, run_cli
from leanbake.fileio import sha256_file
from leanbake.formats import dds, exr, manifest
from leanbake.scene import check as check_mod


def bake(tmp_path, *args, n=16, name="h"):
    height_png(tmp_path / f"{name}.png", np.random.default_rng(2).uniform(0, 1, (n, n)))
    out = tmp_path / "out"
    run_cli("bake", tmp_path / f"{name}.png", "-o", out, "-q", *args, check=True)
    return out, out / f"{name}.lean.json"


def resign(mpath, path):
    doc = json.loads(mpath.read_text())
    for t in doc["textures"]:
        if t["path"] == path.name:
            t["sha256"] = sha256_file(path)
    mpath.write_text(manifest.dumps(doc))


# -- the header is compared with the manifest before any pixel is read ------------------

def test_check_dds_pixel_format_differs_from_manifest(tmp_path, monkeypatch):
    out, m = bake(tmp_path, "--format", "dds")  # unorm16 (DXGI 11)
    img = dds.read_dds(out / "h.lean2.dds")
    dds.write_dds(out / "h.lean2.dds", [lv.view(np.int16) for lv in img.levels], 13)  # same bytes, SNORM
    resign(m, out / "h.lean2.dds")

    read_rows = dds.read_dds_rows

    def guarded(f, img, *args):
        assert img.dxgi_format != 13, "pixels read despite a header that disagrees with the manifest"
        return read_rows(f, img, *args)
    monkeypatch.setattr(dds, "read_dds_rows", guarded)
    rep = check_mod.check(m)
    assert [(p.category, p.detail) for p in rep.problems] == [
        ("format", "pixel format DDS snorm16 in the file, DDS unorm16 in the manifest")]


def test_check_exr_pixel_type_and_size_differ_from_manifest(tmp_path):
    out, m = bake(tmp_path, "--format", "exr")
    img = exr.read_exr(out / "h.lean1.exr")
    exr.write_exr(str(out / "h.lean1.exr"), [lv.astype(np.float32) for lv in img.levels], img.channel_names,
                  "float")
    resign(m, out / "h.lean1.exr")
    img = exr.read_exr(out / "h.lean2.exr")
    exr.write_exr(str(out / "h.lean2.exr"), img.levels[1:], img.channel_names, "half")
    resign(m, out / "h.lean2.exr")
    p = run_cli("check", m)
    assert p.returncode == 1
    assert "h.lean1.exr: format: pixel format EXR float in the file, EXR half in the manifest" in p.stdout
    assert "h.lean2.exr: levels: 4 levels in the file, 5 in the manifest" in p.stdout
    assert "psd" not in p.stdout  # the pixels of a mismatched file are not interpreted


# -- exit codes ----------------------------------------------------------------------

def test_check_exit_codes(tmp_path):
    out, m = bake(tmp_path)
    assert run_cli("check", out).returncode == 0  # clean
    (out / "h.lean1.dds").write_bytes(b"DDS broken")
    p = run_cli("check", out)
    assert p.returncode == 1 and p.stdout.splitlines()[-1].startswith("check: FAILED")  # problems found
    assert run_cli("check", m, "--scene", tmp_path / "scene.toml").returncode == 2  # usage
    assert run_cli("check", out, "--no-such-option").returncode == 2
    p = run_cli("check", tmp_path / "nothing")
    assert p.returncode == 3 and p.stderr.count("\n") == 1  # could not run: no such target
    (tmp_path / "empty").mkdir()
    assert run_cli("check", tmp_path / "empty").returncode == 3  # no manifests at all
    (tmp_path / "bad.toml").write_text("[scene\n")
    p = run_cli("check", out, "--scene", tmp_path / "bad.toml")
    assert p.returncode == 3 and "Traceback" not in p.stderr  # the scene file cannot be read


# -- JSON limits ---------------------------------------------------------------------

@pytest.mark.parametrize("verb", ["check", "info", "mix"])
def test_deeply_nested_manifest_refused_in_one_line(tmp_path, verb):
    out, m = bake(tmp_path)
    deep = tmp_path / "deep.lean.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    args = {"check": [deep], "info": [deep], "mix": [deep, m, "-o", tmp_path / "mixed"]}[verb]
    p = run_cli(verb, *args)
    assert "Traceback" not in p.stderr and "RecursionError" not in p.stderr + p.stdout
    assert p.returncode == 1
    text = p.stdout if verb == "check" else p.stderr
    assert f"nested 100000 deep, more than {manifest.MAX_JSON_DEPTH}; refused" in text
    if verb != "check":
        assert len(p.stderr.strip().splitlines()) == 1


def test_huge_manifest_refused(tmp_path):
    out, m = bake(tmp_path)
    doc = m.read_text()
    m.write_text(doc[:-2] + " " * (manifest.MAX_JSON_BYTES + 10) + "}\n")  # still valid JSON
    with pytest.raises(manifest.BadInput, match="larger than 16 MiB; refused"):
        manifest.load(m)
    rep = check_mod.check(out)
    assert [p.category for p in rep.problems] == ["unreadable"]


def test_deep_scene_manifest_is_a_problem_line(tmp_path):
    out, _m = bake(tmp_path)
    (out / "leanbake-scene.json").write_text('{"a":' * 5000 + "1" + "}" * 5000)
    rep = check_mod.check(out)
    assert [(p.category, "nested 5000 deep" in p.detail) for p in rep.problems] == [("unreadable", True)]


# -- numeric warnings ----------------------------------------------------------------

def test_check_emits_no_runtime_warnings(tmp_path):
    """NaN, Inf and an all-NaN level are findings (`invalid`), never NumPy warnings on stderr."""
    out, m = bake(tmp_path, "--format", "dds", "--dds-format", "float16")
    img = dds.read_dds(out / "h.lean2.dds")
    lv = [a.copy() for a in img.levels]
    lv[0][0, 0, 2] = np.inf
    lv[0][1, 1, :] = np.float16(60000)  # overflows when squared in float16-sized arithmetic
    lv[-1][...] = np.nan  # the 1x1 level is all NaN
    dds.write_dds(out / "h.lean2.dds", lv, img.dxgi_format)
    resign(m, out / "h.lean2.dds")
    p = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "leanbake", "check", str(m)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr == ""
    assert "h.lean2.dds: invalid: 5 texel values decode to NaN or Inf" in p.stdout


# -- memory: headers only for info, row bands for check --------------------------------

PEAK = textwrap.dedent("""
    import json, sys
    from leanbake.formats import info
    from leanbake.scene import check

    def status(key):
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak resident size (VmHWM) to the current one
    before = status("VmRSS")
    if sys.argv[1] == "info":
        info.describe_file(sys.argv[2])
    else:
        assert not check.check(sys.argv[2]).problems
    print(json.dumps({"grew_mib": (status("VmHWM") - before) / 1024}))  # peak over the start, MiB
""")


def peak_growth(*args) -> float:
    p = subprocess.run([sys.executable, "-c", PEAK, *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)["grew_mib"]


def test_info_reads_only_the_dds_header(tmp_path):
    """A 4096^2 RGBA16 DDS with its chain (171 MiB, a sparse file): info stays near its start size."""
    path = tmp_path / "big.dds"
    head = dds.dds_bytes([np.zeros((1, 1, 4), np.uint16)], 11)[:dds.DATA_OFFSET]
    hdr = bytearray(head)
    w = 4096
    for field, value in (("height", w), ("width", w), ("mip_map_count", 13), ("pitch_or_linear_size", w * 8)):
        off = 4 + 4 * dds._FIELDS.index(field)
        hdr[off:off + 4] = value.to_bytes(4, "little")
    with open(path, "wb") as f:
        f.write(bytes(hdr))
        f.truncate(dds.DATA_OFFSET + sum(x * y * 8 for x, y in [(max(1, w >> k),) * 2 for k in range(13)]))
    d = json.loads(run_cli("info", path, "--json", check=True).stdout)
    assert (d["width"], d["mip_count"]) == (4096, 13)
    assert peak_growth("info", path) < 32  # the old reader held the file twice: about 340 MiB


def test_check_memory_does_not_grow_with_texture_size(tmp_path):
    """A flat 2048^2 LEAN pair: decoding it whole would take about 600 MiB; bands take a few."""
    out, m = bake(tmp_path, "--format", "dds", n=4)
    doc = json.loads(m.read_text())
    size = 2048
    for t in doc["textures"]:
        path = out / t["path"]
        texel = dds.read_dds(path).levels[-1][0, 0]  # the mean: a valid LEAN texel
        levels = [np.broadcast_to(texel, (max(1, size >> k), max(1, size >> k), 4)) for k in range(12)]
        dds.write_dds(path, levels, t["pixel_format"]["dxgi_format"])
        t.update(width=size, height=size, levels=12, sha256=sha256_file(path))
    doc["source"]["sha256"] = sha256_file(tmp_path / "h.png")
    m.write_text(manifest.dumps(doc))
    assert peak_growth("check", m) < 200


def test_check_internal_failure_is_exit_3_in_one_line(tmp_path, monkeypatch):
    """Even a bug keeps `check`'s exit status meaningful: 3 (could not run), never 1 (assets bad)."""
    from click.testing import CliRunner
    from leanbake.cli import main

    out, _m = bake(tmp_path)

    def broken(*a, **k):
        raise ZeroDivisionError("division by zero")
    monkeypatch.setattr(check_mod, "check", broken)
    r = CliRunner().invoke(main, ["check", str(out)])
    assert r.exit_code == 3
    assert r.output.strip() == "leanbake: error: internal error: ZeroDivisionError: division by zero"
