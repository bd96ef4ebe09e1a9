"""The required shape of the results, on maps chosen per property.

Every number here comes from the evaluation against the supersampled ground
truth; the thresholds are the properties the evaluation must show, not values copied
from a run.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import reportmaps as maps
from leanbake.evaluation import evaluate
from leanbake.options import BakeOptions

S_VALUES = (1000.0, 10000.0)


@functools.lru_cache(maxsize=None)
def results(name: str, encodings=("exr-float",), rho=None):
    if rho is not None:
        f, g = maps.layer_pair(rho)
        surface = evaluate.layered(name, f, g, 1.0, 1.0)
    else:
        surface = evaluate.Surface(name, MAPS[name]())
    # the properties tested here are far apart, so the first round's estimates suffice
    # (test_report_convergence checks that converged figures are right)
    ev = evaluate.evaluate_surface(surface, list(S_VALUES), BakeOptions(), encodings=list(encodings),
                                   max_texels=64, footprint_budget=1 << 13, max_rounds=0)
    return ev


def row(ev, technique, s, encoding="exr-float"):
    return next(r for r in ev.results
                if r["technique"] == technique and r["shininess"] == s and r["encoding"] == encoding)


MAPS = {
    "iso": maps.iso_bumps,
    "iso2": lambda: maps.iso_bumps(seed=5),
    "grooves": maps.grooves,
    "aniso": maps.aniso_noise,
    "water_a": lambda: maps.sample("water_a_height.png", 16),
    "water_b": lambda: maps.sample("water_b_height.png", 5),
    "pebbles": lambda: maps.sample("pebbles_normal.png", 1),
    "rock": lambda: maps.sample("rock_height.png", 8),
    "bricks": maps.bricks,
}


@pytest.mark.parametrize("name", ["iso", "aniso", "water_a", "water_b", "pebbles"])
@pytest.mark.parametrize("s", S_VALUES)
def test_lean_several_times_below_plain_at_coarse_levels(name, s):
    ev = results(name)
    lean, plain = row(ev, "lean", s)["lobe_coarse"], row(ev, "plain", s)["lobe_coarse"]
    assert lean * 3 < plain, (lean, plain)


@pytest.mark.parametrize("name", ["grooves", "aniso", "water_a", "water_b"])
@pytest.mark.parametrize("s", S_VALUES)
def test_lean_below_isotropic_methods_on_anisotropic_bumps(name, s):
    ev = results(name)
    lean = row(ev, "lean", s)["lobe_coarse"]
    for other in ("toksvig", "vmf", "clean"):
        assert lean < 0.8 * row(ev, other, s)["lobe_coarse"], other
    # and the reason: the isotropic lobes get the covariance wrong, LEAN does not
    assert row(ev, "lean", s)["cov_coarse"] < 1e-5
    assert row(ev, "toksvig", s)["cov_coarse"] > 0.2


@pytest.mark.parametrize("name", ["iso", "iso2"])
@pytest.mark.parametrize("s", S_VALUES)
def test_isotropic_random_bumps_share_a_floor(name, s):
    ev = results(name)
    floor = ev.floor[S_VALUES.index(s)]["lobe_coarse"]
    assert floor > 0.1          # the truth is not a single Gaussian: there is a floor
    lean = row(ev, "lean", s)["lobe_coarse"]
    assert lean == pytest.approx(floor, rel=1e-3)   # float LEAN is the moment-matched Gaussian
    for other in ("toksvig", "vmf", "clean"):
        # isotropic bumps: the isotropic methods sit on the same floor, not far above or below
        assert 0.9 * floor < row(ev, other, s)["lobe_coarse"] < 1.3 * floor, other


@pytest.mark.parametrize("name", ["rock", "bricks"])
def test_multimodal_footprints_fail_for_every_single_lobe(name):
    ev = results(name)
    s = 1000.0
    errors = {t: row(ev, t, s)["lobe_coarse"] for t in ("toksvig", "vmf", "clean", "lean")}
    assert min(errors.values()) > 0.5, errors    # nobody represents several lobes
    # the worst texel is reported with its location, and it sits on a multimodal footprint
    worst = row(ev, "lean", s)["lobe_worst"]
    assert worst["error"] > 0.7
    smp = ev.samples[worst["level"]]
    b = ev.surface.b
    f = int(round(np.sqrt(smp.footprint)))
    patch = b[worst["y"] * f:(worst["y"] + 1) * f, worst["x"] * f:(worst["x"] + 1) * f].reshape(-1, 2)
    flat = np.hypot(patch[:, 0], patch[:, 1]) < 0.05
    assert 0.02 < flat.mean() < 0.98     # a mix of flat faces and grooves/chamfers


def test_mixture_exact_matches_per_frame_generation():
    ev = results("pair-0.5", ("exr-float", "exr-half"), rho=0.5)
    for s in S_VALUES:
        for enc, tol in (("exr-float", 1e-3), ("exr-half", 2e-2)):   # level 0: quantization only
            exact, frame = row(ev, "mixture-exact", s, enc), row(ev, "per-frame", s, enc)
            ci = np.add(exact["lobe_levels_ci95"], frame["lobe_levels_ci95"])
            np.testing.assert_array_less(np.abs(np.subtract(exact["lobe_levels"], frame["lobe_levels"])),
                                         tol + ci)
        # moments: exact up to float32 rounding
        assert row(ev, "mixture-exact", s)["cov_overall"] < 1e-5
        assert row(ev, "mixture-exact", s)["mean_overall"] < 1e-4


def test_approximation_error_grows_with_coherence():
    # coherence = correlation rho of the two layers' slopes; measured at the coarse
    # levels, where a footprint holds enough bumps for rho to be what it contains
    covs, excess = [], []
    for rho in (0.0, 0.5, 0.9, 1.0):
        ev = results(f"pair-{rho}", rho=rho)
        r = row(ev, "mixture-approx", 1000.0)
        covs.append(r["cov_coarse"])
        excess.append(r["lobe_coarse"] - row(ev, "mixture-exact", 1000.0)["lobe_coarse"])
    assert all(a < b for a, b in zip(covs, covs[1:])), covs
    # the pointwise lobe error saturates at high coherence (0.9 vs 1.0 are within noise)
    assert excess[0] < excess[1] < excess[2] and excess[1] < excess[3], excess
    assert covs[-1] > 2 * covs[0]
    assert excess[0] < 0.1 < excess[-1]
