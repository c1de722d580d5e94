"""Standard and expanded uncertainties from a parameter covariance, in the units an engineer reads.

Covariance order (robcal convention): left rotation perturbation δθ (rad, tracker frame {L},
R_true = exp([δθ]×) R̂), translation of ``tracker_from_base`` (mm, {L}), then the TCP (mm,
flange frame {E}) when estimated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.solver._arrays import FloatArray, readonly

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
MDEG_PER_RAD = 180.0 / np.pi * 1000.0



@dataclass(frozen=True)
class Uncertainty:
    """1σ and expanded (coverage factor ``k``) uncertainties per axis.

    Rotation: about the tracker-frame axes x, y, z (δθ components). Translation: the base origin
    in the tracker frame, per tracker axis. TCP: per flange axis (None when not estimated).
    """

    k: float
    rotation_std_rad: FloatArray
    translation_std_mm: FloatArray
    tcp_std_mm: FloatArray | None = None

    @property
    def rotation_std_arcsec(self) -> FloatArray:
        return readonly(self.rotation_std_rad * ARCSEC_PER_RAD)

    @property
    def rotation_expanded_arcsec(self) -> FloatArray:
        return readonly(self.k * self.rotation_std_rad * ARCSEC_PER_RAD)

    @property
    def rotation_expanded_mdeg(self) -> FloatArray:
        return readonly(self.k * self.rotation_std_rad * MDEG_PER_RAD)

    @property
    def translation_expanded_mm(self) -> FloatArray:
        return readonly(self.k * self.translation_std_mm)

    @property
    def tcp_expanded_mm(self) -> FloatArray | None:
        return None if self.tcp_std_mm is None else readonly(self.k * self.tcp_std_mm)

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "k": self.k,
            "rotation_std_arcsec": self.rotation_std_arcsec.tolist(),
            "rotation_expanded_arcsec": self.rotation_expanded_arcsec.tolist(),
            "rotation_expanded_mdeg": self.rotation_expanded_mdeg.tolist(),
            "translation_std_mm": self.translation_std_mm.tolist(),
            "translation_expanded_mm": self.translation_expanded_mm.tolist(),
        }
        if self.tcp_std_mm is not None and self.tcp_expanded_mm is not None:
            d["tcp_std_mm"] = self.tcp_std_mm.tolist()
            d["tcp_expanded_mm"] = self.tcp_expanded_mm.tolist()
        return d


def uncertainty_from_covariance(covariance: ArrayLike, *, k: float = 2.0) -> Uncertainty:
    """Per-axis uncertainties from a 6×6 (pose) or 9×9 (pose + TCP) covariance."""
    c = np.asarray(covariance, dtype=np.float64)
    if c.shape not in ((6, 6), (9, 9)):
        raise SolverError(f"covariance must be 6×6 or 9×9, got {c.shape}")
    sd = np.sqrt(np.clip(np.diag(c), 0.0, None))
    return Uncertainty(float(k), readonly(sd[0:3]), readonly(sd[3:6]),
                       readonly(sd[6:9]) if c.shape == (9, 9) else None)
