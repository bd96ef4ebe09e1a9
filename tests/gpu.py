"""Real GPU pipelines for the shader tests: OpenGL through EGL and Vulkan through wgpu.

Here (no GPU) these are Mesa's llvmpipe and lavapipe; on a machine with a GPU
they are its drivers.  Where a device or a tool is missing, :func:`unavailable`
skips with the reason, or fails when ``LEANBAKE_REQUIRE_GPU=1`` (set by
``.ci/run``), so CI never passes a GPU test it did not run.

Textures are uploaded from the baked files as stored, every level as its own
mip level (nothing is regenerated): unorm16 as GL_RGBA16, snorm16 as
GL_RGBA16_SNORM, half as GL_RGBA16F, float as GL_RGBA32F (and the matching
WebGPU formats).  The scenes write, per pixel, the shaded value and the exact
inputs the shader used (uv, lod, h), as float32, so the numpy reference
evaluates the same points.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess

import numpy as np
import pytest

REQUIRE = os.environ.get("LEANBAKE_REQUIRE_GPU") == "1"
SIZE = (160, 128)          # framebuffer width, height
MEASURED: dict[str, dict] = {}  # label -> worst errors, printed at the end of the run
SHININESS = 300.0
F0 = 0.04
LIGHT = (0.3, -0.2, 1.0)
#: The plane scene's light: near the mirror direction of the view rays, so the highlight is in view.
PLANE_LIGHT = (0.0, 0.85, 0.5)
#: The plane scene: texture repeats per world unit, camera height and pitch.
PLANE_UV_PER_UNIT = 0.35
CAMERA = (0.0, -1.0, 1.2)
PITCH_DEG = 30.0
FOV_DEG = 60.0


def unavailable(reason: str):
    """Skip (locally) or fail (CI: LEANBAKE_REQUIRE_GPU=1) a test that cannot reach a GPU, a tool or an extra."""
    if REQUIRE:
        pytest.fail(f"LEANBAKE_REQUIRE_GPU=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        unavailable(f"{name} is not installed (Debian: glslang-tools, spirv-tools)")
    return path


# --------------------------------------------------------------------------
# Compilers
# --------------------------------------------------------------------------

def compile_spirv(source: str, stage: str, tmp_path, *, target: str, hlsl: bool = False) -> None:
    """Compile with glslangValidator to SPIR-V (``target`` opengl or vulkan) and run spirv-val."""
    glslang, spirv_val = tool("glslangValidator"), tool("spirv-val")
    src = tmp_path / f"shader.{'hlsl' if hlsl else stage}"
    src.write_text(source)
    spv = tmp_path / "shader.spv"
    cmd = [glslang, "--auto-map-bindings", "--auto-map-locations", "-o", str(spv)]
    cmd += ["-G"] if target == "opengl" else ["-V"]
    if hlsl:
        cmd += ["-D", "-S", stage, "-e", "main"]
    p = subprocess.run([*cmd, str(src)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"glslang failed:\n{p.stdout}\n{p.stderr}\n{_numbered(source)}"
    env = "opengl4.5" if target == "opengl" else "vulkan1.1"
    p = subprocess.run([spirv_val, "--target-env", env, str(spv)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"spirv-val failed:\n{p.stdout}\n{p.stderr}"


def _numbered(source: str) -> str:
    return "\n".join(f"{i + 1:4d} {line}" for i, line in enumerate(source.splitlines()))


# --------------------------------------------------------------------------
# Devices
# --------------------------------------------------------------------------

def gl_context():
    """A moderngl context on EGL (headless), with PyOpenGL bound to it."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import moderngl
        from OpenGL import GL  # noqa: F401
    except ImportError as e:
        unavailable(f"the gpu extra is not installed ({e})")
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:  # no EGL display / driver
        unavailable(f"no EGL OpenGL device: {' '.join(str(e).split())}")


