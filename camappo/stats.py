"""Every interval camappo prints or writes, computed here and nowhere else.

- Across seeds (a handful of per-seed values): the Student-t interval, mean ± t_{n-1} s / sqrt(n).
  With 3 seeds the 95% quantile is 4.30, not 1.96: a normal quantile would understate the
  interval about 2.2x. One value gives no spread: the half-width is NaN and prints as "—".
- A rate within one seed (successes out of n episodes): the Wilson score interval, which stays
  inside [0, 1] and is not degenerate at 0 or n successes (a normal interval at 1,000 of 1,000
  would claim ± 0).
- A mean of a continuous per-episode quantity within one seed (speed, reward): the t interval of
  the episodes (at n = 1,000 episodes its quantile is 1.962).

Quantiles come from scipy. Half-widths are what ``*_ci95`` fields hold; rates also carry their
Wilson bounds in ``*_ci95_lo`` / ``*_ci95_hi`` (the interval is not symmetric about the rate).
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np
from scipy import stats as _st

LEVEL = 0.95
NO_SPREAD = "—"  # printed where one value gives no interval


def t_quantile(n: int, level: float = LEVEL) -> float:
    """The two-sided Student-t quantile for a mean of ``n`` values (n - 1 degrees of freedom)."""
    if n < 2:
        return math.nan
    return float(_st.t.ppf(0.5 + level / 2.0, n - 1))


def t_interval(values: Iterable[float], level: float = LEVEL) -> tuple[float, float]:
    """(mean, half-width) of the t interval of ``values``; the half-width is NaN for one value."""
    v = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, np.float64)
    v = v.ravel()
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), t_quantile(v.size, level) * float(v.std(ddof=1)) / math.sqrt(v.size)


def wilson_interval(successes: float, n: int, level: float = LEVEL) -> tuple[float, float]:
    """(low, high) Wilson score interval of a rate of ``successes`` in ``n`` trials."""
    if n <= 0:
        return math.nan, math.nan
    z = float(_st.norm.ppf(0.5 + level / 2.0))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_summary(flags: Iterable[float], level: float = LEVEL) -> dict[str, float]:
    """Rate of 0/1 ``flags`` with its Wilson interval: {rate, ci95 (half of the width), lo, hi}."""
    f = np.asarray(flags, np.float64).ravel()
    lo, hi = wilson_interval(float(f.sum()), f.size, level)
    return {"mean": float(f.mean()) if f.size else math.nan, "ci95": (hi - lo) / 2.0,
            "lo": lo, "hi": hi}


def difference_interval(a: Iterable[float], b: Iterable[float],
                        level: float = LEVEL) -> tuple[float, float]:
    """(mean(a) - mean(b), half-width) for two independent samples (Welch's t interval)."""
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    if a.size < 2 or b.size < 2:
        return float(a.mean() - b.mean()), math.nan
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se2 = va + vb
    if se2 == 0:
        return float(a.mean() - b.mean()), 0.0
    dof = se2**2 / ((va**2 / (a.size - 1) if va else 0.0) + (vb**2 / (b.size - 1) if vb else 0.0))
    q = float(_st.t.ppf(0.5 + level / 2.0, dof))
    return float(a.mean() - b.mean()), q * math.sqrt(se2)


def fmt(mean: float, half: float, digits: int = 2) -> str:
    """"m ± h", or "m (—)" where there is no spread to show."""
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return NO_SPREAD
    if half is None or (isinstance(half, float) and math.isnan(half)):
        return f"{mean:.{digits}f} ({NO_SPREAD})"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def fmt_across(values: Iterable[float], digits: int = 2) -> str:
    """The t interval of per-seed ``values``, formatted (one seed: no spread)."""
    return fmt(*t_interval(values), digits=digits)


def fmt_rate(rate: float, lo: float, hi: float, digits: int = 3) -> str:
    """"r [lo, hi]": a rate with its Wilson bounds."""
    return f"{rate:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
