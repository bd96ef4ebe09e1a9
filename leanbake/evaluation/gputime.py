"""GPU run time of the real shaders: GL timer queries (ARB_timer_query) on an EGL device.

For each technique and encoding, the fragment shader that
:mod:`leanbake.evaluation.costs` compiles to count its instructions (LEAN and
per-frame generation: the shader :func:`leanbake.shaders.generate` writes
for the textures, with their decode constants) shades every pixel of a
``width`` x ``height`` viewport once (one full-screen triangle, no overdraw),
sampling the technique's textures as the encoding stores them (every baked mip
level uploaded, 16-bit integers as normalized formats, trilinear, repeat).
The texture coordinates step :data:`TEXELS_PER_PIXEL` base texels per pixel
on each axis (LOD 1.3: every sample is trilinear, whatever the viewport), the
half-vector sweeps +-0.2 in slope over the viewport.  After :data:`WARMUP`
draws, each of ``repeats`` draws is timed on the device:

* ``time_elapsed``: a GL_TIME_ELAPSED query around the draw (a GPU);
* ``timestamps``: a GL_TIMESTAMP query (``glQueryCounter``) before the draw,
  flushed so that it runs on its own, and one after it.  Used on software
  rasterizers (llvmpipe): llvmpipe bins a query into every 64 x 64 tile and each
  thread keeps the start and end of its last tile only, so its GL_TIME_ELAPSED
  measures the last tiles of the draw, not the draw (Mesa ``lp_rast.c``,
  ``lp_rast_begin_query``), while its timestamp is the end of the last tile.

Times are given as ms per megapixel (= ns per pixel): median, quartiles and
IQR (:func:`leanbake.evaluation.timing.median_iqr`), with the renderer string.

:func:`open_device` decides whether to time (``--gpu-timing auto|on|off``):
``auto`` times only on a device that is not a CPU rasterizer and otherwise
says why in the report; ``on`` times on whatever EGL device there is and
fails in one line without one or without timer queries; ``off`` does not time.
"""

from __future__ import annotations

import numpy as np

from leanbake import shaders
from leanbake.core import precision
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.errors import BadInput, LeanbakeError
from leanbake.evaluation import costs, preview_gpu
from leanbake.evaluation.techniques import Surface, Technique
from leanbake.evaluation.timing import crop_surface, median_iqr
from leanbake.options import BakeOptions

MODES = ("auto", "on", "off")
#: Renderer-string names of CPU rasterizers (lower case): their times are not a GPU's.
CPU_RASTERIZERS = ("llvmpipe", "softpipe", "lavapipe", "swrast", "software rasterizer")
#: The report's default viewport, pixels (width, height).
VIEWPORT = (1024, 1024)
#: Timed draws per technique and encoding, at least.
MIN_REPEATS = 7
#: Untimed draws first (shader compilation, caches, clocks).
WARMUP = 2
#: Base texels per pixel along each axis of the timed draw (LOD log2(2.5) = 1.3).
TEXELS_PER_PIXEL = 2.5

VERTEX = """#version 450
layout(location = 0) out vec2 uv;
layout(location = 1) out vec3 h_in;
uniform vec2 uv_span;
const vec2 corners[3] = vec2[3](vec2(-1.0, -1.0), vec2(3.0, -1.0), vec2(-1.0, 3.0));
void main() {
    vec2 c = corners[gl_VertexID];
    gl_Position = vec4(c, 0.0, 1.0);
    vec2 p = 0.5 * c + 0.5;   // 0..1 over the viewport
    uv = p * uv_span + vec2(0.013, 0.027);
    h_in = vec3(0.4 * (p - 0.5), 1.0);
}
"""


def cpu_rasterizer(renderer: str) -> str | None:
    """The CPU rasterizer named in a GL renderer string, or None for a GPU.

    Parameters
    ----------
    renderer : str
        ``GL_RENDERER``, e.g. ``llvmpipe (LLVM 15.0.6, 256 bits)``.

    Returns
    -------
    str or None
        ``llvmpipe``, ``softpipe``, ... or None.
    """
    low = renderer.lower()
    return next((name for name in CPU_RASTERIZERS if name in low), None)


