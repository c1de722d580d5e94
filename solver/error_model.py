"""The arm's geometric errors as the solver sees them: names, priors, batched FK and Jacobians.

The error vector is :meth:`robcal.kinematics.Kinematics.with_errors`'s (joint zero offsets
rad, link-vector shifts mm, two axis tilts rad per joint, the tool shift mm).
:func:`parameter_names` / :func:`parameter_kinds` / :func:`prior_sigmas` name it;
:func:`fk_batch` is the forward kinematics of many joint vectors at once, :class:`ErrorChain`
that of many error vectors at once, applied to the nominal geometry directly; a
:class:`PointModel` predicts y = R·FK(q; x)·p + t and its Jacobian in the base, the TCP and
any error entries (central differences, every perturbed arm in one batch), and
:func:`design_jacobian` is that Jacobian at the nominal arm, for designing poses. The estimator
that uses them is :mod:`robcal.solver.identify`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from robcal.geometry import rotations_about_axes, skew
from robcal.kinematics import Kinematics
from robcal.solver._arrays import FloatArray

#: central-difference steps per kind of entry
FD_STEP = {"offset": 1e-6, "shift": 1e-4, "tilt": 1e-6}  # central differences: rad, mm, rad
_AXES = "xyz"


def parameter_names(arm: Kinematics) -> list[str]:
    """Names of the entries of :meth:`Kinematics.with_errors`'s vector, in its order."""
    n = arm.n_joints
    names = [f"j{i + 1}.offset_rad" for i in range(n)]
    names += [f"j{i + 1}.origin.{c}_mm" for i in range(n) for c in _AXES]
    names += [f"tool.{c}_mm" for c in _AXES]
    names += [f"j{i + 1}.tilt_{c}_rad" for i in range(n) for c in "uv"]
    return names


def parameter_kinds(arm: Kinematics) -> list[str]:
    n = arm.n_joints
    return ["offset"] * n + ["shift"] * (3 * (n + 1)) + ["tilt"] * (2 * n)


def prior_sigmas(arm: Kinematics, *, joint_offset_rad: float, link_mm: float,
                 axis_tilt_rad: float = 0.0) -> FloatArray:
    """The prior σ of every error entry (with_errors order) from three per-kind σ."""
    by_kind = {"offset": joint_offset_rad, "shift": link_mm, "tilt": axis_tilt_rad}
    return np.array([by_kind[k] for k in parameter_kinds(arm)], dtype=np.float64)