def wgpu_device(features=("float32-filterable", "texture-format16bit-norm")):
    """A wgpu device (Vulkan lavapipe here) with the features the encodings need."""
    os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
    # Vulkan only: wgpu's GL backend would make its own EGL context current over moderngl's
    os.environ.setdefault("WGPU_BACKEND_TYPE", "Vulkan")
    try:
        import wgpu
    except ImportError as e:
        unavailable(f"the gpu extra is not installed ({e})")
    try:
        adapter = wgpu.gpu.request_adapter_sync(power_preference="high-performance")
    except Exception as e:
        unavailable(f"no wgpu adapter: {' '.join(str(e).split())}")
    if adapter is None:
        unavailable("no wgpu adapter (install mesa-vulkan-drivers libvulkan1)")
    missing = [f for f in features if f not in adapter.features]
    if missing:
        unavailable(f"the wgpu adapter lacks {', '.join(missing)}")
    return adapter.request_device_sync(required_features=list(features))


# --------------------------------------------------------------------------
# The scenes
# --------------------------------------------------------------------------

def plane_matrix() -> np.ndarray:
    """World -> clip (4x4, row-major, acting on column vectors) of the plane scene's camera."""
    pitch = math.radians(PITCH_DEG)
    fwd = np.array([0.0, math.cos(pitch), -math.sin(pitch)])
    right = np.array([1.0, 0.0, 0.0])
    up = np.cross(right, fwd)
    eye = np.array(CAMERA)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -fwd
    view[:3, 3] = -view[:3, :3] @ eye
    f = 1.0 / math.tan(math.radians(FOV_DEG) / 2)
    near, far = 0.05, 100.0
    aspect = SIZE[0] / SIZE[1]
    proj = np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])
    return proj @ view


#: Plane corners (world x, y at z = 0), two triangles.
PLANE = [(-8.0, -0.5), (8.0, -0.5), (8.0, 40.0), (-8.0, -0.5), (8.0, 40.0), (-8.0, 40.0)]
QUAD = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]


def _lit(x: float) -> str:
    return repr(float(x)) if "." in repr(float(x)) or "e" in repr(float(x)) else repr(float(x)) + ".0"


def _vec(v) -> str:
    return ", ".join(_lit(x) for x in v)


def glsl_harness(include: str, samplers: list[str], weights: tuple[float, float] | None, scene: str,
                 base_size: tuple[int, int], levels: int, version: str = "330") -> tuple[str, str]:
    """(vertex, fragment) GLSL for ``scene`` (quad or plane) around a generated include.

    Outputs: o0 = (D from leanbake_ndf_lod, uv, lod); o1 = (h, leanbake_specular_lod).
    """
    mat = plane_matrix()
    corners = PLANE if scene == "plane" else QUAD
    vs = "\n".join([
        f"#version {version}{' core' if version == '330' else ''}",
        f"const vec2 corners[6] = vec2[6]({', '.join(f'vec2({_vec(c)})' for c in corners)});",
        # GLSL matrices are column-major: pass the transpose of the row-major matrix
        f"const mat4 world_to_clip = mat4({_vec(mat.T.ravel())});",
        "layout(location = 0) out vec2 v_uv;" if version == "450" else "out vec2 v_uv;",
        "void main() {",
        "    vec2 c = corners[gl_VertexID];" if version == "330" else "    vec2 c = corners[gl_VertexIndex];",
        ("    gl_Position = world_to_clip * vec4(c, 0.0, 1.0);\n"
         f"    v_uv = c * {_lit(PLANE_UV_PER_UNIT)};") if scene == "plane" else
        "    gl_Position = vec4(c, 0.0, 1.0);\n    v_uv = c;",
        "}", ""])
    if version == "450":
        decl = [f"layout(binding = {i}) uniform sampler2D {n};" for i, n in enumerate(samplers)]
        io = ["layout(location = 0) in vec2 v_uv;", "layout(location = 0) out vec4 o0;",
              "layout(location = 1) out vec4 o1;"]
    else:
        decl = [f"uniform sampler2D {n};" for n in samplers]
        io = ["in vec2 v_uv;", "layout(location = 0) out vec4 o0;", "layout(location = 1) out vec4 o1;"]
    args = ", ".join(samplers + ([_lit(weights[0]), _lit(weights[1])] if weights else []))
    fs = "\n".join([f"#version {version}{' core' if version == '330' else ''}", *decl, include, *io,
                    FRAGMENT_BODY_GLSL.format(
                        scene=1 if scene == "plane" else 0, w=_lit(base_size[0]), h=_lit(base_size[1]),
                        lod=_quad_lod(scene, levels, "gl_FragCoord.xy"), uvscale=_lit(_uv_scale(scene)),
                        light=_vec(PLANE_LIGHT if scene == "plane" else LIGHT), s=_lit(SHININESS), f0=_lit(F0),
                        cam=_vec(CAMERA), per=_lit(PLANE_UV_PER_UNIT),
                        ndf=_calls(scene, args)[0], spec=_calls(scene, args)[1])])
    return vs, fs