def _timer_problem(ctx) -> str | None:
    """Why ``ctx`` cannot time draws with timer queries, or None when it can."""
    from OpenGL import GL
    if ctx.version_code < 330 and "GL_ARB_timer_query" not in ctx.extensions:
        return f"OpenGL {ctx.version_code / 100:.1f} without GL_ARB_timer_query: no timer queries"
    for target, name in ((GL.GL_TIME_ELAPSED, "GL_TIME_ELAPSED"), (GL.GL_TIMESTAMP, "GL_TIMESTAMP")):
        if int(GL.glGetQueryiv(target, GL.GL_QUERY_COUNTER_BITS)) <= 0:
            return f"{name} queries have no counter bits: no timer queries"
    return None


def open_device(mode: str) -> tuple[dict, object | None]:
    """Decide whether the report times the shaders on the GPU, and open the device if so.

    Parameters
    ----------
    mode : str
        ``auto`` (time on a device that is not a CPU rasterizer, else record
        why not), ``on`` (time on any EGL device; LeanbakeError, one line,
        without one or without timer queries) or ``off``.

    Returns
    -------
    record : dict
        For the report: ``mode``, ``timed`` (bool), ``reason`` (why not
        timed, else None), ``renderer``, ``vendor``, ``version`` (GL strings or
        None), ``cpu_rasterizer`` (its name or None), ``method``
        (``time_elapsed``, ``timestamps`` or None) and ``note``.
    ctx : moderngl.Context or None
        The open OpenGL 4.5 context when ``timed`` (the caller releases it).
    """
    if mode not in MODES:
        raise BadInput(f"--gpu-timing {mode!r}: expected one of {', '.join(MODES)}")
    rec = {"mode": mode, "timed": False, "reason": None, "renderer": None, "vendor": None, "version": None,
           "cpu_rasterizer": None, "method": None, "note": None}
    if mode == "off":
        rec["reason"] = "not requested (--gpu-timing off)"
        return rec, None
    try:
        ctx = preview_gpu.context("--gpu-timing", require=450)
    except preview_gpu.GpuUnavailable as e:
        why = str(e).removeprefix("--gpu-timing: ").removeprefix("--gpu-timing ")
        if mode == "on":
            raise preview_gpu.GpuUnavailable(f"--gpu-timing on: {why}") from None
        rec["reason"] = why
        return rec, None
    info = ctx.info
    rec.update(renderer=info.get("GL_RENDERER", ""), vendor=info.get("GL_VENDOR", ""),
               version=info.get("GL_VERSION", ""))
    cpu = cpu_rasterizer(rec["renderer"])
    rec["cpu_rasterizer"] = cpu
    problem = _timer_problem(ctx)
    if problem is None and cpu and mode == "auto":
        problem = (f"{cpu} is a CPU rasterizer (EGL renderer {rec['renderer']}): its times are not a "
                   "GPU's; --gpu-timing on times it anyway")
    if problem is not None:
        ctx.release()
        if mode == "on":
            raise LeanbakeError(f"--gpu-timing on: {rec['renderer']}: {problem}")
        rec["reason"] = problem
        return rec, None
    rec["timed"] = True
    rec["method"] = "timestamps" if cpu else "time_elapsed"
    if cpu:
        rec["note"] = (f"{cpu} is a CPU rasterizer: these are its times on this machine's CPU, not a GPU's; "
                       "timed with a GL_TIMESTAMP pair (its GL_TIME_ELAPSED covers only the last tiles)")
    return rec, ctx


def fragment_source(tech: Technique, coded: dict, encoding: str, surface: Surface,
                    options: BakeOptions) -> str:
    """The GLSL 450 fragment shader timed for ``tech`` in ``encoding`` (module doc).

    Parameters
    ----------
    tech : Technique
        The technique.
    coded : dict
        Role -> EncodedTexture of ``roles`` in ``encoding``.
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.
    surface : Surface
        Where the textures come from (its name).
    options : BakeOptions
        The conventions recorded in the generated shader's manifest.

    Returns
    -------
    str
        GLSL 450 source (``uv``, ``h_in`` in; samplers at bindings 0..; ``Params`` at 5).
    """
    if tech.name in costs.GENERATED:
        manifest = preview_gpu.lean_manifest(surface.name, coded, options, encoding)
        return costs.lean_fragment(shaders.generate(manifest, "glsl450"))
    src = costs.shader_source(tech.name)
    if not ENCODINGS[encoding].is_float:
        src = src.replace("#version 450\n", "#version 450\n#define UNORM\n", 1)
    return src


