"""``leanbake preview``: a receding plane shaded four ways, side by side.

Scene (world = tangent space: the plane is z = 0, its normal +z; texture
column = +x, texture "up" (decreasing row, the gl convention) = +y):

* a pinhole camera at height :data:`CAMERA_HEIGHT` looking along +y, tilted
  down by :data:`PITCH_DEG`, vertical field of view :data:`FOV_DEG`;
* the texture tiles the plane (wrap) at :data:`TEXELS_PER_UNIT`, so the near
  rows are magnified and the distant ones strongly minified;
* one directional light placed at the mirror direction of the view ray at
  :data:`HIGHLIGHT_ROW` (a fraction of the image height from the top), so
  the highlight of a flat mirror would sit on the distant, minified region.

Each pixel's level of detail is ``log2`` of the longer screen-space
derivative of the texel coordinates (as a GPU computes it), and the textures
are sampled trilinearly (bilinear in the two nearest levels, then a lerp),
with wrap.  Techniques (from :mod:`leanbake.evaluation.techniques`, textures quantized as
EXR half): plain normal map, Toksvig and LEAN, each shaded with
:func:`leanbake.evaluation.shading.specular` times ``l.z``.  The ground truth
supersamples each pixel on a jittered n x n grid (:func:`subsample_offsets`): at each sub-sample the base-level
slope (bilinear in level 0) with its own Beckmann lobe of variance 1/s.

The plane itself is drawn in a faint grey (display value :data:`GROUND_GREY`)
for context.  All panels share one exposure (the ground truth's 99.5th percentile maps to
white) and a 1/2.2 display gamma.
"""

from __future__ import annotations

import math

import numpy as np

from leanbake.evaluation import limits, techniques
from leanbake.evaluation import shading
from leanbake.core.encoding import ENCODINGS, encode_levels
from leanbake.errors import BadInput
from leanbake import fileio
from leanbake.fileio import OutputSet
from leanbake.formats import png

CAMERA_HEIGHT = 1.0
PITCH_DEG = 20.0
FOV_DEG = 50.0
TEXELS_PER_UNIT = 48.0
HIGHLIGHT_ROW = 0.22
PANELS = (("plain", "plain normal map"), ("toksvig", "Toksvig"), ("lean", "LEAN"),
          ("truth", "ground truth (supersampled)"))
LABEL_HEIGHT = 22
GROUND_GREY = 0.08


