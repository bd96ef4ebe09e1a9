"""Generated shaders on real GPU pipelines: the baked files, as stored, through GL and Vulkan.

Every encoding a bake offers is uploaded from its file with all its mip levels
(never regenerated) and rendered three ways: a full-screen quad with random
fractional LODs (including below 0 and above the last level), a receding
plane whose LOD comes from the screen-space derivatives (both through
leanbake_ndf_lod and leanbake_specular_lod), and a magnified quad (0.16
texels per pixel, so level 0, bilinear) through the implicit-LOD leanbake_ndf
and leanbake_specular.  Each pixel's D and specular BRDF are compared
with :mod:`leanbake.shading` evaluated on the same decoded textures, with the
trilinear filtering written out in :mod:`gpu` (numpy, float64), at the very
uv, lod and h the GPU used (read back as float32 with the result).

The metric: the worst relative error where the reference exceeds 1e-3 of its
maximum.  Sampling, filtering and shading on the GPU are float32 (llvmpipe
and lavapipe filter in full float; real GPUs use ~8-bit filter weights, so
these tolerances assume a software rasterizer).  The quantization of the
16-bit encodings is in both sides, so the same 1e-3 target applies to all.
"""

from __future__ import annotations

import numpy as np
import pytest

import gpu
import leanref
from leanbake import shaders
from leanbake.core import pipeline
from leanbake.core.pipeline import BakeOptions
from leanbake.evaluation import shading
from leanbake.formats import manifest, registry
from leanbake.layers import mixture as layers_mod

pytestmark = pytest.mark.gpu

#: (pixel-format key, option changes) for every pixel format the registry offers (read back
#: here by leanref's own readers: OpenImageIO for EXR, offsets for DDS, the KTX 2.0 spec
#: reader for KTX2, whose levels are uploaded as the file stores them).
ENCODINGS = [(pf.key, {"formats": (pf.container,), registry.CONTAINERS[pf.container].option: pf.name})
             for pf in registry.PIXEL_FORMATS]
TOLERANCE = 1e-3
SCENES = ("quad", "plane", "magnified")
N = 64


def _heights(seed: int, k: tuple[int, int], amp: float) -> np.ndarray:
    y, x = np.mgrid[0:N, 0:N] / N
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (N, N))
    noise = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.exp(-np.add.outer(np.fft.fftfreq(N) ** 2,
                                                                             np.fft.fftfreq(N) ** 2) * 400)))
    h = amp * np.sin(2 * np.pi * (k[0] * x + k[1] * y)) + 0.15 * noise / noise.std()
    return 0.5 + 0.4 * h / np.abs(h).max()


@pytest.fixture(scope="module")
def bakes(tmp_path_factory):
    """One bake of a synthetic height map per encoding: name -> manifest path."""
    from conftest import height_png
    root = tmp_path_factory.mktemp("gpu_bakes")
    src = height_png(root / "waves.png", _heights(5, (3, 2), 1.0))
    out = {}
    for name, changes in ENCODINGS:
        d = root / name
        pipeline.bake(src, d, BakeOptions(height_scale=8.0).replace(**changes), name="waves")
        out[name] = d / "waves.lean.json"
    return out


@pytest.fixture(scope="module")
def gl():
    return gpu.gl_context()


@pytest.fixture(scope="module")
def device():
    return gpu.wgpu_device()


def _stored(manifest_path, doc, role):
    tex = next(t for t in doc["textures"] if t["role"] == role)
    path = manifest_path.parent / tex["path"]
    levels = leanref.read_stored(path, tex["container"])
    return tex, levels


def _moments(manifest_path, container):
    """Decoded (B.x, B.y, M.xx, M.xy, M.yy) levels, (h, w, 5) float64 each (manifest only)."""
    levels, _ = leanref.decode_semantics(manifest_path, container)
    return [np.stack([lv[s] for s in ("B.x", "B.y", "M.xx", "M.xy", "M.yy")], axis=-1) for lv in levels]


