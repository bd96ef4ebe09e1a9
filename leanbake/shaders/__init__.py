"""Shaders generated from a manifest: GLSL 330/450, HLSL, WGSL and Godot.

:func:`generate` turns a bake's manifest into one self-contained include that
samples and decodes that bake's textures (the decode constants ``stored *
scale + offset`` are literals) and shades the LEAN lobe with the numerics of
:mod:`leanbake.shading`.  Every language has the same functions, in tangent
space (z = the geometric normal, x/y = the texture axes in the bake's
``normal_y`` convention), with whatever filtering the sampler does:

* ``leanbake_moments(TEXTURES, uv, out B, out Sigma)`` (WGSL returns a
  ``LeanbakeMoments`` struct with fields ``B`` and ``Sigma``);
* ``leanbake_ndf(TEXTURES, uv, h, s)``: D in 1/sr, P / h.z^4 with Sigma + I/s;
* ``leanbake_ndf_lod(TEXTURES, uv, lod, h, s)``: the same at an explicit LOD;
* ``leanbake_specular(TEXTURES, uv, l, v, s, f0)``: D F G / (4 l.z v.z) with
  Schlick's F and the separable Smith G of :func:`leanbake.shading.smith_g1`;
* ``leanbake_specular_lod(TEXTURES, uv, lod, l, v, s, f0)``;
* and the texture-free ``leanbake_lobe_ndf(B, Sigma, h, s)`` and
  ``leanbake_lobe_specular(B, Sigma, l, v, s, f0)`` they are built from.

``TEXTURES`` is ``lean1, lean2`` for lean and combined manifests and
``f_lean1, f_lean2, g_lean1, g_lean2, mix, t, u`` for a mixture (the two
layers' LEAN pairs, the cross terms C, then the run-time weights).  GLSL and
Godot take ``sampler2D``; HLSL takes ``Texture2D`` and then one
``SamplerState``; WGSL ``texture_2d<f32>`` and then one ``sampler``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from leanbake import __version__, paths
from leanbake.formats import manifest as manifest_mod
from leanbake.core.precision import DEFAULT_SHININESS
from leanbake.errors import BadInput
from leanbake.shaders.codegen import literal, translate
from leanbake.shaders.lobe import LOBE

#: Shading language -> (code family, file extensions written beside the textures).
LANGUAGES = {
    "glsl330": ("glsl", ("glsl",)),
    "glsl450": ("glsl", ("450.glsl",)),
    "hlsl": ("hlsl", ("hlsl", "ush")),
    "wgsl": ("wgsl", ("wgsl",)),
    "godot": ("glsl", ("gdshaderinc", "gdshader")),
}
ALIASES = {"glsl": "glsl330"}
#: With several containers in one manifest, the shader decodes the first of these.
CONTAINER_PREFERENCE = ("dds", "ktx2", "exr")
SUFFIX = "leanbake"
LEAN_SEMANTICS = ("B.x", "B.y", "M.xx", "M.xy", "M.yy")
MIX_SEMANTICS = ("C.xx", "C.yy", "C.xy", "C.yx")


def language(name: str) -> str:
    """The canonical name of a shading language.

    Parameters
    ----------
    name : str
        A key of :data:`LANGUAGES` or :data:`ALIASES` (``glsl`` is ``glsl330``), any case.

    Returns
    -------
    str
        The key of :data:`LANGUAGES`; BadInput (one line) for an unknown language.
    """
    lang = ALIASES.get(str(name).strip().lower(), str(name).strip().lower())
    if lang not in LANGUAGES:
        raise BadInput(f"unknown shader language {name!r}; expected one of "
                       f"{', '.join([*LANGUAGES, *ALIASES])}")
    return lang


def parse_languages(text) -> tuple[str, ...]:
    """Languages from ``"glsl,wgsl"`` or a list, canonical and without repeats.

    Parameters
    ----------
    text : str or iterable of str
        Comma-separated names or a list (aliases allowed, blanks skipped).

    Returns
    -------
    tuple of str
        Canonical names of :data:`LANGUAGES`, first occurrence order; BadInput
        for an unknown one.
    """
    items = text.split(",") if isinstance(text, str) else list(text)
    return tuple(dict.fromkeys(language(x) for x in items if str(x).strip()))


def choose_container(doc: dict, container: str | None = None) -> str:
    """The container whose textures a shader for ``doc`` decodes.

    Parameters
    ----------
    doc : dict
        A manifest.
    container : str, optional
        The container asked for; it must be in the manifest.

    Returns
    -------
    str
        ``container``, else the first of :data:`CONTAINER_PREFERENCE` that the
        manifest has (else its first texture's).
    """
    have = list(dict.fromkeys(t["container"] for t in doc["textures"]))
    if container is not None:
        if container not in have:
            raise BadInput(f"manifest {doc.get('name')!r} has no {container} textures (it has {', '.join(have)})")
        return container
    for c in CONTAINER_PREFERENCE:
        if c in have:
            return c
    return have[0]


def _textures(doc: dict, container: str) -> dict[str, dict]:
    out = {t["role"]: t for t in doc["textures"] if t["container"] == container}
    if not out:
        raise BadInput(f"manifest {doc.get('name')!r} has no {container} textures")
    return out


def _decode_constants(prefix: str, tex: dict) -> list[str]:
    scale = ", ".join(literal(c["scale"]) for c in tex["channels"])
    offset = ", ".join(literal(c["offset"]) for c in tex["channels"])
    return [f"const {prefix}_SCALE: v4 = v4({scale});",
            f"const {prefix}_OFFSET: v4 = v4({offset});"]


def _where(textures: dict[str, dict], var: dict[str, str], semantics) -> dict[str, str]:
    """semantic -> expression of its decoded value, e.g. 'B.x' -> 'x2.x'."""
    found = {}
    for role, tex in textures.items():
        for k, ch in enumerate(tex["channels"]):
            found[ch["semantic"]] = f"{var[role]}.{'xyzw'[k]}"
    missing = [s for s in semantics if s not in found]
    if missing:
        raise BadInput(f"the textures have no {', '.join(missing)} channel(s); not a LEAN bake")
    return found


class _Plan:
    """What differs between manifest kinds: textures, their decode, the moments."""

    def __init__(self, doc: dict, container: str, layer_docs: list[dict] | None):
        self.kind = doc["kind"]
        self.constants: list[str] = []
        if self.kind in ("lean", "combined"):
            tex = _textures(doc, container)
            roles = [r for r in ("lean1", "lean2") if r in tex]
            if roles != ["lean1", "lean2"]:
                raise BadInput(f"manifest {doc.get('name')!r} lacks a {container} lean1/lean2 pair")
            self.samplers = ["lean1", "lean2"]
            self.weights = []
            self.sources = {"lean1": ("LEANBAKE_LEAN1", tex["lean1"]), "lean2": ("LEANBAKE_LEAN2", tex["lean2"])}
            w = _where({r: tex[r] for r in roles}, {"lean1": "x_lean1", "lean2": "x_lean2"}, LEAN_SEMANTICS)
            self.mean = f"v2({w['B.x']}, {w['B.y']})"
            self.sigma = f"leanbake_covariance(B, {w['M.xx']}, {w['M.xy']}, {w['M.yy']})"
        elif self.kind == "mixture":
            if not layer_docs or len(layer_docs) != 2:
                raise BadInput(f"mixture {doc.get('name')!r}: its two layer manifests are needed for a shader")
            self.samplers = ["f_lean1", "f_lean2", "g_lean1", "g_lean2", "mix"]
            self.weights = ["t", "u"]
            self.sources = {}
            exprs = {}
            for letter, ldoc in zip("fg", layer_docs):
                if ldoc.get("kind") not in ("lean", "combined"):
                    raise BadInput(f"mixture {doc.get('name')!r}: layer {letter} is not a LEAN bake")
                tex = _textures(ldoc, container)
                for r in ("lean1", "lean2"):
                    if r not in tex:
                        raise BadInput(f"mixture {doc.get('name')!r}: layer {letter} lacks {container} {r}")
                    self.sources[f"{letter}_{r}"] = (f"LEANBAKE_{letter.upper()}_{r.upper()}", tex[r])
                exprs[letter] = _where({r: tex[r] for r in ("lean1", "lean2")},
                                       {r: f"x_{letter}_{r}" for r in ("lean1", "lean2")}, LEAN_SEMANTICS)
            mtex = _textures(doc, container)
            if "mix" not in mtex:
                raise BadInput(f"mixture {doc.get('name')!r} has no {container} mix texture")
            self.sources["mix"] = ("LEANBAKE_MIX", mtex["mix"])
            c = _where({"mix": mtex["mix"]}, {"mix": "x_mix"}, MIX_SEMANTICS)
            f, g = exprs["f"], exprs["g"]
            self.mean = f"t * v2({f['B.x']}, {f['B.y']}) + u * v2({g['B.x']}, {g['B.y']})"
            self.sigma = ("leanbake_covariance(B, "
                          f"t * t * {f['M.xx']} + u * u * {g['M.xx']} + 2.0 * t * u * {c['C.xx']}, "
                          f"t * t * {f['M.xy']} + u * u * {g['M.xy']} + t * u * ({c['C.xy']} + {c['C.yx']}), "
                          f"t * t * {f['M.yy']} + u * u * {g['M.yy']} + 2.0 * t * u * {c['C.yy']})")
        else:
            raise BadInput(f"manifest kind {self.kind!r} has no shader")
        for name in self.samplers:
            prefix, tex = self.sources[name]
            self.constants += _decode_constants(prefix, tex)
        self.encodings = sorted({tex["encoding"] for _p, tex in self.sources.values()})

    # -- the neutral source -------------------------------------------------
    def texel_params(self) -> str:
        return ", ".join([f"s_{n}: v4" for n in self.samplers] + [f"{w}: f32" for w in self.weights])

    def texel_args(self) -> str:
        return ", ".join([f"s_{n}" for n in self.samplers] + self.weights)

    def tex_params(self) -> str:
        return ", ".join([f"{n}: tex" for n in self.samplers] + ["lean_sampler: smp"]
                         + [f"{w}: f32" for w in self.weights])

    def tex_args(self) -> str:
        return ", ".join(self.samplers + ["lean_sampler"] + self.weights)

    def decode_lines(self) -> list[str]:
        return [f"    let x_{n}: v4 = s_{n} * {self.sources[n][0]}_SCALE + {self.sources[n][0]}_OFFSET;"
                for n in self.samplers]

    def samples(self, lod: bool) -> list[str]:
        call = "SAMPLE_LOD({n}, uv, lod)" if lod else "SAMPLE({n}, uv)"
        return [f"    let s_{n}: v4 = {call.format(n=n)};" for n in self.samplers]


def _neutral(plan: _Plan, family: str) -> str:
    """The bake-specific part of the include in the neutral notation."""
    lines = [*plan.constants, "",
             "// Decoded mean slope B of one filtered sample of every texture.",
             f"fn leanbake_mean({plan.texel_params()}) -> v2 {{", *plan.decode_lines(),
             f"    return {plan.mean};", "}", "",
             "// Covariance Sigma = M - B B^T of one filtered sample of every texture.",
             f"fn leanbake_sigma({plan.texel_params()}) -> m2 {{", *plan.decode_lines(),
             f"    let B: v2 = {plan.mean};", f"    return {plan.sigma};", "}", ""]
    tp, ta = plan.tex_params(), plan.texel_args()
    if family == "wgsl":
        lines += ["struct LeanbakeMoments {", "    B: vec2<f32>,", "    Sigma: mat2x2<f32>,", "}", "",
                  f"fn leanbake_moments({tp}, uv: v2) -> LeanbakeMoments {{", *plan.samples(False),
                  "    let m: LeanbakeMoments;", f"    m.B = leanbake_mean({ta});",
                  f"    m.Sigma = leanbake_sigma({ta});", "    return m;", "}", ""]
    else:
        lines += [f"fn leanbake_moments({tp}, uv: v2, out B: v2, out Sigma: m2) -> void {{",
                  *plan.samples(False), f"    B = leanbake_mean({ta});",
                  f"    Sigma = leanbake_sigma({ta});", "}", ""]
    for lod in (False, True):
        sfx, lp = ("_lod", "lod: f32, ") if lod else ("", "")
        lines += [f"fn leanbake_ndf{sfx}({tp}, uv: v2, {lp}h: v3, s: f32) -> f32 {{", *plan.samples(lod),
                  f"    return leanbake_lobe_ndf(leanbake_mean({ta}), leanbake_sigma({ta}), h, s);", "}", "",
                  f"fn leanbake_specular{sfx}({tp}, uv: v2, {lp}l: v3, v: v3, s: f32, f0: f32) -> f32 {{",
                  *plan.samples(lod),
                  f"    return leanbake_lobe_specular(leanbake_mean({ta}), leanbake_sigma({ta}), l, v, s, f0);",
                  "}", ""]
    return "\n".join(lines)


def _header(doc: dict, lang: str, container: str, plan: _Plan) -> str:
    conv = doc.get("conventions", {})
    baked = conv.get("baked_roughness")
    words = {"lean": "LEAN pair", "combined": "combined LEAN pair", "mixture": "mixture of two LEAN layers"}
    sig = ", ".join(plan.samplers + (["t", "u"] if plan.weights else []))
    lines = [f"leanbake {__version__}: {lang} shader for the {words[plan.kind]} {doc['name']!r} "
             f"({container}, {', '.join(plan.encodings)}). Generated; do not edit.",
             f"Textures: {sig}. Sample them as linear data: no sRGB, no normal-map import, "
             "trilinear or anisotropic filtering, the mips as baked.",
             f"Tangent space: z = geometric normal, y {conv.get('tangent_y', conv.get('normal_y', 'gl'))}. "
             "Add the Blinn-Phong 1/s once, here (argument s)"
             + (f"; the bake already carries 1/S = {baked:g}." if baked else "."),
             "Each channel decodes as stored * scale + offset (the constants below)."]
    return "\n".join(f"// {x}" for x in lines) + "\n"


def generate(manifest: dict, lang: str, *, container: str | None = None,
             layers: list[dict] | None = None) -> str:
    """The shader include for one bake, in shading language ``lang``.

    Parameters
    ----------
    manifest : dict
        A leanbake manifest (kind lean, combined or mixture), as loaded.
    lang : str
        glsl330 (or glsl), glsl450, hlsl, wgsl or godot (the ``.gdshaderinc``;
        see :func:`godot_material` for the ready material).
    container : str, optional
        Whose textures to decode (exr, dds, ...); default: the first of
        :data:`CONTAINER_PREFERENCE` in the manifest.
    layers : list of dict, optional
        For a mixture: the manifests of its layers f and g (see
        :func:`load_with_layers`).

    Returns
    -------
    str
        Source text; GLSL has no ``#version`` line (it is an include).
    """
    lang = language(lang)
    container = choose_container(manifest, container)
    family = LANGUAGES[lang][0]
    plan = _Plan(manifest, container, layers)
    body = translate(LOBE + "\n" + _neutral(plan, family), family)
    return _header(manifest, lang, container, plan) + "\n" + body


def godot_material(manifest: dict, include_path: str, *, container: str | None = None,
                   layers: list[dict] | None = None) -> str:
    """A ready Godot 4 spatial ``.gdshader`` that shades the bake through its ``.gdshaderinc``.

    The LEAN moments are sampled once in ``fragment()`` (implicit-LOD
    filtering needs the fragment's derivatives) and passed to ``light()``,
    which shades each light with ``leanbake_lobe_specular`` in the tangent
    frame (``TANGENT``, ``BINORMAL``, ``NORMAL``: Godot's frame is +Y).

    Parameters
    ----------
    manifest : dict
        The bake's manifest (lean, combined or mixture).
    include_path : str
        How the material names the include, e.g. ``rock.leanbake.gdshaderinc``
        (beside it) or ``res://textures/rock.leanbake.gdshaderinc``.
    container, layers
        As for :func:`generate`.

    Returns
    -------
    str
        The ``.gdshader`` text: uniforms ``lean1``/``lean2`` (or the mixture's
        five textures and ``t``, ``u``) with ``hint_default_black,
        filter_linear_mipmap_anisotropic, repeat_enable``, and ``albedo``,
        ``shininess``, ``f0``.
    """
    container = choose_container(manifest, container)
    plan = _Plan(manifest, container, layers)
    uniforms = [f"uniform sampler2D {n} : hint_default_black, filter_linear_mipmap_anisotropic, repeat_enable;"
                for n in plan.samplers]
    weights = ["uniform float t = 1.0;", "uniform float u = 1.0;"] if plan.weights else []
    args = ", ".join(plan.samplers + plan.weights)
    return "\n".join([
        f"// leanbake {__version__}: Godot 4 material for {manifest['name']!r} ({container}). Generated.",
        "// Import the textures as linear data: no sRGB (no source_color), normal map off, mips kept.",
        "shader_type spatial;",
        "render_mode specular_disabled;",
        "",
        f'#include "{include_path}"',
        "",
        *uniforms, *weights,
        "uniform vec3 albedo = vec3(0.5);",
        f"uniform float shininess = {DEFAULT_SHININESS:.1f};",
        "uniform float f0 = 0.04;",
        "",
        "varying vec3 lean_tangent;",
        "varying vec3 lean_binormal;",
        "varying vec2 lean_B;",
        "varying vec3 lean_Sigma;",
        "",
        "void fragment() {",
        "    ALBEDO = albedo;",
        "    lean_tangent = TANGENT;",
        "    lean_binormal = BINORMAL;",
        "    vec2 B;",
        "    mat2 Sigma;",
        f"    leanbake_moments({args}, UV, B, Sigma);",
        "    lean_B = B;",
        "    lean_Sigma = vec3(Sigma[0][0], Sigma[0][1], Sigma[1][1]);",
        "}",
        "",
        "void light() {",
        "    // tangent frame (view space) -> tangent-space light and view directions",
        "    vec3 tn = normalize(lean_tangent);",
        "    vec3 bn = normalize(lean_binormal);",
        "    vec3 nn = normalize(NORMAL);",
        "    vec3 l = vec3(dot(LIGHT, tn), dot(LIGHT, bn), dot(LIGHT, nn));",
        "    vec3 v = vec3(dot(VIEW, tn), dot(VIEW, bn), dot(VIEW, nn));",
        "    mat2 Sigma = mat2(vec2(lean_Sigma.x, lean_Sigma.y), vec2(lean_Sigma.y, lean_Sigma.z));",
        "    float spec = leanbake_lobe_specular(lean_B, Sigma, l, v, shininess, f0);",
        "    float nl = max(l.z, 0.0);",
        "    // Godot 4's LIGHT_COLOR is the light's colour times energy times PI",
        "    DIFFUSE_LIGHT += albedo * nl * ATTENUATION * LIGHT_COLOR / PI;",
        "    SPECULAR_LIGHT += spec * nl * ATTENUATION * LIGHT_COLOR / PI;",
        "}",
        ""])


def load_with_layers(path) -> tuple[dict, list[dict] | None]:
    """A manifest and, for a mixture, the manifests of its two layers.

    Parameters
    ----------
    path : str or Path
        A ``.lean.json`` or ``.mix.json`` manifest.

    Returns
    -------
    (dict, list of dict or None)
        The validated manifest and, for a mixture, its layers' manifests (found by
        the paths it links, which must be regular files, not ``/proc`` or ``/sys``
        entries: :func:`leanbake.paths.regular_source`), else None.
        BadInput for anything missing or invalid.
    """
    doc = manifest_mod.load(path)
    if doc["kind"] != "mixture":
        return doc, None
    base = Path(path).parent
    out = []
    for i, layer in enumerate(doc.get("layers", [])):
        link = layer.get("manifest")
        if not link:
            raise BadInput(f"{path}: layer {i} has no linked manifest; a mixture shader needs both layers' bakes")
        lp = base / link["path"]
        why = paths.regular_source(lp)  # a linked layer may lie anywhere, but only a regular file is read
        if why is not None:
            raise BadInput(f"{path}: its layer manifest {lp} is {why}" if why == "missing"
                           else f"{path}: its layer manifest {lp} {why}; not read")
        out.append(manifest_mod.load(lp))
    return doc, out


def texture_files(path, doc: dict, container: str, layers: list[dict] | None) -> list[Path]:
    """The texture files a shader for ``doc`` samples; BadInput naming the first missing one.

    Parameters
    ----------
    path : str or Path
        The manifest file.
    doc : dict
        Its contents.
    container : str
        The container whose textures are sampled.
    layers : list of dict or None
        A mixture's layer manifests.

    Returns
    -------
    list of Path
    """
    files = []
    for mpath, d in _manifests(path, doc, layers):
        for tex in d["textures"]:
            if tex["container"] != container:
                continue
            f = mpath.parent / tex["path"]
            if not f.is_file():
                raise BadInput(f"{path}: texture {f} is missing")
            files.append(f)
    return files


def bake_files(path, doc: dict, layers: list[dict] | None) -> list[Path]:
    """Every file of the bake ``doc`` describes, in every container: what a shader written for
    it must not replace (``leanbake shader -o``).  Parameters as :func:`texture_files`, without
    ``container``.

    Returns
    -------
    list of Path
        The manifest, its textures, and for a mixture each layer's manifest and textures.
    """
    return [f for mpath, d in _manifests(path, doc, layers)
            for f in (mpath, *(mpath.parent / str(t.get("path", "")) for t in d["textures"]))]


def _manifests(path, doc: dict, layers: list[dict] | None):
    """(manifest path, manifest) of the bake and, for a mixture, of each of its layers."""
    yield Path(path), doc
    for lk, ld in zip(doc["layers"], layers) if layers else ():
        yield Path(path).parent / lk["manifest"]["path"], ld


def file_names(name: str, lang: str) -> list[str]:
    """The files a language writes beside the textures: ``NAME.leanbake.EXT``.

    Parameters
    ----------
    name : str
        The output base name.
    lang : str
        A shading language (aliases allowed).

    Returns
    -------
    list of str
    """
    return [f"{name}.{SUFFIX}.{ext}" for ext in LANGUAGES[language(lang)][1]]


def sources(doc: dict, lang: str, *, container: str | None = None,
            layers: list[dict] | None = None) -> list[tuple[str, str]]:
    """(file name, text) of every file ``lang`` writes for ``doc`` (Godot: include and material).

    Parameters
    ----------
    doc : dict
        A manifest.
    lang : str
        A shading language.
    container : str, optional
        The container decoded (see :func:`choose_container`).
    layers : list of dict, optional
        A mixture's layer manifests.

    Returns
    -------
    list of (str, str)
    """
    lang = language(lang)
    names = file_names(doc["name"], lang)
    text = generate(doc, lang, container=container, layers=layers)
    if lang == "godot":
        return [(names[0], text), (names[1], godot_material(doc, names[0], container=container, layers=layers))]
    return [(n, text) for n in names]


def records(doc: dict, langs, *, container: str | None = None,
            layers: list[dict] | None = None) -> tuple[list[dict], list[tuple[str, str]]]:
    """Manifest ``shaders`` records and the (file name, text) pairs to write for ``langs``.

    Parameters
    ----------
    doc : dict
        A manifest.
    langs : str or iterable of str
        Shading languages.
    container : str, optional
        The container decoded.
    layers : list of dict, optional
        A mixture's layer manifests.

    Returns
    -------
    records : list of dict
        ``lang``, ``path``, ``container``, ``sha256`` per file.
    files : list of (str, str)
        File name and text.
    """
    recs, files = [], []
    container = choose_container(doc, container)
    for lang in parse_languages(langs):
        for fname, text in sources(doc, lang, container=container, layers=layers):
            data = text.encode("utf-8")
            recs.append({"lang": lang, "path": fname, "container": container,
                         "sha256": hashlib.sha256(data).hexdigest()})
            files.append((fname, text))
    return recs, files


def stage(out, outdir, doc: dict, langs, *, layers: list[dict] | None = None) -> None:
    """Stage the shader files of ``langs`` beside a bake's textures and list them in ``doc``.

    Parameters
    ----------
    out : leanbake.fileio.OutputSet
        The bake's output set: the shader files are renamed into place with
        the textures and the manifest, or not at all.
    outdir : str or Path
        The manifest's directory.
    doc : dict
        The manifest being written; gets its ``shaders`` records
        (``lang``, ``path``, ``sha256``, ``container``).
    langs : iterable of str
        Shading languages; nothing happens for none.
    layers : list of dict, optional
        For a mixture: its layers' manifests.

    Returns
    -------
    None
    """
    if not langs:
        return
    recs, files = records(doc, langs, layers=layers)
    for fname, text in files:
        out.write_text(Path(outdir) / fname, text)
    doc["shaders"] = recs
