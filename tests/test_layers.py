"""The layer identity, the mixture files and the run-time approximation.

The maths under test (LEAN-NOTES "Layers"): for slopes b = t bf + u bg, at
every mip level and for any real t, u,

    B    = t Bf + u Bg
    M.xx = t^2 Mf.xx + u^2 Mg.xx + 2tu E[bf.x bg.x]
    M.yy = t^2 Mf.yy + u^2 Mg.yy + 2tu E[bf.y bg.y]
    M.xy = t^2 Mf.xy + u^2 Mg.xy + tu (E[bf.x bg.y] + E[bg.x bf.y])

The "direct" side is always the LEAN map of the height field t*f + u*g
itself, computed or baked independently of the layer code.
"""

from __future__ import annotations

import json

import numpy as np
import OpenImageIO as oiio
import pytest

from conftest import height_png, normal_png, run_cli
from leanbake.layers import mixture as layers
from leanbake.formats import manifest
from leanbake.core import maths
from leanbake.core.pipeline import bake, lean_levels
from leanbake.options import BakeOptions
from leanbake.errors import BadInput
from leanref import decode_semantics, sigma as ref_sigma

WEIGHTS = [(1.0, 1.0), (0.3, 0.7), (2.0, -1.5), (-0.5, 3.0), (0.0, 1.0)]


def waves(shape, seed, count=6, kmax=5):
    """A smooth periodic field in [0.1, 0.9]: a few integer-frequency cosines."""
    rng = np.random.default_rng(seed)
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    f = np.zeros(shape)
    for _ in range(count):
        kx, ky = rng.integers(-kmax, kmax + 1, 2)
        f += rng.uniform(0.5, 1.0) * np.cos(2 * np.pi * (kx * x / w + ky * y / h) + rng.uniform(0, 6.3))
    return 0.5 + 0.4 * f / np.abs(f).max()


def formula(lf, lg, c, t, u):
    """(B.x, B.y, M.xx, M.xy, M.yy) of t f + u g from the layer parts, written out here."""
    return np.stack([
        t * lf[..., 3] + u * lg[..., 3],
        t * lf[..., 4] + u * lg[..., 4],
        t * t * lf[..., 5] + u * u * lg[..., 5] + 2 * t * u * c[..., 0],
        t * t * lf[..., 6] + u * u * lg[..., 6] + t * u * (c[..., 2] + c[..., 3]),
        t * t * lf[..., 7] + u * u * lg[..., 7] + 2 * t * u * c[..., 1],
    ], axis=-1)


# --------------------------------------------------------------------------
# float64, before quantization
# --------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(32, 32), (24, 40), (15, 9)])
@pytest.mark.parametrize("mip_filter,edge", [("box", "wrap"), ("tent", "clamp"), ("box", "clamp")])
def test_identity_float64_every_level(shape, mip_filter, edge):
    opts = BakeOptions(mip_filter=mip_filter, edge=edge)
    f, g = 6.0 * waves(shape, 1), 3.0 * waves(shape, 2)
    bf = maths.slopes_from_height(f, edge=edge)
    bg = maths.slopes_from_height(g, edge=edge)
    lf, lg = lean_levels(bf, opts), lean_levels(bg, opts)
    cross = layers.mixture_levels(bf, bg, opts)
    for t, u in WEIGHTS:
        direct = lean_levels(maths.slopes_from_height(t * f + u * g, edge=edge), opts)
        assert len(direct) == len(cross) == len(lf)
        for k, (d, a, b, c) in enumerate(zip(direct, lf, lg, cross)):
            expect = formula(a, b, c, t, u)
            scale = 1.0 + np.abs(d[..., 3:]).max()
            np.testing.assert_allclose(d[..., 3:], expect, rtol=0, atol=1e-12 * scale,
                                       err_msg=f"t={t} u={u} level {k}")
            # the library's recombination is the same formula
            np.testing.assert_allclose(layers.recombine(a, b, c, t, u)[..., 3:], expect, rtol=0,
                                       atol=1e-13 * scale)


def test_cross_terms_matter():
    """Without the cross terms the identity fails: the tests above have teeth."""
    f, g = 6.0 * waves((32, 32), 3), 6.0 * waves((32, 32), 3)  # fully correlated
    bf, bg = maths.slopes_from_height(f), maths.slopes_from_height(g)
    opts = BakeOptions()
    direct = lean_levels(bf + bg, opts)
    no_cross = formula(lean_levels(bf, opts)[2], lean_levels(bg, opts)[2], np.zeros((8, 8, 4)), 1, 1)
    assert np.abs(direct[2][..., 5] - no_cross[..., 2]).max() > 0.1 * np.abs(direct[2][..., 5]).max()


