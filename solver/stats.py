"""The a-posteriori variance factor and its χ² test."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from robcal.solver.distributions import chi2_cdf, chi2_ppf


@dataclass(frozen=True)
class Chi2Test:
    """Global test of the weighted residual sum against the noise model.

    ``cost`` = Σ rᵢᵀ Σᵢ⁻¹ rᵢ over the fitted points (dimensionless); under the model it is
    χ²(``dof``). ``variance_factor`` = cost / dof (expected 1). ``p_value`` is two-sided;
    ``passed`` is p ≥ ``alpha``. ``variance_factor`` > 1 means the noise model is optimistic
    (or the robot adds error the model ignores); < 1 that it is pessimistic.
    """

    cost: float
    dof: int
    variance_factor: float
    p_value: float
    alpha: float
    lower: float
    upper: float

    @property
    def passed(self) -> bool:
        return self.p_value >= self.alpha

    def as_dict(self) -> dict[str, Any]:
        return {
            "cost": self.cost,
            "dof": self.dof,
            "variance_factor": self.variance_factor,
            "p_value": self.p_value,
            "alpha": self.alpha,
            "acceptance_variance_factor": [self.lower, self.upper],
            "passed": self.passed,
        }


def chi2_test(cost: float, dof: int, *, alpha: float = 0.05) -> Chi2Test:
    if dof <= 0:
        return Chi2Test(cost, dof, float("nan"), float("nan"), alpha, float("nan"), float("nan"))
    cdf = chi2_cdf(cost, dof)
    p = 2.0 * min(cdf, 1.0 - cdf)
    lo = chi2_ppf(alpha / 2, dof) / dof
    hi = chi2_ppf(1 - alpha / 2, dof) / dof
    return Chi2Test(float(cost), int(dof), float(cost) / dof, p, alpha, lo, hi)
