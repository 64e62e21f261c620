"""The estimator-coverage benchmark's scoring on hand-made rows (no rig, no estimation).

Every expected figure is counted by hand in the comments.
"""

from __future__ import annotations

import bench_reference_estimator as B
import pytest
from scipy import stats


def _row(seed, value, std, truth):
    """One campaign with b1_plus_b2 only: value +/- 1.96 std against the label truth."""
    return {"case": f"case_{seed:03d}", "seed": seed, "error": None,
            "params": {"b1_plus_b2": {"value": value, "std": std,
                                      "ci95": [value - 1.96 * std, value + 1.96 * std]}},
            "labels": {"b1_plus_b2": truth}}


def test_clopper_pearson_exact_ends_and_a_known_value():
    # all held: the lower end solves p^n = 0.025, the upper is 1
    lo, hi = B.clopper_pearson(20, 20)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 20), rel=1e-9)
    # none held: mirror image
    lo, hi = B.clopper_pearson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 20), rel=1e-9)
    # 9 of 40: the binomial tails at the ends are 2.5 % each
    lo, hi = B.clopper_pearson(9, 40)
    assert stats.binom.sf(8, 40, lo) == pytest.approx(0.025, rel=1e-6)
    assert stats.binom.cdf(9, 40, hi) == pytest.approx(0.025, rel=1e-6)


def test_score_counts_coverage_errors_and_skips_missing_estimates():
    rows = [_row(1, 101.0, 1.0, 100.0),       # error +1 %, holds (|z| 1 < 1.96)
            _row(2, 97.0, 1.0, 100.0),        # error -3 %, misses (|z| 3)
            _row(3, 100.5, 0.5, 100.0),       # error +0.5 %, holds (|z| 1)
            {"case": "case_004", "seed": 4, "error": "estimation: boom", "params": {},
             "labels": {"b1_plus_b2": 100.0}}]   # crashed: not counted
    res = B.score(rows)["b1_plus_b2"]
    assert res["n"] == 3 and res["held"] == 2
    assert res["coverage"] == pytest.approx(2 / 3)
    assert res["median_rel_error"] == pytest.approx(0.005)        # of +1, -3, +0.5 %
    assert res["median_abs_rel_error"] == pytest.approx(0.01)     # of 1, 3, 0.5 %
    assert res["median_abs_z"] == pytest.approx(1.0)              # of 1, 3, 1
    assert res["median_rel_halfwidth"] == pytest.approx(0.0196)   # of 1.96, 1.96, 0.98 %
    assert B.score(rows)["b1"]["n"] == 0                           # never estimated
    md = B.markdown(B.score(rows), rows)
    assert "2/3 = 67%" in md and "| b1 | b1 | 0 |" in md
