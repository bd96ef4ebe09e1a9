"""``leanbake preview --gpu``: the preview's four panels shaded on the GPU with the generated GLSL.

The scene is :mod:`leanbake.evaluation.preview`'s: the same camera rays, plane
hits, per-pixel LOD (log2 of the longer screen-space derivative) and light.
The CPU computes that geometry once, in float64, and hands it to the GPU per
pixel as two RGBA32F textures (wrapped texture coordinates, LOD and a
coverage flag; the view direction), so both renderers shade the very same
points.  Everything after that runs on the GPU, through OpenGL on EGL (Mesa
llvmpipe where there is no GPU):

* the textures (EXR-half values, as :func:`~leanbake.evaluation.preview.render`
  uses) are uploaded with every baked mip level, as RGBA16F, never regenerated,
  and sampled with hardware trilinear filtering (``textureLod``) and repeat;
* the LEAN panel calls ``leanbake_ndf_lod`` of the include that
  :func:`leanbake.shaders.generate` writes for these textures;
* the plain and Toksvig panels sample the normal chains and shade their lobes
  with the include's ``leanbake_lobe_ndf``;
* the ground truth renders every sub-sample of the n x n grid as its own pass
  (bilinear level-0 slopes, a Beckmann lobe of variance 1/s), averaged.

Radiance is ``D / (4 l.z v.z) * l.z`` (F = G = 1), as in the numpy preview.
The GPU computes in float32 (and llvmpipe filters in full float), so the
panels agree with the numpy preview to about 1e-3 of the display white (see
``tests/test_preview_gpu.py`` for the measured figure).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading

import numpy as np

from leanbake import shaders
from leanbake.core import pipeline
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.errors import LeanbakeError
from leanbake.evaluation import preview, techniques


class GpuUnavailable(LeanbakeError):
    """No OpenGL device could be created (or the gpu extra is not installed).

    Parameters
    ----------
    message : str
        One line for stderr.
    """


PANEL_CODES = {"plain": 0, "toksvig": 1, "lean": 2, "truth": 3}

#: Seconds a unit of GPU work (opening the device; one technique's timed draws; one preview)
#: may take before leanbake decides the driver hung; ``LEANBAKE_GPU_DEADLINE`` overrides it.
GPU_DEADLINE = 600.0
#: The exit status of a GPU that stopped answering (a failed run, see docs/safety.md).
HUNG_STATUS = 1


def gpu_deadline_seconds() -> float:
    """:data:`GPU_DEADLINE`, or ``LEANBAKE_GPU_DEADLINE`` (finite seconds > 0) when set.

    Returns
    -------
    float
    """
    text = os.environ.get("LEANBAKE_GPU_DEADLINE", "")
    try:
        value = float(text) if text else GPU_DEADLINE
    except ValueError:
        value = math.nan
    if not 0 < value < math.inf:   # also refuses nan and inf (a wait that long overflows)
        raise LeanbakeError(f"LEANBAKE_GPU_DEADLINE={text!r}: expected seconds > 0")
    return value


@contextlib.contextmanager
def gpu_deadline(what: str):
    """Bound a unit of GPU work: past :func:`gpu_deadline_seconds`, one line and exit 1.

    A driver call that never returns (a hung GPU, a lost device) cannot be
    interrupted from Python, so a watchdog thread ends the process: it
    writes ``leanbake: error: WHAT: the GPU did not answer within N s (a hung
    driver?); stopped`` to stderr and exits with :data:`HUNG_STATUS`.  No
    output is staged while GPU work runs (the report and the preview write
    their files afterwards), so nothing is left behind.

    Parameters
    ----------
    what : str
        The work, as the line names it.

    Returns
    -------
    context manager
    """
    seconds = gpu_deadline_seconds()
    done = threading.Event()

    def watch() -> None:
        if not done.wait(seconds):
            os.write(2, f"leanbake: error: {what}: the GPU did not answer within {seconds:g} s "
                        "(a hung driver?); stopped\n".encode())
            os._exit(HUNG_STATUS)

    threading.Thread(target=watch, name="leanbake-gpu-deadline", daemon=True).start()
    try:
        yield
    finally:
        done.set()

FRAGMENT = """
uniform sampler2D geometry;
uniform sampler2D view_dir;
uniform sampler2D normals_plain;
uniform sampler2D normals_toksvig;
uniform sampler2D slopes0;
uniform int panel;
uniform vec3 light;
uniform float s;
out vec4 color;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 g = texelFetch(geometry, p, 0);
    vec3 v = texelFetch(view_dir, p, 0).xyz;
    vec3 l = normalize(light);
    vec3 h = normalize(l + normalize(v));
    float D = 0.0;
    if (panel == 2) {
        D = leanbake_ndf_lod(lean1, lean2, g.xy, g.z, h, s);
    } else if (panel == 0) {
        vec3 n = normalize(textureLod(normals_plain, g.xy, g.z).xyz);
        D = leanbake_lobe_ndf(n.xy / max(n.z, 1.0e-30), mat2(0.0), h, s);
    } else if (panel == 1) {
        vec3 n = textureLod(normals_toksvig, g.xy, g.z).xyz;
        float r = clamp(length(n), 1.0e-12, 1.0);
        vec3 nn = n / r;
        float var = (1.0 - r) / r;
        D = leanbake_lobe_ndf(nn.xy / max(nn.z, 1.0e-30), mat2(var, 0.0, 0.0, var), h, s);
    } else {
        D = leanbake_lobe_ndf(textureLod(slopes0, g.xy, 0.0).xy, mat2(0.0), h, s);
    }
    float radiance = 0.0;
    if (g.w > 0.5 && l.z > 0.0 && v.z > 0.0) {
        radiance = D / (4.0 * normalize(v).z);
    }
    color = vec4(radiance, 0.0, 0.0, 1.0);
}
"""

VERTEX = """#version 330 core
const vec2 corners[3] = vec2[3](vec2(-1.0, -1.0), vec2(3.0, -1.0), vec2(-1.0, 3.0));
void main() { gl_Position = vec4(corners[gl_VertexID], 0.0, 1.0); }
"""


def context(option: str = "--gpu", require: int = 330):
    """A headless OpenGL context on EGL, with PyOpenGL bound to it; GpuUnavailable if none.

    Parameters
    ----------
    option : str
        The command-line option named in the one-line message.
    require : int
        The OpenGL version needed (330: 3.3 core; 450: 4.5, for GLSL 450).

    Returns
    -------
    moderngl.Context
        A standalone context (the caller releases it).
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import moderngl
        from OpenGL import GL  # noqa: F401
    except ImportError as e:
        raise GpuUnavailable(f"{option} needs the gpu extra (pip install 'leanbake[gpu]'): {e}") from None
    with gpu_deadline(f"{option}: opening the EGL device"):
        try:
            return moderngl.create_standalone_context(backend="egl", require=require)
        except Exception as e:
            raise GpuUnavailable(f"{option}: no EGL OpenGL device: {' '.join(str(e).split())}") from None


