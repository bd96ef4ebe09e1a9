"""Deterministic per-pixel shading costs: texture fetches, bytes fetched, ALU instructions.

Each technique of :mod:`leanbake.evaluation.techniques` has a GLSL fragment
shader here that does what its numpy reference does per pixel: sample its
textures once each (trilinear), decode them (``stored * scale + offset`` for
the unorm16 encoding, nothing for half and float), build the slope-space lobe
and evaluate D(h) = exp(-e/2) / (2 pi sqrt(det S) h.z^4) (LEAN-NOTES
"Shading").  The shaders are compiled to SPIR-V with ``glslangValidator``,
optimized with ``spirv-opt -O`` and disassembled with ``spirv-dis`` (Debian
``glslang-tools`` and ``spirv-tools``); the cost is counted from the
optimized disassembly of the entry point:

* ``fetches``: image sample instructions (``OpImageSample*``, ``OpImageFetch``,
  ``OpImageGather``);
* ``alu``: every other instruction of the function body except memory
  (``OpLoad``, ``OpStore``, ``OpAccessChain``, ``OpVariable``), control flow and
  SSA bookkeeping (labels, branches, merges, ``OpPhi``, returns) and plain
  moves (``OpCompositeExtract``/``Construct``, ``OpVectorShuffle``,
  ``OpCopyObject``); an extended instruction (``exp``, ``sqrt``,
  ``normalize``...) counts as one;
* ``bytes``: fetches x 4 channels x the encoding's bytes per channel x 8
  texels (a trilinear sample reads 2 x 2 texels on each of two levels), before
  any cache.

These are what a GPU pays per pixel, and they do not move with machine load.
LEAN (and per-frame generation) is costed with the shader leanbake generates
for a bake (:func:`leanbake.shaders.generate`, GLSL 450, decode constants as
literals, ``leanbake_ndf``); plain, Toksvig, vMF, CLEAN and the two mixture
techniques with this module's shaders (:data:`SOURCES` says which).
"""

from __future__ import annotations

import functools
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from leanbake.core.encoding import ENCODINGS
from leanbake.errors import LeanbakeError

TOOLS = ("glslangValidator", "spirv-opt", "spirv-dis")
TRILINEAR_TEXELS = 8

_HEAD = """#version 450
layout(location = 0) in vec2 uv;
layout(location = 1) in vec3 h_in;
layout(location = 0) out vec4 frag;
layout(binding = 0) uniform sampler2D tex[5];
layout(binding = 5) uniform Params { float s; float t; float u; vec4 scale[5]; vec4 offset[5]; } P;

vec4 fetch(int i) {
    vec4 v = texture(tex[i], uv);
#ifdef UNORM
    v = v * P.scale[i] + P.offset[i];
#endif
    return v;
}

// D(h) of the slope-space Gaussian lobe: centre B, surface covariance sig = (xx, xy, yy)
float lobe(vec2 B, vec3 sig, vec3 h) {
    float inv_s = 1.0 / P.s;
    vec3 S = sig + vec3(inv_s, 0.0, inv_s);
    float det = S.x * S.z - S.y * S.y;
    vec2 d = h.xy / h.z - B;
    float e = (S.z * d.x * d.x - 2.0 * S.y * d.x * d.y + S.x * d.y * d.y) / det;
    float hz2 = h.z * h.z;
    return h.z > 0.0 ? exp(-0.5 * e) / (6.28318531 * sqrt(det) * hz2 * hz2) : 0.0;
}

vec3 lean_sigma(vec4 l1, vec4 l2) {   // lean1 = (N, M.xy), lean2 = (B, M.xx, M.yy)
    vec2 B = l2.xy;
    return vec3(l2.z - B.x * B.x, l1.w - B.x * B.y, l2.w - B.y * B.y);
}

vec3 mix_moments(vec4 f1, vec4 f2, vec4 g1, vec4 g2, vec4 c, out vec2 B) {
    // B = t Bf + u Bg; M = t^2 Mf + u^2 Mg + cross terms c (LEAN-NOTES "Layers")
    B = P.t * f2.xy + P.u * g2.xy;
    float tt = P.t * P.t, uu = P.u * P.u, tu = P.t * P.u;
    vec3 M = vec3(tt * f2.z + uu * g2.z + 2.0 * tu * c.x,
                  tt * f1.w + uu * g1.w + tu * (c.z + c.w),
                  tt * f2.w + uu * g2.w + 2.0 * tu * c.y);
    return M - vec3(B.x * B.x, B.x * B.y, B.y * B.y);
}
"""

