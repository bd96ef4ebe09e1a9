"""Bump layers: mixture textures, generation-time combining, the run-time recombination.

Two height (or normal) layers f and g with weights t and u have slopes
``b = t bf + u bg`` (see ``docs/layers.md``).  Their LEAN moments at
every mip level, for *any* t and u, are

* ``B    = t Bf + u Bg``
* ``M.xx = t^2 Mf.xx + u^2 Mg.xx + 2 t u C.xx``
* ``M.yy = t^2 Mf.yy + u^2 Mg.yy + 2 t u C.yy``
* ``M.xy = t^2 Mf.xy + u^2 Mg.xy + t u (C.xy + C.yx)``

with the cross terms ``C`` = :data:`leanbake.core.maths.MIX_CHANNELS` =
(E[bf.x bg.x], E[bf.y bg.y], E[bf.x bg.y], E[bg.x bf.y]), the *mixture
texture*.  It is linear in the footprint, so it is mipmapped exactly like B and
M.  The run-time *approximation* replaces C with the cross products of the
layers' means, ``cross_moments(Bf, Bg)``; :func:`approximation_error`
measures what that costs.

Library entry points: :func:`mix` (``NAME.mix.{exr,dds}`` + ``NAME.mix.json``,
plus the two layer LEAN pairs when given images) and :func:`combine` (one LEAN
pair of ``sum_i w_i f_i``, kind ``combined``).  A layer is an image path with
its own :class:`~leanbake.core.pipeline.BakeOptions` (kind, height scale, Y convention)
or the ``.lean.json`` manifest of an earlier bake.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leanbake import paths
from leanbake.core import pipeline
from leanbake.formats import manifest
from leanbake.core import inputs, maths, precision
from leanbake import shaders as shaders_mod
from leanbake.options import BakeOptions
from leanbake.errors import BadInput
from leanbake.fileio import OutputSet, base_name_problem, ensure_dir, sha256_file
from leanbake.progress import Progress

MIX_LAYOUT = {"mix": maths.MIX_CHANNELS}
MIX_SUFFIX = manifest.MIX_SUFFIX
#: Options that every layer of a mixture or combination must share with the output.
SHARED_OPTIONS = ("normal_y", "edge", "mip_filter")
#: Reference shininess s of the approximation-error metric (see :func:`approximation_error`).

#: Run-time recombination, for the manifest and for shader authors.  Symbols:
#: Bf, Mf from layer f's LEAN pair, Bg, Mg from layer g's, C from the mixture.
RECOMBINE = {
    "weights": "t (layer f = layers[0]), u (layer g = layers[1]); any real values, chosen at run time",
    "inputs": "Bf, Mf: layer f's LEAN pair; Bg, Mg: layer g's; C: this mixture; all decoded as "
              "stored * scale + offset and sampled with the same UV and filter",
    "B.x": "t*Bf.x + u*Bg.x",
    "B.y": "t*Bf.y + u*Bg.y",
    "M.xx": "t*t*Mf.xx + u*u*Mg.xx + 2*t*u*C.xx",
    "M.yy": "t*t*Mf.yy + u*u*Mg.yy + 2*t*u*C.yy",
    "M.xy": "t*t*Mf.xy + u*u*Mg.xy + t*u*(C.xy + C.yx)",
    "Sigma": "[[M.xx - B.x*B.x, M.xy - B.x*B.y], [M.xy - B.x*B.y, M.yy - B.y*B.y]]; shade with Sigma + I/s",
    "N": "not recoverable from the layers; use normalize(B.x, B.y, 1) as the mean normal",
    "approximation": "without this texture: C.xx ~ Bf.x*Bg.x, C.yy ~ Bf.y*Bg.y, C.xy ~ Bf.x*Bg.y, "
                     "C.yx ~ Bg.x*Bf.y (exact only for layers uncorrelated within each footprint)",
    "valid_while": "the two layers keep this UV relation (no scrolling, scaling or rotating one against "
                   "the other); otherwise the mixture is stale",
    "roughness": "add 1/s once, at shading time (the layers carry no baked roughness)",
    "error_bound": "|M error| <= t^2 eps_V(f) + u^2 eps_V(g) + 2|t u| eps_C, |B error| <= |t| eps_B(f) + "
                   "|u| eps_B(g); eps_C = precision[container].variance_error_bound of this mixture",
}


# --------------------------------------------------------------------------
# The maths on float64 arrays
# --------------------------------------------------------------------------

def recombine(lean_f: np.ndarray, lean_g: np.ndarray, cross: np.ndarray, t: float, u: float) -> np.ndarray:
    """LEAN array (..., 8) of the layered surface ``t f + u g`` from its parts.

    ``lean_f``, ``lean_g``: (..., 8) in :data:`~leanbake.core.maths.CHANNELS` order;
    ``cross``: (..., 4) in :data:`~leanbake.core.maths.MIX_CHANNELS` order (exact
    mixture, or ``cross_moments(Bf, Bg)`` for the approximation).  B and M are
    exact; the N channels hold ``normalize(B.x, B.y, 1)`` (the true mean normal
    of the sum is not recoverable from the layers).

    Parameters
    ----------
    lean_f, lean_g : ndarray
        (..., 8) LEAN arrays of the layers (slopes in height per texel).
    cross : ndarray
        (..., 4) cross terms C.xx, C.yy, C.xy, C.yx.
    t, u : float
        Layer weights (dimensionless).

    Returns
    -------
    ndarray
        (..., 8) float64 LEAN array of ``t f + u g``.
    """
    b = t * lean_f[..., 3:5] + u * lean_g[..., 3:5]
    cxx, cyy, cxy, cyx = (cross[..., k] for k in range(4))
    tt, uu, tu = t * t, u * u, t * u
    m = np.stack([tt * lean_f[..., 5] + uu * lean_g[..., 5] + 2.0 * tu * cxx,
                  tt * lean_f[..., 6] + uu * lean_g[..., 6] + tu * (cxy + cyx),
                  tt * lean_f[..., 7] + uu * lean_g[..., 7] + 2.0 * tu * cyy], axis=-1)
    return np.concatenate([maths.normals_from_slopes(b), b, m], axis=-1)


def approximate_cross(lean_f: np.ndarray, lean_g: np.ndarray) -> np.ndarray:
    """The uncorrelated approximation of the cross terms, (..., 4): C ~ Bf Bg^T.

    Parameters
    ----------
    lean_f, lean_g : ndarray
        (..., 8) LEAN arrays of the layers.

    Returns
    -------
    ndarray
        (..., 4) in :data:`~leanbake.core.maths.MIX_CHANNELS` order.
    """
    return maths.cross_moments(lean_f[..., 3:5], lean_g[..., 3:5])


#: The largest |weight| the approximation-error metric takes.  Not :func:`max_combine_weight`:
#: that keeps the weighted *slopes* inside float64, but the metric also squares them (the
#: recombined M = t^2 Mf + ..., B B^T) and multiplies those squares (det S), so its largest
#: intermediate is about ((|t| + |u|) MAX_SLOPE)^4.  At this bound that is at most 1/16 of
#: float64's largest value: nothing overflows, and no ``inf - inf`` makes a NaN.  (No lower
#: bound: tiny or zero weights underflow to the exact 0 error of S = I/s.)
MAX_METRIC_WEIGHT = float(np.finfo(np.float64).max) ** 0.25 / (4.0 * maths.MAX_SLOPE)


def check_metric(weights, shininess: float) -> None:
    """BadInput unless the error metric's weights are finite and at most :data:`MAX_METRIC_WEIGHT`
    in magnitude, and ``shininess`` is positive and finite.

    Parameters
    ----------
    weights : iterable of float
        (t, u).
    shininess : float
        Reference Blinn-Phong exponent.

    Returns
    -------
    None
    """
    if not all(np.isfinite(w) for w in weights):
        raise BadInput(f"weights {list(weights)} must be finite numbers")
    if any(abs(w) > MAX_METRIC_WEIGHT for w in weights):
        raise BadInput(f"weights {list(weights)}: each |weight| must be at most {MAX_METRIC_WEIGHT:.3g} for the "
                       "approximation error, or its squared moments leave float64's range")
    precision.check_shininess_value(shininess)


def approximation_error(levels_f: list[np.ndarray], levels_g: list[np.ndarray],
                        levels_c: list[np.ndarray], weights: tuple[float, float] = (1.0, 1.0),
                        shininess: float = precision.DEFAULT_SHININESS) -> dict:
    """What the run-time approximation C ~ Bf Bg^T costs, per mip level.

    Metric (stated in the result): at each texel compare the shading
    covariance ``S = Sigma + I/s`` of the exact recombination with ``S'`` of the
    approximation, both at ``weights`` (t, u), with reference shininess ``s``:

    * ``sigma_rel = ||S' - S||_2 / ||S||_2`` (spectral norms; dimensionless);
    * ``peak_rel = |sqrt(det S / det S') - 1|``, the relative error of the
      Beckmann lobe peak 1 / (2 pi sqrt(det S)), over texels where S' is
      positive definite; ``not_pd_texels`` counts the others (and those whose
      det S' is so near 0 that the ratio leaves float64).

    Every figure is finite for weights within :data:`MAX_METRIC_WEIGHT`
    (:func:`check_metric`).

    Each level reports the largest value over its texels; ``max_sigma_rel`` is
    the largest over all levels.  Inputs are float64 mip chains: (h, w, 8) LEAN
    levels of f and g and (h, w, 4) exact mixture levels.

    Parameters
    ----------
    levels_f, levels_g : list of ndarray
        (h, w, 8) float64 LEAN levels of the layers, without baked roughness.
    levels_c : list of ndarray
        (h, w, 4) float64 exact cross-term levels.
    weights : tuple of float
        (t, u).
    shininess : float
        Reference Blinn-Phong exponent s (> 0).

    Returns
    -------
    dict
        ``metric``, ``weights``, ``shininess``, ``max_sigma_rel``,
        ``max_peak_rel`` and per level ``{level, width, height, sigma_rel,
        peak_rel, not_pd_texels}``.
    """
    t, u = weights
    inv_s = 1.0 / shininess
    per_level = []
    for k, (lf, lg, lc) in enumerate(zip(levels_f, levels_g, levels_c)):
        exact = maths.sigma(recombine(lf, lg, lc, t, u))
        approx = maths.sigma(recombine(lf, lg, approximate_cross(lf, lg), t, u))
        s_exact = exact + np.array([inv_s, 0.0, inv_s])
        s_approx = approx + np.array([inv_s, 0.0, inv_s])
        rel = maths.spectral_norm2(approx - exact) / maths.spectral_norm2(s_exact)
        det_e = s_exact[..., 0] * s_exact[..., 2] - s_exact[..., 1] ** 2
        det_a = s_approx[..., 0] * s_approx[..., 2] - s_approx[..., 1] ** 2
        with np.errstate(over="ignore"):  # a det_a near 0 (S' singular to rounding): counted as not PD
            ratio = np.where((det_a > 0) & (s_approx[..., 0] > 0), det_e / np.where(det_a > 0, det_a, 1.0), np.inf)
        pd = np.isfinite(ratio)
        peak = np.abs(np.sqrt(ratio[pd]) - 1.0)
        h, w = lf.shape[:2]
        per_level.append({"level": k, "width": w, "height": h,
                          "sigma_rel": float(rel.max()),
                          "peak_rel": float(peak.max()) if peak.size else 0.0,
                          "not_pd_texels": int(np.count_nonzero(~pd))})
    return {
        "metric": "sigma_rel = max over texels of ||S_approx - S_exact||_2 / ||S_exact||_2 with "
                  "S = Sigma + I/s (spectral norm); peak_rel = max |sqrt(det S_exact / det S_approx) - 1|, "
                  "the relative error of the lobe peak",
        "weights": [float(t), float(u)], "shininess": float(shininess),
        "max_sigma_rel": max(lv["sigma_rel"] for lv in per_level),
        "max_peak_rel": max(lv["peak_rel"] for lv in per_level),
        "levels": per_level,
    }


# --------------------------------------------------------------------------
# Layers: images or manifests
# --------------------------------------------------------------------------

def options_from_record(record: dict, where: str) -> BakeOptions:
    """The :class:`BakeOptions` a manifest's ``options`` record was made with.

    Parameters
    ----------
    record : dict
        A manifest's ``options`` entry.
    where : str
        The manifest, for the message.

    Returns
    -------
    BakeOptions
        BadInput when this leanbake does not understand the record.
    """
    values = {k: v for k, v in record.items() if k != "nz_min"}
    try:
        values["formats"] = tuple(values.get("formats", BakeOptions().formats))
        return BakeOptions(**values)
    except (TypeError, BadInput) as e:
        raise BadInput(f"{where}: options not understood by this leanbake: {e}") from None


@dataclass
class Layer:
    """One layer as given: an image ``path`` with its ``options``, or a ``.lean.json`` manifest.

    ``name``: the base name of its LEAN pair when it is baked (images only).

    Parameters
    ----------
    path : str
        An image or a ``.lean.json`` manifest.
    options : BakeOptions
        The options an image layer is decoded and baked with.
    name : str, optional
        Base name of its LEAN pair (images only).
    """
    path: str
    options: BakeOptions
    name: str | None = None

    @property
    def is_manifest(self) -> bool:
        """Whether ``path`` names a LEAN manifest.

        Returns
        -------
        bool
            True for a ``.lean.json`` path.
        """
        return str(self.path).endswith(manifest.SUFFIX)


@dataclass
class LoadedLayer:
    """A layer decoded to level-0 slopes, with the records a manifest needs.

    Parameters
    ----------
    layer : Layer
        The layer as given.
    options : BakeOptions
        The options it was decoded with (a manifest's recorded ones).
    source : leanbake.core.pipeline.Source
        The decoded source (its ``slopes`` are (H, W, 2) texel-space).
    manifest_path : Path, optional
        The layer's LEAN manifest, when it has one.
    """
    layer: Layer
    options: BakeOptions
    source: pipeline.Source
    manifest_path: Path | None = None

    @property
    def size(self) -> tuple[int, int]:
        """The layer's size.

        Returns
        -------
        tuple of int
            (width, height) in texels.
        """
        return self.source.size


def _check_shared(where: str, layer_options: BakeOptions, options: BakeOptions) -> None:
    for key in SHARED_OPTIONS:
        if getattr(layer_options, key) != getattr(options, key):
            raise BadInput(f"{where}: baked with {key} = {getattr(layer_options, key)}, but the layers are "
                           f"combined with {key} = {getattr(options, key)}; use the same --{key.replace('_', '-')}")
    if layer_options.bake_roughness is not None:
        raise BadInput(f"{where}: has roughness baked in (1/{layer_options.bake_roughness:g}); layered "
                       "moments would carry it (t^2+u^2) times. Bake layers without --bake-roughness "
                       "and add 1/s once at shading time")


def load_layer(layer: Layer, options: BakeOptions, base_dir) -> LoadedLayer:
    """Decode a layer; ``options`` holds the settings every layer must share.

    A manifest layer is re-read from its recorded source with its recorded
    options, and fails as stale when the source's sha256 changed.

    Parameters
    ----------
    layer : Layer
        The layer.
    options : BakeOptions
        Holds :data:`SHARED_OPTIONS`, which the layer must match.
    base_dir : str or Path
        The directory the source record's path is made relative to.

    Returns
    -------
    LoadedLayer
    """
    if not layer.is_manifest:
        _check_shared(layer.path, layer.options, options)
        return LoadedLayer(layer, layer.options, pipeline.load_source(layer.path, layer.options, base_dir))
    doc = manifest.load(layer.path)
    if doc["kind"] != "lean" or "source" not in doc:
        raise BadInput(f"{layer.path}: a {doc['kind']} manifest cannot be a layer; give a LEAN bake of one source")
    opts = options_from_record(doc["options"], layer.path)
    _check_shared(layer.path, opts, options)
    src_path = Path(layer.path).parent / doc["source"]["path"]  # may lie anywhere; only read
    why = paths.regular_source(src_path)
    if why == "missing":
        raise BadInput(f"{layer.path}: its source {src_path} no longer exists")
    if why is not None:
        raise BadInput(f"{layer.path}: its source {src_path} {why}; not read")
    src = pipeline.load_source(src_path, opts, base_dir)
    if src.record["sha256"] != doc["source"]["sha256"]:
        raise BadInput(f"{layer.path}: stale: source {src_path} changed since this bake; bake it again")
    return LoadedLayer(layer, opts, src, Path(layer.path))


def _check_sizes(loaded: list[LoadedLayer]) -> None:
    sizes = {ll.size for ll in loaded}
    if len(sizes) > 1:
        desc = ", ".join(f"{ll.layer.path} is {ll.size[0]}x{ll.size[1]}" for ll in loaded)
        raise BadInput(f"layers of different sizes: {desc}; layers must share one UV grid")


def _layer_record(ll: LoadedLayer, outdir: Path, weight: float | None = None,
                  out: OutputSet | None = None) -> dict:
    """A layer's manifest record; a linked manifest staged in ``out`` is hashed there."""
    rec = {"source": ll.source.record, "options": ll.options.record()}
    if ll.layer.name:
        rec["name"] = ll.layer.name
    if weight is not None:
        rec["weight"] = float(weight)
    if ll.manifest_path is not None:
        rec["manifest"] = {"path": manifest.relpath(ll.manifest_path, outdir),
                           "sha256": sha256_file(out.path_of(ll.manifest_path) if out else ll.manifest_path)}
    return rec


# --------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------

def mix_manifest_path(outdir, name: str) -> Path:
    """Where the mixture manifest of ``name`` goes in ``outdir``.

    Parameters
    ----------
    outdir : str or Path
        The output directory.
    name : str
        The mixture's base name.

    Returns
    -------
    Path
        ``outdir / (name + MIX_SUFFIX)``.
    """
    return Path(outdir) / f"{name}{MIX_SUFFIX}"


def mixture_levels(bf: np.ndarray, bg: np.ndarray, options: BakeOptions) -> list[np.ndarray]:
    """Float64 mip chain (h, w, 4) of the cross terms of level-0 slopes ``bf``, ``bg`` (H, W, 2).

    Parameters
    ----------
    bf, bg : ndarray
        (H, W, 2) texel-space slopes of the layers.
    options : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    list of ndarray
        (h, w, 4) float64 per level in :data:`~leanbake.core.maths.MIX_CHANNELS` order.
    """
    return maths.mip_chain(maths.cross_moments(bf, bg), mip_filter=options.mip_filter, edge=options.edge)


def layer_levels(loaded: LoadedLayer, options: BakeOptions) -> list[np.ndarray]:
    """The layer's float64 LEAN chain without baked roughness (which layers never carry).

    Parameters
    ----------
    loaded : LoadedLayer
        The decoded layer.
    options : BakeOptions
        Mip filter and edge mode.

    Returns
    -------
    list of ndarray
        (h, w, 8) float64 per level in :data:`~leanbake.core.maths.CHANNELS` order.
    """
    return pipeline.lean_levels(loaded.source.slopes.b, options.replace(bake_roughness=None))


def layer_output_names(layers: list[Layer]) -> list[str | None]:
    """The base name each image layer is baked as (None for manifest layers), checked up front.

    Fails (BadInput) before anything is written when two different layers
    (other files, or other options) would be baked under one name, or a name
    is not a plain base name.

    Parameters
    ----------
    layers : list of Layer
        The layers.

    Returns
    -------
    list of str or None
        One entry per layer.
    """
    names: dict[str, tuple] = {}
    out: list[str | None] = []
    for layer in layers:
        if layer.is_manifest:
            out.append(None)
            continue
        name = layer.name or pipeline.default_name(layer.path)
        why = base_name_problem(name)
        if why:
            raise BadInput(f"layer name {name!r} {why}")
        key = (str(Path(layer.path).resolve()), layer.options)
        if names.setdefault(name, key) != key:
            raise BadInput(f"two different layers would both be baked as {name}; give them names "
                           "(--name-a/--name-b)")
        out.append(name)
    return out


def bake_image_layers(out: OutputSet, layers: list[Layer], outdir: Path, progress: Progress,
                      build: list[dict | None] | None = None,
                      loaded: list[LoadedLayer] | None = None) -> list[Layer]:
    """Stage every image layer's own LEAN pair in ``out``; returns the layers as manifests.

    ``loaded``: the layers already decoded by :func:`load_layer` (with
    ``outdir`` as base), so their sources are not decoded again.  Names are
    checked by :func:`layer_output_names` before anything is staged.

    Parameters
    ----------
    out : OutputSet
        Where the pairs are staged.
    layers : list of Layer
        The layers.
    outdir : Path
        The output directory.
    progress : Progress
        Progress lines.
    build : list of (dict or None), optional
        Per layer, the ``build`` record of its pair.
    loaded : list of LoadedLayer, optional
        The layers already decoded.

    Returns
    -------
    list of Layer
        The layers with every image layer replaced by its staged ``.lean.json``.
    """
    names = layer_output_names(layers)
    done = set()
    result = []
    for i, (layer, name) in enumerate(zip(layers, names)):
        if name is None:
            result.append(layer)
            continue
        if name not in done:
            pipeline.stage_bake(out, layer.path, outdir, layer.options, name=name, progress=progress,
                                build=None if build is None else build[i],
                                loaded=None if loaded is None else loaded[i].source)
            done.add(name)
        result.append(Layer(str(pipeline.manifest_path(outdir, name)), layer.options, name))
    return result


def mix(layers: list[Layer], outdir, options: BakeOptions = BakeOptions(), *, name: str | None = None,
        shininess: float = precision.DEFAULT_SHININESS, report_weights: tuple[float, float] = (1.0, 1.0),
        progress: Progress | None = None, build: dict | None = None,
        layer_build: list[dict | None] | None = None, root=None) -> dict:
    """Bake the mixture texture of two layers into ``outdir``; returns its manifest.

    Image layers are baked to their own LEAN pairs too (``NAME.lean*``) so the
    mixture can link them (path + sha256 of their manifests).  Everything is
    checked and decoded before anything is written, and the layer pairs and
    the mixture are one output set: a refused or failed mix changes nothing in
    ``outdir``.  ``options``: the containers, encodings and the
    :data:`SHARED_OPTIONS` of the mixture.  The manifest also records the
    recombination formulas and the :func:`approximation_error` at
    ``report_weights`` and ``shininess``.

    Parameters
    ----------
    layers : list of Layer
        Exactly two layers of one size.
    outdir : str or Path
        The output directory.
    options : BakeOptions
        Containers, encodings and shared options (no ``bake_roughness``).
    name : str, optional
        Base name (default: the layers' names joined, ``_mix``).
    shininess : float
        Reference Blinn-Phong exponent of the recorded approximation error.
    report_weights : tuple of float
        (t, u) of the recorded approximation error.
    progress : Progress, optional
        Progress lines (default quiet).
    build : dict, optional
        The mixture manifest's ``build`` record.
    layer_build : list of (dict or None), optional
        Per layer, the ``build`` record of its own pair.
    root : str or Path, optional
        A directory ``outdir`` lies in, reached from it through real directories only
        (a scene build's OUTDIR; see :class:`leanbake.fileio.OutputSet`).

    Returns
    -------
    dict
        The mixture manifest as written (``NAME.mix.json``).
    """
    if len(layers) != 2:
        raise BadInput(f"a mixture needs exactly two layers, got {len(layers)}")
    if options.bake_roughness is not None:
        raise BadInput("a mixture cannot carry baked roughness; add 1/s once at shading time")
    check_metric(report_weights, shininess)
    progress = progress or Progress(quiet=True)
    layer_names = layer_output_names(layers)
    if name is None:
        name = "_".join(n or pipeline.default_name(ly.path) for n, ly in zip(layer_names, layers)) + "_mix"
    why = base_name_problem(name)
    if why:
        raise BadInput(f"mixture name {name!r} {why}")
    written_options = options.resolved(False)  # no shininess check here: "auto" pixel formats write float16
    precision.check_engine(written_options)
    # Decode first so bad input fails before anything is written.
    loaded = [load_layer(layer, options, outdir) for layer in layers]
    _check_sizes(loaded)
    outdir = ensure_dir(outdir, root)
    progress.step(f"{name}: cross terms {loaded[0].size[0]}x{loaded[0].size[1]}")
    bf, bg = (ll.source.slopes.b for ll in loaded)
    levels_c = mixture_levels(bf, bg, options)
    approx = approximation_error(layer_levels(loaded[0], options), layer_levels(loaded[1], options),
                                 levels_c, report_weights, shininess)
    path = mix_manifest_path(outdir, name)
    with OutputSet(root) as out:
        out.read_only(*(layer.path for layer in layers))
        linked = bake_image_layers(out, layers, outdir, progress, layer_build, loaded)
        for i, layer in enumerate(linked):
            if not layers[i].is_manifest:
                loaded[i].manifest_path = Path(layer.path)
                loaded[i].layer = layer
        written = pipeline.write_textures(out, outdir, name, {"mix": levels_c}, MIX_LAYOUT, written_options, progress)
        doc = manifest.header("mixture", name, build)
        doc.update({
            "layers": [_layer_record(ll, outdir, out=out) for ll in loaded],
            "options": options.record(), "conventions": options.conventions(),
            "stats": {"texels": loaded[0].source.slopes.texels},
            "textures": written.records,
            "precision": {c: _mix_precision(coded["mix"]) for c, coded in written.encoded.items()},
            "recombine": RECOMBINE,
            "approximation": approx,
        })
        doc.update(precision.engine_entry(written_options, None, 0.0, doc["precision"]))
        # a layer baked here is staged, not yet renamed into place: read it where it is now
        layer_docs = [manifest.load(out.path_of(ll.manifest_path)) for ll in loaded] if options.shaders else None
        shaders_mod.stage(out, outdir, doc, options.shaders, layers=layer_docs)
        manifest.stage(out, path, doc)
    progress.step(f"{name}: done")
    return doc


def _mix_precision(coded) -> dict:
    """eps_C: the largest error of any stored cross term (actual and bound)."""
    actual, bound = float(coded.error.max()), float(coded.bound.max())
    return {"variance_error": actual, "variance_error_bound": bound,
            "max_safe_shininess": (1.0 / (2.0 * actual)) if actual > 0 else None,
            "description": "cross-term error eps_C; at t = u = 1 it adds up to 2 eps_C to the "
                           "recombined M (see recombine.error_bound)"}


def combined_slopes(loaded: list[LoadedLayer], weights: list[float]) -> tuple[np.ndarray, int]:
    """Level-0 slopes (H, W, 2) of ``sum_i w_i f_i`` and the number of texels clamped.

    Slopes are linear in the heights, so for height layers this equals the
    slopes of the combined height field ``sum_i w_i * height_scale_i * f_i``.

    Parameters
    ----------
    loaded : list of LoadedLayer
        Layers of one size.
    weights : list of float
        One weight per layer.

    Returns
    -------
    b : ndarray
        (H, W, 2) float64 texel-space slopes, clamped to ``MAX_SLOPE``.
    clamped : int
        Texels clamped.
    """
    b = sum(w * ll.source.slopes.b for w, ll in zip(weights, loaded))  # finite: max_combine_weight
    return maths.clamp_slopes(b)


def max_combine_weight(layers: int) -> float:
    """The largest |weight| :func:`combine` takes with ``layers`` layers.

    Each layer's slopes are clamped to :data:`leanbake.core.maths.MAX_SLOPE`, so at this bound
    the weighted sum of ``layers`` of them stays inside float64 (with a factor 2 to spare for
    rounding): no slope is infinite, and none is ``inf - inf`` = NaN.

    Parameters
    ----------
    layers : int
        Layers combined (>= 1).

    Returns
    -------
    float
        float64's largest value / (2 * MAX_SLOPE * layers).
    """
    return float(np.finfo(np.float64).max) / (2.0 * maths.MAX_SLOPE * max(1, layers))


def combine(layers: list[Layer], weights: list[float], outdir, options: BakeOptions = BakeOptions(), *,
            name: str | None = None, progress: Progress | None = None, build: dict | None = None,
            root=None) -> dict:
    """Bake one LEAN pair of the layered surface ``sum_i w_i f_i`` (kind ``combined``).

    ``layers``: two or more images or LEAN manifests of one size; ``weights``:
    one real number per layer.  Writes ``NAME.lean1/.lean2`` and ``NAME.lean.json``.
    Like a bake, it fails (BadInput, nothing written) when more than
    ``options.max_clamped`` of the combined surface's texels are clamped.

    Parameters
    ----------
    layers : list of Layer
        Two or more layers of one size.
    weights : list of float
        One finite weight per layer.
    outdir : str or Path
        The output directory.
    options : BakeOptions
        Bake options.
    name : str, optional
        Base name (default: the layers' names joined, ``_combined``).
    progress : Progress, optional
        Progress lines (default quiet).
    build : dict, optional
        The manifest's ``build`` record.
    root : str or Path, optional
        A directory ``outdir`` lies in, reached from it through real directories only
        (a scene build's OUTDIR; see :class:`leanbake.fileio.OutputSet`).

    Returns
    -------
    dict
        The manifest as written.
    """
    if len(layers) < 2:
        raise BadInput(f"combining needs at least two layers, got {len(layers)}")
    if len(weights) != len(layers):
        raise BadInput(f"{len(weights)} weights for {len(layers)} layers; give one weight per layer")
    if not all(np.isfinite(w) for w in weights):
        raise BadInput(f"weights {weights} must be finite numbers")
    limit = max_combine_weight(len(layers))
    if any(abs(w) > limit for w in weights):
        raise BadInput(f"weights {weights}: each |weight| must be at most {limit:.4g} with {len(layers)} layers, "
                       "or the combined slopes leave float64's range")
    progress = progress or Progress(quiet=True)
    if name is None:
        name = "_".join(pipeline.default_name(ly.path) for ly in layers) + "_combined"
    why = base_name_problem(name)
    if why:
        raise BadInput(f"output name {name!r} {why}")
    written_options = options.resolved(False)  # no shininess check here: "auto" pixel formats write float16
    precision.check_engine(written_options)
    loaded = [load_layer(layer, options.replace(bake_roughness=None), outdir) for layer in layers]
    _check_sizes(loaded)
    outdir = ensure_dir(outdir, root)
    progress.step(f"{name}: combining {len(loaded)} layers")
    b, clamped = combined_slopes(loaded, weights)
    # bake's --max-clamped check on the sum; each layer's invalid texels were checked as it loaded
    inputs.check_clamp_counts(f"{name} (the combined surface)", int(b.shape[0] * b.shape[1]), clamped, 0,
                              options.max_clamped)
    roles = pipeline.lean_roles(b, options)
    b_max = float(np.abs(b).max())  # the mean slope never exceeds level 0's
    texel, _ = precision.texel_records(roles, options.pixel_formats())
    path = pipeline.manifest_path(outdir, name)
    with OutputSet(root) as out:
        out.read_only(*(layer.path for layer in layers))
        written = pipeline.write_textures(out, outdir, name, roles, pipeline.LEAN_LAYOUT, written_options, progress)
        doc = manifest.header("combined", name, build)
        doc.update({
            "layers": [_layer_record(ll, outdir, w) for ll, w in zip(loaded, weights)],
            "options": options.record(), "conventions": options.conventions(),
            "stats": {"texels": int(b.shape[0] * b.shape[1]), "clamped_texels": clamped,
                      "invalid_texels": sum(ll.source.slopes.invalid for ll in loaded)},
            "textures": written.records,
            "precision": precision.manifest_precision(b_max, written.encoded, texel),
        })
        doc.update(precision.engine_entry(written_options, roles, b_max, doc["precision"]))
        shaders_mod.stage(out, outdir, doc, options.shaders)
        manifest.stage(out, path, doc)
    progress.step(f"{name}: done")
    return doc


def report(layers: list[Layer], options: BakeOptions = BakeOptions(), *,
           weights: tuple[float, float] = (1.0, 1.0), shininess: float = precision.DEFAULT_SHININESS) -> dict:
    """:func:`approximation_error` of two layers, computed without writing anything.

    Parameters
    ----------
    layers : list of Layer
        Exactly two layers of one size.
    options : BakeOptions
        Shared options, mip filter and edge mode.
    weights : tuple of float
        (t, u).
    shininess : float
        Reference Blinn-Phong exponent.

    Returns
    -------
    dict
        As :func:`approximation_error`.
    """
    if len(layers) != 2:
        raise BadInput(f"the approximation error is measured for two layers, got {len(layers)}")
    check_metric(weights, shininess)
    loaded = [load_layer(layer, options.replace(bake_roughness=None), ".") for layer in layers]
    _check_sizes(loaded)
    bf, bg = (ll.source.slopes.b for ll in loaded)
    return approximation_error(layer_levels(loaded[0], options), layer_levels(loaded[1], options),
                               mixture_levels(bf, bg, options), weights, shininess)