#: The magnified scene: uv spans 2 * 0.2 of the texture over the framebuffer's width, so a
#: 64-texel level 0 gives 0.16 texels per pixel: LOD < 0, magnification, level 0 bilinear.
MAGNIFIED_UV_SCALE = 0.2


def _uv_scale(scene: str) -> float:
    return MAGNIFIED_UV_SCALE if scene == "magnified" else 1.37


def _quad_lod(scene: str, levels: int, frag: str) -> str:
    """The LOD expression of a quad: random fractional LODs, or -1 (a marker) when magnified."""
    if scene == "magnified":
        return "-1.0"
    return f"-0.6 + {_lit(levels + 0.6)} * lb_hash({frag})"


def _calls(scene: str, args: str) -> tuple[str, str]:
    """The D and BRDF calls: implicit LOD (leanbake_ndf, leanbake_specular) when magnified, else _lod."""
    s, f0 = _lit(SHININESS), _lit(F0)
    if scene == "magnified":
        return f"leanbake_ndf({args}, uv, h, {s})", f"leanbake_specular({args}, uv, l, v, {s}, {f0})"
    return f"leanbake_ndf_lod({args}, uv, lod, h, {s})", f"leanbake_specular_lod({args}, uv, lod, l, v, {s}, {f0})"


FRAGMENT_BODY_GLSL = """
float lb_hash(vec2 p) {{ return fract(sin(dot(p, vec2(12.9898, 78.233))) * 43758.5453); }}
void main() {{
    vec2 tex_size = vec2({w}, {h});
    vec2 uv;
    float lod;
    vec3 h;
    vec3 v;
    vec3 l = normalize(vec3({light}));
    if ({scene} == 1) {{
        uv = v_uv;
        vec2 t = uv * tex_size;
        lod = log2(max(length(dFdx(t)), length(dFdy(t)))) + 0.3;
        vec3 p = vec3(uv / {per}, 0.0);
        v = normalize(vec3({cam}) - p);
        h = normalize(l + v);
    }} else {{
        uv = v_uv * {uvscale} + vec2(0.113, 0.271);
        lod = {lod};
        vec2 slope = 0.9 * (vec2(lb_hash(gl_FragCoord.yx + 3.1), lb_hash(gl_FragCoord.xy + 7.7)) - 0.5);
        h = normalize(vec3(slope, 1.0));
        if (lb_hash(gl_FragCoord.xy + 1.9) < 0.03) {{ h.z = -h.z; }}
        v = 2.0 * dot(l, h) * h - l;
    }}
    o0 = vec4({ndf}, uv, lod);
    o1 = vec4(h, {spec});
}}
"""


