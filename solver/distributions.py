"""The few distribution functions robcal needs (χ², Student t, F), on :mod:`scipy.special`.

Each is what ``scipy.stats.<dist>.<method>`` returns for scalar arguments, bit for bit: the same
special function (scipy.stats' own ``_cdf``/``_sf``/``_ppf`` of these distributions) and the same
handling of the support's ends and of arguments outside the domain (``nan``).
``tests/test_solver_distributions.py`` compares them with scipy.stats on a grid.

Why not scipy.stats itself: importing it costs about 0.5 s of CPU (it builds every
distribution's docstring), paid by every ``robcal`` process that solves — each dry-run, solve,
check and report — for five scalar functions.
"""

from __future__ import annotations

import math

from scipy import special


def _bad(*values: float) -> bool:
    return any(math.isnan(v) for v in values)


def chi2_cdf(x: float, df: float) -> float:
    """P(X ≤ x) for X ~ χ²(df)."""
    return _chi2(x, df, upper=False)


def chi2_sf(x: float, df: float) -> float:
    """P(X > x) for X ~ χ²(df)."""
    return _chi2(x, df, upper=True)


def _chi2(x: float, df: float, *, upper: bool) -> float:
    """The χ²(df) distribution's lower (``upper`` False) or upper tail at ``x``."""
    x, df = float(x), float(df)
    if _bad(x, df) or not df > 0:
        return math.nan
    if x <= 0.0:
        return 1.0 if upper else 0.0
    if x == math.inf:
        return 0.0 if upper else 1.0
    return float(special.chdtrc(df, x) if upper else special.chdtr(df, x))


def _ppf(q: float, ok: bool, lower: float, inner: float | None) -> float:
    if math.isnan(q) or not ok or not 0.0 <= q <= 1.0:
        return math.nan
    if q == 0.0:
        return lower
    if q == 1.0:
        return math.inf
    assert inner is not None
    return inner


def chi2_ppf(q: float, df: float) -> float:
    """The q-quantile of χ²(df)."""
    q, df = float(q), float(df)
    ok = not math.isnan(df) and df > 0
    inner = float(2 * special.gammaincinv(df / 2, q)) if ok and 0.0 < q < 1.0 else None
    return _ppf(q, ok, 0.0, inner)


def t_ppf(q: float, df: float) -> float:
    """The q-quantile of Student's t with df degrees of freedom."""
    q, df = float(q), float(df)
    ok = not math.isnan(df) and df > 0
    inner = float(special.stdtrit(df, q)) if ok and 0.0 < q < 1.0 else None
    return _ppf(q, ok, -math.inf, inner)


def f_ppf(q: float, dfn: float, dfd: float) -> float:
    """The q-quantile of F(dfn, dfd)."""
    q, dfn, dfd = float(q), float(dfn), float(dfd)
    ok = not _bad(dfn, dfd) and dfn > 0 and dfd > 0
    inner = float(special.fdtri(dfn, dfd, q)) if ok and 0.0 < q < 1.0 else None
    return _ppf(q, ok, 0.0, inner)
