"""The manifest: valid against the shipped JSON Schema (checked with jsonschema directly),
complete enough that a program using only the manifest decodes every output, and with
hashes that match the files."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest

import leanbake
from conftest import height_png, normal_png
from leanbake.core import pipeline
from leanbake.formats import manifest
from leanbake.options import BakeOptions
from leanbake.errors import BadInput
from leanref import ref_levels, ref_moments, ref_slopes

SCHEMA = Path(leanbake.__file__).parent / "data" / "schemas" / "manifest.schema.json"


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture
def baked(tmp_path, rng):
    """A 15x17 height map baked with default options: (input path, manifest path, heights)."""
    heights = rng.integers(0, 65536, (17, 15)) / 65535
    src = height_png(tmp_path / "rock.png", heights)
    pipeline.bake(src, tmp_path / "out", BakeOptions(height_scale=2.5, edge="clamp"))
    return src, tmp_path / "out" / "rock.lean.json", heights


def test_manifest_validates_and_records_the_bake(baked):
    """Schema-valid; the source, its sha256, kind, conventions and every texture's file hash."""
    src, mpath, _ = baked
    doc = json.loads(mpath.read_text())
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(doc, schema, cls=jsonschema.Draft202012Validator)
    assert doc["tool"] == {"name": "leanbake", "version": leanbake.__version__}
    assert doc["source"]["sha256"] == sha256(src)
    assert (mpath.parent / doc["source"]["path"]).resolve() == src.resolve()
    assert doc["source"]["kind"] == "height"
    conv = doc["conventions"]
    assert (conv["normal_y"], conv["edge"], conv["height_scale"], conv["mip_filter"]) == ("gl", "clamp", 2.5, "box")
    assert {(t["role"], t["container"]) for t in doc["textures"]} == {
        (r, c) for r in ("lean1", "lean2") for c in ("exr", "dds")}
    for t in doc["textures"]:
        assert t["sha256"] == sha256(mpath.parent / t["path"])
        assert (t["width"], t["height"], t["levels"], t["rounding"]) == (15, 17, 5, "down")
    assert set(doc["precision"]) == {"exr", "dds"}


def test_schema_rejects_broken_manifests(baked):
    """The schema is not vacuous: a missing scale, a bad hash or an unknown encoding fails."""
    doc = json.loads(baked[1].read_text())
    schema = json.loads(SCHEMA.read_text())
    breakers = [
        lambda d: d["textures"][0]["channels"][0].pop("scale"),
        lambda d: d["textures"][0].__setitem__("sha256", "xyz"),
        lambda d: d["textures"][1].__setitem__("encoding", "srgb8"),
        lambda d: d.pop("precision"),
    ]
    for brk in breakers:
        d = json.loads(json.dumps(doc))
        brk(d)
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(d, schema, cls=jsonschema.Draft202012Validator)
        with pytest.raises(BadInput, match="invalid manifest"):
            manifest.validate(d)


def test_a_manifest_of_many_violations_is_judged_by_its_first_few(baked, monkeypatch):
    """10,000 broken textures: the message names the first by location (textures/0), and the
    validator is asked for no more than SCHEMA_ERRORS_LOOKED_AT of them (collecting all of a
    hostile file's violations cost minutes and gigabytes)."""
    doc = json.loads(baked[1].read_text())
    doc["textures"] = [0] * 10_000 + doc["textures"]
    real = manifest._validator("manifest.schema.json")

    class Counting:
        drawn = 0

        def iter_errors(self, instance):
            for e in real.iter_errors(instance):
                Counting.drawn += 1
                yield e

    monkeypatch.setattr(manifest, "_validator", lambda name: Counting())
    with pytest.raises(BadInput, match="invalid manifest at textures/0: 0 is not of type 'object'"):
        manifest.validate(doc, "m.lean.json")
    assert 1 <= Counting.drawn <= manifest.SCHEMA_ERRORS_LOOKED_AT


