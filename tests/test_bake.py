"""The bake against the maths: every decoded level is the exact box average of the
level-0 LEAN values, Sigma stays PSD, the analytic cases hold, and height and normal
inputs agree.

Expected values come from :mod:`leanref` (independent numpy formulas), and outputs are
read back with OpenImageIO / struct and decoded from the manifest alone.  The tolerance
is always the encoding's stated bound, the manifest's ``max_error`` per channel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import height_png, write_image
from leanbake.core import pipeline
from leanbake.options import BakeOptions
from leanref import (IDX, OPTION_SETS, SEMANTICS, decode_manifest, error_vector, level_sizes,
                     min_eigenvalue, ref_levels, ref_moments, ref_slopes, sigma, sigma_error_bound)

#: Slack for float64 rounding in the reference versus the bake.
F64 = 1e-12
SIZES = [(16, 16), (32, 8), (15, 17), (1, 13), (13, 1), (1, 1)]


def run_bake(tmp_path, image, name="t", **options):
    """Bake ``image`` with ``options`` into a fresh directory; return the decoded containers."""
    out = tmp_path / f"out_{name}"
    doc = pipeline.bake(image, out, BakeOptions(**options), name=name)
    return doc, decode_manifest(out / f"{name}.lean.json")


def random_heights(rng, w, h):
    """16-bit heights k / 65535 (exact in float64 once read)."""
    return rng.integers(0, 65536, (h, w)) / 65535.0


def assert_levels_match(decoded, expected, err, slack=0.0):
    """Every level: |decoded - expected| <= manifest max_error (+ slack) per channel."""
    assert [lv.shape for lv in decoded] == [lv.shape for lv in expected]
    bound = error_vector(err) + slack + F64
    for k, (d, e) in enumerate(zip(decoded, expected)):
        excess = np.abs(d - e) - bound
        worst = np.unravel_index(np.argmax(excess), excess.shape)
        assert excess.max() <= 0, (f"level {k} {SEMANTICS[worst[2]]} at {worst[:2]}: "
                                   f"{d[worst]} vs {e[worst]} (bound {bound[worst[2]]:.3g})")


@pytest.mark.parametrize("opts", OPTION_SETS, ids=lambda o: f"{o['exr_type']}-{o['dds_format']}")
@pytest.mark.parametrize("edge", ["wrap", "clamp"])
@pytest.mark.parametrize("w,h", SIZES, ids=lambda s: str(s))
def test_every_level_is_box_average_and_sigma_psd(tmp_path, rng, w, h, edge, opts):
    """Decoded N, B, M at every level = exact-area average of level 0; Sigma PSD within the bound."""
    heights = random_heights(rng, w, h)
    src = height_png(tmp_path / "h.png", heights)
    slope_filter = "sobel" if opts["dds_format"] == "float16" else "central"
    doc, dec = run_bake(tmp_path, src, height_scale=3.0, edge=edge, slope_filter=slope_filter, **opts)
    expected = ref_levels(ref_moments(ref_slopes(heights, 3.0, edge, slope_filter)))
    assert [(lv.shape[1], lv.shape[0]) for lv in expected] == level_sizes(w, h)
    assert set(dec) == {"exr", "dds"}
    for container, d in dec.items():
        assert_levels_match(d["levels"], expected, d["error"])
        for lv in d["levels"]:
            b = lv[..., 3:5]
            lam = min_eigenvalue(sigma(lv))
            assert np.all(lam >= -sigma_error_bound(b, d["error"]) - F64), container


@pytest.mark.parametrize("slope_filter", ["central", "sobel"])
@pytest.mark.parametrize("wavelength", [8, 16])
@pytest.mark.parametrize("opts", OPTION_SETS, ids=lambda o: f"{o['exr_type']}-{o['dds_format']}")
def test_sine_along_x_closed_form(tmp_path, wavelength, slope_filter, opts):
    """h = A sin(2 pi x / lambda): the 1x1 level has Sigma.xx = A^2 sin^2(2 pi / lambda) / 2.

    Central: dh/dx = A (sin(w(x+1)) - sin(w(x-1))) / 2 = A sin(w) cos(wx), w = 2 pi / lambda,
    and the mean of cos^2 over whole periods is 1/2.  Sobel smooths that across y with
    (1, 2, 1)/4, which leaves a function of x alone unchanged: the same closed form.
    B, Sigma.xy and Sigma.yy are 0.
    """
    amp, w, h = 2.0, 32, 4
    x = np.arange(w)
    src = write_image(tmp_path / "sine.exr",
                      np.tile(np.sin(2 * np.pi * x / wavelength), (h, 1)).astype(np.float32))
    _, dec = run_bake(tmp_path, src, kind="height", height_scale=amp, slope_filter=slope_filter, **opts)
    closed = amp**2 * math.sin(2 * math.pi / wavelength) ** 2 / 2
    input_err = 4 * amp**2 * 2.0**-24  # float32 rounding of the stored sine
    for container, d in dec.items():
        top = d["levels"][-1]
        assert top.shape == (1, 1, 8)
        s = sigma(top)[0, 0]
        tol = sigma_error_bound(top[0, 0, 3:5], d["error"]) + input_err + F64
        assert abs(s[0] - closed) <= tol, (container, s[0], closed)
        assert abs(s[1]) <= tol and abs(s[2]) <= tol
        assert abs(top[0, 0, IDX["B.x"]]) <= d["error"]["B.x"] + 1e-6


@pytest.mark.parametrize("normal_y,xy_sign", [("gl", -1), ("dx", +1)])
def test_diagonal_wave_sobel_closed_form(tmp_path, normal_y, xy_sign):
    """h = A sin(w (col + row)), w = 2 pi / lambda.

    Central: dh/dcol = dh/drow = A sin(w) cos(phi), so Sigma.xx = Sigma.yy = A^2 sin^2(w) / 2.
    Sobel smooths each derivative across the other axis with (1, 2, 1)/4, multiplying
    cos(phi) by (2 + 2 cos w) / 4 = cos^2(w / 2): Sigma.xx = A^2 sin^2(w) cos^4(w/2) / 2.
    b.x = -dh/dcol; b.y = +dh/drow for gl (y up) and -dh/drow for dx, so
    Sigma.xy = -Sigma.xx (gl) or +Sigma.xx (dx).
    """
    amp, lam, n = 1.5, 8, 16
    r, c = np.mgrid[0:n, 0:n]
    src = write_image(tmp_path / "diag.exr", np.sin(2 * np.pi * (r + c) / lam).astype(np.float32))
    w = 2 * math.pi / lam
    for slope_filter, factor in [("central", 1.0), ("sobel", math.cos(w / 2) ** 4)]:
        _, dec = run_bake(tmp_path, src, name=slope_filter, kind="height", height_scale=amp,
                          slope_filter=slope_filter, normal_y=normal_y, exr_type="float",
                          formats=("exr",))
        top = dec["exr"]["levels"][-1][0, 0]
        expect = amp**2 * math.sin(w) ** 2 * factor / 2
        s = sigma(top)
        assert s == pytest.approx([expect, xy_sign * expect, expect], abs=1e-6)


@pytest.mark.parametrize("opts", OPTION_SETS, ids=lambda o: f"{o['exr_type']}-{o['dds_format']}")
def test_flat_map_has_zero_slopes_and_covariance(tmp_path, opts):
    """A constant height map: B = 0, Sigma = 0 and N = (0, 0, 1) at every level."""
    src = height_png(tmp_path / "flat.png", np.full((12, 20), 0.5))
    _, dec = run_bake(tmp_path, src, height_scale=10.0, **opts)
    for d in dec.values():
        for lv in d["levels"]:
            assert np.allclose(lv[..., :3], [0, 0, 1], atol=d["error"]["N.z"] + F64)
            assert np.all(np.abs(lv[..., 3:]) <= error_vector(d["error"])[3:] + F64)


@pytest.mark.parametrize("edge", ["clamp", "wrap"])
@pytest.mark.parametrize("normal_y", ["gl", "dx"])
def test_tilted_plane(tmp_path, normal_y, edge):
    """h = a col + c row: constant B = (-a, +c) for gl (y up = decreasing row, dh/dy = -c)
    and (-a, -c) for dx, and Sigma = 0, on texels whose footprint avoids the edge.

    With wrap the plane's seam makes the edge rows and columns steep, and with clamp
    the edge difference is one-sided; level 0 and level 1 are checked away from edges.
    """
    a, c, n = 0.25, -0.5, 16
    r, col = np.mgrid[0:n, 0:n]
    src = write_image(tmp_path / "plane.exr", (a * col + c * r).astype(np.float32))
    _, dec = run_bake(tmp_path, src, kind="height", edge=edge, normal_y=normal_y,
                      exr_type="float", dds_format="unorm16")
    expect_b = (-a, c) if normal_y == "gl" else (-a, -c)
    for d in dec.values():
        err = d["error"]
        for level, inner in [(0, slice(1, n - 1)), (1, slice(1, n // 2 - 1))]:
            lv = d["levels"][level][inner, inner]
            assert np.all(np.abs(lv[..., 3] - expect_b[0]) <= err["B.x"] + F64)
            assert np.all(np.abs(lv[..., 4] - expect_b[1]) <= err["B.y"] + F64)
            s = sigma(lv)
            assert np.all(np.abs(s) <= sigma_error_bound(lv[..., 3:5], err)[..., None] + F64)
    if edge == "clamp":  # the edge difference is one-sided / 2
        col0 = dec["exr"]["levels"][0][1:-1, 0]
        assert np.allclose(col0[:, 3], -a / 2, atol=1e-7)


def smooth_heights(rng, n=16):
    """A periodic, smooth random height field in [0, 1] (three random waves)."""
    r, c = np.mgrid[0:n, 0:n] * (2 * np.pi / n)
    h = sum(rng.uniform(0.3, 1) * np.sin(kx * c + ky * r + rng.uniform(0, 6.3))
            for kx, ky in [(1, 2), (3, -1), (2, 2)])
    h = (h - h.min()) / (h.max() - h.min())
    return np.rint(h * 65535) / 65535


@pytest.mark.parametrize("normal_file", ["float-exr", "png16"])
@pytest.mark.parametrize("normal_y,input_y", [("gl", None), ("dx", None), ("dx", "gl"), ("gl", "dx")])
def test_height_and_derived_normal_map_bake_alike(tmp_path, rng, normal_y, input_y, normal_file):
    """A height map and n = normalize(-dh/dx, -dh/dy, 1) derived from it give the same LEAN data.

    The normal map is written in ``input_y`` (default ``normal_y``) and baked with
    --normal-y ``normal_y`` (--input-normal-y ``input_y``).  Tolerance: both bakes'
    stated bounds plus the input quantization of the normal map, propagated to b = n.xy/n.z.
    """
    scale = 4.0
    heights = smooth_heights(rng)
    b = ref_slopes(heights, scale, "wrap", "central", input_y or normal_y)
    n = ref_moments(b)[..., :3]
    if normal_file == "float-exr":
        nsrc = write_image(tmp_path / "n.exr", n.astype(np.float32))
        dn = 2.0**-23  # float32 rounding of a unit vector's components
    else:
        nsrc = write_image(tmp_path / "n.png", np.rint((n * 0.5 + 0.5) * 65535).astype(np.uint16))
        dn = 1.0 / 65535  # half a 16-bit step, doubled by 2c - 1
    bmax = np.abs(b).max() + 1
    nz_min = n[..., 2].min()
    db = 1.5 * dn * (1 + bmax) / nz_min
    slack = np.array([db] * 5 + [2 * bmax * db + db * db] * 3)

    hsrc = height_png(tmp_path / "h.png", heights)
    common = dict(normal_y=normal_y, exr_type="float", formats=("exr",))
    _, from_h = run_bake(tmp_path, hsrc, name="h", height_scale=scale, **common)
    _, from_n = run_bake(tmp_path, nsrc, name="n", kind="normal", input_normal_y=input_y, **common)
    eh, en = from_h["exr"], from_n["exr"]
    err = {k: eh["error"][k] + en["error"][k] for k in SEMANTICS}
    assert_levels_match(en["levels"], eh["levels"], err, slack)
    # B.y is far from 0, so a wrong y sign in either path could not pass the comparison
    assert np.abs(eh["levels"][0][..., IDX["B.y"]]).max() > 100 * db


def test_bake_roughness_adds_exactly_one_over_s(tmp_path, rng):
    """--bake-roughness S adds 1/S to M.xx and M.yy at every level and changes nothing else."""
    src = height_png(tmp_path / "h.png", random_heights(rng, 15, 9))
    s = 48.0
    common = dict(height_scale=2.0, exr_type="float", dds_format="unorm16")
    plain_doc, plain = run_bake(tmp_path, src, name="plain", **common)
    rough_doc, rough = run_bake(tmp_path, src, name="rough", bake_roughness=s, **common)
    add = np.zeros(8)
    add[[IDX["M.xx"], IDX["M.yy"]]] = 1.0 / s
    for container in ("exr", "dds"):
        err = {k: plain[container]["error"][k] + rough[container]["error"][k] for k in SEMANTICS}
        expected = [lv + add for lv in plain[container]["levels"]]
        assert_levels_match(rough[container]["levels"], expected, err)
    assert rough_doc["conventions"]["baked_roughness"] == 1.0 / s
    assert rough_doc["options"]["bake_roughness"] == s
    assert plain_doc["conventions"]["baked_roughness"] is None


def test_identical_runs_are_byte_identical(tmp_path, rng):
    """Same input and options: every output file has the same bytes (two dirs, and a rebake)."""
    src = height_png(tmp_path / "h.png", random_heights(rng, 33, 20))
    dirs = [tmp_path / "a", tmp_path / "b"]
    for d in dirs + dirs[:1]:
        pipeline.bake(src, d, BakeOptions(height_scale=5.0))
    files = sorted(p.name for p in dirs[0].iterdir())
    assert files == sorted(p.name for p in dirs[1].iterdir())
    assert len(files) == 5
    for f in files:
        assert (dirs[0] / f).read_bytes() == (dirs[1] / f).read_bytes(), f