#: Storage dtype -> (GL internal format, pixel type): the stored values as they are (16-bit
#: integers as normalized formats, sampled as stored / 65535 or / 32767).
GL_FORMATS = {"<f2": ("GL_RGBA16F", "GL_HALF_FLOAT"), "<f4": ("GL_RGBA32F", "GL_FLOAT"),
              "<u2": ("GL_RGBA16", "GL_UNSIGNED_SHORT"), "<i2": ("GL_RGBA16_SNORM", "GL_SHORT")}


def upload(levels: list[np.ndarray], *, mipmapped: bool = True, nearest: bool = False) -> int:
    """A GL texture of (h, w, 4) ``levels``, each its own mip level (none generated).

    Parameters
    ----------
    levels : list of ndarray
        (h, w, 4) float16, float32, uint16 or int16 per level (:data:`GL_FORMATS`), level 0 first.
    mipmapped : bool
        Trilinear minification (else bilinear on level 0).
    nearest : bool
        Nearest filtering for both minification and magnification.

    Returns
    -------
    int
        The GL texture name (bound, wrap REPEAT).
    """
    from OpenGL import GL
    ifmt, typ = (getattr(GL, n) for n in GL_FORMATS[levels[0].dtype.str])
    tex = int(GL.glGenTextures(1))
    GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
    GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
    for k, lv in enumerate(levels):
        h, w = lv.shape[:2]
        GL.glTexImage2D(GL.GL_TEXTURE_2D, k, ifmt, w, h, 0, GL.GL_RGBA, typ, np.ascontiguousarray(lv))
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_BASE_LEVEL, 0)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAX_LEVEL, len(levels) - 1)
    minf = GL.GL_NEAREST if nearest else (GL.GL_LINEAR_MIPMAP_LINEAR if mipmapped else GL.GL_LINEAR)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, minf)
    GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_NEAREST if nearest else GL.GL_LINEAR)
    for wrap in (GL.GL_TEXTURE_WRAP_S, GL.GL_TEXTURE_WRAP_T):
        GL.glTexParameteri(GL.GL_TEXTURE_2D, wrap, GL.GL_REPEAT)
    return tex


def _half_chain(levels: list[np.ndarray]):
    """The EXR-half storage of a float64 chain (what the numpy preview decodes)."""
    return encode_levels(levels, ENCODINGS["half"], keep_decoded=False)


def lean_manifest(name: str, coded: dict, options, encoding: str = "half") -> dict:
    """The manifest facts :func:`leanbake.shaders.generate` needs, for in-memory LEAN textures.

    Parameters
    ----------
    name : str
        The base name.
    coded : dict
        ``lean1``/``lean2`` -> EncodedTexture with their scale and offset.
    options : BakeOptions
        The conventions recorded.
    encoding : str
        The textures' :data:`leanbake.core.encoding.ENCODINGS` name.

    Returns
    -------
    dict
        A minimal manifest (``textures`` with channel semantics, scale, offset).
    """
    textures = [{"role": role, "container": "memory", "encoding": encoding,
                 "channels": [{"semantic": sem, "scale": float(coded[role].scale[k]),
                               "offset": float(coded[role].offset[k])}
                              for k, sem in enumerate(pipeline.LEAN_LAYOUT[role])]}
                for role in ("lean1", "lean2")]
    return {"name": name, "kind": "lean", "conventions": options.conventions(), "textures": textures}