# --------------------------------------------------------------------------
# After quantization, read back from the written files
# --------------------------------------------------------------------------

def write_double_tiff(path, h: np.ndarray):
    """A 1-channel float64 TIFF, so the directly combined field carries no rounding of its own."""
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(h.shape[1], h.shape[0], 1, oiio.DOUBLE))
    assert out.write_image(np.ascontiguousarray(h[..., None]))
    out.close()
    return path


def read_set(mpath, container):
    """Decoded levels ({semantic: (h, w)}) and per-semantic max_error, read with the
    reference readers (OpenImageIO / struct) and decoded from the manifest alone."""
    manifest.load(mpath)  # and schema-valid
    return decode_semantics(mpath, container)


def stack(levels, names):
    return [np.stack([lv[n] for n in names], axis=-1) for lv in levels]


MOMENTS = ("B.x", "B.y", "M.xx", "M.xy", "M.yy")


@pytest.mark.parametrize("container,fmt", [("exr", "half"), ("exr", "float"), ("dds", "unorm16"),
                                           ("dds", "snorm16"), ("dds", "float16")])
def test_identity_from_written_files(tmp_path, container, fmt):
    shape = (32, 48)
    scale_f, scale_g = 8.0, 3.0
    fq = np.rint(waves(shape, 11) * 65535) / 65535
    gq = np.rint(waves(shape, 12) * 65535) / 65535
    fpath, gpath = height_png(tmp_path / "f.png", fq), height_png(tmp_path / "g.png", gq)
    fmt_opt = {"exr_type": fmt} if container == "exr" else {"dds_format": fmt}
    opts = BakeOptions(formats=(container,), **fmt_opt)
    out = tmp_path / "out"
    layers.mix([layers.Layer(str(fpath), opts.replace(height_scale=scale_f)),
                layers.Layer(str(gpath), opts.replace(height_scale=scale_g))], out, opts, name="fg")
    lf, bf = read_set(out / "f.lean.json", container)
    lg, bg = read_set(out / "g.lean.json", container)
    lc, bc = read_set(out / "fg.mix.json", container)
    Lf, Lg = stack(lf, maths.CHANNELS), stack(lg, maths.CHANNELS)
    C = stack(lc, maths.MIX_CHANNELS)
    ef = np.array([bf[n] for n in maths.CHANNELS])
    eg = np.array([bg[n] for n in maths.CHANNELS])
    ec = np.array([bc[n] for n in maths.MIX_CHANNELS])
    for t, u in WEIGHTS[:4]:
        h = t * scale_f * fq + u * scale_g * gq
        write_double_tiff(tmp_path / "direct.tif", h)
        bake(tmp_path / "direct.tif", out, opts, name="direct")
        ld, bd = read_set(out / "direct.lean.json", container)
        D = stack(ld, MOMENTS)
        ed = np.array([bd[n] for n in MOMENTS])
        # the stated bound: every term's own max_error, weighted as in the formula
        tol = ed + formula(ef[None, None], eg[None, None], ec[None, None], abs(t), abs(u))[0, 0]
        tol = tol + 1e-9 * (1 + np.abs(D[0]).max())  # float64 rounding of the sums
        assert len(D) == len(Lf) == len(C) == maths.level_sizes(48, 32).__len__()
        for k, (d, a, b, c) in enumerate(zip(D, Lf, Lg, C)):
            err = np.abs(d - formula(a, b, c, t, u)).reshape(-1, 5).max(axis=0)
            assert np.all(err <= tol), f"{container}/{fmt} t={t} u={u} level {k}: {err} > {tol}"
    # the bound is tight enough to see a missing cross term
    cross_mag = np.abs(C[1][..., 0]).max()
    assert 2 * cross_mag > 10 * tol[2]


