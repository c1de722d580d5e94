"""Files a run leaves in RUN_DIR besides the journal: ``measurements.csv`` and ``result.json``.

``measurements.csv`` is in the ``robcal solve --measurements`` format (docs/formats.md), so a
run can always be re-solved offline: one row per measured point, the settled flange pose the
controller reported (base frame, mm, unit quaternion w,x,y,z) and the reflector centre the
tracker measured (tracker frame, mm).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from robcal.procedure.steps import MeasuredPoint

MEASUREMENTS_HEADER = ["phase", "robot_x", "robot_y", "robot_z", "robot_qw", "robot_qx",
                       "robot_qy", "robot_qz", "tracker_x", "tracker_y", "tracker_z"]


def write_measurements_csv(points: list[MeasuredPoint], path: str | Path) -> Path:
    p = Path(path)
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(MEASUREMENTS_HEADER)
        for pt in points:
            t = pt.base_from_flange.translation_mm
            q = pt.base_from_flange.quat_wxyz()
            w.writerow([pt.phase, *(f"{v:.6f}" for v in t), *(f"{v:.12f}" for v in q),
                        *(f"{v:.6f}" for v in pt.tracker_mm)])
    return p


def _clean(o: Any) -> Any:
    """JSON-safe: numpy to lists, NaN/inf to None."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if hasattr(o, "tolist"):
        return _clean(o.tolist())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_result_json(result: dict[str, Any], path: str | Path) -> Path:
    p = Path(path)
    p.write_text(json.dumps(_clean(result), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return p
