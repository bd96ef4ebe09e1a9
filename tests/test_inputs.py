"""Input decoding against the documented rules: unorm 2c-1, float as is, 2-channel z
reconstruction, renormalization, n.z clamping and its counts, the Y conventions, exact
16-bit reading, and ``--kind auto``."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

from conftest import run_cli, undecodable_error_exr, write_image
from leanbake.core import pipeline
from leanbake.core import inputs
from leanbake.options import BakeOptions
from leanbake.errors import BadInput

NZ_MIN = 0.01  # the documented n.z clamp


def slopes_of(path, **kw) -> inputs.Slopes:
    img = inputs.read_image(path)
    return inputs.source_slopes(img, inputs.detect_kind(img, kw.pop("kind", "auto")), **kw)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_integer_inputs_read_exactly(tmp_path):
    """uint8 / uint16 read as c / (2^bits - 1) exactly in float64 (no float32 detour)."""
    k16 = np.arange(0, 65536, 61, dtype=np.uint16)[:1000].reshape(20, 50)
    img = inputs.read_image(write_image(tmp_path / "a.png", k16))
    assert img.pixel_type == "uint16" and img.unorm
    assert np.array_equal(img.pixels[..., 0], k16 / 65535.0)
    k8 = np.arange(256, dtype=np.uint8).reshape(16, 16)
    img = inputs.read_image(write_image(tmp_path / "b.png", k8))
    assert np.array_equal(img.pixels[..., 0], k8 / 255.0)


def test_unorm_normals_decode_as_2c_minus_1_and_renormalize(tmp_path, rng):
    """8-bit RGB: n = normalize(2 c / 255 - 1); slopes n.x / n.z, n.y / n.z."""
    c = rng.integers(0, 256, (6, 7, 3)).astype(np.uint8)
    c[..., 2] = rng.integers(200, 256, (6, 7))
    s = slopes_of(write_image(tmp_path / "n.png", c))
    v = 2 * c.astype(np.float64) / 255 - 1
    assert s.kind == "normal"
    assert np.allclose(s.b, v[..., :2] / v[..., 2:3], rtol=1e-12, atol=1e-15)
    n, _ = inputs.decode_normals(inputs.read_image(tmp_path / "n.png"))
    assert np.allclose(n, unit(v), atol=1e-15)


def test_float_normals_are_taken_as_is(tmp_path, rng):
    """Float data is not remapped (no 2c-1), only renormalized: a length-3 normal is fine."""
    v = np.dstack([rng.uniform(-0.5, 0.5, (4, 5, 2)), np.ones((4, 5, 1))]) * 3.0
    path = write_image(tmp_path / "n.exr", v.astype(np.float32))
    s = slopes_of(path)
    v32 = v.astype(np.float32).astype(np.float64)
    assert np.allclose(s.b, v32[..., :2] / v32[..., 2:3], rtol=1e-12)
    n, invalid = inputs.decode_normals(inputs.read_image(path))
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0) and not invalid.any()


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_two_channel_normals_reconstruct_z(tmp_path, dtype):
    """RG (BC5-style) maps: z = sqrt(1 - x^2 - y^2), so b = (x, y) / z."""
    xy = np.array([[[0.6, 0.0], [0.0, -0.6], [0.3, 0.4], [0.0, 0.0]]])
    data = np.rint((xy * 0.5 + 0.5) * 255).astype(np.uint8) if dtype == np.uint8 else xy.astype(np.float32)
    s = slopes_of(write_image(tmp_path / f"rg_{dtype.__name__}.tif", data))
    dec = 2 * data.astype(np.float64) / 255 - 1 if dtype == np.uint8 else data.astype(np.float64)
    z = np.sqrt(1 - (dec**2).sum(-1, keepdims=True))
    assert s.kind == "normal"
    assert np.allclose(s.b, dec / z, rtol=1e-9, atol=1e-12)


def test_steep_normals_are_clamped_and_counted(tmp_path):
    """n.z < 0.01 is clamped to 0.01 (|b| <= sqrt(1 - 0.01^2) / 0.01) and counted; n.z <= 0
    counts as invalid too; the bake fails above --max-clamped."""
    v = np.zeros((2, 4, 3), np.float32)
    v[..., 2] = 1
    v[0, 0] = (1, 0, 0.001)   # steep: clamped
    v[0, 1] = (0, 1, -0.5)    # below the horizon: invalid and clamped
    v[0, 2] = (0.5, 0, 0.5)   # slope 1: untouched
    path = write_image(tmp_path / "steep.exr", v)
    s = slopes_of(path)
    limit = np.sqrt(1 - NZ_MIN**2) / NZ_MIN
    assert (s.clamped, s.invalid) == (2, 1)
    assert np.hypot(*s.b[0, 0]) == pytest.approx(limit)
    assert s.b[0, 0, 0] > 0 and s.b[0, 1, 1] > 0  # direction kept
    assert np.hypot(*s.b[0, 1]) == pytest.approx(limit)
    assert s.b[0, 2] == pytest.approx([1, 0])
    with pytest.raises(BadInput, match=r"steep.exr: 2 of 8 texels .* clamped"):
        pipeline.bake(path, tmp_path / "o", BakeOptions(max_clamped=0.1))
    doc = pipeline.bake(path, tmp_path / "o", BakeOptions(max_clamped=0.25))
    assert (doc["stats"]["clamped_texels"], doc["stats"]["invalid_texels"]) == (2, 1)


def test_normal_y_conventions(tmp_path):
    """A normal with green up (+y in gl) has b.y > 0 read as gl, b.y < 0 read as dx; and
    --input-normal-y gl with --normal-y dx flips it into the dx frame."""
    c = np.full((2, 2, 3), 128, np.uint8)
    c[..., 1], c[..., 2] = 200, 230
    path = write_image(tmp_path / "up.png", c)
    gl = slopes_of(path, normal_y="gl").b[..., 1]
    dx = slopes_of(path, normal_y="dx").b[..., 1]
    conv = slopes_of(path, normal_y="dx", input_normal_y="gl").b[..., 1]
    assert np.all(gl > 0)
    assert np.array_equal(dx, gl)  # read as dx already: stored as is
    assert np.array_equal(conv, -gl)


@pytest.mark.parametrize("name,pixels,expected", [
    ("grey1", np.full((3, 3), 7, np.uint8), "height"),
    ("greyrgb", np.repeat(np.arange(9, dtype=np.uint8).reshape(3, 3, 1), 3, axis=2), "height"),
    ("greyrgba", np.dstack([np.repeat(np.arange(9, dtype=np.uint8).reshape(3, 3, 1), 3, 2),
                            np.full((3, 3, 1), 255, np.uint8)]), "height"),
    ("rgb", np.dstack([np.full((3, 3), 128), np.full((3, 3), 130), np.full((3, 3), 255)]).astype(np.uint8),
     "normal"),
    ("rgba", np.dstack([np.full((3, 3), 128), np.full((3, 3), 120), np.full((3, 3), 255),
                        np.full((3, 3), 255)]).astype(np.uint8), "normal"),
    ("rg", np.full((3, 3, 2), 128, np.uint8), "normal"),
])
def test_kind_auto(tmp_path, name, pixels, expected):
    """auto: 1 channel or RGB(A) with R == G == B is a height map; other 2-4 channels normals."""
    img = inputs.read_image(write_image(tmp_path / f"{name}.tif", pixels))
    assert inputs.detect_kind(img, "auto") == expected


def test_kind_forced_and_impossible(tmp_path):
    """--kind overrides auto; a 1-channel normal map or a 2-channel height map is an error."""
    grey = inputs.read_image(write_image(tmp_path / "g.png", np.full((2, 2, 3), 9, np.uint8)))
    assert inputs.detect_kind(grey, "normal") == "normal"
    one = inputs.read_image(write_image(tmp_path / "one.png", np.zeros((2, 2), np.uint8)))
    with pytest.raises(BadInput, match="one.png: a 1-channel image cannot be a normal map"):
        inputs.detect_kind(one, "normal")
    rg = inputs.read_image(write_image(tmp_path / "rg.tif", np.zeros((2, 2, 2), np.uint8)))
    with pytest.raises(BadInput, match="rg.tif: a 2-channel image cannot be a height map"):
        inputs.detect_kind(rg, "height")


def test_bake_that_cannot_fit_in_memory_fails_before_reading(tmp_path, monkeypatch):
    """A map whose bake needs more memory than is available fails with one clear line
    naming the size and both amounts, before any pixel is read."""
    path = write_image(tmp_path / "big.png", np.zeros((64, 32), np.uint8))
    need = 64 * 32 * inputs.BAKE_BYTES_PER_TEXEL
    monkeypatch.setattr(inputs, "available_memory", lambda: need - 1)
    with pytest.raises(BadInput, match=r"big\.png: a 32x64 bake needs about .* GiB of memory; .* available"):
        inputs.read_image(path)
    monkeypatch.setattr(inputs, "available_memory", lambda: need)
    assert inputs.read_image(path).shape == (64, 32, 1)


def test_available_memory_is_read_from_the_system():
    have = inputs.available_memory()
    assert have is None or 0 < have <= 2**50


@pytest.mark.parametrize("name, dtype, fmt, tiled", [
    ("g8.png", np.uint8, "uint8", False), ("g16.tif", np.uint16, "uint16", False),
    ("g16t.tif", np.uint16, "uint16", True), ("g16.png", np.uint16, "uint16", False)])
def test_progressive_decode_gives_the_bytes_of_a_whole_read(tmp_path, name, dtype, fmt, tiled, monkeypatch):
    """A bake reads one-channel scanline maps row by row beside its statistics pass (tiled files,
    which have no scanlines, are read whole): every output is the bytes of a bake of the map read
    whole first, for 8- and 16-bit PNG and 16-bit TIFF, tiled or not."""
    import hashlib
    import OpenImageIO as oiio
    from leanbake.core import pipeline
    from leanbake.options import BakeOptions
    a = (np.random.default_rng(3).random((700, 333)) * np.iinfo(dtype).max).astype(dtype)
    spec = oiio.ImageSpec(333, 700, 1, fmt)
    if tiled:
        spec.tile_width = spec.tile_height = 64
    out = oiio.ImageOutput.create(str(tmp_path / name))
    assert out.open(str(tmp_path / name), spec) and out.write_image(a[..., None])
    out.close()
    opts = BakeOptions(height_scale=8.0, formats=("exr", "dds"))
    img = inputs.read_image(tmp_path / name, progressive=True)
    assert (img.decoder is None) == tiled   # the row-by-row path is taken where it can be
    with img.decoding():
        pass
    assert np.array_equal(img.raw[..., 0], a)

    def digests(d):
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())
                if not p.name.startswith(".")}
    pipeline.bake(tmp_path / name, tmp_path / "progressive", opts)
    real = inputs.read_image
    monkeypatch.setattr(inputs, "read_image", lambda path, need=inputs.in_memory_need, progressive=False:
                        real(path, need, False))
    pipeline.bake(tmp_path / name, tmp_path / "whole", opts)
    assert digests(tmp_path / "progressive") == digests(tmp_path / "whole")
    assert len(digests(tmp_path / "whole")) == 5


def test_an_error_message_that_is_not_utf8_is_one_line(tmp_path):
    """A file that makes OpenImageIO's error message undecodable is refused as BadInput naming it,
    when read for a bake (every reader) and when a scene reads its header."""
    from leanbake.scene import scenefile
    bad = undecodable_error_exr(tmp_path / "bad.exr")
    with pytest.raises(BadInput, match=r"bad\.exr: cannot read image: unreadable error message \(not UTF-8\)"):
        inputs.read_image(bad)
    assert scenefile._image_header(bad) is None


def test_oiio_error_never_raises():
    """oiio_error: the last non-blank line; ``default`` when there is none; a fixed text when the
    binding cannot decode the message."""
    from leanbake.formats.oiio_text import UNREADABLE_MESSAGE, oiio_error

    class Source:
        def __init__(self, msg):
            self.msg = msg

        def geterror(self):
            if isinstance(self.msg, Exception):
                raise self.msg
            return self.msg
    assert oiio_error(Source("first\n  last line \n\n")) == "last line"
    assert oiio_error(Source(""), default="") == ""
    assert oiio_error(Source(" \n"), default="no first image") == "no first image"
    assert oiio_error(Source(UnicodeDecodeError("utf-8", b"\xbc", 0, 1, "invalid start byte"))) \
        == UNREADABLE_MESSAGE


@pytest.mark.parametrize("extra", [(), ("--mip-filter", "tent"), ("--slope-filter", "sobel")])
def test_heights_past_float64_after_the_height_scale_are_one_line(tmp_path, extra):
    """A float height map whose heights times the scale overflow: inf - inf would be a NaN slope
    no clamping repairs, so the bake refuses in one line, and just inside the range it bakes."""
    from leanbake.core.inputs import MAX_SCALED_HEIGHT
    path = tmp_path / "plateau.exr"
    h = np.full((8, 8, 1), 2.0, np.float32)
    h[2:5, 2:5] = 1.0
    oiio.ImageBuf(h).write(str(path))
    scale = 1.01 * MAX_SCALED_HEIGHT / 2.0
    p = run_cli("bake", path, "-o", tmp_path / "o", "--kind", "height", "--height-scale", repr(scale),
                "--max-clamped", "1", "--format", "exr", "-q", *extra)
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert "exceed float64's range" in p.stderr and not (tmp_path / "o").exists()
    p = run_cli("bake", path, "-o", tmp_path / "ok", "--kind", "height", "--height-scale", repr(scale / 1.02),
                "--max-clamped", "1", "--format", "exr", "-q", *extra)
    assert p.returncode == 0 and p.stderr == "", p.stderr