def render(surface: techniques.Surface, s: float, options, width: int = 320, height: int = 200,
           supersample: int = 8) -> dict[str, np.ndarray]:
    """The preview's panels, shaded on the GPU.

    Parameters
    ----------
    surface : leanbake.evaluation.techniques.Surface
        What is shaded (level-0 slopes).
    s : float
        Blinn-Phong exponent.
    options : leanbake.options.BakeOptions
        The bake options of the panels' textures (baked roughness is ignored).
    width, height : int
        Panel size in pixels.
    supersample : int
        The ground truth's n x n sub-samples per pixel.

    Returns
    -------
    dict
        As :func:`leanbake.evaluation.preview.render`: ``plain``, ``toksvig``,
        ``lean``, ``truth`` -> (height, width) float64 radiance per unit
        irradiance, ``ground`` -> (height, width) bool. GpuUnavailable (one
        line) without an EGL device or the gpu extra.
    """
    ctx = context()
    with gpu_deadline("preview --gpu"):
        return _render(ctx, surface, s, options, width, height, supersample)


def _render(ctx, surface, s, options, width, height, supersample) -> dict[str, np.ndarray]:
    from OpenGL import GL
    opt = options.replace(bake_roughness=None)
    textures = {}
    coded = {role: _half_chain(levels) for role, levels in techniques.BY_NAME["lean"].bake(surface, opt).items()}
    for role, c in coded.items():
        textures[role] = upload(c.stored)
    for key in ("plain", "toksvig"):
        (chain,) = techniques.BY_NAME[key].bake(surface, opt).values()
        textures[f"normals_{key}"] = upload(_half_chain(chain).stored)
    b = surface.b.astype(np.float32)
    textures["slopes0"] = upload([np.concatenate([b, np.zeros_like(b)], axis=-1)], mipmapped=False)
    include = shaders.generate(lean_manifest(surface.name, coded, opt), "glsl330")
    prog = ctx.program(vertex_shader=VERTEX, fragment_shader="#version 330 core\nuniform sampler2D lean1;\n"
                       "uniform sampler2D lean2;\n" + include + FRAGMENT)
    target = ctx.texture((width, height), 4, dtype="f4")
    fbo = ctx.framebuffer(color_attachments=[target])
    vao = ctx.vertex_array(prog, [])
    light = preview.light_direction(width, height)
    prog["light"].value = tuple(float(x) for x in light)
    prog["s"].value = float(s)

    def draw(panel: str, jitter=(0.5, 0.5)) -> np.ndarray:
        rays = preview.camera_rays(width, height, jitter)
        col, row = preview.plane_hit(rays)
        ground = np.isfinite(col)
        if panel == "truth":  # level-0 slopes: no LOD
            lod = np.zeros((height, width))
        else:
            lod = preview.level_of_detail(np.where(ground, col, 0.0), np.where(ground, row, 0.0))
        w0, h0 = surface.size
        geom = np.stack([np.where(ground, np.mod(col / w0, 1.0), 0.0), np.where(ground, np.mod(row / h0, 1.0), 0.0),
                         np.where(ground, lod, 0.0), ground.astype(float)], axis=-1).astype(np.float32)
        view = np.concatenate([-rays, np.zeros((height, width, 1))], axis=-1).astype(np.float32)
        units = {"geometry": upload([geom], mipmapped=False, nearest=True),
                 "view_dir": upload([view], mipmapped=False, nearest=True), **textures}
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        prog["panel"].value = PANEL_CODES[panel]
        for unit, (name, tex) in enumerate(units.items()):
            if name in prog:
                prog[name].value = unit
            GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
            GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
        vao.render(vertices=3)
        out = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32).reshape(height, width, 4)[..., 0]
        GL.glDeleteTextures(2, [units["geometry"], units["view_dir"]])
        return out.astype(np.float64), ground

    images = {}
    for key in ("plain", "toksvig", "lean"):
        images[key], images["ground"] = draw(key)
    offsets = preview.subsample_offsets(supersample)
    sums = np.zeros((preview.TRUTH_SUBSETS, height, width))
    for k, jitter in enumerate(offsets):
        sums[k % preview.TRUTH_SUBSETS] += draw("truth", jitter)[0]
    images["truth"], images["truth_var"] = preview.truth_from_subsets(sums, len(offsets))
    GL.glDeleteTextures(len(textures), list(textures.values()))
    for r in (vao, fbo, target, prog):
        r.release()
    ctx.release()
    return images
