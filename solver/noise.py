"""The tracker noise model: per-point 3×3 covariance in the tracker frame {L}.

A laser tracker measures a range r (interferometer / ADM) and two angles about its own origin:
a horizontal angle about the vertical z axis and a vertical angle. Noise σ_r on the range and
σ_a on each angle maps to a covariance in {L} that is elongated across the line of sight:

    Σ = σ_r² u uᵀ + (ρ σ_a)² e_h e_hᵀ + (r σ_a)² e_v e_vᵀ + σ_iso² I

with u the unit line of sight, e_h the horizontal tangent (a horizontal-angle error moves the
point by ρ σ_a, ρ = √(x² + y²) its distance from the vertical axis), e_v the vertical tangent
(r σ_a). σ_iso adds an isotropic term (the isotropic special case, or a robot-side
repeatability that is the same in every direction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.solver._arrays import FloatArray


@dataclass(frozen=True)
class TrackerNoise:
    """Standard uncertainties of a tracker measurement.

    ``range_mm``: σ of the range (mm). ``angle_rad``: σ of each of the two angles (rad).
    ``isotropic_mm``: σ of an additional isotropic term per axis (mm).
    """

    range_mm: float = 0.0
    angle_rad: float = 0.0
    isotropic_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("range_mm", "angle_rad", "isotropic_mm"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0.0:
                raise SolverError(f"TrackerNoise.{name} must be finite and >= 0, got {v!r}")
            object.__setattr__(self, name, v)
        if self.range_mm == 0.0 and self.angle_rad == 0.0 and self.isotropic_mm == 0.0:
            raise SolverError("TrackerNoise: all standard uncertainties are zero")

    @classmethod
    def isotropic(cls, sigma_mm: float) -> TrackerNoise:
        """The same σ (mm) along every axis, independent of the point's position."""
        return cls(isotropic_mm=sigma_mm)

    def covariance(self, points_mm: ArrayLike) -> FloatArray:
        """Covariance (mm²) of each point, shape (..., 3, 3), for points (..., 3) in {L}."""
        p = np.asarray(points_mm, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise SolverError(f"TrackerNoise.covariance: points must have shape (..., 3), got {p.shape}")
        out = np.zeros((*p.shape[:-1], 3, 3))
        if self.isotropic_mm > 0.0:
            out += self.isotropic_mm**2 * np.eye(3)
        if self.range_mm == 0.0 and self.angle_rad == 0.0:
            return out
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho = np.hypot(x, y)
        r = np.sqrt(rho**2 + z**2)
        tiny = 1e-12
        r_safe = np.where(r > tiny, r, 1.0)
        u = np.where((r > tiny)[..., None], p / r_safe[..., None], np.array([1.0, 0.0, 0.0]))
        # horizontal tangent; on the vertical axis any horizontal direction will do
        on_axis = rho <= 1e-9 * np.maximum(r, tiny)
        rho_safe = np.where(on_axis, 1.0, rho)
        e_h = np.stack([-y / rho_safe, x / rho_safe, np.zeros_like(x)], axis=-1)
        e_h = np.where(on_axis[..., None], np.array([0.0, 1.0, 0.0]), e_h)
        e_v = np.cross(u, e_h)
        e_v = e_v / np.linalg.norm(e_v, axis=-1, keepdims=True)

        def outer(a: FloatArray) -> FloatArray:
            return a[..., :, None] * a[..., None, :]

        out += self.range_mm**2 * outer(u)
        out += ((rho * self.angle_rad) ** 2)[..., None, None] * outer(e_h)
        out += ((r * self.angle_rad) ** 2)[..., None, None] * outer(e_v)
        return out

    def sigma_mm(self, points_mm: ArrayLike) -> FloatArray:
        """RMS σ per axis (mm) of each point: √(trace Σ / 3), shape (...)."""
        c = self.covariance(points_mm)
        s: FloatArray = np.sqrt(np.trace(c, axis1=-2, axis2=-1) / 3.0)
        return s

    def as_dict(self) -> dict[str, float]:
        return {"range_mm": self.range_mm, "angle_rad": self.angle_rad, "isotropic_mm": self.isotropic_mm}


def inv3(m: FloatArray) -> FloatArray:
    """Inverse of a stack of 3×3 matrices (..., 3, 3) by the adjugate (fast for many small ones)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    out = np.empty_like(m)
    out[..., 0, 0] = e * i - f * h
    out[..., 1, 0] = f * g - d * i
    out[..., 2, 0] = d * h - e * g
    out[..., 0, 1] = c * h - b * i
    out[..., 1, 1] = a * i - c * g
    out[..., 2, 1] = b * g - a * h
    out[..., 0, 2] = b * f - c * e
    out[..., 1, 2] = c * d - a * f
    out[..., 2, 2] = a * e - b * d
    det = a * out[..., 0, 0] + b * out[..., 1, 0] + c * out[..., 2, 0]
    res: FloatArray = out / det[..., None, None]
    return res


def weights_from_covariance(cov: FloatArray, *, what: str = "point") -> FloatArray:
    """Inverse of each 3×3 covariance (..., 3, 3); a singular one is a clear error."""
    ev = np.linalg.eigvalsh(cov)
    bad = ev[..., 0] <= 1e-12 * np.maximum(ev[..., -1], 1e-300)
    if np.any(bad):
        idx = np.argwhere(bad)[0].tolist()
        raise SolverError(
            f"the noise model gives a singular covariance for {what} {idx} (a point at the tracker "
            "origin, or only range noise); add an angle or isotropic term"
        )
    w = np.asarray(np.linalg.inv(cov), dtype=np.float64)
    return w


@dataclass(frozen=True)
class Weighting:
    """The noise model evaluated once at a set of tracker points, what a fit weights them with:
    ``covariance`` (n, 3, 3, mm²) of each point and its inverse ``weights``; without a noise model
    (``noise`` None: unknown isotropic noise, estimated from the residuals) the identity.
    ``weighting[idx]`` is the weighting of those points (the same arrays, indexed)."""

    noise: TrackerNoise | None
    covariance: FloatArray
    weights: FloatArray

    @property
    def known(self) -> bool:
        """Whether the covariances are a noise model's (else the identity, scaled by the fit)."""
        return self.noise is not None

    def __getitem__(self, idx: ArrayLike) -> Weighting:
        i = np.asarray(idx)
        return Weighting(self.noise, self.covariance[i], self.weights[i])


def weigh(noise: TrackerNoise | None, points_mm: ArrayLike, *, what: str = "tracker point") -> Weighting:
    """The :class:`Weighting` of tracker points (n, 3) in {L}: the noise model's covariance at
    each and its inverse (a singular one is a clear error naming ``what`` and the index), or the
    identity without a noise model."""
    p = np.asarray(points_mm, dtype=np.float64)
    cov = np.broadcast_to(np.eye(3), (p.shape[0], 3, 3)).copy() if noise is None else noise.covariance(p)
    return Weighting(noise, cov, weights_from_covariance(cov, what=what))
