"""The maths module against the formulas: slopes and their sign conventions, the exact-area
box filter for any size (hypothesis over sizes), non-negative tent weights, clamping and
the PSD measure, each checked against :mod:`leanref` or a closed form."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from leanbake.core import maths
from leanref import level_sizes, min_eigenvalue, ref_levels, ref_moments, ref_slopes, sigma

sizes = st.tuples(st.integers(1, 40), st.integers(1, 40))


@settings(max_examples=40, deadline=None)
@given(sizes, st.integers(0, 2**32 - 1))
def test_box_chain_is_exact_area_average_for_any_size(size, seed):
    """mip_chain(box) = box average of level 0 onto every ROUND_DOWN size (w, h up to 40)."""
    w, h = size
    a = np.random.default_rng(seed).standard_normal((h, w, 3))
    got = maths.mip_chain(a, mip_filter="box")
    want = ref_levels(a)
    assert [g.shape for g in got] == [x.shape for x in want]
    for g, x in zip(got, want):
        np.testing.assert_allclose(g, x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("w,h", [(1, 1), (1, 7), (7, 1), (16, 16), (15, 17), (100, 3)])
def test_level_sizes(w, h):
    assert maths.level_sizes(w, h) == level_sizes(w, h)
    assert len(maths.level_sizes(w, h)) == int(np.floor(np.log2(max(w, h)))) + 1


@pytest.mark.parametrize("edge", ["wrap", "clamp"])
@settings(max_examples=15, deadline=None)
@given(sizes, st.integers(0, 2**32 - 1))
def test_tent_weights_are_non_negative_and_preserve_constants(edge, size, seed):
    """The tent filter never produces values outside the input range (non-negative weights
    summing to 1) and keeps Sigma PSD."""
    w, h = size
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((h, w, 1))
    for lv in maths.mip_chain(a, mip_filter="tent", edge=edge)[1:]:
        assert lv.min() >= a.min() - 1e-12 and lv.max() <= a.max() + 1e-12
    b = rng.standard_normal((h, w, 2))
    for lv in maths.mip_chain(maths.base_moments(b), mip_filter="tent", edge=edge):
        assert np.all(min_eigenvalue(sigma(lv)) >= -1e-12)
    ones = maths.mip_chain(np.ones((h, w, 1)), mip_filter="tent", edge=edge)
    assert all(np.allclose(lv, 1.0) for lv in ones)


@pytest.mark.parametrize("slope_filter", ["central", "sobel"])
@pytest.mark.parametrize("edge", ["wrap", "clamp"])
@pytest.mark.parametrize("normal_y", ["gl", "dx"])
def test_slopes_from_height_match_reference(slope_filter, edge, normal_y, rng):
    h = rng.random((9, 11))
    got = maths.slopes_from_height(h, 2.5, edge=edge, slope_filter=slope_filter, normal_y=normal_y)
    np.testing.assert_allclose(got, ref_slopes(h, 2.5, edge, slope_filter, normal_y), atol=1e-14)


def test_slope_sign_convention():
    """A height rising to the right has b.x < 0; rising toward the top of the image (row 0)
    has b.y < 0 in gl (y up) and b.y > 0 in dx (y down); n = normalize(b, 1)."""
    r, c = np.mgrid[0:5, 0:5].astype(float)
    right = maths.slopes_from_height(c, edge="clamp")[2, 2]
    assert right == pytest.approx([-1, 0])
    up = -r  # higher at row 0
    assert maths.slopes_from_height(up, edge="clamp", normal_y="gl")[2, 2] == pytest.approx([0, -1])
    assert maths.slopes_from_height(up, edge="clamp", normal_y="dx")[2, 2] == pytest.approx([0, 1])
    n = maths.normals_from_slopes(np.array([[[-1.0, 0.0]]]))[0, 0]
    assert n == pytest.approx([-1 / np.sqrt(2), 0, 1 / np.sqrt(2)])


def test_base_moments_layout(rng):
    b = rng.standard_normal((3, 4, 2))
    np.testing.assert_allclose(maths.base_moments(b), ref_moments(b), atol=1e-15)
    assert maths.CHANNELS == ("N.x", "N.y", "N.z", "B.x", "B.y", "M.xx", "M.xy", "M.yy")


def test_clamp_slopes_limits_length_and_counts(rng):
    limit = np.sqrt(1 - 0.01**2) / 0.01  # |b| of a unit normal with n.z = 0.01 (LEAN-NOTES)
    assert maths.MAX_SLOPE == pytest.approx(limit, rel=1e-15)
    b = rng.standard_normal((10, 10, 2)) * 60
    out, count = maths.clamp_slopes(b)
    length = np.hypot(b[..., 0], b[..., 1])
    assert count == int((length > limit).sum()) > 0
    assert np.hypot(out[..., 0], out[..., 1]).max() <= limit * (1 + 1e-15)
    keep = length <= limit
    assert np.array_equal(out[keep], b[keep])
    # clamped slopes keep their direction, and correspond to n.z = NZ_MIN
    over = ~keep
    np.testing.assert_allclose(out[over] / np.hypot(*out[over].T)[:, None],
                               b[over] / length[over][:, None], atol=1e-12)
    assert maths.normals_from_slopes(out)[over][:, 2] == pytest.approx(0.01)



@pytest.mark.parametrize("planes", [False, True])
def test_huge_and_infinite_slopes_clamp_to_max_slope_without_warnings(planes):
    """Slopes far past MAX_SLOPE (1e200, 1.7e308: their squares overflow) and infinite ones are
    scaled back to length MAX_SLOPE, with no NumPy warning: a finite slope keeps its direction,
    an infinite one the direction of its infinite components; the count is every such texel."""
    m = maths.MAX_SLOPE
    b = np.array([[[1e200, -1e200], [1.7e308, 0.0], [np.inf, 5.0]],
                  [[-np.inf, np.inf], [0.0, -np.inf], [3.0, -4.0]]])
    expect = np.array([[[m / np.sqrt(2), -m / np.sqrt(2)], [m, 0.0], [m, 0.0]],
                       [[-m / np.sqrt(2), m / np.sqrt(2)], [0.0, -m], [3.0, -4.0]]])
    with np.errstate(all="raise"):
        if planes:
            p = np.ascontiguousarray(np.moveaxis(b, -1, 0))
            count = maths.clamp_slope_planes(p)
            out = np.moveaxis(p, 0, -1)
        else:
            out, count = maths.clamp_slopes(b)
    assert count == 5
    np.testing.assert_allclose(out, expect, rtol=1e-15, atol=0)


def test_symmetric_2x2_eigen_and_norm_match_numpy(rng):
    s = rng.standard_normal((200, 3))
    mats = np.stack([np.stack([s[:, 0], s[:, 1]], -1), np.stack([s[:, 1], s[:, 2]], -1)], -2)
    ev = np.linalg.eigvalsh(mats)
    lam1, lam2, phi = maths.eigen2(s)
    np.testing.assert_allclose(np.stack([lam2, lam1], -1), ev, atol=1e-12)
    np.testing.assert_allclose(maths.from_eigen2(lam1, lam2, phi), s, atol=1e-12)
    np.testing.assert_allclose(maths.spectral_norm2(s), np.linalg.norm(mats, ord=2, axis=(-2, -1)), atol=1e-12)


def test_psd_violation_is_minus_the_smallest_eigenvalue(rng):
    s = rng.standard_normal((200, 3))
    np.testing.assert_allclose(maths.psd_violation(s), np.maximum(0, -min_eigenvalue(s)), atol=1e-12)
    # a negative Sigma.xy is legitimate
    assert maths.psd_violation(np.array([1.0, -0.9, 1.0])) == 0


@pytest.mark.parametrize("slope_filter", ["central", "sobel"])
@pytest.mark.parametrize("edge", ["wrap", "clamp"])
def test_band_slopes_are_the_whole_map_slopes_to_the_bit(slope_filter, edge):
    """band_slopes_from_height of any band (rows r0 .. r1 and one halo row each side, wrapped or
    clamped) gives the bits of slopes_from_height's rows r0 .. r1, for maps from 1x1 up, uint16
    and float heights, both y conventions; -0 included (flat rows)."""
    rng = np.random.default_rng(11)
    for h, w in ((1, 1), (1, 2), (2, 1), (2, 2), (3, 5), (7, 3), (9, 17)):
        for heights in ((rng.random((h, w)) * 65535).astype(np.uint16), rng.standard_normal((h, w)),
                        np.full((h, w), 7, np.uint16)):
            for normal_y in ("gl", "dx"):
                whole = maths.slopes_from_height(heights, 3.7, edge=edge, slope_filter=slope_filter,
                                                 normal_y=normal_y)
                for r0 in range(h):
                    for r1 in range(r0 + 1, h + 1):
                        halo = np.arange(r0 - 1, r1 + 1)
                        halo = halo % h if edge == "wrap" else np.clip(halo, 0, h - 1)
                        band = maths.band_slopes_from_height(heights[halo], 3.7, edge=edge,
                                                             slope_filter=slope_filter, normal_y=normal_y)
                        np.testing.assert_array_equal(
                            np.moveaxis(band, 0, -1).view(np.uint64), whole[r0:r1].view(np.uint64))
