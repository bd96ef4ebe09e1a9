"""Numerical stability of the bake (the bake side).

* ``precision.max_safe_shininess`` follows Olano's criterion, recomputed here from the
  decoded files: eps_V = max(eps_M, 2 max|B| eps_B), s_max = 1 / eps_V.
* ``--shininess S`` fails above the limit of a written encoding, naming what each
  encoding holds; ``--allow-unsafe`` warns instead; presets can set it.
* Property tests (hypothesis): whatever the map (checkerboards at large height scales,
  8-bit normals, 1x1 / 1xN / odd sizes, constants, spikes, random normals) and the
  encoding, the written files hold no NaN/Inf and Sigma is PSD within the stated bound.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from conftest import height_png, run_cli, write_image
from leanbake.core import pipeline, precision
from leanbake.options import BakeOptions
from leanref import (OPTION_SETS, decode_manifest, min_eigenvalue, read_dds_raw, read_exr_levels_oiio,
                     ref_levels, ref_moments, ref_slopes, sigma, sigma_error_bound)

B_CHANNELS, M_CHANNELS = [3, 4], [5, 6, 7]


def olano_max_safe(decoded: list[np.ndarray], true: list[np.ndarray]) -> float:
    """1 / max(eps_M, 2 max|B| eps_B) from decoded and exact (h, w, 8) levels.

    eps_M, eps_B: the largest |decoded - exact| of any M / B channel at any texel of
    any level; max|B|: the largest exact |B.x|, |B.y|.
    """
    eps_m = max(np.abs(d[..., M_CHANNELS] - t[..., M_CHANNELS]).max() for d, t in zip(decoded, true))
    eps_b = max(np.abs(d[..., B_CHANNELS] - t[..., B_CHANNELS]).max() for d, t in zip(decoded, true))
    b_max = max(np.abs(t[..., B_CHANNELS]).max() for t in true)
    return 1.0 / max(eps_m, 2 * b_max * eps_b)


@pytest.mark.parametrize("opts", OPTION_SETS, ids=lambda o: f"{o['exr_type']}-{o['dds_format']}")
def test_max_safe_shininess_is_olanos_criterion(tmp_path, rng, opts):
    """The manifest's max safe shininess = 1/eps_V recomputed from the files, per container;
    the in-memory table (--shininess) agrees with the written containers."""
    heights = rng.integers(0, 65536, (19, 23)) / 65535
    src = height_png(tmp_path / "h.png", heights)
    doc = pipeline.bake(src, tmp_path / "o", BakeOptions(height_scale=6.0, **opts), shininess=1.0)
    true = ref_levels(ref_moments(ref_slopes(heights, 6.0)))
    dec = decode_manifest(tmp_path / "o" / "h.lean.json")
    table = doc["shininess"]["max_safe"]
    labels = {"exr": f"EXR {opts['exr_type']}", "dds": f"DDS {opts['dds_format']}"}
    for container, d in dec.items():
        expect = olano_max_safe(d["levels"], true)
        got = doc["precision"][container]["max_safe_shininess"]
        # Never above the true limit (rel 1e-6: the reference's own float64 rounding); below it
        # by at most the float32 pipeline's proven error, <= 1/8 step on an error of ~1/2 step.
        assert expect / 1.25 <= got <= expect * (1 + 1e-6), (container, got, expect)
        assert table[labels[container]] == doc["precision"][container]["max_safe_shininess"]
    assert table["EXR half"] == table["DDS float16"]
    assert table["EXR half"] < table["DDS unorm16"] < table["EXR float"]


def test_half_limit_at_unit_slope(tmp_path):
    """A wave with max |B| = 1: half holds s in [~700, ~2000], between LEAN-NOTES' worst case
    (eps_V ~ 1.5e-3 B^2, s ~ 700) and the best case near the top of a binade (half an ulp
    2^-12, 2 |B| eps_B = 2^-11, s = 2048); the actual error never exceeds the stated bound;
    unorm16 over [-1, 1] holds far more (notes: ~3e4)."""
    x = np.arange(64)
    src = write_image(tmp_path / "w.exr", np.tile(np.sin(2 * np.pi * x / 64), (4, 1)).astype(np.float32))
    scale = 1.0 / np.sin(2 * np.pi / 64)  # central difference amplitude 1
    doc = pipeline.bake(src, tmp_path / "o", BakeOptions(kind="height", height_scale=scale), shininess=1.0)
    table = doc["shininess"]["max_safe"]
    assert 600 < table["EXR half"] < 2600
    assert table["DDS unorm16"] > 10 * table["EXR half"]
    for p in doc["precision"].values():
        assert p["variance_error"] <= p["variance_error_bound"]


@pytest.mark.parametrize("s,text", [(690.3, "690"), (27999.0, "27,000"), (1.0e8, "10⁸"), (4.69e6, "4.6·10⁶"),
                                    (1.5e5, "150,000"), (3.7, "3.7"), (None, "any s")])
def test_format_shininess_rounds_down(s, text):
    assert precision.format_shininess(s) == text


@pytest.fixture
def steep(tmp_path, rng):
    """A bumpy 32x32 height map (|B| up to ~2) and an earlier bake of it in ``out``."""
    src = height_png(tmp_path / "steep.png", rng.random((32, 32)))
    out = tmp_path / "out"
    run_cli("bake", src, "-o", out, "--height-scale", "4", "-q", check=True)
    return src, out


def table_of(out):
    return json.loads((out / "steep.lean.json").read_text())["precision"]


def test_unsafe_shininess_fails_and_names_encodings(steep):
    """S above EXR half's limit: exit 1, one line naming what every encoding holds, and the
    earlier outputs byte-identical with no temporary files."""
    src, out = steep
    half = table_of(out)["exr"]["max_safe_shininess"]
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    p = run_cli("bake", src, "-o", out, "--height-scale", "4", "-q", "--shininess", f"{2 * half:.0f}")
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr
    line = lines[0]
    assert line.startswith(f"leanbake: error: {src}: shininess")
    assert f"EXR half holds s ≤ {precision.format_shininess(half)} for this map" in line
    for label in ("DDS unorm16 holds s ≤ ", "DDS snorm16 holds s ≤ ", "EXR float holds s ≤ "):
        assert label in line
    would = line.split("; ")[-2]
    assert would.endswith("would hold it") and "EXR float" in would and "DDS float32" in would
    assert "EXR half" not in would and "KTX2" not in line  # KTX2 is named only when written
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_allow_unsafe_warns_and_records(steep):
    """--allow-unsafe writes the bake, warns on stderr (even with --quiet), and the manifest
    records the shininess asked for and the encodings that cannot hold it."""
    src, out = steep
    half = table_of(out)["exr"]["max_safe_shininess"]
    s = round(2 * half)
    p = run_cli("bake", src, "-o", out, "--height-scale", "4", "-q", "--shininess", s, "--allow-unsafe")
    assert p.returncode == 0
    assert p.stderr.startswith("leanbake: warning: ") and "EXR half holds s ≤" in p.stderr
    doc = json.loads((out / "steep.lean.json").read_text())
    assert doc["shininess"]["requested"] == s and doc["shininess"]["allow_unsafe"] is True
    assert doc["shininess"]["unsafe"] == ["EXR half"]

    # with --json every stderr line is a JSON object, the warning too (not a text line)
    p = run_cli("bake", src, "-o", out, "--height-scale", "4", "--json", "--shininess", s, "--allow-unsafe")
    assert p.returncode == 0
    records = [json.loads(line) for line in p.stderr.splitlines()]
    warnings = [r["warning"] for r in records if "warning" in r]
    assert len(warnings) == 1 and "EXR half holds s ≤" in warnings[0], records
    assert json.loads(p.stdout)["ok"] is True


def test_safe_shininess_and_preset_shininess(steep, tmp_path):
    """A safe S passes silently and is recorded; a preset's shininess is applied, and the
    --shininess flag overrides it."""
    src, out = steep
    half = table_of(out)["exr"]["max_safe_shininess"]
    p = run_cli("bake", src, "-o", out, "--height-scale", "4", "-q", "--shininess", f"{half / 2:.0f}")
    assert (p.returncode, p.stderr) == (0, "")
    assert json.loads((out / "steep.lean.json").read_text())["shininess"]["unsafe"] == []
    preset = tmp_path / "shiny.toml"
    preset.write_text(f"[bake]\nheight_scale = 4.0\nshininess = {2 * half:.0f}\n")
    p = run_cli("bake", src, "-o", out, "-q", "--preset", preset)
    assert p.returncode == 1 and "EXR half holds" in p.stderr
    p = run_cli("bake", src, "-o", out, "-q", "--preset", preset, "--shininess", "10")
    assert p.returncode == 0, p.stderr
    p = run_cli("bake", src, "-o", out, "-q", "--preset", preset, "--format", "dds")
    assert p.returncode == 0, p.stderr  # unorm16 holds it


# --------------------------------------------------------------------------
# Property tests: no NaN/Inf and no indefinite Sigma beyond the bound
# --------------------------------------------------------------------------

SIZES = st.sampled_from([(1, 1), (1, 7), (9, 1), (2, 1), (15, 17), (5, 3), (8, 8), (16, 4), (13, 13)])


@st.composite
def height_maps(draw):
    """(heights (h, w) float32, height_scale): checkerboards, constants, spikes, noise."""
    w, h = draw(SIZES)
    kind = draw(st.sampled_from(["checker", "constant", "spike", "noise"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    r, c = np.mgrid[0:h, 0:w]
    if kind == "checker":
        cell = draw(st.integers(1, 3))
        a = ((r // cell + c // cell) % 2).astype(float)
    elif kind == "constant":
        a = np.full((h, w), draw(st.floats(-1e3, 1e3)))
    elif kind == "spike":
        a = np.zeros((h, w))
        a[rng.integers(h), rng.integers(w)] = draw(st.sampled_from([1.0, -1.0, 1e3]))
    else:
        a = rng.random((h, w))
    scale = draw(st.sampled_from([0.01, 1.0, 30.0, 500.0]))
    return a.astype(np.float32), scale


@st.composite
def normal_maps(draw):
    """(normals (h, w, C), dtype): 8-bit quantized bumps, random unit normals, constants,
    2-channel RG maps, grazing normals."""
    w, h = draw(SIZES)
    kind = draw(st.sampled_from(["random", "constant", "grazing", "rg"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "constant":
        v = np.broadcast_to(unit(rng.normal(size=3) * [1, 1, 0] + [0, 0, 1.2]), (h, w, 3)).copy()
    elif kind == "grazing":
        v = unit(np.dstack([rng.normal(size=(h, w, 2)), np.full((h, w, 1), 1e-3)]))
    else:
        v = rng.normal(size=(h, w, 3))
        v[..., 2] = np.abs(v[..., 2]) + 0.05
        v = unit(v)
    if kind == "rg":
        v = v[..., :2]
    dtype = draw(st.sampled_from([np.uint8, np.uint16, np.float16, np.float32]))
    return v, dtype


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def encode_image(v, dtype):
    if np.dtype(dtype).kind == "u":
        top = np.iinfo(dtype).max
        return np.rint((v * 0.5 + 0.5) * top).astype(dtype)
    return v.astype(dtype)


def check_outputs(outdir: Path, name: str):
    """Every written texel finite; decoded Sigma PSD within the stated bound at every level."""
    doc = json.loads((outdir / f"{name}.lean.json").read_text())
    for tex in doc["textures"]:
        path = outdir / tex["path"]
        levels = read_exr_levels_oiio(path) if tex["container"] == "exr" else read_dds_raw(path)[1]
        for lv in levels:
            assert np.all(np.isfinite(lv.astype(np.float64))), tex["path"]
    for container, d in decode_manifest(outdir / f"{name}.lean.json").items():
        for k, lv in enumerate(d["levels"]):
            assert np.all(np.isfinite(lv))
            lam = min_eigenvalue(sigma(lv))
            bound = sigma_error_bound(lv[..., 3:5], d["error"])
            assert np.all(lam >= -bound - 1e-12), (container, k, lam.min(), bound.max())
        assert np.all(np.abs(d["levels"][0][..., 3:5]) <= 100.0 + d["error"]["B.x"] + d["error"]["B.y"])


OPTS = st.sampled_from(OPTION_SETS)
EDGE = st.sampled_from(["wrap", "clamp"])
PROPERTY = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPERTY
@given(height_maps(), OPTS, EDGE, st.sampled_from(["central", "sobel"]))
def test_height_maps_stay_finite_and_psd(hmap, opts, edge, slope_filter):
    heights, scale = hmap
    with tempfile.TemporaryDirectory() as tmp:
        src = write_image(Path(tmp) / "h.exr", heights)
        pipeline.bake(src, Path(tmp) / "o", BakeOptions(kind="height", height_scale=scale, edge=edge,
                                                        slope_filter=slope_filter, max_clamped=1.0, **opts))
        check_outputs(Path(tmp) / "o", "h")


@PROPERTY
@given(normal_maps(), OPTS, EDGE, st.sampled_from(["box", "tent"]))
def test_normal_maps_stay_finite_and_psd(nmap, opts, edge, mip_filter):
    v, dtype = nmap
    with tempfile.TemporaryDirectory() as tmp:
        src = write_image(Path(tmp) / "n.tif", encode_image(v, dtype))
        pipeline.bake(src, Path(tmp) / "o", BakeOptions(kind="normal", edge=edge, mip_filter=mip_filter,
                                                        max_clamped=1.0, **opts))
        check_outputs(Path(tmp) / "o", "n")