def wgsl_harness(include: str, samplers: list[str], weights: tuple[float, float] | None, scene: str,
                 base_size: tuple[int, int], levels: int) -> str:
    """One WGSL module (vs_main, fs_main) for ``scene``; bindings 0..n-1 textures, n the sampler."""
    mat = plane_matrix()
    corners = PLANE if scene == "plane" else QUAD
    decl = [f"@group(0) @binding({i}) var {n}: texture_2d<f32>;" for i, n in enumerate(samplers)]
    decl.append(f"@group(0) @binding({len(samplers)}) var lean_sampler_binding: sampler;")
    args = ", ".join(samplers + ["lean_sampler_binding"]
                     + ([_lit(weights[0]), _lit(weights[1])] if weights else []))
    cols = ", ".join(f"vec4<f32>({_vec(mat[:, j])})" for j in range(4))
    pos = ("    out.pos = world_to_clip * vec4<f32>(c, 0.0, 1.0);\n"
           f"    out.uv = c * {_lit(PLANE_UV_PER_UNIT)};") if scene == "plane" else \
        "    out.pos = vec4<f32>(c, 0.0, 1.0);\n    out.uv = c;"
    return "\n".join([include, *decl, f"""
struct VOut {{ @builtin(position) pos: vec4<f32>, @location(0) uv: vec2<f32>, }};
struct FOut {{ @location(0) o0: vec4<f32>, @location(1) o1: vec4<f32>, }};
const corners = array<vec2<f32>, 6>({', '.join(f'vec2<f32>({_vec(c)})' for c in corners)});
const world_to_clip = mat4x4<f32>({cols});

@vertex
fn vs_main(@builtin(vertex_index) i: u32) -> VOut {{
    var out: VOut;
    let c = corners[i];
{pos}
    return out;
}}

fn lb_hash(p: vec2<f32>) -> f32 {{ return fract(sin(dot(p, vec2<f32>(12.9898, 78.233))) * 43758.5453); }}

@fragment
fn fs_main(in: VOut) -> FOut {{
    let tex_size = vec2<f32>({_lit(base_size[0])}, {_lit(base_size[1])});
    let l = normalize(vec3<f32>({_vec(PLANE_LIGHT if scene == "plane" else LIGHT)}));
    var uv: vec2<f32>;
    var lod: f32;
    var h: vec3<f32>;
    var v: vec3<f32>;
    let t = in.uv * tex_size;
    let rho = max(length(dpdx(t)), length(dpdy(t)));
    if ({1 if scene == "plane" else 0} == 1) {{
        uv = in.uv;
        lod = log2(rho) + 0.3;
        let p = vec3<f32>(uv / {_lit(PLANE_UV_PER_UNIT)}, 0.0);
        v = normalize(vec3<f32>({_vec(CAMERA)}) - p);
        h = normalize(l + v);
    }} else {{
        uv = in.uv * {_lit(_uv_scale(scene))} + vec2<f32>(0.113, 0.271);
        lod = {_quad_lod(scene, levels, "in.pos.xy")};
        let slope = 0.9 * (vec2<f32>(lb_hash(in.pos.yx + 3.1), lb_hash(in.pos.xy + 7.7)) - 0.5);
        h = normalize(vec3<f32>(slope, 1.0));
        if (lb_hash(in.pos.xy + 1.9) < 0.03) {{ h.z = -h.z; }}
        v = 2.0 * dot(l, h) * h - l;
    }}
    var o: FOut;
    o.o0 = vec4<f32>({_calls(scene, args)[0]}, uv, lod);
    o.o1 = vec4<f32>(h, {_calls(scene, args)[1]});
    return o;
}}
"""])


# --------------------------------------------------------------------------
# OpenGL
# --------------------------------------------------------------------------

def gl_formats():
    from OpenGL import GL
    return {"unorm16": (GL.GL_RGBA16, GL.GL_UNSIGNED_SHORT, np.uint16),
            "snorm16": (GL.GL_RGBA16_SNORM, GL.GL_SHORT, np.int16),
            "half": (GL.GL_RGBA16F, GL.GL_HALF_FLOAT, np.float16),
            "float": (GL.GL_RGBA32F, GL.GL_FLOAT, np.float32)}