def _reference(moment_levels, o0, o1, scene):
    """numpy D and specular at the GPU's own uv, lod and h: (D_gpu, D_ref, spec_gpu, spec_ref, drawn)."""
    drawn = np.linalg.norm(o1[..., :3], axis=-1) > 0.5
    uv, lod, h = o0[drawn][:, 1:3].astype(np.float64), o0[drawn][:, 3].astype(np.float64), \
        o1[drawn][:, :3].astype(np.float64)
    f = gpu.trilinear_wrap(moment_levels, uv, lod)
    B = f[:, :2]
    sigma = np.stack([f[:, 2] - B[:, 0] ** 2, f[:, 3] - B[:, 0] * B[:, 1], f[:, 4] - B[:, 1] ** 2], axis=-1)
    d_ref = shading.ndf(h, B, sigma, gpu.SHININESS)
    l = shading.normalize(np.array(gpu.PLANE_LIGHT if scene == "plane" else gpu.LIGHT))
    if scene == "plane":
        p = np.concatenate([uv / gpu.PLANE_UV_PER_UNIT, np.zeros((len(uv), 1))], axis=-1)
        v = shading.normalize(np.array(gpu.CAMERA) - p)
    else:
        hn = shading.normalize(h)
        v = 2 * np.sum(l * hn, axis=-1, keepdims=True) * hn - l
    spec_ref = shading.specular(l, v, B, sigma, gpu.SHININESS, f0=gpu.F0, shadowing=True)
    return o0[drawn][:, 0], d_ref, o1[drawn][:, 3], spec_ref


def _check(label, d_gpu, d_ref, s_gpu, s_ref):
    assert np.all(np.isfinite(d_gpu)) and np.all(np.isfinite(s_gpu)), f"{label}: non-finite GPU values"
    assert np.all(d_gpu[d_ref == 0] == 0), f"{label}: D != 0 where the reference is 0 (h.z <= 0)"
    err_d, n_d = gpu.worst_relative_error(d_gpu, d_ref)
    err_s, n_s = gpu.worst_relative_error(s_gpu, s_ref)
    gpu.MEASURED[label] = {"ndf": err_d, "specular": err_s, "pixels": n_d}
    assert n_d > 1000 and n_s > 1000, f"{label}: too few pixels compared ({n_d}, {n_s})"
    assert err_d <= TOLERANCE, f"{label}: worst relative error of D {err_d:.3g} > {TOLERANCE}"
    assert err_s <= TOLERANCE, f"{label}: worst relative error of the specular BRDF {err_s:.3g} > {TOLERANCE}"


def _container(doc):
    return doc["textures"][0]["container"]


@pytest.mark.parametrize("encoding", [e for e, _ in ENCODINGS])
def test_gl_uploads_every_baked_level_as_stored(bakes, gl, encoding):
    # the GPU holds each baked level exactly as the file stores it (custom mips, nothing regenerated)
    doc = manifest.load(bakes[encoding])
    for role in ("lean1", "lean2"):
        tex, levels = _stored(bakes[encoding], doc, role)
        handle = gpu.gl_upload(levels, tex["encoding"])
        for k, lv in enumerate(levels):
            got = gpu.gl_read_level(handle, k)
            want = leanref.sampler_value(lv, tex["encoding"])
            np.testing.assert_allclose(got, want, rtol=2e-7, atol=1e-7 if tex["encoding"] in ("unorm16", "snorm16")
                                       else 0, err_msg=f"{encoding} {role} level {k}")


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("encoding", [e for e, _ in ENCODINGS])
def test_glsl_matches_numpy_reference(bakes, gl, encoding, scene):
    path = bakes[encoding]
    doc = manifest.load(path)
    textures = {}
    for role in ("lean1", "lean2"):
        tex, levels = _stored(path, doc, role)
        textures[role] = gpu.gl_upload(levels, tex["encoding"])
    w, h, n = doc["textures"][0]["width"], doc["textures"][0]["height"], doc["textures"][0]["levels"]
    vs, fs = gpu.glsl_harness(shaders.generate(doc, "glsl330"), ["lean1", "lean2"], None, scene, (w, h), n)
    o0, o1 = gpu.gl_render(gl, vs, fs, textures)
    _check(f"glsl330 {encoding} {scene}", *_reference(_moments(path, _container(doc)), o0, o1, scene))


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("encoding", [e for e, _ in ENCODINGS])
def test_wgsl_matches_numpy_reference(bakes, device, encoding, scene):
    path = bakes[encoding]
    doc = manifest.load(path)
    textures = []
    for role in ("lean1", "lean2"):
        tex, levels = _stored(path, doc, role)
        textures.append(gpu.wgpu_upload(device, levels, tex["encoding"]))
    w, h, n = doc["textures"][0]["width"], doc["textures"][0]["height"], doc["textures"][0]["levels"]
    module = gpu.wgsl_harness(shaders.generate(doc, "wgsl"), ["lean1", "lean2"], None, scene, (w, h), n)
    o0, o1 = gpu.wgpu_render(device, module, textures)
    _check(f"wgsl {encoding} {scene}", *_reference(_moments(path, _container(doc)), o0, o1, scene))


