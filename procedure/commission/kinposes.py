"""Commissioning, optional step: the kinematic identification's poses around home (``--kinematics N``).

The poses come from the identification's own design (:func:`robcal.procedure.design.kindesign.
design_kinematics`: greedy A-optimal over every identified parameter, given the poses measured
anyway), drawn around the joints the arm stands at home, every candidate through the same
:class:`~robcal.procedure.commission.site.Screen` as the other targets (the box, the tracker's range
and line of sight from where the survey put it, reach and joint limits clear of singularities,
what the pre-flight or the sight check dropped). The pre-flight then checks each move of the
plan like any other target's. The site config gets them as ``[procedure.kinematics].poses``:
the run measures exactly those (it designs nothing again) and prints their predicted σ and gain.

The design's settings come from the base config's ``[procedure.kinematics]`` (a dry-run's CONFIG)
where it has them, else robcal's defaults; its region is the safety box and its reach half of
``[safety].max_step_mm`` around home (so every move between its poses is one allowed step).
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.procedure.commission.site import Screen, SightModel
from robcal.procedure.commission.writer import Table
from robcal.procedure.design.kindesign import KinematicsDesign, design_kinematics
from robcal.procedure.setup.settings import KinematicsConfig

#: the design's settings a base config may give (the others are the design's defaults)
SETTINGS = ("info_threshold", "tilt_deg", "turn_deg", "seed")


@dataclass(frozen=True)
class Designed:
    """The designed poses, the design (predicted σ, gain) and the config it was made with."""

    design: KinematicsDesign
    config: KinematicsConfig

    @property
    def poses(self) -> list[Pose]:
        return self.design.poses

    def summary(self) -> str:
        return self.design.summary()


def design_table(count: int, base: dict[str, Any], why: str) -> Table:
    """``[procedure.kinematics]`` as the design reads it (``count`` and the settings), to parse
    into the :class:`KinematicsConfig` the design takes (region, reach, prior and point σ
    follow from the rest of the config)."""
    t = Table("procedure.kinematics", "the identification's design (replaced by its poses)")
    t.add("count", count, "asked")
    for k in SETTINGS:
        if k in base:
            t.add(k, base[k], why)
    return t


def design(kin: KinematicsConfig, home: Pose, q_home: np.ndarray, screen: Screen, common: list[Pose],
           tcp_mm: np.ndarray, advice: str) -> Designed:
    """``kin.count`` poses around home through ``screen``; refused, with what to change, when
    too few candidates pass it."""
    screen.tally.clear()
    try:
        kd = design_kinematics(kin, home, screen.kin, accept=screen, common=common, tcp_guess_mm=tcp_mm,
                               home_joints_rad=q_home)
    except ConfigError as exc:
        t = screen.tally
        lost = ", ".join(f"{k}: {v}" for k, v in t.most_common() if k != "visible")
        blind = t["reflector turned away"] + t["out of range"] > t["visible"]
        raise ConfigError(
            f"cannot design {kin.count} poses for the kinematic identification around this home "
            f"({str(exc).removeprefix('[procedure.kinematics]: ')}"
            + (f"; of those in it, dropped: {lost}" if lost else "") + "): "
            f"ask for fewer (--kinematics {t['visible']} at most), or give them more room: a larger "
            "box (--box, --box-size) or a longer step (--max-step; the poses stay within half of it "
            "from home)" + (f"; most were out of the tracker's view: {advice}" if blind else "")) from exc
    return Designed(kd, kin)


def poses_table(d: Designed, values: list[list[float]], base_why: str, asked: dict[str, Any]) -> Table:
    """``[procedure.kinematics]`` with the designed poses, every value saying where it came from."""
    k = d.config
    p = d.design.predicted[-1]
    t = Table("procedure.kinematics",
              "the kinematic identification: the arm's geometric errors with the base and the TCP\n"
              f"({len(d.poses)} poses designed, A-optimal over every identified parameter, after the "
              "sample points;\n"
              f"predicted 1σ, largest axis: base {p['base_mm'] * 1000:.0f} µm, {p['base_arcsec']:.1f}″, "
              f"TCP {p['tcp_mm'] * 1000:.0f} µm at a point σ of {k.point_sigma_mm * 1000:.1f} µm)")
    t.add("info_threshold", k.info_threshold, base_why if "info_threshold" in asked else "default")
    t.add("poses", values,
          f"designed: around home's joints, flange axis within {k.tilt_deg:g}° and orientation within "
          f"{k.turn_deg:g}° of home's, within {k.radius_mm:g} mm of home (half of max_step_mm), in the "
          f"box, seen by the tracker (seed {k.seed})"
          + "".join(f"; {key} {base_why}" for key in ("tilt_deg", "turn_deg", "seed") if key in asked))
    return t


def unchecked_facing(d: Designed, sight: SightModel) -> str:
    """The note for poses designed on an assumed reflector axis (no ``--facing``, no ``--check-sight``)."""
    worst = max(sight.off_deg(p) for p in d.poses)
    return (f"kinematics: its poses turn the reflector up to {worst:.0f}° off the beam, for a reflector "
            "whose axis faces the tracker at home (assumed: no --facing); an axis off the beam there "
            "adds to that: give --facing as mounted, or --check-sight to see each pose once")


def gain_comment(d: Designed) -> list[str]:
    """The config's header lines on the identification's predicted gain."""
    g = d.design.gain
    if g is None:
        return []
    return textwrap.wrap(f"The identification's predicted gain over the base + TCP fit: {g.text()}.", 100)


__all__ = ["Designed", "design", "design_table", "gain_comment", "poses_table", "unchecked_facing"]
