"""A serial revolute arm: forward kinematics, Jacobian, joint limits, inverse kinematics (mm, rad).

Why one module of ~520 lines: one class, the serial chain: its forward kinematics, Jacobian,
limits, inverse kinematics and error model all read the same joint origins and axes; the
named arms are kr16.py, ur.py and piper.py.

A :class:`Kinematics` is a serial chain of revolute joints written the URDF way: joint *i* sits
at a fixed transform ``parent_from_joint_i`` (its "origin") from the previous joint frame and
turns about a unit ``axis`` given in its own frame; a fixed ``tool`` transform goes from the last
joint frame to the flange. So

    base_from_flange(q) = O_1 · Rot(a_1, q_1 + δ_1) · O_2 · Rot(a_2, q_2 + δ_2) ···
                          O_n · Rot(a_n, q_n + δ_n) · T_tool

with ``δ`` the joint zero offsets (zero on a nominal arm). A standard DH table maps onto this form
(``from_dh``). :meth:`Kinematics.with_errors` gives the same arm with geometric errors (joint
zero offsets, link-vector shifts, axis tilts): the "true" arm behind a nominal model.

IK returns the solution nearest the seed (joint-space distance). A model with a closed form (a
:data:`ClosedForm` given by its module, e.g. the KR 16-2's spherical wrist: up to 8 branches,
every joint-wrap within the limits considered) uses it, with a numeric polish of a branch that
misses the tolerance next to a singularity; an arm with errors, or one without a closed form, is
solved by damped least squares (Levenberg-Marquardt) from the closed-form branches of its
nominal parent, or from the seed and a fixed set of starts. A pose that cannot be reached raises
:class:`robcal.errors.UnreachableError` with the reason.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import UnreachableError
from robcal.geometry import (
    FloatArray,
    Pose,
    log_so3,
    rot_x,
    rot_y,
    rot_z,
    rotation_about,
    skew,
)

#: the IK's answers by (arm, target, seed) bytes, oldest first (:meth:`Kinematics.ik`)
_IK_CACHE: dict[tuple[object, bytes, bytes], tuple[FloatArray | None, str | None]] = {}
_IK_CACHE_SIZE = 20_000
_IK_LOCK = threading.Lock()

#: IK acceptance: position residual (mm) and rotation residual (rad) of the returned solution.
IK_TOL_MM = 1e-7
IK_TOL_RAD = 1e-10
_LENGTH_SCALE_MM = 500.0  # weights rotation errors like a lever of this length in the LM solve
_FAR_BRANCH_RAD = 0.5  # a closed-form answer this far from the seed: also try LM from the seed

#: A closed-form IK: (arm, target base_from_flange 4×4, seed joints, reasons) → every branch
#: (joints in (−π, π], limits not yet applied); appends to ``reasons`` why none exists.
ClosedForm = Callable[["Kinematics", FloatArray, FloatArray, list[str]], list[FloatArray]]


def tf(rot: FloatArray | None = None, trans: ArrayLike | None = None) -> FloatArray:
    """A 4×4 homogeneous transform from a rotation matrix and a translation (mm)."""
    m = np.eye(4)
    if rot is not None:
        m[:3, :3] = rot
    if trans is not None:
        m[:3, 3] = np.asarray(trans, dtype=np.float64)
    return m


rx, ry, rz = rot_x, rot_y, rot_z  # short names for the models' closed forms


def _cross3(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a × b of two 3-vectors: numpy.cross's arithmetic without its per-call overhead."""
    a0, a1, a2 = (float(c) for c in np.asarray(a, dtype=np.float64))
    b0, b1, b2 = (float(c) for c in np.asarray(b, dtype=np.float64))
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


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
        joint_scales: ArrayLike | None = None,
        home_joints_rad: ArrayLike | None = None,
        closed_form: ClosedForm | None = None,
        parent: Kinematics | None = None,
    ) -> None:
        self.name = name
        self.n_joints = len(origins)
        self._origins = np.array([np.asarray(o, dtype=np.float64) for o in origins])
        ax = np.array([np.asarray(a, dtype=np.float64) for a in axes])
        self._axes = ax / np.linalg.norm(ax, axis=1, keepdims=True)
        self._origin_r = self._origins[:, :3, :3].copy()
        self._origin_t = self._origins[:, :3, 3].copy()
        # pure functions of the geometry, for the hot paths (_frames runs in every IK iteration):
        # the axes' cross-product matrices K and K² (Rodrigues, as rotations_about_axes), and
        # which origins turn at all (a product with an exact identity is skipped: same bits)
        self._axis_k = skew(self._axes)
        self._axis_k2 = self._axis_k @ self._axis_k
        self._origin_turns = [not np.array_equal(o, np.eye(3)) for o in self._origin_r]
        self._origin_shifts = [bool(np.any(t != 0.0)) for t in self._origin_t]
        self._tool = np.asarray(tool, dtype=np.float64)
        n = self.n_joints

        def frozen(v: ArrayLike | None, fill: float, shape: tuple[int, ...] = (n,)) -> FloatArray:
            a = np.full(shape, fill) if v is None else np.array(v, dtype=np.float64).reshape(shape)
            a.setflags(write=False)
            return a

        self.joint_limits_rad: FloatArray = frozen(joint_limits_rad, 0.0, (n, 2))
        self.max_joint_speed_rad_s: FloatArray = frozen(max_joint_speed_rad_s, 0.0)
        self.joint_offsets_rad: FloatArray = frozen(joint_offsets_rad, 0.0)
        #: transmission (gear-ratio) factors: joint i turns by joint_scales[i]·q_i (+ its offset)
        self.joint_scales: FloatArray = frozen(joint_scales, 1.0)
        self.home_joints_rad: FloatArray = frozen(home_joints_rad, 0.0)
        self._closed_form = closed_form
        self._parent = parent
        self._dh: dict[str, list[float]] = {}
        # everything the IK depends on, for its cache (:func:`_ik_cached`): two arms with equal
        # keys solve every pose identically (the closed form is the model module's function)
        self._ik_key: tuple[object, ...] = (
            b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in (
                self._origins, self._axes, self._tool, self.joint_limits_rad, self.joint_offsets_rad,
                self.joint_scales)),
            closed_form, None if parent is None else parent._ik_key)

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
        rs, ps, m = self._frames_arrays(q)
        return list(zip(rs, ps, strict=True)), m

    def _frames_arrays(self, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """As :meth:`_frames`: joint frame rotations (n, 3, 3), origins (n, 3), base_from_flange."""
        theta = q * self.joint_scales + self.joint_offsets_rad
        # every joint's own rotation at once: rotations_about_axes(axes, theta) with K, K² cached
        c, s = np.cos(theta), np.sin(theta)
        rots = np.eye(3) + s[:, None, None] * self._axis_k + (1.0 - c)[:, None, None] * self._axis_k2
        n = self.n_joints
        rs = np.empty((n, 3, 3))
        ps = np.empty((n, 3))
        r = np.eye(3)
        p = np.zeros(3)
        for i in range(n):
            if self._origin_shifts[i]:
                p = p + r @ self._origin_t[i]
            if self._origin_turns[i]:
                r = r @ self._origin_r[i]
            rs[i] = r
            ps[i] = p
            r = r @ rots[i]
        m = np.empty((4, 4))
        m[:3, :3] = r @ self._tool[:3, :3]
        m[:3, 3] = p + r @ self._tool[:3, 3]
        m[3] = (0.0, 0.0, 0.0, 1.0)
        return rs, ps, m

    def fk_matrices(self, qs_rad: ArrayLike) -> FloatArray:
        """base_from_flange (m, 4, 4) for m joint vectors ``qs_rad`` (m, n) at once (a sampled
        path: the same arithmetic as :meth:`fk_matrix`, vectorised over the samples)."""
        qs = np.asarray(qs_rad, dtype=np.float64).reshape(-1, self.n_joints)
        if not np.all(np.isfinite(qs)):
            raise ValueError(f"{self.name}: joints are not finite")
        theta = qs * self.joint_scales + self.joint_offsets_rad  # (m, n)
        c, s = np.cos(theta), np.sin(theta)
        m = qs.shape[0]
        r = np.broadcast_to(np.eye(3), (m, 3, 3)).copy()
        p = np.zeros((m, 3))
        for i in range(self.n_joints):
            if self._origin_shifts[i]:
                p = p + r @ self._origin_t[i]
            if self._origin_turns[i]:
                r = r @ self._origin_r[i]
            rot = (np.eye(3) + s[:, i, None, None] * self._axis_k[i]
                   + (1.0 - c[:, i])[:, None, None] * self._axis_k2[i])
            r = r @ rot
        out = np.zeros((m, 4, 4))
        out[:, :3, :3] = r @ self._tool[:3, :3]
        out[:, :3, 3] = p + r @ self._tool[:3, 3]
        out[:, 3, 3] = 1.0
        return out

    def fk_matrix(self, q_rad: ArrayLike) -> FloatArray:
        """base_from_flange as a 4×4 matrix (mm)."""
        return self._frames_arrays(self._check_q(q_rad))[2]

    def fk(self, q_rad: ArrayLike) -> Pose:
        """base_from_flange at joints ``q_rad``."""
        m = self.fk_matrix(q_rad)
        return Pose(m[:3, :3], m[:3, 3])

    def joint_positions_mm(self, q_rad: ArrayLike) -> FloatArray:
        """(n + 1, 3) positions in the base frame: every joint origin, then the flange origin."""
        _, ps, flange = self._frames_arrays(self._check_q(q_rad))
        return np.concatenate([ps, flange[None, :3, 3]])

    def jacobian(self, q_rad: ArrayLike) -> FloatArray:
        """(6, n) geometric Jacobian of the flange in the base frame: rows [v (mm/rad); ω]."""
        return self._jacobian(self._check_q(q_rad))[0]

    def _jacobian(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        rs, ps, flange = self._frames_arrays(q)
        return self._jacobian_of(rs, ps, flange), flange

    def _jacobian_of(self, rs: FloatArray, ps: FloatArray, flange: FloatArray) -> FloatArray:
        """The Jacobian from :meth:`_frames_arrays`' output."""
        # every column at once: w_i = R_i a_i s_i, v_i = w_i × (p − o_i)
        w = (rs @ self._axes[:, :, None])[:, :, 0] * self.joint_scales[:, None]
        d = flange[:3, 3] - ps
        j = np.empty((6, self.n_joints))
        j[0] = w[:, 1] * d[:, 2] - w[:, 2] * d[:, 1]
        j[1] = w[:, 2] * d[:, 0] - w[:, 0] * d[:, 2]
        j[2] = w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]
        j[3:] = w.T
        return j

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
        A pure function of the arm, the target and the seed: the answers are cached (a plan's
        seeded poses are solved again from the same seeds by every simulated cell, the
        pre-flight and the run).
        """
        seed = self.home_joints_rad if q_seed_rad is None else self._check_q(q_seed_rad, "seed")
        target = base_from_flange.matrix
        key = (self._ik_key, np.ascontiguousarray(target, dtype=np.float64).tobytes(),
               np.ascontiguousarray(seed, dtype=np.float64).tobytes())
        hit = _IK_CACHE.get(key)
        if hit is None:
            try:
                hit = (self._ik(target, seed), None)
            except UnreachableError as exc:
                hit = (None, str(exc))
            with _IK_LOCK:
                _IK_CACHE[key] = hit
                while len(_IK_CACHE) > _IK_CACHE_SIZE:
                    del _IK_CACHE[next(iter(_IK_CACHE))]  # the oldest entry
        q, reason = hit
        if q is None:
            raise UnreachableError(reason)
        return q.copy()

    def _ik(self, target: FloatArray, seed: FloatArray) -> FloatArray:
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
        m = self._frames_arrays(q)[2]
        dp = float(np.linalg.norm(target[:3, 3] - m[:3, 3]))
        dr = float(np.linalg.norm(log_so3(target[:3, :3] @ m[:3, :3].T)))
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
            e[3:] = log_so3(target[:3, :3] @ m[:3, :3].T)
            ew: FloatArray = e * w
            return ew

        j, m = self._jacobian(q)
        e = err(m)
        cost = float(e @ e)
        tiny = 1e-9 * np.eye(self.n_joints)
        for _ in range(max_iter):
            if math.sqrt(cost) < 1e-10:
                return q
            jw = j * w[:, None]
            a = jw.T @ jw
            g = jw.T @ e
            dq = np.linalg.solve(a + lam * (np.diag(np.diag(a)) + tiny), g)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:
                dq *= 0.5 / step
            q_new = q + dq
            rs, ps, m_new = self._frames_arrays(q_new)  # the Jacobian only if the step is taken
            e_new = err(m_new)
            c_new = float(e_new @ e_new)
            if c_new < cost:
                q, j, e, cost = q_new, self._jacobian_of(rs, ps, m_new), e_new, c_new
                lam = max(lam / 10.0, 1e-12)
                if step < 1e-14:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        dp, dr = self._residual(q, target)
        return q if dp <= IK_TOL_MM and dr <= IK_TOL_RAD else None

    # ---- closed form (given by the model module) ---------------------------------------
    def _analytic(self, target: FloatArray, seed: FloatArray,
                  reasons: list[str]) -> list[FloatArray] | None:
        if self._closed_form is not None and self._parent is None:
            return self._closed_form(self, target, seed, reasons)
        return None

    # ---- geometric errors (the "true" arm behind a nominal model) -----------------------
    @property
    def n_error_parameters(self) -> int:
        """Length of the error vector of :meth:`with_errors`: n + 3(n + 1) + 2n."""
        return 6 * self.n_joints + 3

    def with_errors(self, errors: ArrayLike, *, name: str | None = None) -> Kinematics:
        """This arm with geometric errors: the real arm behind a nominal controller model.

        ``errors`` is one vector in a fixed order: n joint zero offsets (rad, added to q), then
        3 (n + 1) link-vector shifts (mm, x/y/z of every joint origin, then of the tool
        translation, each in its parent frame), then 2 n axis tilts (rad, about two axes
        perpendicular to each joint axis: ``u = a × x̂`` (or ``a × ŷ`` when a ∥ x̂) normalised,
        then ``v = a × u``; the axis becomes ``Rot(u, t₁)·Rot(v, t₂)·a``). The result solves its
        IK numerically from this arm's closed-form branches. A simulated arm draws the vector
        (robcal.mocks.cell.kinematics.perturbed); the uncertainty budget displaces one entry at a
        time.
        """
        n = self.n_joints
        x = np.asarray(errors, dtype=np.float64).reshape(-1)
        if x.shape != (self.n_error_parameters,):
            raise ValueError(f"{self.name}: the error vector has {self.n_error_parameters} entries, "
                             f"got {x.shape[0]}")
        offsets = x[:n]
        shifts = x[n:n + 3 * (n + 1)].reshape(n + 1, 3)
        tilts = x[n + 3 * (n + 1):].reshape(n, 2)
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
            u = _cross3(a, (1.0, 0.0, 0.0))
            if np.linalg.norm(u) < 0.5:
                u = _cross3(a, (0.0, 1.0, 0.0))
            u /= np.linalg.norm(u)
            v = _cross3(a, u)
            axes.append(rotation_about(u, tilts[i, 0]) @ rotation_about(v, tilts[i, 1]) @ a)
        return Kinematics(
            name or f"{self.name} (true)", origins, axes, tool, self.joint_limits_rad,
            self.max_joint_speed_rad_s, joint_offsets_rad=self.joint_offsets_rad + offsets,
            home_joints_rad=self.home_joints_rad, closed_form=None, parent=self._parent or self,
        )

    def with_home(self, home_joints_rad: ArrayLike) -> Kinematics:
        """The same arm with another home configuration (rad)."""
        k = Kinematics(self.name, list(self._origins), list(self._axes), self._tool,
                       self.joint_limits_rad, self.max_joint_speed_rad_s,
                       joint_offsets_rad=self.joint_offsets_rad, joint_scales=self.joint_scales,
                       home_joints_rad=home_joints_rad, closed_form=self._closed_form, parent=self._parent)
        k._dh = dict(self._dh)
        return k

    def with_joint_scales(self, scales: ArrayLike, *, name: str | None = None) -> Kinematics:
        """This arm with transmission (gear-ratio) errors: joint i turns by scales[i]·q_i. Not an
        entry of :meth:`with_errors` (the uncertainty budget's prior does not list it); the
        simulated cell uses it as an error the prior does not know. IK is solved numerically."""
        sc = np.asarray(scales, dtype=np.float64).reshape(self.n_joints)
        return Kinematics(name or self.name, list(self._origins), list(self._axes), self._tool,
                          self.joint_limits_rad, self.max_joint_speed_rad_s,
                          joint_offsets_rad=self.joint_offsets_rad, joint_scales=self.joint_scales * sc,
                          home_joints_rad=self.home_joints_rad, closed_form=None,
                          parent=self._parent or self)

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
                closed_form: ClosedForm | None = None) -> Kinematics:
        """Standard DH: A_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i), θ_i = q_i + offset_i."""
        n = len(a_mm)
        links = [tf(rz(theta_offset_rad[i])) @ tf(None, [0.0, 0.0, d_mm[i]])
                 @ tf(None, [a_mm[i], 0.0, 0.0]) @ tf(rx(alpha_rad[i])) for i in range(n)]
        # Rz(q_i) then the fixed part; the fixed part of link i is the origin of joint i+1.
        origins = [np.eye(4), *links[:-1]]
        k = Kinematics(name, origins, [[0.0, 0.0, 1.0]] * n, links[-1], joint_limits_rad,
                       max_joint_speed_rad_s, home_joints_rad=home_joints_rad, closed_form=closed_form)
        k._dh = {"a": list(a_mm), "alpha": list(alpha_rad), "d": list(d_mm)}
        return k