def test_every_kind_of_manifest_the_writers_make_is_schema_valid(tmp_path, rng):
    """Manifests are validated where they are read, not when written; so every writer's
    output is checked here, with jsonschema directly: a height bake on the banded path,
    a normal-map bake on the whole-array path with a scene build record, a combined
    pair and a mixture (which also writes its layers' pairs)."""
    from leanbake.layers import mixture

    schema = json.loads(SCHEMA.read_text())
    h1 = height_png(tmp_path / "a.png", rng.integers(0, 65536, (24, 20)) / 65535)
    h2 = height_png(tmp_path / "b.png", rng.integers(0, 65536, (24, 20)) / 65535)
    b = rng.normal(0, 0.3, (16, 16, 2))   # slopes; the normal is (b, 1) normalised
    normal = normal_png(tmp_path / "n.png", np.dstack([b, np.ones((16, 16, 1))])
                        / np.sqrt(1 + (b ** 2).sum(-1, keepdims=True)))
    out = tmp_path / "out"
    opts = BakeOptions(height_scale=3.0)
    assert pipeline.takes_banded_path(opts)
    pipeline.bake(h1, out, opts)
    whole = BakeOptions(formats=("exr",), exr_type="float", bake_roughness=512.0, mip_filter="tent")
    assert not pipeline.takes_banded_path(whole)
    record = {"key": "0" * 64, "scene": "s", "material": "m", "target": "t"}
    pipeline.bake(normal, out, whole, build=record)
    mixture.combine([mixture.Layer(str(h1), opts), mixture.Layer(str(h2), opts)], [1.0, -0.5], out, opts, name="ab")
    mixture.mix([mixture.Layer(str(h1), opts), mixture.Layer(str(h2), opts)], out, opts, name="mx")
    written = sorted(out.glob("*.json"))
    kinds = {}
    for path in written:
        doc = json.loads(path.read_text())
        jsonschema.validate(doc, schema, cls=jsonschema.Draft202012Validator)
        kinds.setdefault(doc["kind"], []).append(path.name)
    assert sorted(kinds) == ["combined", "lean", "mixture"], kinds
    assert json.loads((out / "n.lean.json").read_text())["build"] == record


#: A stand-alone decoder: json + numpy + OpenImageIO + struct, nothing from leanbake.
STANDALONE = r'''
import json, struct, sys
from pathlib import Path
import numpy as np, OpenImageIO as oiio
mpath = Path(sys.argv[1]); doc = json.loads(mpath.read_text()); out = {}
for t in doc["textures"]:
    f = mpath.parent / t["path"]
    if t["container"] == "exr":
        inp = oiio.ImageInput.open(str(f)); levels = []
        while inp.seek_subimage(0, len(levels)):
            s = inp.spec(); levels.append(np.asarray(inp.read_image(0, len(levels), 0, 4, oiio.FLOAT), np.float64))
        inp.close()
    else:
        data = f.read_bytes(); fmt = struct.unpack_from("<I", data, 128)[0]
        dt = {10: "<f2", 11: "<u2", 13: "<i2", 2: "<f4"}[fmt]; w, h, off, levels = t["width"], t["height"], 148, []
        for _ in range(t["levels"]):
            a = np.frombuffer(data, dt, w * h * 4, off).reshape(h, w, 4).astype(np.float64); off += a.size * np.dtype(dt).itemsize
            levels.append(a / 65535 if fmt == 11 else np.maximum(a / 32767, -1) if fmt == 13 else a)
            w, h = max(1, w // 2), max(1, h // 2)
    for c in t["channels"]:
        k = "RGBA".index(c["name"])
        out.setdefault(t["container"], {})[c["semantic"]] = [(lv[..., k] * c["scale"] + c["offset"]).tolist() for lv in levels]
        out[t["container"]]["err:" + c["semantic"]] = c["max_error"]
print(json.dumps(out))
'''


def test_standalone_program_decodes_from_manifest_alone(baked, tmp_path):
    """A separate program reading only the manifest and the files recovers B and M (and N)
    equal to the independently computed box averages, within each channel's max_error."""
    _, mpath, heights = baked
    script = tmp_path / "decode.py"
    script.write_text(STANDALONE)
    p = subprocess.run([sys.executable, str(script), str(mpath)], capture_output=True, text=True,
                       check=True, cwd=tmp_path)
    decoded = json.loads(p.stdout)
    expected = ref_levels(ref_moments(ref_slopes(heights, 2.5, "clamp")))
    semantics = ("N.x", "N.y", "N.z", "B.x", "B.y", "M.xx", "M.xy", "M.yy")
    for container in ("exr", "dds"):
        for i, sem in enumerate(semantics):
            for k, lv in enumerate(decoded[container][sem]):
                diff = np.abs(np.array(lv) - expected[k][..., i]).max()
                assert diff <= decoded[container]["err:" + sem] + 1e-12, (container, sem, k, diff)


def test_manifest_load_errors(tmp_path):
    """load() names the file and the problem: missing, not JSON, not a manifest."""
    with pytest.raises(BadInput, match="nope.json: no such file"):
        manifest.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{oops")
    with pytest.raises(BadInput, match="bad.json: not valid JSON"):
        manifest.load(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(BadInput, match="list.json: not a leanbake manifest"):
        manifest.load(tmp_path / "list.json")
