"""Forward and inverse kinematics of the simulated arms (mm, rad).

A :class:`Kinematics` is a serial chain of revolute joints written the URDF way: joint *i* sits
at a fixed transform ``parent_from_joint_i`` (its "origin") from the previous joint frame and
turns about a unit ``axis`` given in its own frame; a fixed ``tool`` transform goes from the last
joint frame to the flange. So

    base_from_flange(q) = O_1 · Rot(a_1, q_1 + δ_1) · O_2 · Rot(a_2, q_2 + δ_2) ···
                          O_n · Rot(a_n, q_n + δ_n) · T_tool

with ``δ`` the joint zero offsets (zero on a nominal arm). A standard DH table maps onto this form
(``from_dh``). Two nominal arms ship:

- ``kr16_2``: KUKA KR 16-2, geometry and limits from the published model
  (ros-industrial/kuka_experimental ``kuka_kr16_support/urdf/kr16_2_macro.xacro``, which follows
  KUKA's data sheet): A1 at 675 mm height about −z, A2 offset 260 mm, lower arm 680 mm, forearm
  670 mm with a 35 mm drop, spherical wrist, flange 158 mm past the wrist centre. The flange frame
  is KUKA's ``$FLANGE`` (z out of the flange), so at HOME (0, −90°, 90°, 0, 0, 0) the flange is at
  (1088, 0, 1320) mm with A, B, C = 0°, 90°, 0°.
- ``ur5e``: Universal Robots UR5e, the nominal DH table UR publishes (d1 162.5, a2 −425,
  a3 −392.2, d4 133.3, d5 99.7, d6 99.6 mm); the flange frame is UR's ``tool0``.

The "true" arm of a simulated cell is :meth:`Kinematics.perturbed`: seeded joint zero offsets,
link-vector errors (every joint origin and the tool shifted by a few hundredths to tenths of a
millimetre) and optional small axis tilts, which gives absolute positioning errors of a few
tenths of a millimetre, as an uncalibrated industrial arm has.

IK returns the solution nearest the seed (joint-space distance). The KR 16-2 nominal arm has a
closed-form solution (spherical wrist: up to 8 branches, every joint-wrap within the limits
considered); a perturbed arm, or one without a closed form, is solved by damped least squares
(Levenberg-Marquardt) from the closed-form branches of its nominal parent, or from the seed and a
fixed set of starts. A pose that cannot be reached raises :class:`robcal.errors.UnreachableError`
with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robcal.errors import UnreachableError
from robcal.solver.poses import Pose

FloatArray = NDArray[np.float64]

#: IK acceptance: position residual (mm) and rotation residual (rad) of the returned solution.
IK_TOL_MM = 1e-7
IK_TOL_RAD = 1e-10
_LENGTH_SCALE_MM = 500.0  # weights rotation errors like a lever of this length in the LM solve
_FAR_BRANCH_RAD = 0.5  # a closed-form answer this far from the seed: also try LM from the seed


def _rot_axis(axis: FloatArray, angle: float) -> FloatArray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    v = 1.0 - c
    return np.array([
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ])


def _tf(rot: FloatArray | None = None, trans: ArrayLike | None = None) -> FloatArray:
    m = np.eye(4)
    if rot is not None:
        m[:3, :3] = rot
    if trans is not None:
        m[:3, 3] = np.asarray(trans, dtype=np.float64)
    return m


def _rx(a: float) -> FloatArray:
    return _rot_axis(np.array([1.0, 0.0, 0.0]), a)


def _ry(a: float) -> FloatArray:
    return _rot_axis(np.array([0.0, 1.0, 0.0]), a)


def _rz(a: float) -> FloatArray:
    return _rot_axis(np.array([0.0, 0.0, 1.0]), a)


def _log_rot(r: FloatArray) -> FloatArray:
    """Rotation vector of a rotation matrix (robust near 0 and π)."""
    cos_t = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_t = 0.5 * float(np.linalg.norm(w))
    theta = math.atan2(sin_t, cos_t)
    if theta < 1e-12:
        return 0.5 * w
    if math.pi - theta < 1e-6:
        # near π: axis from the symmetric part
        m = (r + r.T) / 2.0 - cos_t * np.eye(3)
        k = int(np.argmax(np.diag(m)))
        axis = m[:, k] / math.sqrt(max(m[k, k], 1e-300))
        if np.dot(axis, w) < 0:
            axis = -axis
        out: FloatArray = axis * theta
        return out
    res: FloatArray = w * (theta / (2.0 * sin_t))
    return res


class Kinematics:
    """A serial revolute arm. Lengths mm, angles rad; ``fk`` returns ``base_from_flange``."""

    def __init__(
        self,
        name: str,
        origins: Sequence[FloatArray],
        axes: Sequence[ArrayLike],
        tool: FloatArray,
        joint_limits_rad: ArrayLike,
        max_joint_speed_rad_s: ArrayLike,
        *,
        joint_offsets_rad: ArrayLike | None = None,
        home_joints_rad: ArrayLike | None = None,
        closed_form: str | None = None,
        parent: Kinematics | None = None,
    ) -> None:
        self.name = name
        self.n_joints = len(origins)
        self._origins = np.array([np.asarray(o, dtype=np.float64) for o in origins])
        ax = np.array([np.asarray(a, dtype=np.float64) for a in axes])
        self._axes = ax / np.linalg.norm(ax, axis=1, keepdims=True)
        self._origin_r = self._origins[:, :3, :3].copy()
        self._origin_t = self._origins[:, :3, 3].copy()
        self._k1 = np.array([[[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]] for x, y, z in self._axes])
        self._k2 = self._k1 @ self._k1
        self._tool = np.asarray(tool, dtype=np.float64)
        lim = np.asarray(joint_limits_rad, dtype=np.float64).reshape(self.n_joints, 2)
        lim.setflags(write=False)
        self.joint_limits_rad: FloatArray = lim
        sp = np.asarray(max_joint_speed_rad_s, dtype=np.float64).reshape(self.n_joints)
        sp.setflags(write=False)
        self.max_joint_speed_rad_s: FloatArray = sp
        off = (np.zeros(self.n_joints) if joint_offsets_rad is None
               else np.asarray(joint_offsets_rad, dtype=np.float64).reshape(self.n_joints))
        off.setflags(write=False)
        self.joint_offsets_rad: FloatArray = off
        home = (np.zeros(self.n_joints) if home_joints_rad is None
                else np.asarray(home_joints_rad, dtype=np.float64).reshape(self.n_joints))
        home.setflags(write=False)
        self.home_joints_rad: FloatArray = home
        self._closed_form = closed_form
        self._parent = parent
        self._dh: dict[str, list[float]] = {}

    def __repr__(self) -> str:
        kind = "perturbed" if self._parent is not None else "nominal"
        return f"Kinematics({self.name!r}, {kind}, {self.n_joints} joints)"

    # ---- forward ------------------------------------------------------------------------
    def _check_q(self, q_rad: ArrayLike, what: str = "joints") -> FloatArray:
        q = np.asarray(q_rad, dtype=np.float64).reshape(-1)
        if q.shape != (self.n_joints,):
            raise ValueError(f"{self.name}: {what} must have {self.n_joints} values, got {q.shape[0]}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{self.name}: {what} are not finite: {q}")
        return q

    def _frames(self, q: FloatArray) -> tuple[list[tuple[FloatArray, FloatArray]], FloatArray]:
        """Joint frames (rotation, origin) in the base frame, before each joint's own rotation,
        and base_from_flange (4×4)."""
        theta = q + self.joint_offsets_rad
        c, s = np.cos(theta), np.sin(theta)
        # Rodrigues for every joint at once: R_i = I + sin θ_i [a_i]× + (1 − cos θ_i) [a_i]×²
        rots = np.eye(3) + s[:, None, None] * self._k1 + (1.0 - c)[:, None, None] * self._k2
        r = np.eye(3)
        p = np.zeros(3)
        frames = []
        for i in range(self.n_joints):
            p = p + r @ self._origin_t[i]
            r = r @ self._origin_r[i]
            frames.append((r, p))
            r = r @ rots[i]
        m = np.empty((4, 4))
        m[:3, :3] = r @ self._tool[:3, :3]
        m[:3, 3] = p + r @ self._tool[:3, 3]
        m[3] = (0.0, 0.0, 0.0, 1.0)
        return frames, m

    def fk_matrix(self, q_rad: ArrayLike) -> FloatArray:
        """base_from_flange as a 4×4 matrix (mm)."""
        return self._frames(self._check_q(q_rad))[1]

    def fk(self, q_rad: ArrayLike) -> Pose:
        """base_from_flange at joints ``q_rad``."""
        m = self.fk_matrix(q_rad)
        return Pose(m[:3, :3], m[:3, 3])

    def joint_positions_mm(self, q_rad: ArrayLike) -> FloatArray:
        """(n + 1, 3) positions in the base frame: every joint origin, then the flange origin."""
        frames, flange = self._frames(self._check_q(q_rad))
        return np.array([f[1] for f in frames] + [flange[:3, 3]])

    def jacobian(self, q_rad: ArrayLike) -> FloatArray:
        """(6, n) geometric Jacobian of the flange in the base frame: rows [v (mm/rad); ω]."""
        return self._jacobian(self._check_q(q_rad))[0]

    def _jacobian(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        frames, flange = self._frames(q)
        p = flange[:3, 3]
        j = np.empty((6, self.n_joints))
        for i, (r, o) in enumerate(frames):
            w = r @ self._axes[i]
            j[:3, i] = np.cross(w, p - o)
            j[3:, i] = w
        return j, flange

    # ---- limits -------------------------------------------------------------------------
    def within_limits(self, q_rad: ArrayLike, tol_rad: float = 1e-9) -> bool:
        q = np.asarray(q_rad, dtype=np.float64)
        lo, hi = self.joint_limits_rad[:, 0], self.joint_limits_rad[:, 1]
        return bool(np.all(q >= lo - tol_rad) and np.all(q <= hi + tol_rad))

    def limit_violations(self, q_rad: ArrayLike) -> list[str]:
        q = np.asarray(q_rad, dtype=np.float64)
        out = []
        for i, (v, (lo, hi)) in enumerate(zip(q, self.joint_limits_rad, strict=True)):
            if not lo - 1e-9 <= v <= hi + 1e-9:
                out.append(f"joint {i + 1} = {math.degrees(v):.3f}° outside "
                           f"[{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°]")
        return out

    def _wrap_near(self, q: FloatArray, seed: FloatArray) -> FloatArray | None:
        """Per joint, the 2π-equivalent of q nearest the seed that lies within the limits."""
        out = np.empty_like(q)
        for i in range(self.n_joints):
            lo, hi = self.joint_limits_rad[i]
            base = q[i] + 2.0 * math.pi * round((seed[i] - q[i]) / (2.0 * math.pi))
            cands = [base + k * 2.0 * math.pi for k in (-2, -1, 0, 1, 2)]
            ok = [c for c in cands if lo - 1e-9 <= c <= hi + 1e-9]
            if not ok:
                return None
            s_i = float(seed[i])
            best = min(ok, key=lambda c: abs(c - s_i))
            out[i] = min(max(best, lo), hi)
        return out

    # ---- inverse ------------------------------------------------------------------------
    def ik(self, base_from_flange: Pose, q_seed_rad: ArrayLike | None = None) -> FloatArray:
        """Joints (rad) reaching ``base_from_flange``, the solution nearest ``q_seed_rad``.

        The returned joints are within the limits and their FK matches the target to
        ``IK_TOL_MM`` / ``IK_TOL_RAD``. Raises :class:`UnreachableError` with the reason.
        """
        seed = self.home_joints_rad if q_seed_rad is None else self._check_q(q_seed_rad, "seed")
        target = base_from_flange.matrix
        reasons: list[str] = []
        cands = self._analytic(target, seed, reasons)
        if cands is None and self._parent is not None:
            cands = self._parent._analytic(target, seed, reasons)
        sols: list[FloatArray] = []
        starts: list[FloatArray]
        if cands is not None:
            wrapped = [w for c in cands if (w := self._wrap_near(c, seed)) is not None]
            if not wrapped and cands:
                near = min(cands, key=lambda c: len(self.limit_violations(c)))
                reasons.append(f"all {len(cands)} closed-form branches violate the joint limits (e.g. "
                               + "; ".join(self.limit_violations(near)) + ")")
            wrapped.sort(key=lambda w: float(np.linalg.norm(w - seed)))
            if self._parent is None and self._closed_form is not None:
                # Near a singularity (e.g. the wrist at A5 ≈ 0) the closed form loses digits and
                # the branch nearest the seed can miss the tolerance: polish such a branch
                # numerically instead of dropping it (dropping it made the IK jump to a far
                # branch for a 0.01 mm step), and try the seed itself as a start.
                sols = []
                for w in wrapped:
                    if not self._residual_ok(w, target):
                        q = self._solve_lm(target, w)
                        w = None if q is None else self._wrap_near(q, seed)
                    if w is not None and self._residual_ok(w, target):
                        sols.append(w)
                        break  # sorted by distance to the seed: the first valid one is the nearest
                if not sols or float(np.linalg.norm(sols[0] - seed)) > _FAR_BRANCH_RAD:
                    q = self._solve_lm(target, seed)
                    w = None if q is None else self._wrap_near(q, seed)
                    if w is not None and self._residual_ok(w, target):
                        sols.append(w)
                starts = []
            else:
                starts = wrapped
        else:
            starts = []
        if self._closed_form is None or self._parent is not None:
            # numerical: closed-form branches of the nominal parent first, then generic starts
            starts = [*starts, seed, *self._default_starts(seed)]
        for s in starts:
            q = self._solve_lm(target, s)
            if q is None:
                continue
            w = self._wrap_near(q, seed)
            if w is not None and self._residual_ok(w, target):
                sols.append(w)
                if cands is not None:
                    break  # starts sorted by distance to the seed: the first hit is the nearest branch
        if not sols:
            p = target[:3, 3]
            if not reasons:
                reasons.append("no converged solution within the joint limits from "
                               f"{len(starts)} starts")
            raise UnreachableError(
                f"{self.name}: flange pose at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm (base frame) is "
                f"unreachable: {'; '.join(reasons)}"
            )
        best = min(sols, key=lambda w: float(np.linalg.norm(w - seed)))
        return best

    def _residual(self, q: FloatArray, target: FloatArray) -> tuple[float, float]:
        m = self._frames(q)[1]
        dp = float(np.linalg.norm(target[:3, 3] - m[:3, 3]))
        dr = float(np.linalg.norm(_log_rot(target[:3, :3] @ m[:3, :3].T)))
        return dp, dr

    def _residual_ok(self, q: FloatArray, target: FloatArray) -> bool:
        dp, dr = self._residual(q, target)
        return dp <= IK_TOL_MM and dr <= IK_TOL_RAD

    def _default_starts(self, seed: FloatArray) -> list[FloatArray]:
        """Deterministic extra starts for the numerical IK: home and sign flips of the seed."""
        starts = [np.array(self.home_joints_rad)]
        rng = np.random.default_rng(12345)
        lo, hi = self.joint_limits_rad[:, 0], self.joint_limits_rad[:, 1]
        span_lo, span_hi = np.maximum(lo, -math.pi), np.minimum(hi, math.pi)
        for _ in range(16):
            starts.append(rng.uniform(span_lo, span_hi))
        return starts

    def _solve_lm(self, target: FloatArray, q0: FloatArray, max_iter: int = 100) -> FloatArray | None:
        """Levenberg-Marquardt on [position error (mm); rotation error × L (mm)]."""
        q = np.array(q0, dtype=np.float64)
        lam = 1e-3
        w = np.array([1.0, 1.0, 1.0, _LENGTH_SCALE_MM, _LENGTH_SCALE_MM, _LENGTH_SCALE_MM])

        def err(m: FloatArray) -> FloatArray:
            e = np.empty(6)
            e[:3] = target[:3, 3] - m[:3, 3]
            e[3:] = _log_rot(target[:3, :3] @ m[:3, :3].T)
            ew: FloatArray = e * w
            return ew

        j, m = self._jacobian(q)
        e = err(m)
        cost = float(e @ e)
        for _ in range(max_iter):
            if math.sqrt(cost) < 1e-10:
                return q
            jw = j * w[:, None]
            a = jw.T @ jw
            g = jw.T @ e
            dq = np.linalg.solve(a + lam * (np.diag(np.diag(a)) + 1e-9 * np.eye(self.n_joints)), g)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:
                dq *= 0.5 / step
            q_new = q + dq
            j_new, m_new = self._jacobian(q_new)
            e_new = err(m_new)
            c_new = float(e_new @ e_new)
            if c_new < cost:
                q, j, e, cost = q_new, j_new, e_new, c_new
                lam = max(lam / 10.0, 1e-12)
                if step < 1e-14:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        dp, dr = self._residual(q, target)
        return q if dp <= IK_TOL_MM and dr <= IK_TOL_RAD else None

    # ---- closed form (KUKA-style 6R, spherical wrist) ----------------------------------
    def _analytic(self, target: FloatArray, seed: FloatArray,
                  reasons: list[str]) -> list[FloatArray] | None:
        if self._closed_form == "kuka6" and self._parent is None:
            return _kuka6_ik(self, target, seed, reasons)
        if self._closed_form == "ur6" and self._parent is None:
            return _ur6_ik(self, target, seed, reasons)
        return None

    # ---- the "true" arm -----------------------------------------------------------------
    def perturbed(
        self,
        rng: np.random.Generator,
        *,
        joint_offset_sigma_rad: float,
        link_error_sigma_mm: float,
        axis_tilt_sigma_rad: float = 0.0,
        name: str | None = None,
    ) -> Kinematics:
        """A copy with seeded geometric errors: the real arm behind a nominal controller model.

        Each joint origin and the tool translation get an N(0, link_error_sigma_mm²) shift per
        component, each joint a zero offset N(0, joint_offset_sigma_rad²), each joint axis a tilt
        of N(0, axis_tilt_sigma_rad²) about two axes perpendicular to it. The draws happen in a
        fixed order, so one generator state gives one arm.
        """
        n = self.n_joints
        offsets = rng.normal(0.0, 1.0, n) * joint_offset_sigma_rad
        shifts = rng.normal(0.0, 1.0, (n + 1, 3)) * link_error_sigma_mm
        tilts = rng.normal(0.0, 1.0, (n, 2)) * axis_tilt_sigma_rad
        origins = []
        for i in range(n):
            o = np.array(self._origins[i])
            o[:3, 3] += shifts[i]
            origins.append(o)
        tool = np.array(self._tool)
        tool[:3, 3] += shifts[n]
        axes = []
        for i in range(n):
            a = self._axes[i]
            u = np.cross(a, [1.0, 0.0, 0.0])
            if np.linalg.norm(u) < 0.5:
                u = np.cross(a, [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(a, u)
            axes.append(_rot_axis(u, tilts[i, 0]) @ _rot_axis(v, tilts[i, 1]) @ a)
        return Kinematics(
            name or f"{self.name} (true)", origins, axes, tool, self.joint_limits_rad,
            self.max_joint_speed_rad_s, joint_offsets_rad=self.joint_offsets_rad + offsets,
            home_joints_rad=self.home_joints_rad, closed_form=None, parent=self._parent or self,
        )

    def with_home(self, home_joints_rad: ArrayLike) -> Kinematics:
        """The same arm with another home configuration (rad)."""
        k = Kinematics(self.name, list(self._origins), list(self._axes), self._tool,
                       self.joint_limits_rad, self.max_joint_speed_rad_s,
                       joint_offsets_rad=self.joint_offsets_rad, home_joints_rad=home_joints_rad,
                       closed_form=self._closed_form, parent=self._parent)
        k._dh = dict(self._dh)
        return k

    @property
    def geometry(self) -> dict[str, FloatArray]:
        """The chain parameters (copies): origins (n,4,4), axes (n,3), tool (4,4), offsets (n,)."""
        return {"origins": self._origins.copy(), "axes": self._axes.copy(),
                "tool": self._tool.copy(), "joint_offsets_rad": np.array(self.joint_offsets_rad)}

    # ---- constructors -------------------------------------------------------------------
    @staticmethod
    def from_dh(name: str, a_mm: Sequence[float], alpha_rad: Sequence[float], d_mm: Sequence[float],
                theta_offset_rad: Sequence[float], joint_limits_rad: ArrayLike,
                max_joint_speed_rad_s: ArrayLike, *, home_joints_rad: ArrayLike | None = None,
                closed_form: str | None = None) -> Kinematics:
        """Standard DH: A_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i), θ_i = q_i + offset_i."""
        n = len(a_mm)
        links = [_tf(_rz(theta_offset_rad[i])) @ _tf(None, [0.0, 0.0, d_mm[i]])
                 @ _tf(None, [a_mm[i], 0.0, 0.0]) @ _tf(_rx(alpha_rad[i])) for i in range(n)]
        # Rz(q_i) then the fixed part; the fixed part of link i is the origin of joint i+1.
        origins = [np.eye(4), *links[:-1]]
        k = Kinematics(name, origins, [[0.0, 0.0, 1.0]] * n, links[-1], joint_limits_rad,
                       max_joint_speed_rad_s, home_joints_rad=home_joints_rad, closed_form=closed_form)
        k._dh = {"a": list(a_mm), "alpha": list(alpha_rad), "d": list(d_mm)}
        return k


# ---- the KR 16-2 ----------------------------------------------------------------------------
_KR16 = {
    "d1": 675.0, "a1": 260.0, "a2": 680.0, "a3": 670.0, "c3": -35.0, "d6": 158.0,
}


def kr16_2() -> Kinematics:
    """KUKA KR 16-2 (nominal). Joints A1..A6 in rad, KUKA signs; flange = KUKA $FLANGE."""
    g = _KR16
    origins = [
        _tf(None, [0.0, 0.0, g["d1"]]),
        _tf(None, [g["a1"], 0.0, 0.0]),
        _tf(None, [g["a2"], 0.0, 0.0]),
        _tf(None, [g["a3"], 0.0, g["c3"]]),
        _tf(),
        _tf(),
    ]
    axes = [[0, 0, -1], [0, 1, 0], [0, 1, 0], [-1, 0, 0], [0, 1, 0], [-1, 0, 0]]
    tool = _tf(_ry(math.pi / 2.0), [g["d6"], 0.0, 0.0])
    limits = np.radians([[-185, 185], [-155, 35], [-130, 154], [-350, 350], [-130, 130], [-350, 350]])
    speeds = np.radians([156, 156, 156, 330, 330, 615])
    home = np.radians([0.0, -90.0, 90.0, 0.0, 0.0, 0.0])
    return Kinematics("kr16_2", origins, axes, tool, limits, speeds, home_joints_rad=home,
                      closed_form="kuka6")


def _kuka6_ik(k: Kinematics, target: FloatArray, seed: FloatArray,
              reasons: list[str]) -> list[FloatArray]:
    """All closed-form solutions of the KR 16-2 chain (up to 8), unwrapped in (−π, π]."""
    g = _KR16
    r_f = target[:3, :3]
    tool = k._tool
    r_6 = r_f @ tool[:3, :3].T
    wc = target[:3, 3] - r_6 @ tool[:3, 3]  # wrist centre (A4/A5/A6 axes meet), base frame
    wx, wy, wz = wc
    l2 = g["a2"]
    l3 = math.hypot(g["a3"], g["c3"])
    beta = math.atan2(g["c3"], g["a3"])
    rho = math.hypot(wx, wy)
    out: list[FloatArray] = []
    q1_front = math.atan2(-wy, wx) if rho > 1e-9 else 0.0
    reach_fail = []
    for q1 in (q1_front, q1_front + math.pi):
        r_signed = wx * math.cos(q1) - wy * math.sin(q1)
        x = r_signed - g["a1"]
        z = wz - g["d1"]
        dist = math.hypot(x, z)
        cg = (dist * dist - l2 * l2 - l3 * l3) / (2.0 * l2 * l3)
        if cg > 1.0 + 1e-12 or cg < -1.0 - 1e-12:
            reach_fail.append(dist)
            continue
        cg = max(-1.0, min(1.0, cg))
        for sgn in (1.0, -1.0):
            gam = sgn * math.acos(cg)
            phi2 = math.atan2(z, x) - math.atan2(l3 * math.sin(gam), l2 + l3 * math.cos(gam))
            q2 = -phi2
            q3 = beta - gam
            r03 = _rz(-q1) @ _ry(q2 + q3)
            w = r03.T @ r_6  # = Rx(-q4) · Ry(q5) · Rx(-q6)
            cb = max(-1.0, min(1.0, w[0, 0]))
            b = math.acos(cb)
            if math.sin(b) < 1e-9:
                # wrist singular (A5 = 0 or ±π): only q4 ± q6 is defined; keep q4 at the seed
                a = -float(seed[3])
                if cb > 0:
                    total = math.atan2(w[2, 1], w[1, 1])  # W = Rx(a + c)
                    out.append(np.array([q1, q2, q3, -a, 0.0, -(total - a)]))
                else:
                    m = w @ _ry(math.pi).T  # W = Rx(a - c) · Ry(π)
                    diff = math.atan2(m[2, 1], m[1, 1])
                    out.append(np.array([q1, q2, q3, -a, math.pi, -(a - diff)]))
                continue
            for bb in (b, -b):
                sb = math.sin(bb)
                a = math.atan2(w[1, 0] / sb, -w[2, 0] / sb)
                c = math.atan2(w[0, 1] / sb, w[0, 2] / sb)
                out.append(np.array([q1, q2, q3, -a, bb, -c]))
    if not out:
        reasons.append(
            f"wrist centre ({wx:.1f}, {wy:.1f}, {wz:.1f}) mm is out of reach: distance from "
            f"axis 2 {min(reach_fail):.1f} mm, the arm spans [{abs(l2 - l3):.1f}, {l2 + l3:.1f}] mm"
        )
    return [np.array([math.remainder(v, 2.0 * math.pi) for v in q]) for q in out]


# ---- the UR5e -------------------------------------------------------------------------------
def ur5e() -> Kinematics:
    """Universal Robots UR5e (nominal DH). Joints base..wrist 3 in rad; flange = UR tool0."""
    a = [0.0, -425.0, -392.2, 0.0, 0.0, 0.0]
    d = [162.5, 0.0, 0.0, 133.3, 99.7, 99.6]
    alpha = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]
    limits = np.radians([[-360.0, 360.0]] * 6)
    speeds = np.radians([180.0] * 6)
    home = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    return Kinematics.from_dh("ur5e", a, alpha, d, [0.0] * 6, limits, speeds, home_joints_rad=home,
                              closed_form="ur6")


def _dh_tf(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    return _tf(_rz(theta)) @ _tf(None, [0.0, 0.0, d]) @ _tf(None, [a, 0.0, 0.0]) @ _tf(_rx(alpha))


def _ur6_ik(k: Kinematics, target: FloatArray, seed: FloatArray,
            reasons: list[str]) -> list[FloatArray]:
    """All closed-form solutions (up to 8) of a UR-type DH arm (after Andersen 2018, "Kinematics
    of a UR robot"): q1 from the wrist-1 circle, q5 and q6 from the flange axes, then q2, q3 as a
    planar two-link arm in the x1-y1 plane and q4 from what is left."""
    a, d, al = k._dh["a"], k._dh["d"], k._dh["alpha"]
    a2, a3, d1, d4, d5, d6 = a[1], a[2], d[0], d[3], d[4], d[5]
    r = target[:3, :3]
    p06 = target[:3, 3]
    p05 = p06 - d6 * r[:, 2]
    rho = math.hypot(p05[0], p05[1])
    out: list[FloatArray] = []
    if rho < abs(d4) - 1e-9:
        reasons.append(f"wrist 1 centre within {abs(d4):.1f} mm of the base axis (shoulder singularity)")
        return out
    psi = math.atan2(p05[1], p05[0])
    phi = math.acos(max(-1.0, min(1.0, d4 / rho)))
    far = []
    for q1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = (p06[0] * s1 - p06[1] * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        b5 = math.acos(max(-1.0, min(1.0, c5)))
        for q5 in (b5, -b5):
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = float(seed[5])  # wrist singular: q6 free, keep the seed's
            else:
                q6 = math.atan2((-r[0, 1] * s1 + r[1, 1] * c1) / s5, (r[0, 0] * s1 - r[1, 0] * c1) / s5)
            t01 = _dh_tf(q1, d1, a[0], al[0])
            t45 = _dh_tf(q5, d5, a[4], al[4])
            t56 = _dh_tf(q6, d6, a[5], al[5])
            t14 = np.linalg.inv(t01) @ target @ np.linalg.inv(t45 @ t56)
            px, py = t14[0, 3], t14[1, 3]  # joints 2-4 move in the x1-y1 plane
            n = math.hypot(px, py)
            c3 = (n * n - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-12:
                far.append(n)
                continue
            b3 = math.acos(max(-1.0, min(1.0, c3)))
            for q3 in (b3, -b3):
                q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                t12 = _dh_tf(q2, d[1], a2, al[1])
                t23 = _dh_tf(q3, d[2], a3, al[2])
                t34 = np.linalg.inv(t12 @ t23) @ t14
                q4 = math.atan2(t34[1, 0], t34[0, 0])
                out.append(np.array([q1, q2, q3, q4, q5, q6]))
    if not out:
        reasons.append("wrist out of reach" + (
            f": shoulder-to-wrist distance {min(far):.1f} mm, the arm spans "
            f"[{abs(abs(a2) - abs(a3)):.1f}, {abs(a2) + abs(a3):.1f}] mm" if far else ""))
    return [np.array([math.remainder(v, 2.0 * math.pi) for v in q]) for q in out]


MODELS = {"kr16_2": kr16_2, "ur5e": ur5e}

#: ISO 9283 pose repeatability RP of the real arms (data sheets), mm.
REPEATABILITY_MM = {"kr16_2": 0.04, "ur5e": 0.03}


def nominal(model: str) -> Kinematics:
    """The nominal arm by short name ("kr16_2", "ur5e")."""
    try:
        return MODELS[model]()
    except KeyError:
        raise ValueError(f"unknown robot model {model!r}; known: {', '.join(sorted(MODELS))}") from None