def test_combine_matches_direct_bake(tmp_path):
    """`leanbake combine` of two height PNGs = the bake of t f + u g (float64 TIFF)."""
    shape = (32, 32)
    fq = np.rint(waves(shape, 21) * 65535) / 65535
    gq = np.rint(waves(shape, 22) * 65535) / 65535
    height_png(tmp_path / "f.png", fq)
    height_png(tmp_path / "g.png", gq)
    t, u = 1.5, -0.75
    write_double_tiff(tmp_path / "direct.tif", t * 4.0 * fq + u * 2.0 * gq)
    out = tmp_path / "out"
    run_cli("combine", tmp_path / "f.png", tmp_path / "g.png", "--weights", f"{t},{u}", "--height-scale-a", 4,
            "--height-scale-b", 2, "--format", "dds", "--name", "fg", "-o", out, "-q", check=True)
    run_cli("bake", tmp_path / "direct.tif", "--format", "dds", "-o", out, "-q", check=True)
    doc = manifest.load(out / "fg.lean.json")
    assert doc["kind"] == "combined"
    assert [ly["weight"] for ly in doc["layers"]] == [t, u]
    assert [ly["options"]["height_scale"] for ly in doc["layers"]] == [4.0, 2.0]
    comb, bc = read_set(out / "fg.lean.json", "dds")
    dire, bd = read_set(out / "direct.lean.json", "dds")
    for k, (a, b) in enumerate(zip(comb, dire)):
        for n in maths.CHANNELS[3:]:
            assert np.abs(a[n] - b[n]).max() <= bc[n] + bd[n] + 1e-12, (k, n)



def test_combine_applies_max_clamped_to_the_combined_surface(tmp_path, rng):
    """Each layer is gentle, but the weighted sum is steeper than n.z = 0.01 everywhere (up to
    the largest weight combine takes): combine fails as bake does, in one line, before writing;
    with --max-clamped 1 it bakes, counting the texels where |t b_a + u b_b| > MAX_SLOPE,
    with no NumPy warning.  A weight above that largest one is refused in one line."""
    h = {n: np.rint((0.5 + 0.4 * rng.random((16, 16))) * 65535) / 65535 for n in ("a", "b")}
    for n in h:
        height_png(tmp_path / f"{n}.png", h[n])
    out = tmp_path / "o"
    top = layers.max_combine_weight(2)
    assert 1e305 < top < 1e307  # float64's largest / (2 * about 100 * 2)
    for w, weights in ((1e4, "1e4,1e4"), (top, f"{top!r},{top!r}")):
        with np.errstate(all="raise"):
            b = w * maths.slopes_from_height(h["a"]) + w * maths.slopes_from_height(h["b"])
        steep = int(np.count_nonzero(np.hypot(b[..., 0], b[..., 1]) > maths.MAX_SLOPE))
        assert steep > 0.9 * 256
        p = run_cli("combine", tmp_path / "a.png", tmp_path / "b.png", "--weights", weights, "-o", out, "-q")
        assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
        assert p.stderr.startswith("leanbake: error: a_b_combined (the combined surface): ")
        assert "were clamped, above the 1% allowed by --max-clamped" in p.stderr
        assert not list(out.glob("a_b_combined*")), list(out.iterdir())
        p = run_cli("combine", tmp_path / "a.png", tmp_path / "b.png", "--weights", weights, "-o", out, "-q",
                    "--max-clamped", "1")
        assert (p.returncode, p.stderr) == (0, ""), p.stderr
        stats = json.loads((out / "a_b_combined.lean.json").read_text())["stats"]
        assert (stats["clamped_texels"], stats["texels"]) == (steep, 256)
        assert run_cli("check", out).returncode == 0
        for f in out.glob("a_b_combined*"):
            f.unlink()
    p = run_cli("combine", tmp_path / "a.png", tmp_path / "b.png", "--weights", f"{2 * top!r},1", "-o", out, "-q")
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "must be at most" in p.stderr, p.stderr


def test_combine_normal_layers_add_slopes(tmp_path, rng):
    """For normal maps the slopes add: combine(n1, n2; t, u) has B = t b1 + u b2 at level 0."""
    b1 = rng.normal(0, 0.3, (16, 16, 2))
    b2 = rng.normal(0, 0.3, (16, 16, 2))
    normal_png(tmp_path / "n1.png", maths.normals_from_slopes(b1))
    normal_png(tmp_path / "n2.png", maths.normals_from_slopes(b2))
    opts = BakeOptions(formats=("exr",), exr_type="float")
    layers.combine([layers.Layer(str(tmp_path / "n1.png"), opts), layers.Layer(str(tmp_path / "n2.png"), opts)],
                         [2.0, -1.0], tmp_path / "o", opts, name="nn")
    lv, _ = decode_semantics(tmp_path / "o" / "nn.lean.json", "exr")
    # what the decoder reads from each 8-bit file, independently: b = n.xy / n.z
    def dec(p):
        px = oiio.ImageBuf(str(p)).get_pixels(oiio.FLOAT).astype(np.float64) / 1.0
        n = px * 2 - 1
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return n[..., :2] / n[..., 2:3]
    want = 2.0 * dec(tmp_path / "n1.png") - dec(tmp_path / "n2.png")
    np.testing.assert_allclose(lv[0]["B.x"], want[..., 0], atol=1e-6 * (1 + np.abs(want).max()))
    np.testing.assert_allclose(lv[0]["B.y"], want[..., 1], atol=1e-6 * (1 + np.abs(want).max()))


