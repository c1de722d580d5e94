"""``robcal compensate``: commands that make the real arm reach its targets under the identified model.

A controller that runs its nominal model (no model change accepted) is given, for each target
``base_from_flange``, the nominal pose whose joints the *identified* arm needs to reach the
target: ``nominal.fk(identified.ik(target))`` (:func:`robcal.solver.identify.corrected_target`,
the inverse of the error the identification measured). The joints are taken on the branch the
nominal controller would use for the target itself (the nominal IK from the arm's home as the
seed), so the command keeps its KUKA S/T and the arm its configuration.

Frames: targets are the flange in the robot base frame *of the identified model* (result.json
``kinematics.tracker_from_base`` places that frame in the tracker frame: a target known in the
tracker or cell frame is mapped with it first). The identified model's base and the controller's
differ only by the errors no measurement separates from a base move (docs/solver.md).

Predicted accuracy per target, in the tracker (world) frame: the identification's fit covariance
(base, identified entries: result.json ``kinematics.covariance_fit_model_frame``) through the
point's sensitivity at the target's joints, the poorly observed entries' prior through what they
do to the point less what the estimate absorbed of them (``sensitivity_poorly_observed``), and
the arm's repeatability when the run's config states it. Reported as the expected 3-D position
error of the flange (RMS, mm); :meth:`IdentifiedModel.sigma_mm` has the formula.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robcal import __version__
from robcal.errors import InputFileError, UnreachableError
from robcal.geometry import Pose, rotation_angle_rad, skew
from robcal.kinematics import Kinematics, nominal
from robcal.procedure.outputs.targetfiles import TargetFile, read_targets, render
from robcal.solver.identify import corrected_target, fk_batch, parameter_kinds, parameter_names

_FD = {"offset": 1e-6, "shift": 1e-4, "tilt": 1e-6}  # central-difference steps: rad, mm, rad


@dataclass(frozen=True)
class IdentifiedModel:
    """The identified arm of a run (from its result.json ``kinematics``)."""

    nominal: Kinematics
    model: Kinematics
    errors: np.ndarray  # with_errors vector
    tracker_from_base: Pose
    identified: tuple[int, ...]  # entries of the vector the identification estimated
    covariance_fit: np.ndarray  # (9 + k)²: rotation, translation, TCP, the identified entries
    sensitivity_po: np.ndarray  # (9 + k, n_po): d estimate / d poorly observed entry
    poorly_observed: tuple[int, ...]
    prior_sigma: np.ndarray
    repeatability_mm: float
    provenance: dict[str, Any]

    def command(self, target: Pose) -> tuple[Pose, np.ndarray]:
        """The nominal-model command for ``target`` and the joints the arm will take there."""
        seed = self.nominal.ik(target, self.nominal.home_joints_rad)
        q = self.model.ik(target, seed)
        return corrected_target(self.nominal, self.model, target, seed), q

    def sigma_mm(self, q: np.ndarray) -> np.ndarray:
        """Expected 3-D position error (RMS, mm, tracker frame) of the flange at each joint vector
        (n, joints): δy = J ε + (J G − J_po) x_po with J the point's sensitivity to the estimated
        parameters (base rotation and translation, the identified entries; ε their fit error,
        covariance ``covariance_fit``), G the estimate's sensitivity to the poorly observed entries
        x_po (prior σ) and J_po the point's own; plus the repeatability on each axis."""
        q = np.atleast_2d(q)
        kinds = parameter_kinds(self.nominal)
        cols = list(self.identified) + list(self.poorly_observed)
        n, k = q.shape[0], len(self.identified)
        r = self.tracker_from_base.rotation
        _, b = fk_batch(self.model, q)
        jac = np.zeros((n, 3, 9 + len(cols)))
        jac[:, :, 0:3] = -skew(b @ r.T)  # d(R b)/dδθ, left perturbation
        jac[:, :, 3:6] = np.eye(3)
        for c, idx in enumerate(cols):  # the flange origin: the TCP columns stay 0
            h = _FD[kinds[idx]]
            e = self.errors.copy()
            e[idx] += h
            _, p_plus = fk_batch(self.nominal.with_errors(e), q)
            e[idx] -= 2 * h
            _, p_minus = fk_batch(self.nominal.with_errors(e), q)
            jac[:, :, 9 + c] = (p_plus - p_minus) @ r.T / (2 * h)
        j_est, j_po = jac[:, :, :9 + k], jac[:, :, 9 + k:]
        var = np.einsum("nak,kl,nal->n", j_est, self.covariance_fit, j_est)
        m = np.einsum("nak,kj->naj", j_est, self.sensitivity_po) - j_po
        var += np.einsum("naj,j,naj->n", m, self.prior_sigma[list(self.poorly_observed)] ** 2, m)
        var += 3.0 * self.repeatability_mm ** 2
        out: np.ndarray = np.sqrt(np.clip(var, 0.0, None))
        return out