def fk_batch(arm: Kinematics, q_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
    """base_from_flange of every joint vector at once: rotations (n, 3, 3), origins (n, 3) mm."""
    g = arm.geometry
    q = np.asarray(q_rad, dtype=np.float64).reshape(-1, arm.n_joints)
    theta = q * np.asarray(arm.joint_scales) + g["joint_offsets_rad"]
    n = q.shape[0]
    r = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    for i in range(arm.n_joints):
        o = g["origins"][i]
        p = p + r @ o[:3, 3]
        r = r @ o[:3, :3]
        rot = rotations_about_axes(np.broadcast_to(g["axes"][i], (n, 3)), theta[:, i])
        r = r @ rot
    tool = g["tool"]
    return r @ tool[:3, :3], p + r @ tool[:3, 3]


class ErrorChain:
    """Forward kinematics of many error vectors at once, the with_errors parametrisation applied
    to the nominal geometry directly (tests check it against :meth:`Kinematics.with_errors`)."""

    def __init__(self, nominal: Kinematics) -> None:
        g = nominal.geometry
        self.nj = nominal.n_joints
        self.o_r = g["origins"][:, :3, :3]
        self.o_t = g["origins"][:, :3, 3]
        self.o_r_turns = [not np.array_equal(o, np.eye(3)) for o in self.o_r]
        self.axes = g["axes"]
        self.tool_r = g["tool"][:3, :3]
        self.tool_t = g["tool"][:3, 3]
        self.offsets = g["joint_offsets_rad"]
        self.scales = np.asarray(nominal.joint_scales, dtype=np.float64)
        us, vs = [], []
        for a in self.axes:  # the tilt directions of with_errors
            u = np.cross(a, [1.0, 0.0, 0.0])
            if np.linalg.norm(u) < 0.5:
                u = np.cross(a, [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            us.append(u)
            vs.append(np.cross(a, u))
        self.u = np.array(us)
        self.v = np.array(vs)

    def fk(self, xs: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """xs (V, 6n + 3) error vectors, q (n, joints): flange rotations (V, n, 3, 3), origins (V, n, 3).

        A vector that equals ``xs[0]`` in every entry of the joints before joint i (the finite
        differences' perturbed vectors differ from it in one entry) shares ``xs[0]``'s chain up
        to joint i: it is copied from there, not recomputed, so a batch of V perturbed vectors
        costs about half of V chains."""
        nj = self.nj
        nv, n = xs.shape[0], q.shape[0]
        off = xs[:, :nj]
        shifts = xs[:, nj:nj + 3 * (nj + 1)].reshape(nv, nj + 1, 3)
        tilts = xs[:, nj + 3 * (nj + 1):].reshape(nv, nj, 2)
        # the chain step each entry enters at (joint i: its offset, origin shift and tilts; the
        # tool shift at step nj); a vector's first differing step from xs[0] (nj + 1: none)
        step = np.concatenate([np.arange(nj), np.repeat(np.arange(nj + 1), 3), np.repeat(np.arange(nj), 2)])
        differs = xs != xs[:1]
        first = np.where(differs, step[None], nj + 1).min(axis=1)
        first[0] = 0
        order = np.argsort(first, kind="stable")  # xs[0] first, then by the step they depart at
        ends = np.searchsorted(first[order], np.arange(nj + 2), side="right")  # active per step
        off, shifts, tilts = off[order], shifts[order], tilts[order]
        # per vector and joint: its own rotation there (offset or a tilt differ from xs[0]'s)
        turns_own = (off != off[:1]) | np.any(tilts != tilts[:1], axis=2)
        turns_own[0] = True
        ru = rotations_about_axes(np.broadcast_to(self.u, (nv, nj, 3)), tilts[..., 0])
        rv = rotations_about_axes(np.broadcast_to(self.v, (nv, nj, 3)), tilts[..., 1])
        axes = np.einsum("vjab,vjbc,jc->vja", ru, rv, self.axes)
        k1 = skew(axes)  # (V, nj, 3, 3): Rodrigues per vector and joint, as rotations_about_axes
        k2 = k1 @ k1
        theta = (q * self.scales + self.offsets)[None] + off[:, None, :]  # (V, n, nj)
        r = np.empty((nv, n, 3, 3))
        p = np.empty((nv, n, 3))
        r[0] = np.eye(3)
        p[0] = 0.0
        act = 1
        for i in range(nj):
            e = int(ends[i])
            r[act:e] = r[0]  # these equal xs[0] before joint i: its chain so far
            p[act:e] = p[0]
            t_i = self.o_t[i][None] + shifts[:e, i]  # (e, 3)
            p[:e] = p[:e] + np.einsum("vnab,vb->vna", r[:e], t_i)
            if self.o_r_turns[i]:  # a product with an exact identity is skipped: same bits
                r[:e] = r[:e] @ self.o_r[i]
            # joint i's rotation: computed for xs[0] and the vectors whose offset or tilts of
            # joint i differ from its; the others turn by xs[0]'s
            own = np.flatnonzero(turns_own[:e, i])
            same = np.flatnonzero(~turns_own[1:e, i]) + 1
            th = theta[own, :, i]
            c, s_ = np.cos(th), np.sin(th)
            rot = (np.eye(3) + s_[..., None, None] * k1[own, None, i]
                   + (1.0 - c)[..., None, None] * k2[own, None, i])
            if same.size:
                sl = _as_slice(same)
                r[sl] = r[sl] @ rot[0]
            sl = _as_slice(own)
            r[sl] = r[sl] @ rot
            act = e
        e = int(ends[nj])
        r[act:e] = r[0]
        p[act:e] = p[0]
        tt = self.tool_t[None] + shifts[:e, nj]
        rf = np.empty((nv, n, 3, 3))
        pf = np.empty((nv, n, 3))
        rf[order[:e]] = r[:e] @ self.tool_r
        pf[order[:e]] = p[:e] + np.einsum("vnab,vb->vna", r[:e], tt)
        rf[order[e:]] = rf[0]  # equal to xs[0] in every entry
        pf[order[e:]] = pf[0]
        return rf, pf


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A sorted index array as a slice when it is a contiguous range (a view, not a copy)."""
    if idx.size and int(idx[-1]) - int(idx[0]) + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class PointModel:
    """Predictions and Jacobians of y = R·FK(q; x)·p + t for the identified entries."""

    def __init__(self, nominal: Kinematics, q: FloatArray) -> None:
        self.nominal = nominal
        self.q = q
        self.kinds = parameter_kinds(nominal)
        self.chain = ErrorChain(nominal)

    def jacobian(self, r: FloatArray, x: FloatArray, p: FloatArray,
                 cols: Sequence[int]) -> tuple[FloatArray, FloatArray]:
        """(prediction R·b (n, 3), d prediction / d [δθ, δt, δp, x_cols] (n, 3, 9 + len(cols))),
        the kinematic columns by central differences (every perturbed arm in one batch)."""
        xs = np.repeat(x[None], 1 + 2 * len(cols), axis=0)
        h = np.array([FD_STEP[self.kinds[j]] for j in cols])
        for c, col in enumerate(cols):
            xs[1 + 2 * c, col] += h[c]
            xs[2 + 2 * c, col] -= h[c]
        rf, pf = self.chain.fk(xs, self.q)
        b = np.einsum("vnij,j->vni", rf, p) + pf
        u = b[0] @ r.T
        n = b.shape[1]
        j = np.empty((n, 3, 9 + len(cols)))
        j[..., 0:3] = -skew(u)
        j[..., 3:6] = np.eye(3)
        j[..., 6:9] = np.einsum("ij,njk->nik", r, rf[0])
        if cols:
            db = (b[1::2] - b[2::2]) / (2.0 * h[:, None, None])  # (k, n, 3)
            j[..., 9:] = np.einsum("ij,knj->nik", r, db)
        return u, j


def design_jacobian(nominal: Kinematics, joints_rad: ArrayLike, tcp_mm: ArrayLike) -> FloatArray:
    """d (TCP point in the base frame) / d (δθ, δt, δp, every error entry) at the nominal arm,
    (n, 3, 9 + 6 joints + 3): for designing poses before the tracker is placed (with isotropic
    noise the information does not depend on tracker_from_base, so R = I here)."""
    q = np.asarray(joints_rad, dtype=np.float64).reshape(-1, nominal.n_joints)
    prob = PointModel(nominal, q)
    return prob.jacobian(np.eye(3), np.zeros(nominal.n_error_parameters),
                         np.asarray(tcp_mm, dtype=np.float64).reshape(3),
                         list(range(nominal.n_error_parameters)))[1]
