"""The Wilson score interval of the success rates, against values computed independently."""

from __future__ import annotations

from decimal import Decimal, getcontext

import pytest

from harvester.app.stats import interval_text, wilson

# The bounds are the roots of the score test (k - n p)^2 = z^2 n p (1 - p), z = 1.959964,
# found by bisection in 50-digit decimals (`_score_bound` below, a different computation
# from the closed form in harvester.app.stats), rounded to 6 decimals.
EXACT = {
    (3, 10): (0.107791, 0.603222),
    (0, 10): (0.0, 0.277533),
    (10, 10): (0.722467, 1.0),
    (45, 100): (0.356145, 0.547554),
    (1, 1): (0.206549, 1.0),
    (216, 233): (0.886274, 0.953951),
}


@pytest.mark.parametrize(("k", "n"), sorted(EXACT))
def test_wilson_matches_exact_values(k, n):
    lo, hi = wilson(k, n)
    assert (lo, hi) == pytest.approx(EXACT[(k, n)], abs=1e-6)


def test_wilson_edges_and_no_attempts():
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    assert wilson(0, 0) is None
    assert interval_text(0, 0) == "-"
    assert interval_text(3, 10) == "10.8-60.3 %"
    with pytest.raises(ValueError):
        wilson(4, 3)


def _score_bound(k: int, n: int, lower: bool) -> float:
    getcontext().prec = 50
    z, kd, nd = Decimal("1.959964"), Decimal(k), Decimal(n)
    if (lower and k == 0) or (not lower and k == n):
        return float(0 if lower else 1)
    lo, hi = (Decimal(0), kd / nd) if lower else (kd / nd, Decimal(1))
    for _ in range(120):
        mid = (lo + hi) / 2
        inside = (kd - nd * mid) ** 2 < z * z * nd * mid * (1 - mid)
        if inside == lower:
            hi = mid
        else:
            lo = mid
    return float((lo + hi) / 2)


@pytest.mark.parametrize("n", [1, 2, 7, 30, 233])
def test_wilson_inverts_the_score_test(n):
    for k in range(n + 1):
        lo, hi = wilson(k, n)
        assert lo <= k / n <= hi
        assert lo == pytest.approx(_score_bound(k, n, True), abs=1e-9)
        assert hi == pytest.approx(_score_bound(k, n, False), abs=1e-9)