class TimedDraw:
    """One technique's real fragment shader over a ``width`` x ``height`` viewport, ready to time.

    Parameters
    ----------
    ctx : moderngl.Context
        From :func:`open_device` (OpenGL 4.5).
    tech : Technique
        The technique.
    surface : Surface
        Its textures are baked from a crop of at most 256 x 256 texels.
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.
    width, height : int
        Viewport, pixels.
    shininess : float
        Blinn-Phong exponent.
    """

    def __init__(self, ctx, tech: Technique, surface: Surface, encoding: str, width: int, height: int,
                 shininess: float = precision.DEFAULT_SHININESS):
        from OpenGL import GL
        self.ctx, self.width, self.height = ctx, int(width), int(height)
        opt = BakeOptions()
        crop = crop_surface(surface)
        roles = tech.bake(crop, opt)
        coded = {role: encode_levels(levels, ENCODINGS[encoding], keep_decoded=False)
                 for role, levels in roles.items()}
        source = fragment_source(tech, coded, encoding, crop, opt)
        try:
            self.prog = ctx.program(vertex_shader=VERTEX, fragment_shader=source)
        except Exception as e:
            raise LeanbakeError(f"GPU timing: the {tech.name} shader ({encoding}) does not build on "
                                f"{ctx.info.get('GL_RENDERER', '?')}: {' '.join(str(e).split())[:300]}") from None
        self.textures = [preview_gpu.upload(c.stored) for c in coded.values()]
        params = np.zeros(44, np.float32)   # std140: s, t, u, pad; vec4 scale[5]; vec4 offset[5]
        params[0] = shininess
        if crop.layers is not None:
            params[1:3] = crop.layers[2:]
        for k, c in enumerate(coded.values()):
            params[4 + 4 * k:8 + 4 * k] = c.scale
            params[24 + 4 * k:28 + 4 * k] = c.offset
        self.ubo = ctx.buffer(params.tobytes())
        tex_w, tex_h = crop.size
        self.prog["uv_span"].value = (TEXELS_PER_PIXEL * self.width / tex_w, TEXELS_PER_PIXEL * self.height / tex_h)
        self.fbo = _framebuffer(ctx, self.width, self.height)
        self.vao = ctx.vertex_array(self.prog, [])
        self.queries = [int(q) for q in GL.glGenQueries(3)]   # elapsed; timestamp before, after

    @property
    def pixels(self) -> int:
        """Shaded pixels per draw.

        Returns
        -------
        int
        """
        return self.width * self.height

    def _bind(self) -> None:
        from OpenGL import GL
        self.fbo.use()
        for unit, tex in enumerate(self.textures):
            GL.glActiveTexture(GL.GL_TEXTURE0 + unit)
            GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
        self.ubo.bind_to_uniform_block(5)

    def draw(self) -> None:
        """One untimed draw, finished.

        Returns
        -------
        None
        """
        self._bind()
        self.vao.render(vertices=3)
        self.ctx.finish()

    def time_draw(self, method: str) -> int:
        """One draw timed with GL timer queries.

        Parameters
        ----------
        method : str
            ``time_elapsed`` or ``timestamps`` (module doc).

        Returns
        -------
        int
            Nanoseconds on the device's clock.
        """
        from OpenGL import GL
        self._bind()
        self.ctx.finish()
        qe, q0, q1 = self.queries
        if method == "time_elapsed":
            GL.glBeginQuery(GL.GL_TIME_ELAPSED, qe)
            self.vao.render(vertices=3)
            GL.glEndQuery(GL.GL_TIME_ELAPSED)
            self.ctx.finish()
            ns = int(GL.glGetQueryObjectui64v(qe, GL.GL_QUERY_RESULT))
        elif method == "timestamps":
            GL.glQueryCounter(q0, GL.GL_TIMESTAMP)
            GL.glFlush()
            self.vao.render(vertices=3)
            GL.glQueryCounter(q1, GL.GL_TIMESTAMP)
            self.ctx.finish()
            ns = int(GL.glGetQueryObjectui64v(q1, GL.GL_QUERY_RESULT)) - \
                int(GL.glGetQueryObjectui64v(q0, GL.GL_QUERY_RESULT))
        else:
            raise BadInput(f"timer method {method!r}: expected time_elapsed or timestamps")
        err = GL.glGetError()
        if err != GL.GL_NO_ERROR:
            raise LeanbakeError(f"GPU timing: GL error {err:#x} in a timed draw")
        return ns

    def times(self, method: str, repeats: int = MIN_REPEATS, warmup: int = WARMUP) -> list[int]:
        """``repeats`` timed draws after ``warmup`` untimed ones.

        Parameters
        ----------
        method : str
            ``time_elapsed`` or ``timestamps``.
        repeats, warmup : int
            Timed and untimed draws.

        Returns
        -------
        list of int
            Nanoseconds per draw.
        """
        for _ in range(warmup):
            self.draw()
        return [self.time_draw(method) for _ in range(repeats)]

    def image(self) -> np.ndarray:
        """What the last draw wrote.

        Returns
        -------
        ndarray
            (height, width, 4) float32; channel 0 is the shader's D(h) (1/sr).
        """
        data = self.fbo.read(components=4, dtype="f4")
        return np.frombuffer(data, np.float32).reshape(self.height, self.width, 4).copy()

    def release(self) -> None:
        """Free the GL objects (not the context, nor its framebuffer).

        Returns
        -------
        None
        """
        from OpenGL import GL
        GL.glDeleteTextures(len(self.textures), self.textures)
        GL.glDeleteQueries(len(self.queries), self.queries)
        for r in (self.vao, self.ubo, self.prog):
            r.release()