def gl_upload(levels: list[np.ndarray], encoding: str) -> int:
    """A GL texture with ``levels`` as its mip levels (as stored; no mipmap generation)."""
    from OpenGL import GL
    ifmt, typ, dtype = gl_formats()[encoding]
    tex = int(GL.glGenTextures(1))
    GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    for k, lv in enumerate(levels):
        h, w = lv.shape[:2]
        GL.glTexImage2D(GL.GL_TEXTURE_2D, k, ifmt, w, h, 0, GL.GL_RGBA, typ,
                        np.ascontiguousarray(lv, dtype=dtype))
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_BASE_LEVEL, 0)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAX_LEVEL, len(levels) - 1)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR_MIPMAP_LINEAR)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_S, GL.GL_REPEAT)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_T, GL.GL_REPEAT)
    err = GL.glGetError()
    assert err == GL.GL_NO_ERROR, f"GL error {err:#x} uploading {encoding}"
    return tex


def gl_read_level(tex: int, level: int) -> np.ndarray:
    """What the GL stores in mip ``level`` of ``tex``, as float32 (h, w, 4)."""
    from OpenGL import GL
    GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
    w = GL.glGetTexLevelParameteriv(GL.GL_TEXTURE_2D, level, GL.GL_TEXTURE_WIDTH)
    h = GL.glGetTexLevelParameteriv(GL.GL_TEXTURE_2D, level, GL.GL_TEXTURE_HEIGHT)
    GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
    data = GL.glGetTexImage(GL.GL_TEXTURE_2D, level, GL.GL_RGBA, GL.GL_FLOAT)
    return np.frombuffer(data, np.float32).reshape(int(h), int(w), 4)


_FBOS: dict = {}


