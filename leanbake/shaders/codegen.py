"""One shader source, four shading languages.

The LEAN maths is written once, in a small neutral notation, and translated
line by line into GLSL (330 and Vulkan 450, and Godot's shading language,
which takes the same body), HLSL (SM 5) and WGSL.  The notation:

* types ``f32 v2 v3 v4 m2`` (float, 2-4 vectors, 2x2 matrix), ``tex`` (a 2D
  float texture) and ``smp`` (a sampler; GLSL has combined samplers, so
  ``smp`` parameters and the argument ``lean_sampler`` vanish there);
* ``fn NAME(a: T, b: T) -> T {`` declares a function (``-> void`` for none;
  ``out`` before a parameter name makes it an output, C-family only);
* ``let NAME: T = EXPR;`` or ``let NAME: T;`` declares a local (mutable);
* constructors ``v2(..)``, ``v3(..)``, ``v4(..)``, ``m2(..)``;
* ``SAMPLE(t, uv)`` and ``SAMPLE_LOD(t, uv, lod)`` sample through the
  sampler ``lean_sampler`` (HLSL, WGSL) or the combined sampler (GLSL);
* ``const NAME: T = EXPR;`` a module constant;
* everything else (``if``, ``return``, operators, ``exp log sqrt abs max min
  clamp normalize dot length``, swizzles, ``m[i][j]``) is common to all.

Function parameters are never assigned to (WGSL parameters are immutable).
"""

from __future__ import annotations

import re

#: Language families: how each neutral type is spelled.
TYPES = {
    "glsl": {"f32": "float", "v2": "vec2", "v3": "vec3", "v4": "vec4", "m2": "mat2",
             "tex": "sampler2D", "void": "void"},
    "hlsl": {"f32": "float", "v2": "float2", "v3": "float3", "v4": "float4", "m2": "float2x2",
             "tex": "Texture2D", "smp": "SamplerState", "void": "void"},
    "wgsl": {"f32": "f32", "v2": "vec2<f32>", "v3": "vec3<f32>", "v4": "vec4<f32>", "m2": "mat2x2<f32>",
             "tex": "texture_2d<f32>", "smp": "sampler"},
}
SAMPLER = "lean_sampler"

_FN = re.compile(r"^(\s*)fn (\w+)\((.*)\) -> (\w+) \{$")
_LET = re.compile(r"^(\s*)let (\w+): (\w+)( = .*)?;$")
_CONST = re.compile(r"^(\s*)const (\w+): (\w+) = (.*);$")
_SAMPLE = re.compile(r"SAMPLE\((\w+), ")
_SAMPLE_LOD = re.compile(r"SAMPLE_LOD\((\w+), ")


def _type(family: str, name: str) -> str:
    try:
        return TYPES[family][name]
    except KeyError:
        return name  # a struct name


def _params(family: str, text: str) -> str:
    out = []
    for p in (q.strip() for q in text.split(",") if q.strip()):
        decl, typ = (s.strip() for s in p.split(":"))
        qual, _, name = decl.rpartition(" ")
        if typ == "smp" and family == "glsl":
            continue
        if family == "wgsl":
            if qual:
                raise ValueError(f"WGSL has no out parameters: {p}")
            out.append(f"{name}: {_type(family, typ)}")
        else:
            out.append(f"{qual + ' ' if qual else ''}{_type(family, typ)} {name}")
    return ", ".join(out)


def _expr(family: str, text: str) -> str:
    if family == "glsl":
        text = text.replace(f", {SAMPLER}", "")
        text = _SAMPLE_LOD.sub(r"textureLod(\1, ", text)
        text = _SAMPLE.sub(r"texture(\1, ", text)
    elif family == "hlsl":
        text = _SAMPLE_LOD.sub(rf"\1.SampleLevel({SAMPLER}, ", text)
        text = _SAMPLE.sub(rf"\1.Sample({SAMPLER}, ", text)
    else:
        text = _SAMPLE_LOD.sub(rf"textureSampleLevel(\1, {SAMPLER}, ", text)
        text = _SAMPLE.sub(rf"textureSample(\1, {SAMPLER}, ", text)
    for neutral in ("v2", "v3", "v4", "m2"):
        text = re.sub(rf"\b{neutral}\(", _type(family, neutral) + "(", text)
    return text


def _statements(source: str) -> list[str]:
    """Source lines with a statement continued over several lines joined into one."""
    out: list[str] = []
    pending = None
    for line in source.splitlines():
        if pending is not None:
            pending += " " + line.strip()
            if pending.rstrip().endswith((";", "{")):
                out.append(pending)
                pending = None
            continue
        stripped = line.strip()
        if stripped.startswith(("let ", "const ", "fn ", "return ")) and not stripped.endswith((";", "{")):
            pending = line.rstrip()
            continue
        out.append(line)
    if pending is not None:
        raise ValueError(f"unterminated statement: {pending}")
    return out


def translate(source: str, family: str) -> str:
    """The neutral ``source`` in language family ``family`` (glsl, hlsl or wgsl).

    Parameters
    ----------
    source : str
        Shader source in the neutral dialect.
    family : {"glsl", "hlsl", "wgsl"}
        The target family.

    Returns
    -------
    str
        The translated source, ending in a newline.
    """
    lines = []
    for line in _statements(source):
        m = _FN.match(line)
        if m:
            indent, name, params, ret = m.groups()
            params = _params(family, params)
            if family == "wgsl":
                tail = "" if ret == "void" else f" -> {_type(family, ret)}"
                lines.append(f"{indent}fn {name}({params}){tail} {{")
            else:
                lines.append(f"{indent}{_type(family, ret)} {name}({params}) {{")
            continue
        m = _LET.match(line)
        if m:
            indent, name, typ, init = m.groups()
            init = _expr(family, init or "")
            if family == "wgsl":
                lines.append(f"{indent}var {name}: {_type(family, typ)}{init};")
            else:
                lines.append(f"{indent}{_type(family, typ)} {name}{init};")
            continue
        m = _CONST.match(line)
        if m:
            indent, name, typ, value = m.groups()
            value = _expr(family, value)
            t = _type(family, typ)
            lines.append({"glsl": f"{indent}const {t} {name} = {value};",
                          "hlsl": f"{indent}static const {t} {name} = {value};",
                          "wgsl": f"{indent}const {name}: {t} = {value};"}[family])
            continue
        lines.append(_expr(family, line))
    return "\n".join(lines) + "\n"


def literal(x: float) -> str:
    """A float literal every language parses: shortest round-trip decimal, always with a point.

    Parameters
    ----------
    x : float
        A finite number (ValueError otherwise).

    Returns
    -------
    str
    """
    text = repr(float(x))
    if "inf" in text or "nan" in text:
        raise ValueError(f"not a finite constant: {x}")
    if "e" in text and "." not in text.split("e")[0]:
        mant, exp = text.split("e")
        text = f"{mant}.0e{exp}"
    elif "e" not in text and "." not in text:
        text += ".0"
    return text