# --------------------------------------------------------------------------
# The uncorrelated approximation
# --------------------------------------------------------------------------

def sinusoid_pair(n=32):
    y, x = np.mgrid[0:n, 0:n].astype(np.float64)
    f = 3.0 * np.sin(2 * np.pi * 3 * x / n) + np.cos(2 * np.pi * 5 * x / n)   # varies along x only
    g = 2.0 * np.sin(2 * np.pi * 2 * y / n + 0.4)                            # varies along y only
    return f, g


@pytest.mark.parametrize("weights", WEIGHTS[:4])
def test_approximation_exact_for_uncorrelated_layers(weights):
    f, g = sinusoid_pair()
    opts = BakeOptions()
    bf, bg = maths.slopes_from_height(f), maths.slopes_from_height(g)
    rep = layers.approximation_error(lean_levels(bf, opts), lean_levels(bg, opts),
                                     layers.mixture_levels(bf, bg, opts), weights)
    assert rep["max_sigma_rel"] < 1e-12
    assert rep["max_peak_rel"] < 1e-12


def test_approximation_wrong_for_layer_paired_with_itself():
    """f with itself at t = u = 1: exact Sigma = 4 Sigma_f, approximation 2 Sigma_f (derived by hand)."""
    f = 5.0 * waves((32, 32), 5)
    b = maths.slopes_from_height(f)
    opts = BakeOptions()
    lf = lean_levels(b, opts)
    s = 1000.0
    rep = layers.approximation_error(lf, lf, layers.mixture_levels(b, b, opts), (1, 1), s)
    assert rep["levels"][0]["sigma_rel"] == 0  # one texel: no correlation to miss
    for k in range(1, len(lf)):
        sf = ref_sigma(lf[k])
        lam = 0.5 * (sf[..., 0] + sf[..., 2]) + np.hypot(0.5 * (sf[..., 0] - sf[..., 2]), sf[..., 1])
        expect = (2 * lam / (4 * lam + 1 / s)).max()
        assert rep["levels"][k]["sigma_rel"] == pytest.approx(expect, rel=1e-9)
    assert rep["max_sigma_rel"] > 0.4


def test_mix_cli_report_and_manifest(tmp_path):
    f, g = sinusoid_pair(16)
    height_png(tmp_path / "f.png", (f - f.min()) / np.ptp(f))
    height_png(tmp_path / "g.png", (g - g.min()) / np.ptp(g))
    p = run_cli("mix", tmp_path / "f.png", tmp_path / "g.png", "-o", tmp_path / "o", "--report",
                "--format", "exr", "--height-scale-a", 3, check=True)
    assert "sigma_rel" in p.stdout and "largest" in p.stdout
    doc = manifest.load(tmp_path / "o" / "f_g_mix.mix.json")
    assert doc["kind"] == "mixture"
    assert doc["recombine"]["M.xy"] == "t*t*Mf.xy + u*u*Mg.xy + t*u*(C.xy + C.yx)"
    assert [t["path"] for t in doc["textures"]] == ["f_g_mix.mix.exr"]
    assert [c["semantic"] for c in doc["textures"][0]["channels"]] == list(maths.MIX_CHANNELS)
    assert doc["layers"][0]["options"]["height_scale"] == 3.0
    from leanbake.fileio import sha256_file
    for ly in doc["layers"]:
        assert sha256_file(tmp_path / "o" / ly["manifest"]["path"]) == ly["manifest"]["sha256"]
    # measure-only: nothing written
    p = run_cli("mix", tmp_path / "f.png", tmp_path / "f.png", "--report", "--json", check=True)
    assert json.loads(p.stdout)["approximation"]["max_sigma_rel"] > 0.1


