"""Point pairs → ``tracker_from_base``, with the cross-check and the Monte Carlo check:
:func:`fit_pairs`, beside :func:`robcal.solver.calibrate.calibrate` (a whole run).

A pair is a robot point (mm, base frame) and the same point seen by the tracker (mm, tracker
frame). The fit is :func:`robcal.solver.rigid.fit_rigid`; the cross-check refits with the
paper's Cayley method (with ``method="cayley"``: with the optimal one) and compares; a failed
cross-check is reported, not raised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.errors import SolverError
from robcal.solver.montecarlo import MonteCarloResult, monte_carlo_rigid
from robcal.solver.noise import TrackerNoise
from robcal.solver.rigid import RigidFit, fit_rigid
from robcal.solver.verify import CrossCheck, cross_check, failed_cross_check


@dataclass(frozen=True)
class PairsResult:
    """``fit``: the headline fit; ``other`` / ``check``: the cross-check fit and its comparison
    (None when not run; ``other`` None also when that fit failed, ``check.error`` says why);
    ``monte_carlo``: the Monte Carlo check (None when not asked)."""

    fit: RigidFit
    noise: TrackerNoise | None
    other: RigidFit | None
    check: CrossCheck | None
    monte_carlo: MonteCarloResult | None

    def checks_dict(self) -> dict[str, Any]:
        """The noise model, the cross-check and the Monte Carlo check as JSON-ready keys (the
        fit's own are :meth:`RigidFit.as_dict`)."""
        cc = None if self.check is None else self.check.as_dict()
        if cc is not None:
            cc["other_rmse_mm"] = None if self.other is None else self.other.rmse_mm
        return {"noise": None if self.noise is None else self.noise.as_dict(), "cross_check": cc,
                "monte_carlo": None if self.monte_carlo is None else self.monte_carlo.as_dict()}


def fit_pairs(robot_mm: NDArray[np.float64], tracker_mm: NDArray[np.float64], *,
              method: str = "optimal", noise: TrackerNoise | None = None,
              reject_outliers: bool = False, cross_check_fit: bool | None = None,
              monte_carlo: int = 0, seed: int = 0) -> PairsResult:
    """Fit ``tracker_from_base`` to the pairs. ``cross_check_fit``: None = on, except for
    ``method="kabsch"`` (a plain closed form asked for). Raises :class:`SolverError` when the
    headline fit fails."""
    fit = fit_rigid(robot_mm, tracker_mm, method=method, noise=noise, reject_outliers=reject_outliers)
    other_name = "cayley" if method != "cayley" else "optimal"
    want_check = method != "kabsch" if cross_check_fit is None else cross_check_fit
    other = check = None
    if want_check:
        try:
            other = fit_rigid(robot_mm, tracker_mm, method=other_name, noise=noise,
                              reject_outliers=reject_outliers)
            check = cross_check(fit, other)
        except SolverError as exc:
            other = None
            check = failed_cross_check(fit.method, other_name, str(exc))
    mc = monte_carlo_rigid(fit, robot_mm, tracker_mm, draws=monte_carlo, seed=seed) if monte_carlo else None
    return PairsResult(fit=fit, noise=noise, other=other, check=check, monte_carlo=mc)
