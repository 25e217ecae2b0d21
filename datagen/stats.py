"""Interval estimates for the rates every stage reports (numpy only).

:func:`wilson_interval` is the one Wilson score interval of the project: the label card
(``labeling.report``), the eval (``training.evaluate``) and the classification figures use it.
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate k / n (95 % by default); (nan, nan) when n = 0."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # The interval always holds p (at k = 0 or k = n the bound equals p up to rounding).
    return float(max(0.0, min(p, centre - half))), float(min(1.0, max(p, centre + half)))


def rate(k: int, n: int, *, empty: float | None = float("nan"), digits: int | None = None) -> dict:
    """``{"rate", "k", "n", "ci95": [lo, hi]}``: a rate k / n with its count and 95 % Wilson interval.

    Where n = 0 the rate is ``empty`` and the interval (nan, nan), or None with ``empty=None``
    (the label card's JSON, which holds no NaN). ``digits`` rounds the interval's bounds."""
    k, n = int(k), int(n)
    if n == 0 and empty is None:
        return {"rate": None, "k": k, "n": n, "ci95": None}
    lo, hi = wilson_interval(k, n)
    if digits is not None:
        lo, hi = round(lo, digits), round(hi, digits)
    return {"rate": k / n if n else empty, "k": k, "n": n, "ci95": [lo, hi]}