def gl_render(ctx, vs: str, fs: str, textures: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Draw six vertices of ``vs``/``fs`` into two RGBA32F targets; returns (o0, o1), (H, W, 4) each.

    ``textures``: sampler uniform name -> GL texture, bound to units in this order.
    """
    from OpenGL import GL
    prog = ctx.program(vertex_shader=vs, fragment_shader=fs)
    if ctx not in _FBOS:  # one framebuffer per context (moderngl rebinds the last one it used)
        _FBOS[ctx] = ctx.framebuffer(color_attachments=[ctx.texture(SIZE, 4, dtype="f4") for _ in range(2)])
    fbo = _FBOS[ctx]
    vao = ctx.vertex_array(prog, [])
    fbo.use()
    fbo.clear(0.0, 0.0, 0.0, 0.0)
    for unit, (name, tex) in enumerate(textures.items()):
        assert name in prog, f"sampler {name} is not used by the shader"
        prog[name].value = unit
        GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
        GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
    vao.render(vertices=6)
    ctx.finish()
    out = [np.frombuffer(fbo.read(components=4, attachment=i, dtype="f4"), np.float32)
           .reshape(SIZE[1], SIZE[0], 4).copy() for i in range(2)]
    vao.release()
    prog.release()
    return out[0], out[1]


# --------------------------------------------------------------------------
# wgpu
# --------------------------------------------------------------------------

WGPU_FORMATS = {"unorm16": "rgba16unorm", "snorm16": "rgba16snorm", "half": "rgba16float", "float": "rgba32float"}


def wgpu_upload(device, levels: list[np.ndarray], encoding: str):
    """A wgpu texture with ``levels`` as its mip levels, written level by level as stored."""
    import wgpu
    h0, w0 = levels[0].shape[:2]
    tex = device.create_texture(size=(w0, h0, 1), format=WGPU_FORMATS[encoding], mip_level_count=len(levels),
                                usage=wgpu.TextureUsage.TEXTURE_BINDING | wgpu.TextureUsage.COPY_DST)
    for k, lv in enumerate(levels):
        h, w = lv.shape[:2]
        data = np.ascontiguousarray(lv)
        device.queue.write_texture({"texture": tex, "mip_level": k, "origin": (0, 0, 0)}, data,
                                   {"offset": 0, "bytes_per_row": w * data.itemsize * 4, "rows_per_image": h},
                                   (w, h, 1))
    return tex


def wgpu_render(device, module_source: str, textures: list) -> tuple[np.ndarray, np.ndarray]:
    """Draw the harness module into two rgba32float targets; returns (o0, o1) like :func:`gl_render`."""
    import wgpu
    module = device.create_shader_module(code=module_source)
    w, h = SIZE
    targets = [device.create_texture(size=(w, h, 1), format="rgba32float",
                                     usage=wgpu.TextureUsage.RENDER_ATTACHMENT | wgpu.TextureUsage.COPY_SRC)
               for _ in range(2)]
    sampler = device.create_sampler(address_mode_u="repeat", address_mode_v="repeat", mag_filter="linear",
                                    min_filter="linear", mipmap_filter="linear")
    pipeline = device.create_render_pipeline(
        layout="auto",
        vertex={"module": module, "entry_point": "vs_main"},
        primitive={"topology": "triangle-list"},
        fragment={"module": module, "entry_point": "fs_main",
                  "targets": [{"format": "rgba32float"}, {"format": "rgba32float"}]})
    entries = [{"binding": i, "resource": t.create_view()} for i, t in enumerate(textures)]
    entries.append({"binding": len(textures), "resource": sampler})
    bind = device.create_bind_group(layout=pipeline.get_bind_group_layout(0), entries=entries)
    enc = device.create_command_encoder()
    rp = enc.begin_render_pass(color_attachments=[
        {"view": t.create_view(), "load_op": "clear", "store_op": "store", "clear_value": (0, 0, 0, 0)}
        for t in targets])
    rp.set_pipeline(pipeline)
    rp.set_bind_group(0, bind)
    rp.draw(6)
    rp.end()
    device.queue.submit([enc.finish()])
    out = []
    for t in targets:
        data = device.queue.read_texture({"texture": t, "mip_level": 0, "origin": (0, 0, 0)},
                                         {"offset": 0, "bytes_per_row": w * 16, "rows_per_image": h}, (w, h, 1))
        out.append(np.frombuffer(data, np.float32).reshape(h, w, 4).copy())
    return out[0], out[1]


# --------------------------------------------------------------------------
# The numpy side: trilinear filtering written out here, independently
# --------------------------------------------------------------------------

def bilinear_wrap(level: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """GL_LINEAR with GL_REPEAT at normalized ``uv`` (P, 2) from (h, w, C) ``level``: (P, C)."""
    h, w = level.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = uv[:, 1] * h - 0.5
    i0, j0 = np.floor(x), np.floor(y)
    a, b = (x - i0)[:, None], (y - j0)[:, None]
    i0, j0 = i0.astype(np.int64), j0.astype(np.int64)
    i1, j1 = np.mod(i0 + 1, w), np.mod(j0 + 1, h)
    i0, j0 = np.mod(i0, w), np.mod(j0, h)
    return ((1 - a) * (1 - b) * level[j0, i0] + a * (1 - b) * level[j0, i1]
            + (1 - a) * b * level[j1, i0] + a * b * level[j1, i1])


def trilinear_wrap(levels: list[np.ndarray], uv: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """GL_LINEAR_MIPMAP_LINEAR at explicit ``lod`` (P,), clamped to [0, levels - 1]: (P, C).

    lod <= 0 is magnification: GL_LINEAR in level 0.
    """
    lod = np.clip(lod, 0.0, len(levels) - 1)
    d0 = np.floor(lod).astype(np.int64)
    frac = (lod - d0)[:, None]
    out = np.zeros((len(uv), levels[0].shape[2]))
    for d in np.unique(d0):
        m = d0 == d
        lo = bilinear_wrap(levels[d], uv[m])
        hi = bilinear_wrap(levels[min(d + 1, len(levels) - 1)], uv[m])
        out[m] = (1 - frac[m]) * lo + frac[m] * hi
    return out


def worst_relative_error(gpu: np.ndarray, ref: np.ndarray, floor: float = 1e-3) -> tuple[float, int]:
    """Largest |gpu - ref| / ref where ref > floor * max(ref), and how many values were compared."""
    mask = ref > floor * ref.max()
    return float(np.max(np.abs(gpu[mask] - ref[mask]) / ref[mask])), int(mask.sum())
