"""What the identification is predicted to gain over the base + TCP fit, before anything moves.

The design (:mod:`robcal.procedure.design.kindesign`) predicts the identification's σ. What a user
also needs is the other side: how far the plain base + TCP fit on the nominal arm will be off,
the arm's errors absorbed into the base and the TCP, and so the gain. Both follow from the
prior alone (``[solver.robot_errors]``, the design's point σ from ``[solver.noise]``) and the
poses, through the same linearised model the solver fits (at the nominal arm, R = I: with
isotropic noise the tracker's placement does not matter):

    y = S x + e,   x ~ N(0, I) (the arm's error entries in prior units),  e ~ N(0, σ² I)

S the points' sensitivities to every error entry at its prior σ
(:func:`robcal.solver.identify.design_jacobian`). The base + TCP fit's estimate moves by
G_bt y (G = the fit's least-squares operator on the base + TCP columns J); the identification's
by G_id y over J and the entries the observability rules identify (:func:`~robcal.solver.identify.analyse`
on the same rows, the run's ``info_threshold``). The truths are those a dry-run compares with
(:func:`robcal.procedure.outputs.kinematics.truth_comparison`): the drawn base (nominal frame) and the
base of the identified model, which differs from it by D x_red (the redundant entries
re-expressed in the base, the TCP and the kept entries: a least-squares fit of their columns,
exact because they are redundant).

The printed gain is a ratio of norms with a minimum (the smaller of the base + TCP fit's errors
against either truth, over the identification's against its own): no closed form. So the
linear model is sampled: ``draws`` seeded draws of (x, e), each a handful of matrix products
(4000 draws of a 60-pose run: a few ms). Its quantiles are the gain's spread over cells drawn
from the prior: a single cell's gain is itself a ratio of two random errors, so the spread is
wide (a factor of several between the 5 % and 95 % quantiles); the RMS errors over cells are
sharp.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.kinematics import Kinematics
from robcal.solver.identify import analyse, design_jacobian, parameter_names
from robcal.solver.uncertainty import ARCSEC_PER_RAD

#: the quantiles of the predicted gain that are reported (the 90 % interval and the quartiles)
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
DRAWS = 4000


@dataclass(frozen=True)
class GainPrediction:
    """The predicted base errors (RMS over cells drawn from the prior: µm and arcsec, the norm of
    the translation and of the rotation) of the base + TCP fit (against the drawn truth, and the
    smaller of that and the identified model's frame, as the dry-run compares) and of the
    identification (against its model's frame), and the gain's quantiles per cell."""

    base_tcp_um: float
    base_tcp_arcsec: float
    identified_um: float
    identified_arcsec: float
    gain_translation: dict[str, float]  # quantile ("p05", ...) → gain
    gain_rotation: dict[str, float]
    draws: int
    seed: int
    point_sigma_mm: float

    @property
    def expected(self) -> tuple[float, float]:
        """The median gains (translation, rotation): what a target stated as a gain is held to."""
        return self.gain_translation["p50"], self.gain_rotation["p50"]

    def text(self) -> str:
        gt, gr = self.gain_translation, self.gain_rotation
        return (f"base + TCP fit on the nominal arm predicted off by {self.base_tcp_um:.0f} µm, "
                f"{self.base_tcp_arcsec:.1f} arcsec (RMS over cells from the prior), the identification "
                f"by {self.identified_um:.0f} µm, {self.identified_arcsec:.1f} arcsec: expected gain "
                f"{gt['p50']:.1f}×/{gr['p50']:.1f}× (translation/rotation; 90 % of cells "
                f"{gt['p05']:.1f}-{gt['p95']:.1f}×/{gr['p05']:.1f}-{gr['p95']:.1f}×)")

    def as_dict(self) -> dict[str, Any]:
        return {
            "base_tcp_fit_base_error_rms_um": self.base_tcp_um,
            "base_tcp_fit_base_error_rms_arcsec": self.base_tcp_arcsec,
            "identified_base_error_rms_um": self.identified_um,
            "identified_base_error_rms_arcsec": self.identified_arcsec,
            "gain_translation": self.gain_translation, "gain_rotation": self.gain_rotation,
            "gain_definition": ("per cell: min(base + TCP fit's base error vs the drawn truth, vs the "
                                "identified model's frame) / the identification's vs its model's frame "
                                "(as dry_run.kinematics.base_improvement); quantiles over cells drawn "
                                "from the prior"),
            "draws": self.draws, "seed": self.seed, "point_sigma_mm": self.point_sigma_mm,
        }


def predict_gain(nom: Kinematics, prior_sigma: np.ndarray, joints_rad: np.ndarray, tcp_mm: np.ndarray,
                 point_sigma_mm: float, *, info_threshold: float, draws: int = DRAWS,
                 seed: int = 0) -> GainPrediction:
    """The :class:`GainPrediction` of measuring at ``joints_rad`` (every fitted pose, (n, joints))
    with the reflector at ``tcp_mm`` (flange frame) and an isotropic point σ (see the module doc)."""
    sig = np.asarray(prior_sigma, dtype=np.float64)
    j = design_jacobian(nom, joints_rad, tcp_mm) / point_sigma_mm  # whitened rows
    jb = j[..., :9].reshape(-1, 9)
    jk = j[..., 9:].reshape(-1, sig.size)
    obs = analyse(jb, jk, sig, parameter_names(nom), info_threshold=info_threshold)
    live = np.flatnonzero(sig > 0)
    s = jk[:, live] * sig[live]  # the entries in prior units
    reason = [obs.reason[i] for i in live]
    ident = [c for c, why in enumerate(reason) if why == "identified"]
    keep = [c for c, why in enumerate(reason) if why in ("identified", "poorly observed")]
    red = [c for c, why in enumerate(reason) if why == "redundant"]
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((s.shape[1], draws))
    y = s @ x + rng.standard_normal((s.shape[0], draws))
    d_bt = np.linalg.pinv(jb) @ y  # (9, draws): estimate − drawn truth
    d_id = (np.linalg.pinv(np.column_stack([jb, s[:, ident]])) @ y)[:9]
    if red:
        d, *_ = np.linalg.lstsq(np.column_stack([jb, s[:, keep]]), s[:, red], rcond=None)
        shift = d[:9] @ x[red]  # the identified model's frame − the drawn one
    else:
        shift = np.zeros_like(d_bt)

    def norms(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.linalg.norm(v[3:6], axis=0), np.linalg.norm(v[0:3], axis=0) * ARCSEC_PER_RAD

    bt_t, bt_r = norms(d_bt)
    btm_t, btm_r = norms(d_bt - shift)
    id_t, id_r = norms(d_id - shift)

    def rms(v: np.ndarray) -> float:
        return float(np.sqrt(np.mean(v * v)))

    def quantiles(v: np.ndarray) -> dict[str, float]:
        return {f"p{round(q * 100):02d}": float(np.quantile(v, q)) for q in QUANTILES}

    return GainPrediction(
        base_tcp_um=rms(bt_t) * 1000.0, base_tcp_arcsec=rms(bt_r),
        identified_um=rms(id_t) * 1000.0, identified_arcsec=rms(id_r),
        gain_translation=quantiles(np.minimum(bt_t, btm_t) / np.maximum(id_t, 1e-12)),
        gain_rotation=quantiles(np.minimum(bt_r, btm_r) / np.maximum(id_r, 1e-12)),
        draws=draws, seed=seed, point_sigma_mm=point_sigma_mm)


__all__ = ["DRAWS", "QUANTILES", "GainPrediction", "predict_gain"]
