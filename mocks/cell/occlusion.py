"""What can block the tracker's beam: obstacles (spheres, boxes, time windows) and the segment
geometry the line-of-sight test uses (mm, tracker frame; the beam runs from the origin)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robcal.geometry import FloatArray


@dataclass(frozen=True)
class Obstacle:
    kind: str  # "sphere" | "box" | "window"
    a: FloatArray | None = None  # sphere centre / box min (mm, tracker frame)
    b: FloatArray | None = None  # box max
    radius_mm: float = 0.0
    start_s: float = 0.0
    end_s: float = math.inf
    name: str = ""

    def blocks(self, p_mm: FloatArray) -> bool:
        """Does the beam from the tracker origin to ``p_mm`` pass through this obstacle?"""
        if self.kind == "sphere":
            assert self.a is not None
            return segment_point_distance(np.zeros(3), p_mm, self.a) < self.radius_mm
        if self.kind == "box":
            assert self.a is not None and self.b is not None
            return segment_hits_box(p_mm, self.a, self.b)
        return False


def segment_point_distance(a: FloatArray, b: FloatArray, c: FloatArray) -> float:
    ab = b - a
    den = float(ab @ ab)
    s = 0.0 if den == 0 else min(1.0, max(0.0, float((c - a) @ ab) / den))
    return float(np.linalg.norm(a + s * ab - c))


def segment_segment_distance(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> float:
    """Shortest distance between segments [p0, p1] and [q0, q1] (sampled exactly enough here)."""
    u, v, w = p1 - p0, q1 - q0, p0 - q0
    a, b, c, d, e = float(u @ u), float(u @ v), float(v @ v), float(u @ w), float(v @ w)
    den = a * c - b * b
    s = 0.0 if den < 1e-12 else min(1.0, max(0.0, (b * e - c * d) / den))
    t = 0.0 if c < 1e-12 else min(1.0, max(0.0, (b * s + e) / c))
    s = 0.0 if a < 1e-12 else min(1.0, max(0.0, (b * t - d) / a))
    return float(np.linalg.norm((p0 + s * u) - (q0 + t * v)))


def segment_hits_box(p: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    """Slab test for the segment from the origin to p against an axis-aligned box."""
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(p[k]) < 1e-12:
            if not lo[k] <= 0.0 <= hi[k]:
                return False
            continue
        a, b = lo[k] / p[k], hi[k] / p[k]
        if a > b:
            a, b = b, a
        t0, t1 = max(t0, a), min(t1, b)
        if t0 > t1:
            return False
    return True


__all__ = ["Obstacle", "segment_hits_box", "segment_point_distance", "segment_segment_distance"]
