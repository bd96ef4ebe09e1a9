"""Where LEAN loses: isotropic gravel whose second moment is dominated by steep flanks.

The gravel of docs/evaluation.md ("Where LEAN loses"), from its generator in
tools/report_maps.py, at 256 x 256 (650 stones, the same density as the
documented 512 x 512 map), height scale 4, s = 1000, EXR half, converged to 5%.
Slopes come from tests/leanref.py.  The rounded stones (steep flanks) put LEAN
behind Toksvig and vMF by more than the two ci95 added; the same stones with a
paraboloid profile (gentle flanks) do not.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest

import leanref
from leanbake.evaluation import evaluate
from leanbake.options import BakeOptions

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import report_maps  # noqa: E402

S = 1000.0


def gravel_slopes(profile):
    return leanref.ref_slopes(report_maps.gravel(n=256, stones=650, profile=profile), 4.0)


@functools.lru_cache(maxsize=None)
def coarse(profile):
    ev = evaluate.evaluate_surface(evaluate.Surface(profile, gravel_slopes(profile)), [S], BakeOptions(),
                                   encodings=["exr-half"], ci_target=0.05)
    assert ev.convergence["converged"], ev.convergence["unconverged"]
    return {r["technique"]: (r["lobe_coarse"], r["lobe_coarse_ci95"]) for r in ev.results}


def tail_share(b, top=0.10):
    """Share of the second moment E[|b|^2] held by the steepest ``top`` fraction of texels."""
    m2 = np.sort(np.sum(b.reshape(-1, 2) ** 2, -1))[::-1]
    return m2[:int(top * len(m2))].sum() / m2.sum()


def test_steep_flanks_dominate_the_second_moment():
    assert tail_share(gravel_slopes("round")) > 0.5
    assert tail_share(gravel_slopes("caps")) < 0.4


@pytest.mark.parametrize("other", ["toksvig", "vmf"])
def test_lean_is_behind_the_isotropic_methods_on_rounded_gravel(other):
    r = coarse("round")
    (lean, ci_l), (iso, ci_i) = r["lean"], r[other]
    assert lean - iso > ci_l + ci_i, (lean, ci_l, other, iso, ci_i)
    assert lean / iso > 1.05


def test_lean_is_level_with_toksvig_on_gentle_gravel():
    r = coarse("caps")
    (lean, ci_l), (tok, ci_t) = r["lean"], r["toksvig"]
    assert abs(lean - tok) <= ci_l + ci_t, (lean, ci_l, tok, ci_t)