def _framebuffer(ctx, width: int, height: int):
    """An RGBA32F framebuffer of the size, one per size and context, kept until the context goes.

    (moderngl rebinds the framebuffer that was bound last whenever it creates
    one, so a released framebuffer must never be the last one bound.)
    """
    if not isinstance(ctx.extra, dict):
        ctx.extra = {}
    cache = ctx.extra.setdefault("leanbake.gputime.framebuffers", {})
    if (width, height) not in cache:
        cache[(width, height)] = ctx.framebuffer(color_attachments=[ctx.texture((width, height), 4, dtype="f4")])
    return cache[(width, height)]


def gpu_time(ctx, method: str, tech: Technique, surface: Surface, encoding: str, *,
             viewport: tuple[int, int] = VIEWPORT, repeats: int = MIN_REPEATS, warmup: int = WARMUP) -> dict:
    """GPU time of ``tech``'s shader in ``encoding``: ms per megapixel, median and IQR.

    Parameters
    ----------
    ctx : moderngl.Context
        From :func:`open_device`.
    method : str
        Its record's ``method``.
    tech : Technique
        The technique.
    surface : Surface
        Textures are baked from its crop.
    encoding : str
        An ENCODINGS name.
    viewport : tuple of int
        (width, height), pixels.
    repeats : int
        Timed draws (at least :data:`MIN_REPEATS`).
    warmup : int
        Untimed draws first.

    Returns
    -------
    dict
        ``median``, ``q1``, ``q3``, ``iqr`` in ms per 10^6 pixels (= ns per
        pixel), ``repeats``, ``draws_ns`` (each timed draw, ns), ``pixels``.
    """
    if repeats < MIN_REPEATS:
        raise BadInput(f"GPU timing repeats = {repeats}: at least {MIN_REPEATS} (median and IQR)")
    with preview_gpu.gpu_deadline(f"GPU time of {tech.name}, {encoding}"):
        td = TimedDraw(ctx, tech, surface, encoding, *viewport)
        try:
            draws = td.times(method, repeats, warmup)
        finally:
            td.release()
    out = median_iqr([ns / td.pixels for ns in draws], repeats)
    out.update(draws_ns=draws, pixels=td.pixels)
    return out