def load_model(run_dir: str | Path) -> IdentifiedModel:
    """The identified model of ``run_dir`` (a run folder or its result.json); a run without a
    kinematic identification is refused, saying how to make one."""
    from robcal.procedure.outputs.exports import load_result

    res, sha, path = load_result(run_dir)
    kin = res.get("kinematics")
    if not isinstance(kin, dict) or "error_vector" not in kin:
        raise InputFileError(f"{path}: no identified kinematic model (result.json has no 'kinematics'): "
                             "robcal compensate needs a run with [procedure.kinematics] (docs/solver.md)")
    if "covariance_fit_model_frame" not in kin:
        raise InputFileError(f"{path}: kinematics: no covariance_fit_model_frame (written by robcal "
                             f"{res.get('robcal_version', '?')}); run `robcal report` on it with this "
                             "version")
    model_name = ((res.get("provenance") or {}).get("robot") or {}).get("model")
    try:
        nom = nominal(str(model_name))
    except Exception as exc:  # an unknown name: refused with the file and key
        raise InputFileError(f"{path}: provenance.robot.model {model_name!r}: not a known robot "
                             "model") from exc
    names = parameter_names(nom)
    ev = kin["error_vector"]
    try:
        values = np.asarray(ev["values"], dtype=float)
        cov = np.asarray(kin["covariance_fit_model_frame"], dtype=float)
        sens = kin["sensitivity_poorly_observed"]
        prior = np.asarray(kin["prior_sigma"], dtype=float)
        tfb = Pose.from_matrix(np.asarray(kin["tracker_from_base"]["matrix"], dtype=float))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(f"{path}: kinematics: malformed identified model ({exc})") from exc
    if list(ev.get("names", [])) != names or values.shape != (len(names),) or prior.shape != (len(names),):
        raise InputFileError(f"{path}: kinematics.error_vector: expected the {len(names)} entries of a "
                             f"{nom.name} in robcal's order")
    ident = [names.index(n) for n in kin["identified"]]
    if cov.shape != (9 + len(ident),) * 2 or not np.isfinite(cov).all() or not np.isfinite(values).all():
        raise InputFileError(f"{path}: kinematics.covariance_fit_model_frame: expected a finite "
                             f"{9 + len(ident)}×{9 + len(ident)} matrix")
    poor = [names.index(n) for n, why in kin.get("fixed", {}).items() if why == "poorly observed"]
    try:
        g = np.array([sens[names[i]] for i in poor], dtype=float).reshape(len(poor), 9 + len(ident)).T
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(f"{path}: kinematics.sensitivity_poorly_observed: expected a column of "
                             f"{9 + len(ident)} numbers per poorly observed entry") from exc
    rep = _repeatability(res)
    prov = {"run": str(path.parent), "run_name": res.get("name"), "result_sha256": sha,
            "run_created_utc": res.get("created_utc"), "model": f"{nom.name} + {len(ident)} identified "
            "error entries (result.json kinematics)", "robcal_version": __version__,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    return IdentifiedModel(nom, nom.with_errors(values, name=f"{nom.name} (identified)"), values, tfb,
                           tuple(ident), cov, g, tuple(poor), prior, rep, prov)


def _repeatability(res: dict[str, Any]) -> float:
    """The arm's repeatability σ (mm, per axis) from the run's config, 0 when not found."""
    from robcal.errors import RobcalError
    from robcal.procedure.setup.config import load_config

    cfg_path = (res.get("provenance") or {}).get("config_path")
    journal = Path((res.get("provenance") or {}).get("journal") or "")
    cands = [Path(cfg_path), journal.parent / Path(cfg_path).name] if cfg_path else []
    cfg_path = next((c for c in cands if c.is_file()), None)
    if cfg_path is None:
        return 0.0
    try:
        cfg = load_config(cfg_path)
    except RobcalError:
        return 0.0
    n = cfg.solver.noise
    return float(n.repeatability_sigma_mm) if n is not None else 0.0


@dataclass(frozen=True)
class Compensated:
    names: list[str]
    targets: list[Pose]
    commands: list[Pose]
    joints_rad: np.ndarray
    sigma_mm: np.ndarray


def compensate_poses(model: IdentifiedModel, targets: list[Pose], names: list[str],
                     where: list[str] | None = None) -> Compensated:
    cmds, qs = [], []
    for i, t in enumerate(targets):
        try:
            c, q = model.command(t)
        except UnreachableError as exc:
            at = where[i] if where else f"target {names[i]}"
            raise UnreachableError(f"{at}: {names[i]}: {exc}") from exc
        cmds.append(c)
        qs.append(q)
    q_arr = np.array(qs).reshape(-1, model.nominal.n_joints)
    return Compensated(names, list(targets), cmds, q_arr, model.sigma_mm(q_arr))


def compensate_file(run_dir: str | Path, targets_path: str | Path, out_path: str | Path) -> dict[str, Any]:
    """Read ``targets_path``, write the commands to ``out_path`` (same format, provenance in its
    header) and ``out_path`` + ``.json`` (provenance, per target: command, change, predicted σ)."""
    model = load_model(run_dir)
    tf: TargetFile = read_targets(targets_path)
    comp = compensate_poses(model, [t.pose for t in tf.targets], [t.name for t in tf.targets],
                            [f"{tf.path}:{t.line}" for t in tf.targets])
    prov = model.provenance | {"targets": str(tf.path), "format": tf.fmt}
    header = [f"robcal compensate {__version__}: commands for a controller on its nominal "
              f"{model.nominal.name} model",
              f"run {prov['run']} ({prov['run_name']}, result.json sha256 {prov['result_sha256'][:12]}…)",
              f"model {prov['model']}; written {prov['created_utc']}; per-target accuracy in "
              f"{Path(out_path).name}.json"]
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(tf, comp.commands, header), encoding="utf-8")
    rows, warnings = [], []
    for t, q in zip(tf.targets, comp.joints_rad, strict=True):
        turn = sum(1 << i for i, v in enumerate(q) if v < 0.0)
        if t.turn is not None and turn != t.turn:
            warnings.append(f"{tf.path}:{t.line}: {t.name}: T {t.turn} given, but the arm's joints nearest "
                            f"home at the target are T {turn}: compensated for that configuration, which "
                            f"the controller takes only with T {turn}")
    for t, cmd, s in zip(tf.targets, comp.commands, comp.sigma_mm, strict=True):
        d = cmd.translation_mm - t.pose.translation_mm
        ang = rotation_angle_rad(cmd.rotation @ t.pose.rotation.T)
        rows.append({"name": t.name, "line": t.line, "target_kuka": list(t.pose.to_kuka()),
                     "command_kuka": list(cmd.to_kuka()), "change_mm": d.tolist(),
                     "change_norm_mm": float(np.linalg.norm(d)), "change_deg": math.degrees(ang),
                     "predicted_sigma_mm": float(s)})
    side = {"provenance": prov, "units": "mm, degrees (KUKA A, B, C); predicted_sigma_mm: expected 3-D "
            "position error (RMS) of the flange at the target, tracker frame",
            "accuracy_basis": "the identification's fit covariance and the poorly observed entries' prior "
            "through the point's sensitivity at the target (tracker frame) + repeatability "
            f"{model.repeatability_mm:g} mm per axis",
            "targets": rows, "not_compensated": tf.passed_through, "warnings": warnings}
    from robcal.procedure.outputs.formats import write_json

    write_json(side, out.with_name(out.name + ".json"))
    return side


__all__ = ["Compensated", "IdentifiedModel", "compensate_file", "compensate_poses", "load_model"]