def camera_rays(width: int, height: int, jitter: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """(height, width, 3) unit ray directions through pixel positions (+jitter in [0, 1)).

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    jitter : tuple of float
        Offset (x, y) inside each pixel, in pixels.

    Returns
    -------
    ndarray
        (height, width, 3) float64 unit directions, tangent space of the plane
        (z up), the camera pitched down by :data:`PITCH_DEG`.
    """
    pitch = math.radians(PITCH_DEG)
    fwd = np.array([0.0, math.cos(pitch), -math.sin(pitch)])
    up = np.array([0.0, math.sin(pitch), math.cos(pitch)])
    right = np.array([1.0, 0.0, 0.0])
    tan = math.tan(math.radians(FOV_DEG) / 2)
    j, i = np.meshgrid(np.arange(width) + jitter[0], np.arange(height) + jitter[1])
    x = (2 * j / width - 1) * tan * width / height
    y = (1 - 2 * i / height) * tan
    return shading.normalize(fwd + x[..., None] * right + y[..., None] * up)


def plane_hit(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texel coordinates (col, row) (float, unwrapped) where rays hit z = 0; NaN above the horizon.

    Parameters
    ----------
    rays : ndarray
        (..., 3) unit ray directions from the camera.

    Returns
    -------
    col, row : ndarray
        (...) float64 base-texel coordinates (unwrapped), NaN where a ray misses.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays[..., 2] < -1e-6, CAMERA_HEIGHT / -rays[..., 2], np.nan)
    px, py = rays[..., 0] * t, rays[..., 1] * t
    return px * TEXELS_PER_UNIT, -py * TEXELS_PER_UNIT


def level_of_detail(col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """log2 of the longer screen-space derivative of the texel coordinates (>= 0).

    Parameters
    ----------
    col, row : ndarray
        (height, width) base-texel coordinates per pixel.

    Returns
    -------
    ndarray
        (height, width) float64 mip level, >= 0.
    """
    dcx, dcy = np.gradient(col, axis=1), np.gradient(col, axis=0)
    drx, dry = np.gradient(row, axis=1), np.gradient(row, axis=0)
    rho = np.maximum(np.hypot(dcx, drx), np.hypot(dcy, dry))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.maximum(np.log2(rho), 0.0)


def bilinear(level: np.ndarray, col: np.ndarray, row: np.ndarray, base: tuple[int, int]) -> np.ndarray:
    """Bilinear, wrapping fetch from (h, w, C) ``level`` at base-texel coordinates (P,).

    Parameters
    ----------
    level : ndarray
        (h, w, C) one mip level.
    col, row : ndarray
        (P,) base-texel coordinates (texel centres at +0.5).
    base : tuple of int
        Level-0 (width, height).

    Returns
    -------
    ndarray
        (P, C) float64.
    """
    h, w = level.shape[:2]
    x = col * (w / base[0]) - 0.5
    y = row * (h / base[1]) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    return ((1 - fy) * ((1 - fx) * level[y0, x0] + fx * level[y0, x1])
            + fy * ((1 - fx) * level[y1, x0] + fx * level[y1, x1]))


def trilinear(levels: list[np.ndarray], col, row, lod) -> np.ndarray:
    """Trilinear fetch (P, C) at base-texel coordinates and per-pixel ``lod`` (P,).

    Parameters
    ----------
    levels : list of ndarray
        (h, w, C) mip chain, level 0 first.
    col, row : ndarray
        (P,) base-texel coordinates.
    lod : ndarray
        (P,) mip level, clipped to the chain.

    Returns
    -------
    ndarray
        (P, C) float64.
    """
    base = (levels[0].shape[1], levels[0].shape[0])
    lod = np.clip(lod, 0, len(levels) - 1)
    k = np.minimum(np.floor(lod).astype(int), len(levels) - 1)
    f = (lod - k)[:, None]
    out = np.zeros((len(col), levels[0].shape[2]))
    for L in np.unique(k):
        m = k == L
        a = bilinear(levels[L], col[m], row[m], base)
        b = bilinear(levels[min(L + 1, len(levels) - 1)], col[m], row[m], base)
        out[m] = (1 - f[m]) * a + f[m] * b
    return out


def light_direction(width: int, height: int) -> np.ndarray:
    """The mirror direction of the view ray at the centre column, HIGHLIGHT_ROW from the top.

    Parameters
    ----------
    width, height : int
        Image size in pixels.

    Returns
    -------
    ndarray
        (3,) unit direction to the light, tangent space.
    """
    d = camera_rays(width, height)[int(HIGHLIGHT_ROW * height), width // 2]
    return shading.normalize(np.array([d[0], d[1], -d[2]]))


def radiance(l, v, center, sigma, s) -> np.ndarray:
    """Reflected radiance per unit irradiance: BRDF * l.z (F = 1, G = 1).

    Parameters
    ----------
    l, v : ndarray
        (..., 3) directions to the light and the viewer.
    center : ndarray
        (..., 2) lobe centres, slopes.
    sigma : ndarray
        (..., 3) covariances without 1/s.
    s : float
        Blinn-Phong exponent.

    Returns
    -------
    ndarray
        (...) float64, 1/sr.
    """
    return shading.specular(l, v, center, sigma, s) * np.maximum(l[..., 2], 0.0)


#: Peak bytes per panel pixel of a preview: the rays, texel coordinates, derivatives and level
#: of detail, each panel's trilinear fetches and radiance, the truth's subset sums and the
#: composed RGB image.  Measured (peak RSS less the run's baseline, 1024x1024): about 500 B;
#: rounded up.
PIXEL_BYTES = 560
#: Ground-truth sub-samples (width x height x supersample^2) of a preview, at most: the
#: largest documented setting, 320x200 at --supersample 64 (2.6e8, 150 s here), fits; the
#: truth's time grows with it, about 0.6 us a sub-sample.
MAX_SUBSAMPLES = 1 << 28


def check_size(width: int, height: int, supersample: int) -> None:
    """Refuse, before any work, a panel size past the memory budget or a truth past :data:`MAX_SUBSAMPLES`.

    Parameters
    ----------
    width, height : int
        Panel size in pixels.
    supersample : int
        Ground-truth sub-samples per pixel along each axis.

    Returns
    -------
    None
        BadInput naming the options and the limit.
    """
    limits.check_memory(width * height * PIXEL_BYTES, f"--width {width} --height {height}: "
                        f"{width * height} pixels per panel", "lower --width or --height")
    if width * height * supersample ** 2 > MAX_SUBSAMPLES:
        raise BadInput(f"--width {width} --height {height} --supersample {supersample}: "
                       f"{width * height * supersample ** 2} ground-truth sub-samples, more than the limit "
                       f"of {MAX_SUBSAMPLES}; lower --supersample, --width or --height")


CI_TARGET = 0.1  # preview figures whose ci95 exceeds this fraction of their value are warned about
TRUTH_SUBSETS = 4  # the truth's sub-samples are dealt round-robin into this many subsets


def truth_from_subsets(sums: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth and the variance of its estimate, per pixel, from subset sums.

    Parameters
    ----------
    sums : ndarray
        (K, H, W) sums of the sub-samples' radiance dealt round-robin into K subsets.
    count : int
        Sub-samples in all (the subsets hold ``count // K`` or one more each).

    Returns
    -------
    truth, variance : ndarray
        (H, W) each: the mean over every sub-sample, and the variance of that mean estimated
        from the spread of the subset means (zero when there are fewer than two subsets).
    """
    K = sums.shape[0]
    sizes = np.array([len(range(k, count, K)) for k in range(K)], float)
    truth = sums.sum(0) / count
    used = sizes > 0
    if used.sum() < 2:
        return truth, np.zeros_like(truth)
    means = sums[used] / sizes[used][:, None, None]
    # weighted spread of the subset means; the mean of count samples has variance sigma^2 / count
    w = sizes[used][:, None, None]
    sigma2 = np.sum(w * (means - truth) ** 2, 0) / (used.sum() - 1)
    return truth, sigma2 / count


#: The truth's noise-corrected mean square must exceed this fraction of its raw mean square for
#: a relative error to exist: below it the two terms cancel to rounding (a pixel with one lit
#: sub-sample of four has variance estimate exactly truth^2, so an unresolved truth gives 0).
RESOLVED_FRACTION = 1e-9


def relative_figure(e2: float, v_e2: float, n2: float, v_n2: float) -> dict:
    """sqrt(e2 / n2) with its delta-method ci95, or ``None`` for both when it does not exist.

    sd = 0.5 / r * sqrt(v_e2 / n2^2 + r^4 v_n2 / n2^2) for r = sqrt(e2 / n2), computed as
    0.5 / r * hypot(sqrt(v_e2) / n2, r^2 sqrt(v_n2) / n2): n2 is divided out before any
    square is taken, so a tiny n2 neither underflows to a division by zero nor overflows.

    Parameters
    ----------
    e2, v_e2 : float
        The squared error's mean and the variance of that mean (radiance^2, radiance^4).
    n2, v_n2 : float
        The truth's mean square and its variance, the same units; ``n2 <= 0`` means the truth
        is not resolved.

    Returns
    -------
    dict
        ``{"value", "ci95"}``, dimensionless; both ``None`` when n2 <= 0 or either is past
        float range (JSON ``null``).
    """
    none = {"value": None, "ci95": None}
    if not n2 > 0:
        return none
    rel2 = e2 / n2
    value = math.sqrt(rel2)
    if value > 0:
        sd = 0.5 / value * math.hypot(math.sqrt(v_e2) / n2, rel2 * math.sqrt(v_n2) / n2)
    else:
        sd = math.sqrt(math.sqrt(v_e2) / n2)
    ci95 = 1.96 * sd
    return {"value": value, "ci95": ci95} if math.isfinite(value) and math.isfinite(ci95) else none


def describe_figure(figure: dict) -> str:
    """``VALUE ± CI95`` of a :func:`relative_figure` for a message, ``n/a`` when it does not exist."""
    if figure["value"] is None:
        return "n/a"
    return f"{figure['value']:.3g} ± {figure['ci95']:.2g}"


def panel_errors(images: dict, keys) -> dict[str, dict]:
    """Each panel's relative RMS error against the truth, corrected for the truth's own noise, with ci95.

    The truth is a Monte Carlo estimate T' = T + e with E[e] = 0 and per-pixel variance v
    (``truth_var``), so mean((X - T')^2) over-states mean((X - T)^2) by mean(v), and mean(T'^2)
    over-states mean(T^2) by the same.  Both are subtracted.  The ci95 is the delta method on
    the ratio, with Var(mean((X - T')^2)) ~ 4 mean((X - T)^2 v) / P^2 over P pixels (the
    truth's noise is independent from pixel to pixel).  Radiances are first divided by the
    brightest pixel's (the ratios do not change).  When mean(T'^2) - mean(v) is not above
    :data:`RESOLVED_FRACTION` of mean(T'^2) (a black truth, or every lit pixel lit by one
    sub-sample) there is no relative error: value and ci95 are ``None``.

    Parameters
    ----------
    images : dict
        :func:`render`'s panels, with ``truth`` and ``truth_var``.
    keys : iterable of str
        The panels to compare.

    Returns
    -------
    dict
        key -> ``{"value", "ci95"}``, dimensionless (see :func:`relative_figure`).
    """
    truth, var = images["truth"], images["truth_var"]
    keys = list(keys)
    # in units of the brightest pixel: the figures are ratios, a dim truth's radiance^4 terms
    # would underflow and a bright panel's squares over a dim truth's peak could overflow
    peak = max(float(np.max(np.abs(images[k]))) for k in ["truth", *keys])
    unit = peak if peak > 0 else 1.0
    truth, var = truth / unit, var / unit ** 2
    P = truth.size
    m2 = float(np.mean(truth ** 2))
    norm2 = m2 - float(np.mean(var))
    if not norm2 > RESOLVED_FRACTION * m2:
        norm2 = 0.0
    v_n2 = 4.0 * float(np.sum(truth ** 2 * var)) / P ** 2
    out = {}
    for k in keys:
        d2 = (images[k] / unit - truth) ** 2
        e2 = max(float(np.mean(d2 - var)), 0.0)
        v_e2 = 4.0 * float(np.sum(np.maximum(d2 - var, 0.0) * var)) / P ** 2 + 2.0 * float(np.sum(var ** 2)) / P ** 2
        out[k] = relative_figure(e2, v_e2, norm2, v_n2)
    return out


def subsample_offsets(n: int, seed: int = 0) -> list[tuple[float, float]]:
    """The ground truth's n x n sub-pixel offsets: one seeded random point in each cell of an n x n grid.

    A jittered (stratified) pattern rather than the cell centres: a regular lattice of samples
    resonates with periodic maps in minified pixels (where a pixel covers many texels), and its
    error then moves up and down with n instead of converging.  The same offsets serve every pixel
    and both renderers (numpy and GPU).

    Parameters
    ----------
    n : int
        Sub-samples per pixel along each axis (values below 1 count as 1).
    seed : int
        Random seed.

    Returns
    -------
    list of (float, float)
        n^2 offsets (x, y) in [0, 1), in pixels.
    """
    n = max(1, int(n))
    u = np.random.default_rng([seed, n]).random((n, n, 2))
    return [((a + u[a, b, 0]) / n, (b + u[a, b, 1]) / n) for a in range(n) for b in range(n)]


def render(surface: techniques.Surface, s: float, options, width: int = 320, height: int = 200,
           supersample: int = 8) -> dict[str, np.ndarray]:
    """Linear radiance images (height, width) per panel key of :data:`PANELS`.

    Parameters
    ----------
    surface : Surface
        The input's level-0 slopes.
    s : float
        Blinn-Phong exponent.
    options : BakeOptions
        Mip filter, edge mode (the panels are stored as half floats).
    width, height : int
        Panel size in pixels.
    supersample : int
        Ground-truth samples per pixel along each axis.

    Returns
    -------
    dict
        Panel key -> (height, width) float64 radiance, and ``ground``: the
        (height, width) bool mask of pixels on the plane.
    """
    rays = camera_rays(width, height)
    col, row = plane_hit(rays)
    ground = np.isfinite(col)
    lod = level_of_detail(np.where(ground, col, 0.0), np.where(ground, row, 0.0))
    l = light_direction(width, height)
    v = -rays[ground]
    out = {}
    opt = options.replace(bake_roughness=None)
    for key, _ in PANELS[:3]:
        tech = techniques.BY_NAME[key]
        texels = {}
        for role, levels in tech.bake(surface, opt).items():
            decoded = encode_levels(levels, ENCODINGS["half"]).decoded
            texels[role] = trilinear(decoded, col[ground], row[ground], lod[ground])
        center, sigma = techniques.technique_lobe(tech, texels, s, surface)
        img = np.zeros((height, width))
        img[ground] = radiance(l, v, center, sigma, s)
        out[key] = img
    offsets = subsample_offsets(supersample)
    sums = np.zeros((TRUTH_SUBSETS, height, width))
    for k, jitter in enumerate(offsets):
        r = camera_rays(width, height, jitter)
        c2, r2 = plane_hit(r)
        g = np.isfinite(c2)
        slope = bilinear(surface.b, c2[g], r2[g], surface.size)
        sums[k % TRUTH_SUBSETS][g] += radiance(l, -r[g], slope, np.zeros(3), s)
    out["truth"], out["truth_var"] = truth_from_subsets(sums, len(offsets))
    out["ground"] = ground
    return out


def _label(text: str, width: int) -> np.ndarray:
    """(LABEL_HEIGHT, width) grey-level image of ``text`` rendered with matplotlib (Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    dpi = 100
    fig = Figure(figsize=(width / dpi, LABEL_HEIGHT / dpi), dpi=dpi, facecolor="black")
    canvas = FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, text, color="white", ha="center", va="center", fontsize=10)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())[:LABEL_HEIGHT, :width, :3]
    return rgba.mean(axis=-1) / 255.0


def read_precision_map(path, size: tuple[int, int]) -> np.ndarray:
    """Level 0 of a ``bake --precision-map`` EXR: s_max per texel (H, W), for a map of ``size`` (w, h).

    Parameters
    ----------
    path : str or Path
        The EXR.
    size : tuple of int
        (width, height) of the input it must match.

    Returns
    -------
    ndarray
        (H, W) float64 safe Blinn-Phong exponent per texel (+inf: unbounded).
    """
    from leanbake.formats import exr

    fileio.require_regular_file(path)  # in the words of every other input: nothing else is opened
    img = exr.read_exr(str(path))
    if img.attributes.get("leanbake:semantics") != "texel_safe_shininess" or img.levels[0].shape[2] != 1:
        raise BadInput(f"{path}: not a leanbake precision map (bake --precision-map)")
    if (img.width, img.height) != tuple(size):
        raise BadInput(f"{path}: precision map is {img.width}x{img.height}, the input {size[0]}x{size[1]}")
    return np.asarray(img.levels[0][..., 0], dtype=np.float64)


def flagged_pixels(smax: np.ndarray, s: float, width: int, height: int) -> np.ndarray:
    """(height, width) mask of plane pixels whose level-0 texel (nearest, wrap) has s_max < s.

    Parameters
    ----------
    smax : ndarray
        (H, W) s_max per texel.
    s : float
        Blinn-Phong exponent.
    width, height : int
        Panel size in pixels.

    Returns
    -------
    ndarray
        (height, width) bool.
    """
    rays = camera_rays(width, height)
    col, row = plane_hit(rays)
    ground = np.isfinite(col)
    h, w = smax.shape
    out = np.zeros((height, width), dtype=bool)
    c = np.floor(col[ground]).astype(np.int64) % w
    r = np.floor(row[ground]).astype(np.int64) % h
    out[ground] = smax[r, c] < s
    return out


def compose(images: dict[str, np.ndarray], labels: bool = True) -> np.ndarray:
    """Panels side by side with labels above, tone-mapped: (H, W, 3) float in [0, 1].

    ``images["flagged"]`` (optional): a mask drawn in red over the LEAN panel
    (texels the per-texel precision criterion flags at this s).

    Parameters
    ----------
    images : dict
        As :func:`render` returns, optionally with ``flagged``.
    labels : bool
        Draw the panel labels.

    Returns
    -------
    ndarray
        (H, W, 3) float64 display values (gamma 2.2), white at the truth's
        99.5th percentile.
    """
    truth = images["truth"]
    white = float(np.percentile(truth[truth > 0], 99.5)) if np.any(truth > 0) else 1.0
    cols = []
    for key, text in PANELS:
        img = np.clip(images[key] / white, 0, 1) ** (1 / 2.2)
        if "ground" in images:       # a faint plane, the same in every panel, for context
            img = np.maximum(img, np.where(images["ground"], GROUND_GREY, 0.0))
        rgb = np.repeat(img[..., None], 3, axis=-1)
        if key == "lean" and "flagged" in images:
            m = images["flagged"]
            rgb[m] = 0.5 * rgb[m] + 0.5 * np.array([1.0, 0.0, 0.0])
        if labels:
            lab = np.repeat(_label(text, img.shape[1])[..., None], 3, axis=-1)
            rgb = np.concatenate([lab, rgb], axis=0)
        cols.append(rgb)
        cols.append(np.full((rgb.shape[0], 2, 3), 0.35))
    return np.concatenate(cols[:-1], axis=1)


def write_png(outputs: OutputSet, path, rgb: np.ndarray) -> None:
    """Stage (H, W, 3) values in [0, 1] as an 8-bit sRGB PNG ``path`` in ``outputs``.

    The PNG is encoded in memory (:func:`leanbake.formats.png.encode_rgb8`) and written to the
    staged file by this process, so a failed write (a full disk) is an error here. OpenImageIO's
    PNG writer did not report one: it said the file was written and left it empty.

    Parameters
    ----------
    outputs : OutputSet
        Where the PNG is staged; it replaces ``path`` when the set commits.
    path : str or Path
        The PNG's final name.
    rgb : ndarray
        (H, W, 3) display values in [0, 1] (clipped).

    Returns
    -------
    None
        OutputError on a failed write.
    """
    data = np.ascontiguousarray(np.rint(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    outputs.write_bytes(path, png.encode_rgb8(data))


def preview(surface: techniques.Surface, s: float, options, path, *, width: int = 320, height: int = 200,
            supersample: int = 8, gpu: bool = False, precision_map=None, source=None) -> dict:
    """Render, compose and write the preview; returns a summary with panel errors.

    ``gpu``: shade the panels on the GPU through the generated GLSL
    (:mod:`leanbake.evaluation.preview_gpu`) instead of numpy.

    ``rmse_vs_truth``: per technique, the RMS radiance difference from the
    ground truth panel divided by the truth's RMS (linear, before tone mapping).
    ``precision_map``: a ``bake --precision-map`` EXR of this input; pixels
    whose level-0 texel has s_max < s are tinted red in the LEAN panel
    (``flagged_pixels`` in the summary counts them).

    Parameters
    ----------
    surface : Surface
        The input's level-0 slopes.
    s : float
        Blinn-Phong exponent.
    options : BakeOptions
        Mip filter and edge mode.
    path : str or Path
        The ``.png`` to write.
    width, height : int
        Panel size in pixels.
    supersample : int
        Ground-truth samples per pixel along each axis.
    gpu : bool
        Render on the GPU.
    precision_map : str or Path, optional
        A precision-map EXR of this input.
    source : str or Path, optional
        The input file ``surface`` was read from. Neither it nor ``precision_map`` is ever
        replaced by the preview (OutputError when ``path`` names one).

    Returns
    -------
    dict
        ``path``, ``shininess``, panel size, ``renderer``, ``rmse_vs_truth``
        (dimensionless; ``None`` for a truth not resolved, see :func:`panel_errors`),
        ``warnings`` and, with a precision map, ``flagged_pixels``.  The PNG is
        staged and replaces ``path`` only once everything is computed.
    """
    if not str(path).lower().endswith(".png"):
        raise BadInput(f"{path}: the preview is written as PNG; give a .png file name")
    check_size(width, height, supersample)
    out = OutputSet()
    out.read_only(*(p for p in (source, precision_map) if p is not None))
    out.check_target(path)  # an input named as the output: refused before the render, not after it
    smax = None if precision_map is None else read_precision_map(precision_map, surface.size)
    if gpu:
        from leanbake.evaluation import preview_gpu
        images = preview_gpu.render(surface, s, options, width, height, supersample)
    else:
        images = render(surface, s, options, width, height, supersample)
    if smax is not None:
        images["flagged"] = flagged_pixels(smax, s, width, height)
    figures = panel_errors(images, [k for k, _ in PANELS[:3]])
    rgb = compose(images)
    with out:   # everything is computed: only the write itself can fail now
        write_png(out, path, rgb)
    errs = {k: f["value"] for k, f in figures.items()}
    unresolved = [k for k, f in figures.items() if f["value"] is None]
    loose = [k for k, f in figures.items()
             if f["value"] is not None and not f["ci95"] <= CI_TARGET * max(f["value"], 1e-12)]
    warnings = [f"the ground truth is not converged at --supersample {supersample}: "
                + ", ".join(f"{k} {describe_figure(figures[k])}" for k in loose)
                + f" (ci95 above {CI_TARGET:.0%}); raise --supersample"] if loose else []
    if unresolved:
        warnings.append(f"the ground truth is not resolved at --supersample {supersample}: its mean "
                        "square is within its own noise, so there is no relative error for "
                        + ", ".join(unresolved) + "; raise --supersample")
    return {"path": str(path), "shininess": s, "panel_width": width, "panel_height": height,
            "renderer": "gpu" if gpu else "numpy", "rmse_vs_truth": errs,
            "rmse_vs_truth_ci95": {k: f["ci95"] for k, f in figures.items()}, "warnings": warnings,
            **({"flagged_pixels": int(images["flagged"].sum())} if "flagged" in images else {})}
