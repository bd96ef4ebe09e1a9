"""The public API: every exported name resolves, and a bake through it matches the CLI's bytes."""

from __future__ import annotations

import numpy as np

import leanbake
from conftest import height_png, run_cli


def test_every_public_name_resolves():
    for name in leanbake.__all__:
        assert getattr(leanbake, name) is not None, name
    assert set(dir(leanbake)) == set(leanbake.__all__)


def test_api_bake_equals_cli_bake(tmp_path):
    src = height_png(tmp_path / "h.png", np.random.default_rng(3).random((16, 24)))
    doc = leanbake.bake(src, tmp_path / "api", leanbake.BakeOptions(height_scale=3.0))
    run_cli("bake", src, "--height-scale", "3", "-o", tmp_path / "cli", "--quiet", check=True)
    for tex in doc["textures"]:
        assert (tmp_path / "api" / tex["path"]).read_bytes() == (tmp_path / "cli" / tex["path"]).read_bytes()
    back = leanbake.read_manifest(tmp_path / "cli" / "h.lean.json")
    assert [t["sha256"] for t in back["textures"]] == [t["sha256"] for t in doc["textures"]]
    assert leanbake.check(tmp_path / "cli").problems == []
