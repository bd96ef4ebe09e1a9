"""`leanbake check`: break real baked outputs in each way and see it caught."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import height_png, run_cli
from leanbake.formats import dds
from leanbake.formats import manifest
from leanbake.fileio import sha256_file
from test_scene import SCENE, write_scene


@pytest.fixture
def built(tmp_path):
    s = write_scene(tmp_path)
    out = tmp_path / "out"
    run_cli("build", s, "-o", out, "-q", check=True)
    return s, out


def check(out, *extra):
    p = run_cli("check", out, *extra)
    assert "Traceback" not in p.stderr
    return p


def rewrite_dds(mpath, path, levels, fmt):
    """Replace a texture and re-sign it in its manifest, so only the intended defect remains."""
    dds.write_dds(path, levels, fmt)
    doc = json.loads(mpath.read_text())
    for t in doc["textures"]:
        if t["path"] == path.name:
            t["sha256"] = sha256_file(path)
    mpath.write_text(manifest.dumps(doc))


def test_clean_build_passes(built):
    s, out = built
    p = check(out, "--scene", s)
    assert p.returncode == 0, p.stdout
    assert p.stdout.strip().splitlines()[-1].startswith("check: OK: 9 manifests")
    doc = json.loads(check(out, "--json").stdout)
    assert doc["ok"] and doc["problems"] == []


def test_missing_and_hash(built):
    _s, out = built
    (out / "dds" / "rock.lean1.dds").unlink()
    data = bytearray((out / "dds" / "river_p.lean2.dds").read_bytes())
    data[-1] ^= 0xFF
    (out / "dds" / "river_p.lean2.dds").write_bytes(bytes(data))
    p = check(out)
    assert p.returncode == 1
    lines = p.stdout.splitlines()
    assert any("rock.lean1.dds: missing" in x for x in lines)
    assert any("river_p.lean2.dds: hash" in x for x in lines)
    assert lines[-1].startswith("check: FAILED") and "2 problems" in lines[-1]


def test_unreadable(built):
    _s, out = built
    (out / "dds" / "river_q.lean1.dds").write_bytes(b"DDS " + b"\0" * 20)
    (out / "dds" / "cloth_warp.lean.json").write_text("{ not json")
    p = check(out)
    assert p.returncode == 1
    assert "river_q.lean1.dds: unreadable" in p.stdout
    assert "cloth_warp.lean.json: unreadable" in p.stdout


def test_stale_source(built, tmp_path):
    _s, out = built
    height_png(tmp_path / "sx.png", np.zeros((16, 16)))
    p = check(out)
    assert p.returncode == 1
    assert "cloth_warp.lean.json: stale: source ../../sx.png changed since the bake" in p.stdout


def test_missing_level_and_wrong_size(built):
    _s, out = built
    m = out / "dds" / "rock.lean.json"
    img = dds.read_dds(out / "dds" / "rock.lean1.dds")
    rewrite_dds(m, out / "dds" / "rock.lean1.dds", img.levels[:-1], img.dxgi_format)
    m2 = out / "dds" / "water_one.lean.json"
    img = dds.read_dds(out / "dds" / "water_one.lean2.dds")
    rewrite_dds(m2, out / "dds" / "water_one.lean2.dds", img.levels[1:], img.dxgi_format)  # 8x8 first
    p = check(out)
    assert p.returncode == 1
    assert "rock.lean1.dds: levels: 4 levels in the file, 5 in the manifest" in p.stdout
    assert "water_one.lean2.dds: levels: level 0 is 8x8x4, expected 16x16x4" in p.stdout


def test_nan_and_not_psd(tmp_path):
    rng = np.random.default_rng(2)
    height_png(tmp_path / "h.png", rng.uniform(0, 1, (16, 16)))
    out = tmp_path / "o"
    run_cli("bake", tmp_path / "h.png", "--format", "dds", "--dds-format", "float16", "-o", out, "-q", check=True)
    m = out / "h.lean.json"
    assert check(m).returncode == 0
    img = dds.read_dds(out / "h.lean2.dds")  # (B.x, B.y, M.xx, M.yy)
    lv = [a.copy() for a in img.levels]
    lv[2][1, 1, 2] = -0.5  # M.xx < B.x^2 - ...: Sigma.xx < 0 at one texel of level 2
    rewrite_dds(m, out / "h.lean2.dds", lv, img.dxgi_format)
    p = check(m)
    assert p.returncode == 1 and "psd: dds level 2: Sigma not PSD at 1 texels" in p.stdout
    lv[3][0, 0, 0] = np.nan
    rewrite_dds(m, out / "h.lean2.dds", lv, img.dxgi_format)
    p = check(m, "--json")
    doc = json.loads(p.stdout)
    assert not doc["ok"] and {"psd", "invalid"} <= {x["category"] for x in doc["problems"]}


def test_quantized_sigma_within_bound_passes(tmp_path):
    """A steep map in unorm16: Sigma may dip below 0 by rounding, within 2 eps_V; no false alarm."""
    y, x = np.mgrid[0:16, 0:16]
    height_png(tmp_path / "h.png", (x % 2) * 1.0)  # flat inside every 1-texel footprint, steep between
    run_cli("bake", tmp_path / "h.png", "--height-scale", 20, "-o", tmp_path / "o", "-q", check=True)
    assert check(tmp_path / "o").returncode == 0


def test_mixture_not_belonging_to_layers(built, tmp_path):
    _s, out = built
    mix = out / "dds" / "water.mix.json"
    doc = json.loads(mix.read_text())
    # point the mixture at another layer's manifest (with that manifest's real sha256)
    doc["layers"][1]["manifest"] = {"path": "river_q.lean.json", "sha256": sha256_file(out / "dds" / "river_q.lean.json")}
    mix.write_text(manifest.dumps(doc))
    p = check(out)
    assert p.returncode == 1
    assert "water.mix.json: mixture: layer 1 river_q.lean.json was baked from another source" in p.stdout
    # a layer re-baked after the mixture: its manifest no longer has the linked sha256
    doc["layers"][1]["manifest"] = {"path": "water_two.lean.json", "sha256": "0" * 64}
    mix.write_text(manifest.dumps(doc))
    assert "water_two.lean.json changed since the mixture was baked" in check(out).stdout


def test_outputs_not_matching_plan(built, tmp_path):
    s, out = built
    s.write_text(SCENE.format(targets='["dds"]').replace("height_scale = 2", "height_scale = 4")
                 .replace("[materials.cloth]", "[materials.cloth2]"))
    p = check(out, "--scene", s)
    assert p.returncode == 1
    assert "rock.lean.json: plan: does not match the scene's plan" in p.stdout
    assert "cloth_warp.lean.json: plan: not in the scene's plan" in p.stdout
    assert "cloth2_warp.lean.json: plan: planned output dds/cloth2_warp is missing" in p.stdout
    assert check(out).returncode == 0  # without --scene the outputs themselves are fine


def test_check_bad_target(tmp_path):
    p = check(tmp_path / "nothing")
    assert p.returncode == 3 and "no such file or directory" in p.stderr  # the check could not run
