"""The one statistics module against hand-computed intervals."""

import math

import numpy as np
import pytest

from camappo import stats
from camappo.experiments import evaluate, summary


def test_three_seed_t_interval_uses_4_30_not_1_96():
    # mean 0.85, s = 0.05, t_{0.975, 2} = 4.302653: half = 4.302653 * 0.05 / sqrt(3)
    mean, half = stats.t_interval([0.80, 0.85, 0.90])
    assert mean == pytest.approx(0.85)
    assert half == pytest.approx(4.302653 * 0.05 / math.sqrt(3), rel=1e-5)
    assert half == pytest.approx(0.124207, abs=1e-5)


def test_one_seed_has_no_spread():
    mean, half = stats.t_interval([0.7])
    assert mean == 0.7 and math.isnan(half)
    assert stats.fmt_across([0.7]) == "0.70 (—)"
    assert "±" not in summary.cell([0.7], 0.72)


def test_wilson_interval_hand_computed():
    # 8 of 10: centre (0.8 + z^2/20) / (1 + z^2/10), half z sqrt(0.016 + z^2/400) / (1 + z^2/10)
    lo, hi = stats.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    # all successes: not the degenerate [1, 1] of a normal interval
    lo, hi = stats.wilson_interval(1000, 1000)
    assert hi == 1.0 and lo == pytest.approx(0.99617, abs=1e-4)


def test_evaluation_rates_get_wilson_bounds():
    per_episode = {"success": np.r_[np.ones(8), np.zeros(2)], "crashed": np.r_[np.zeros(8), np.ones(2)],
                   "avg_speed": np.linspace(20, 24, 10), "return": np.zeros(10),
                   "length": np.full(10, 100)}
    out = evaluate.summarize(per_episode)
    assert out["success_rate"] == pytest.approx(0.8)
    assert out["success_rate_ci95_lo"] == pytest.approx(0.4902, abs=1e-4)
    assert out["collision_rate_ci95_hi"] == pytest.approx(1 - 0.4902, abs=1e-4)
    # t over 10 episodes: t_{0.975, 9} = 2.262157
    sd = np.linspace(20, 24, 10).std(ddof=1)
    assert out["avg_speed_ci95"] == pytest.approx(2.262157 * sd / math.sqrt(10), rel=1e-5)


def test_difference_interval_welch():
    a, b = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 4.0, 6.0])
    diff, half = stats.difference_interval(a, b)
    va, vb = a.var(ddof=1) / 4, b.var(ddof=1) / 3
    dof = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 2)
    from scipy import stats as st
    assert diff == pytest.approx(-1.5)
    assert half == pytest.approx(st.t.ppf(0.975, dof) * math.sqrt(va + vb))


def test_markdown_tables_have_a_header_a_rule_and_a_row_per_entry():
    from camappo.util import markdown_table

    assert markdown_table(["a", "b"], [[1, "x"], [2.5, ""]]) == [
        "| a | b |", "|---|---|", "| 1 | x |", "| 2.5 |  |"]
    assert markdown_table(["only"], []) == ["| only |", "|---|"]