_BODIES = {
    "plain": """    vec3 n = normalize(fetch(0).xyz);
    frag = vec4(lobe(n.xy / n.z, vec3(0.0), h));""",
    "toksvig": """    vec3 N = fetch(0).xyz;
    float r = length(N);
    vec3 n = N / r;
    float var = (1.0 - r) / r;
    frag = vec4(lobe(n.xy / n.z, vec3(var, 0.0, var), h));""",
    "vmf": """    vec4 t0 = fetch(0);
    vec3 n = normalize(t0.xyz);
    float var = max(t0.w, 0.0);
    frag = vec4(lobe(n.xy / n.z, vec3(var, 0.0, var), h));""",
    "clean": """    vec4 t0 = fetch(0);
    float var = 0.5 * (t0.z - dot(t0.xy, t0.xy));
    frag = vec4(lobe(t0.xy, vec3(var, 0.0, var), h));""",
    "lean": """    vec4 l1 = fetch(0), l2 = fetch(1);
    frag = vec4(lobe(l2.xy, lean_sigma(l1, l2), h));""",
    "mixture-exact": """    vec4 f1 = fetch(0), f2 = fetch(1), g1 = fetch(2), g2 = fetch(3), c = fetch(4);
    vec2 B;
    vec3 sig = mix_moments(f1, f2, g1, g2, c, B);
    frag = vec4(lobe(B, sig, h));""",
    "mixture-approx": """    vec4 f1 = fetch(0), f2 = fetch(1), g1 = fetch(2), g2 = fetch(3);
    // uncorrelated layers: E[bf bg^T] ~ Bf Bg^T
    vec4 c = vec4(f2.x * g2.x, f2.y * g2.y, f2.x * g2.y, g2.x * f2.y);
    vec2 B;
    vec3 sig = mix_moments(f1, f2, g1, g2, c, B);
    frag = vec4(lobe(B, sig, h));""",
}
_BODIES["per-frame"] = _BODIES["lean"]

#: Techniques costed with the generated shader of a real bake.
GENERATED = ("lean", "per-frame")
#: Where each technique's shader comes from (reported next to the costs).
SOURCES = {name: ("leanbake.shaders.generate (glsl450)" if name in GENERATED else "leanbake.evaluation.costs")
           for name in _BODIES}
#: Encoding -> the bake options whose single container stores it.
_CONTAINER_OF = {"half": {"formats": ("exr",), "exr_type": "half"},
                 "float": {"formats": ("exr",), "exr_type": "float"},
                 "unorm16": {"formats": ("dds",), "dds_format": "unorm16"},
                 "snorm16": {"formats": ("dds",), "dds_format": "snorm16"}}


def generated_source(encoding: str) -> str:
    """The fragment shader costed for LEAN in ``encoding``: a 16 x 16 bake's generated GLSL 450
    include (:func:`leanbake.shaders.generate`) and a ``main`` that calls ``leanbake_ndf``.

    Parameters
    ----------
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.

    Returns
    -------
    str
        GLSL 450 source.
    """
    import numpy as np
    import OpenImageIO as oiio

    from leanbake import shaders
    from leanbake.core import pipeline
    from leanbake.errors import OutputError
    from leanbake.formats.oiio_text import oiio_path
    from leanbake.options import BakeOptions

    with tempfile.TemporaryDirectory(prefix="leanbake-cost-") as tmp:
        src = Path(tmp) / "h.png"
        y, x = np.mgrid[0:16, 0:16]
        h = np.rint((0.5 + 0.25 * np.sin(x / 2.5) * np.cos(y / 3.5)) * 65535).astype(np.uint16)[..., None]
        name = oiio_path(src, OutputError)  # TMPDIR may have any name
        out = oiio.ImageOutput.create(name)
        out.open(name, oiio.ImageSpec(16, 16, 1, oiio.UINT16))
        out.write_image(h)
        out.close()
        opt = BakeOptions(**_CONTAINER_OF[encoding])
        doc = pipeline.bake(src, Path(tmp) / "out", opt, name="cost")
        include = shaders.generate(doc, "glsl450", container=opt.formats[0])
    return lean_fragment(include)


def lean_fragment(include: str) -> str:
    """The LEAN fragment shader around a generated GLSL 450 include: ``main`` calls ``leanbake_ndf``.

    The interface is the one of :func:`shader_source`: ``uv`` (location 0),
    ``h_in`` (location 1), ``frag`` out, ``lean1``/``lean2`` at bindings 0 and 1
    and the ``Params`` block (``s``) at binding 5.

    Parameters
    ----------
    include : str
        :func:`leanbake.shaders.generate` output for ``glsl450``.

    Returns
    -------
    str
        GLSL 450 source.
    """
    return ("#version 450\n" + include + """
layout(location = 0) in vec2 uv;
layout(location = 1) in vec3 h_in;
layout(location = 0) out vec4 frag;
layout(binding = 0) uniform sampler2D lean1;
layout(binding = 1) uniform sampler2D lean2;
layout(binding = 5) uniform Params { float s; } P;
void main() {
    frag = vec4(leanbake_ndf(lean1, lean2, uv, normalize(h_in), P.s));
}
""")

