"""robcal.solver.distributions gives what scipy.stats gives, bit for bit (it exists so that a
robcal process need not import scipy.stats): on a grid of quantiles and degrees of freedom that
covers what the solver, the budget and the drift test ask, the ends of the support and
arguments outside the domain."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from scipy import stats

from robcal.solver import distributions as d

QS = [0.0, 1e-12, 0.0005, 0.01, 0.025, 0.05, 0.5, 0.95, 0.975, 0.99, 1 - 1e-9, 1.0, -0.1, 1.5, math.nan]
DFS = [1, 2, 3, 6, 9, 0.37, 1.0, 4.5, 17.25, 250, 1e6, 0, -1, math.nan]
XS = [-1.0, 0.0, 1e-9, 0.3, 1.0, 3.0, 9.5, 40.0, 1e4, math.inf, math.nan]


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))


@pytest.mark.parametrize("df", DFS)
def test_chi2_matches_scipy_stats(df: float) -> None:
    for q in QS:
        assert same(d.chi2_ppf(q, df), float(stats.chi2.ppf(q, df))), (q, df)
    for x in XS:
        assert same(d.chi2_cdf(x, df), float(stats.chi2.cdf(x, df))), (x, df)
        assert same(d.chi2_sf(x, df), float(stats.chi2.sf(x, df))), (x, df)


@pytest.mark.parametrize("df", DFS)
def test_t_and_f_quantiles_match_scipy_stats(df: float) -> None:
    for q in QS:
        assert same(d.t_ppf(q, df), float(stats.t.ppf(q, df))), (q, df)
        for dfn in (3, 9):
            assert same(d.f_ppf(q, dfn, df), float(stats.f.ppf(q, dfn, df))), (q, dfn, df)
            assert same(d.f_ppf(q, df, dfn), float(stats.f.ppf(q, df, dfn))), (q, df, dfn)


def test_random_arguments_match_scipy_stats() -> None:
    rng = np.random.default_rng(3)
    for q, df, x in zip(rng.uniform(0, 1, 300), rng.uniform(0.05, 400, 300), rng.exponential(20, 300),
                        strict=True):
        assert d.chi2_ppf(q, df) == float(stats.chi2.ppf(q, df))
        assert d.chi2_sf(x, df) == float(stats.chi2.sf(x, df))
        assert d.chi2_cdf(x, df) == float(stats.chi2.cdf(x, df))
        assert d.t_ppf(q, df) == float(stats.t.ppf(q, df))
        assert d.f_ppf(q, 3, df) == float(stats.f.ppf(q, 3, df))


def test_no_robcal_module_imports_scipy_stats() -> None:
    """The point of the module: no part of robcal imports scipy.stats (read from the installed
    package's source, so a module moved or added later is covered too)."""
    import ast
    from pathlib import Path

    import robcal

    found = []
    for path in Path(robcal.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [f"{node.module}.{a.name}" for a in node.names]
                     if isinstance(node, ast.ImportFrom) and node.module else [])
            found += [f"{path.name}:{node.lineno} {n}" for n in names
                      if n == "scipy.stats" or n.startswith("scipy.stats.")]
    assert not found, found


def test_a_solver_and_its_report_need_no_scipy_stats() -> None:
    """What a dry-run's own process imports to solve and report leaves scipy.stats out (a fresh
    interpreter: this test's process has imported it)."""
    import subprocess

    code = ("import sys, robcal.solver, robcal.solver.identify, robcal.cli; "
            "robcal.cli.build_parser(); print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