def test_mix_from_manifests_and_stale(tmp_path):
    a, b = waves((16, 16), 7), waves((16, 16), 8)
    height_png(tmp_path / "a.png", a)
    height_png(tmp_path / "b.png", b)
    opts = BakeOptions(formats=("exr",))
    bake(tmp_path / "a.png", tmp_path / "o", opts)
    bake(tmp_path / "b.png", tmp_path / "o", opts.replace(height_scale=2.0))
    ma, mb = str(tmp_path / "o" / "a.lean.json"), str(tmp_path / "o" / "b.lean.json")
    doc = layers.mix([layers.Layer(ma, opts), layers.Layer(mb, opts)], tmp_path / "o", opts, name="ab")
    assert doc["layers"][1]["options"]["height_scale"] == 2.0
    height_png(tmp_path / "a.png", b)  # the source changes after the bake
    with pytest.raises(BadInput, match="stale"):
        layers.mix([layers.Layer(ma, opts), layers.Layer(mb, opts)], tmp_path / "o", opts, name="ab2")


def test_bad_layers(tmp_path):
    height_png(tmp_path / "a.png", waves((16, 16), 1))
    height_png(tmp_path / "b.png", waves((16, 8), 1))
    p = run_cli("mix", tmp_path / "a.png", tmp_path / "b.png", "-o", tmp_path / "o")
    assert p.returncode == 1 and "different sizes" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    p = run_cli("mix", tmp_path / "a.png", tmp_path / "a.png", "-o", tmp_path / "o", "--bake-roughness", 100)
    assert p.returncode == 1 and "roughness" in p.stderr
    p = run_cli("combine", tmp_path / "a.png", tmp_path / "a.png", "--weights", "1,2,3", "-o", tmp_path / "o")
    assert p.returncode == 1 and "3 weights for 2 layers" in p.stderr


def test_mix_of_two_images_writes_every_shader(tmp_path):
    """The layers' pairs are baked in the same output set as the mixture: their manifests are
    still staged when the mixture's shader reads them."""
    rng = np.random.default_rng(11)
    a = height_png(tmp_path / "a.png", rng.random((16, 16)))
    b = height_png(tmp_path / "b.png", rng.random((16, 16)))
    out = tmp_path / "out"
    p = run_cli("mix", a, b, "-o", out, "--shaders", "glsl", "-q")
    assert p.returncode == 0, p.stderr
    assert {f.name for f in out.glob("*.leanbake.glsl")} == {"a.leanbake.glsl", "b.leanbake.glsl",
                                                              "a_b_mix.leanbake.glsl"}
    assert run_cli("check", out).returncode == 0


def test_mix_weights_past_the_metric_bound_are_one_line(tmp_path, rng):
    """Weights whose squares leave float64 once printed numpy warnings and a NaN that JSON
    refused (a traceback), or exited 0 with ``nan%``: now one line, exit 1, nothing written."""
    height_png(tmp_path / "a.png", rng.random((16, 16)))
    height_png(tmp_path / "b.png", rng.random((16, 16)))
    top = layers.MAX_METRIC_WEIGHT
    for weights in ("1e200,1", "1e308,1e308", f"1,{-2 * top!r}"):
        for args in (["-o", tmp_path / "o9"], ["--report"], ["--report", "--json"]):
            p = run_cli("mix", tmp_path / "a.png", tmp_path / "b.png", *args, "--weights", weights, "-q")
            assert p.returncode == 1, (weights, args, p.stdout, p.stderr)
            assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
            line = json.loads(p.stderr)["error"] if "--json" in args else p.stderr
            assert "must be at most" in line and "nan" not in p.stdout, line
    assert not (tmp_path / "o9").exists()


@pytest.mark.parametrize("weights", ["top,top", "top,-top", "1e-300,1e-300", "0,0", "5e-324,1"])
def test_mix_report_is_finite_at_the_weight_bound_and_for_tiny_weights(tmp_path, weights):
    """At the largest allowed weights, on slopes at the clamp (the largest moments there are),
    and at tiny or zero weights, every figure of the metric is a finite number: no warning, no NaN."""
    top = repr(layers.MAX_METRIC_WEIGHT)
    y, x = np.mgrid[0:16, 0:16]
    height_png(tmp_path / "a.png", (x % 2).astype(float))           # slopes of 1 x 1000: clamped
    height_png(tmp_path / "b.png", ((x + 2 * y) % 3) / 2.0)
    p = run_cli("mix", tmp_path / "a.png", tmp_path / "b.png", "--report", "--json", "--height-scale", 1000,
                "--max-clamped", 1, "--weights", weights.replace("top", top), "-q")
    assert p.returncode == 0, p.stderr
    assert "Warning" not in p.stderr and p.stderr == "", p.stderr
    rep = json.loads(p.stdout)["approximation"]
    figures = [rep["max_sigma_rel"], rep["max_peak_rel"]] + [lv[k] for lv in rep["levels"]
                                                             for k in ("sigma_rel", "peak_rel")]
    assert all(np.isfinite(figures)), figures