_NOT_ALU = {
    "OpLoad", "OpStore", "OpAccessChain", "OpInBoundsAccessChain", "OpVariable", "OpCopyMemory",
    "OpLabel", "OpBranch", "OpBranchConditional", "OpSelectionMerge", "OpLoopMerge", "OpSwitch",
    "OpReturn", "OpReturnValue", "OpKill", "OpUnreachable", "OpPhi", "OpFunction", "OpFunctionEnd",
    "OpFunctionParameter", "OpLine", "OpNoLine", "OpCompositeExtract", "OpCompositeConstruct",
    "OpVectorShuffle", "OpCopyObject",
}
_FETCH = re.compile(r"^OpImage(Sample\w*|Fetch|Gather|DrefGather)$")


def shader_source(technique: str) -> str:
    """GLSL 450 fragment shader of ``technique`` (``-DUNORM`` selects the unorm16 decode).

    Parameters
    ----------
    technique : str
        A key of :data:`SOURCES`.

    Returns
    -------
    str
        GLSL 450 source.
    """
    if technique not in _BODIES:
        raise LeanbakeError(f"no shader for technique {technique!r}")
    return _HEAD + "\nvoid main() {\n    vec3 h = normalize(h_in);\n" + _BODIES[technique] + "\n}\n"


def missing_tools() -> list[str]:
    """The shader tools (:data:`TOOLS`) not found on PATH.

    Returns
    -------
    list of str
        Empty when every tool is installed.
    """
    return [t for t in TOOLS if shutil.which(t) is None]


def count_spirv(disassembly: str) -> dict:
    """Fetch and ALU counts of the function bodies of a ``spirv-dis`` listing (module doc).

    Parameters
    ----------
    disassembly : str
        ``spirv-dis --raw-id`` output.

    Returns
    -------
    dict
        ``fetches`` and ``alu`` instruction counts.
    """
    fetches = alu = 0
    inside = False
    for line in disassembly.splitlines():
        tokens = line.split()
        if not tokens or tokens[0].startswith(";"):
            continue
        op = tokens[2] if len(tokens) > 2 and tokens[1] == "=" else tokens[0]
        if op == "OpFunction":
            inside = True
        elif op == "OpFunctionEnd":
            inside = False
        elif inside:
            if _FETCH.match(op):
                fetches += 1
            elif op not in _NOT_ALU:
                alu += 1
    return {"fetches": fetches, "alu": alu}


def _run(cmd: list[str]) -> str:
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        raise LeanbakeError(f"{cmd[0]} timed out") from None
    if p.returncode != 0:
        raise LeanbakeError(f"{cmd[0]} failed: {(p.stderr or p.stdout).strip().splitlines()[:1]}")
    return p.stdout


@functools.lru_cache(maxsize=None)
def compiled_counts(technique: str, encoding: str) -> dict:
    """Fetches and ALU instructions of the technique's optimized SPIR-V (module doc).

    Parameters
    ----------
    technique : str
        A technique name.
    encoding : str
        An :data:`leanbake.core.encoding.ENCODINGS` name.

    Returns
    -------
    dict
        As :func:`count_spirv`; LeanbakeError when the shader tools are missing.
    """
    missing = missing_tools()
    if missing:
        raise LeanbakeError(f"shader costs need {', '.join(missing)} (Debian packages glslang-tools, "
                            "spirv-tools)")
    unorm = not ENCODINGS[encoding].is_float
    code = generated_source(encoding) if technique in GENERATED else shader_source(technique)
    with tempfile.TemporaryDirectory(prefix="leanbake-spirv-") as tmp:
        src = Path(tmp) / "shader.frag"
        src.write_text(code, encoding="utf-8")
        spv, opt = Path(tmp) / "shader.spv", Path(tmp) / "opt.spv"
        _run(["glslangValidator", "-V", "-S", "frag", *(["-DUNORM"] if unorm else []), str(src),
              "-o", str(spv)])
        _run(["spirv-opt", "-O", str(spv), "-o", str(opt)])
        return count_spirv(_run(["spirv-dis", "--raw-id", str(opt)]))


def pixel_costs(technique: str, encoding: str) -> dict:
    """Per-pixel costs of ``technique`` with textures in ``encoding`` (an ENCODINGS name).

    Returns {"fetches", "bytes", "alu", "shader"}: bytes = fetches x 4 x
    bytes per channel x TRILINEAR_TEXELS.

    Parameters
    ----------
    technique : str
        A technique name.
    encoding : str
        An ENCODINGS name.

    Returns
    -------
    dict
        ``fetches``, ``bytes`` (per pixel, trilinear), ``alu`` and ``shader`` (source file).
    """
    import numpy as np

    counts = compiled_counts(technique, encoding)
    per_texel = 4 * np.dtype(ENCODINGS[encoding].dtype).itemsize
    return {"fetches": counts["fetches"], "bytes": counts["fetches"] * per_texel * TRILINEAR_TEXELS,
            "alu": counts["alu"], "shader": SOURCES[technique]}