# --------------------------------------------------------------------------
# Mixtures: the run-time recombination equals the generation-time combination
# --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def layered(tmp_path_factory):
    """Two correlated layers baked as a mixture and, at each weight pair, as a combined bake (EXR float)."""
    from conftest import height_png
    root = tmp_path_factory.mktemp("gpu_layers")
    f = height_png(root / "f.png", _heights(7, (2, 1), 1.0))
    g = height_png(root / "g.png", _heights(7, (2, 1), 0.6) * 0.5 + _heights(9, (1, 3), 1.0) * 0.5)
    opt = BakeOptions(height_scale=6.0, formats=("exr",), exr_type="float")
    lay = [layers_mod.Layer(str(f), opt, "f"), layers_mod.Layer(str(g), opt, "g")]
    layers_mod.mix(lay, root, opt, name="fg")
    combined = {}
    for t, u in ((1.0, 1.0), (2.0, -1.5)):
        name = f"fg_{t:g}_{u:g}".replace("-", "m").replace(".", "p")
        layers_mod.combine(lay, [t, u], root, opt, name=name)
        combined[(t, u)] = root / f"{name}.lean.json"
    return root / "fg.mix.json", combined


def _uploads(path, doc, prefix=""):
    out = {}
    for role in [t["role"] for t in doc["textures"]]:
        tex, levels = _stored(path, doc, role)
        out[prefix + role] = gpu.gl_upload(levels, tex["encoding"])
    return out


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("weights", [(1.0, 1.0), (2.0, -1.5)])
def test_mixture_shader_matches_combined_bake(layered, gl, weights, scene):
    mix_path, combined = layered
    doc, layer_docs = shaders.load_with_layers(mix_path)
    textures = {}
    for letter, lk in zip("fg", doc["layers"]):
        lp = mix_path.parent / lk["manifest"]["path"]
        textures.update(_uploads(lp, manifest.load(lp), f"{letter}_"))
    textures.update(_uploads(mix_path, doc))
    tex0 = doc["textures"][0]
    size, n = (tex0["width"], tex0["height"]), tex0["levels"]
    samplers = ["f_lean1", "f_lean2", "g_lean1", "g_lean2", "mix"]
    vs, fs = gpu.glsl_harness(shaders.generate(doc, "glsl330", layers=layer_docs), samplers, weights, scene, size, n)
    m0, m1 = gpu.gl_render(gl, vs, fs, {k: textures[k] for k in samplers})
    cpath = combined[weights]
    cdoc = manifest.load(cpath)
    vs, fs = gpu.glsl_harness(shaders.generate(cdoc, "glsl330"), ["lean1", "lean2"], None, scene, size, n)
    c0, c1 = gpu.gl_render(gl, vs, fs, _uploads(cpath, cdoc))
    np.testing.assert_array_equal(m0[..., 1:], c0[..., 1:])  # the same pixels, uv, lod and h
    drawn = np.linalg.norm(m1[..., :3], axis=-1) > 0.5
    label = f"glsl330 mixture t,u={weights[0]:g},{weights[1]:g} {scene} vs combined"
    err_d, n_d = gpu.worst_relative_error(m0[drawn][:, 0].astype(np.float64), c0[drawn][:, 0].astype(np.float64))
    err_s, _ = gpu.worst_relative_error(m1[drawn][:, 3].astype(np.float64), c1[drawn][:, 3].astype(np.float64))
    gpu.MEASURED[label] = {"ndf": err_d, "specular": err_s, "pixels": n_d}
    assert n_d > 1000
    assert err_d <= TOLERANCE and err_s <= TOLERANCE, (err_d, err_s)
    # and both match the numpy recombination of the decoded layers
    moments = _mixture_moments(mix_path, doc, weights)
    _check(f"glsl330 mixture t,u={weights[0]:g},{weights[1]:g} {scene}", *_reference(moments, m0, m1, scene))


def _mixture_moments(mix_path, doc, weights):
    """(B, M) levels of t f + u g from the decoded layers and cross terms (LEAN-NOTES "Layers")."""
    t, u = weights
    lv = {}
    for letter, lk in zip("fg", doc["layers"]):
        lv[letter], _ = leanref.decode_semantics(mix_path.parent / lk["manifest"]["path"], "exr")
    cross, _ = leanref.decode_semantics(mix_path, "exr")
    out = []
    for f, g, c in zip(lv["f"], lv["g"], cross):
        bx, by = t * f["B.x"] + u * g["B.x"], t * f["B.y"] + u * g["B.y"]
        mxx = t * t * f["M.xx"] + u * u * g["M.xx"] + 2 * t * u * c["C.xx"]
        myy = t * t * f["M.yy"] + u * u * g["M.yy"] + 2 * t * u * c["C.yy"]
        mxy = t * t * f["M.xy"] + u * u * g["M.xy"] + t * u * (c["C.xy"] + c["C.yx"])
        out.append(np.stack([bx, by, mxx, mxy, myy], axis=-1))
    return out


# --------------------------------------------------------------------------
# The lobe alone: finite in float32 for s = 1 .. 1e6, h.z -> 0, indefinite Sigma
# --------------------------------------------------------------------------

LOBE_FS = """#version 330 core
{include}
in vec2 v_uv;
layout(location = 0) out vec4 o0;
layout(location = 1) out vec4 o1;
void main() {{
    vec2 p = gl_FragCoord.xy;
    float s = exp(log(1.0e6) * floor(p.x / 16.0) / 9.0);        // 1 .. 1e6 over ten columns
    float k = floor(p.y / 16.0);                                  // eight covariance cases
    float a = 0.0; float b = 0.0; float c = 0.0;
    if (k == 1.0) {{ a = 1.0e-4; c = 2.0e-4; b = 5.0e-5; }}
    if (k == 2.0) {{ a = 0.3; c = 0.2; b = 0.2449489742783178; }}  // singular (det 0)
    if (k == 3.0) {{ a = 0.01; c = 0.02; b = 0.03; }}              // indefinite
    if (k == 4.0) {{ a = -1.0e-3; c = -2.0e-3; b = 0.0; }}         // negative definite
    if (k == 5.0) {{ a = 4.0; c = 9.0; b = 1.0; }}
    if (k == 6.0) {{ a = 1.0e-8; c = 1.0e-8; b = 0.0; }}
    if (k == 7.0) {{ a = 0.5; c = 0.5; b = -0.4999999; }}
    vec2 B = vec2(0.3, -0.2) * mod(k, 3.0);
    float phi = 6.2831853 * fract(p.x / 16.0);
    float theta = 1.5707963 * (1.0 - pow(0.5, 1.0 + 24.0 * fract(p.y / 16.0)));  // up to h.z ~ 1e-7
    vec3 h = vec3(sin(theta) * cos(phi), sin(theta) * sin(phi), cos(theta));
    mat2 Sigma = mat2(a, b, b, c);
    o0 = vec4(leanbake_lobe_ndf(B, Sigma, h, s), s, k, 0.0);
    o1 = vec4(h, leanbake_lobe_specular(B, Sigma, vec3(h.x, -h.y, h.z), vec3(-h.x, h.y, h.z), s, 0.04));
}}
"""


def test_lobe_is_finite_and_matches_reference_in_float32(bakes, gl):
    doc = manifest.load(bakes["exr-half"])
    vs, _ = gpu.glsl_harness("", [], None, "quad", (1, 1), 1)
    fs = LOBE_FS.format(include=shaders.generate(doc, "glsl330"))
    o0, o1 = gpu.gl_render(gl, vs, fs, {})
    rows, cols = 8 * 16, 10 * 16
    o0, o1 = o0[:rows, :cols], o1[:rows, :cols]
    assert np.all(np.isfinite(o0[..., 0])) and np.all(np.isfinite(o1[..., 3]))
    assert o0[..., 0].min() >= 0 and o1[..., 3].min() >= 0
    cases = np.array([[0, 0, 0], [1e-4, 5e-5, 2e-4], [0.3, 0.2449489742783178, 0.2], [0.01, 0.03, 0.02],
                      [-1e-3, 0, -2e-3], [4, 1, 9], [1e-8, 0, 1e-8], [0.5, -0.4999999, 0.5]])
    k = o0[..., 2].astype(int)
    s = o0[..., 1].astype(np.float64)
    assert s.min() == pytest.approx(1.0) and s.max() == pytest.approx(1e6, rel=1e-5)
    B = np.array([0.3, -0.2]) * np.mod(k, 3)[..., None]
    h = o1[..., :3].astype(np.float64)
    ref = shading.ndf(h, B, cases[k], s)
    assert o0[..., 0][ref == 0].max() == 0
    # D = exp(log D) with log D = -q/(2 h.z^2) - log 2pi - log det(S)/2 - 4 log h.z, each term rounded
    # in float32: the relative error of D is bounded by ~ulp * (sum of the terms' magnitudes)
    S = shading.total_covariance(cases[k], s)
    det = S[..., 0] * S[..., 2] - S[..., 1] ** 2
    hz = shading.normalize(h)[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        log_d = shading.log_ndf(h, B, cases[k], s)
        terms = np.abs(log_d) + np.abs(0.5 * np.log(det)) + 2 * np.abs(4 * np.log(hz)) + 2.0
    got = o0[..., 0].astype(np.float64)
    ok = ref > 1e-30  # float32's normal range ends near 1e-38
    rel = np.abs(got[ok] - ref[ok]) / ref[ok]
    assert np.max(rel / terms[ok]) < 5e-5, np.max(rel / terms[ok])
    assert np.median(rel) < 1e-5
