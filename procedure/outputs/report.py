"""The run's human-readable report: a self-contained ``report.html`` plus PNG copies of its plots.

Figures a metrologist expects (after Yang et al. 2018, Fig. 4-6): per-point transformation
error on the verification points for the initial (paper, eq. 1 + TCP) and the optimised
transform, an RMSE comparison, residual distributions of the fit, and the uncertainty table.
Input is the ``result.json`` dictionary (see docs/outputs.md); nothing here recomputes results.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

AXES = ("x", "y", "z")


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float]) -> tuple[Figure, Any]:
    """A figure and its axes through matplotlib's object API: no pyplot, no global backend (the
    PNG is rendered by Agg when saved), so importing robcal never changes a caller's matplotlib
    set-up and no figure outlives its function."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols)


def fig_to_png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _per_point_plot(ver: dict[str, Any], title: str) -> bytes:
    err = np.array(ver.get("errors_xyz_mm", []), dtype=float).reshape(-1, 3)
    fig, ax = subplots(figsize=(8, 3.2))
    if len(err):
        idx = np.arange(1, len(err) + 1)
        w = 0.22
        for k, axis in enumerate(AXES):
            ax.bar(idx + (k - 1) * w, err[:, k], width=w, label=f"Δ{axis}")
        ax.plot(idx, np.linalg.norm(err, axis=1), "k.-", lw=0.8, label="|Δ|")
        ax.set_xticks(idx)
        ax.tick_params(axis="x", labelsize=7)
    ax.axhline(0.0, color="0.5", lw=0.5)
    ax.set_xlabel("verification point (errors along the tracker axes)")
    ax.set_ylabel("measured − transformed (mm)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=4)
    return fig_to_png(fig)


def _rmse_plot(result: dict[str, Any]) -> bytes:
    rows = []
    for key, name in (("initial_verification", "initial R0 (paper eq. 1)"),
                      ("paper_verification", "paper method (Cayley, refined)"),
                      ("verification", f"robcal ({result.get('method', 'optimal')})")):
        v = result.get(key)
        if v and v.get("n_points", 0):
            rows.append((name, v["rmse_axis_mm"], v["rmse_mm"]))
    fig, ax = subplots(figsize=(6.5, 3.2))
    w = 0.2
    for i, (name, axis_rmse, rmse3) in enumerate(rows):
        vals = [*axis_rmse, rmse3]
        ax.bar(np.arange(4) + (i - (len(rows) - 1) / 2) * w, vals, width=w, label=name)
    ax.set_xticks(range(4), ["x", "y", "z", "3D"])
    ax.set_ylabel("RMSE on verification points (mm)")
    ax.set_title("RMSE comparison (cf. paper Fig. 6)", fontsize=10)
    ax.legend(fontsize=7)
    return fig_to_png(fig)


def _residual_plot(result: dict[str, Any]) -> bytes:
    res = np.array(result.get("residuals_mm", []), dtype=float).reshape(-1, 3)
    fit_idx = [i for i, lab in enumerate(result.get("point_labels", [])) if not lab.startswith("verify")]
    fig, axs = subplots(1, 2, figsize=(8, 3.0))
    if len(res):
        for k, axis in enumerate(AXES):
            axs[0].hist(res[:, k], bins=min(20, max(5, len(res) // 2)), alpha=0.5, label=axis)
        axs[1].plot(np.linalg.norm(res, axis=1), "o", ms=3)
        for o in result.get("outlier_points", []):
            if o["index"] in fit_idx:
                j = fit_idx.index(o["index"])
                if j < len(res):
                    axs[1].plot(j, np.linalg.norm(res[j]), "rx", ms=8)
    axs[0].set_xlabel("fit residual per axis (mm, tracker frame)")
    axs[0].legend(fontsize=7)
    axs[1].set_xlabel("fit point (x: flagged outlier)")
    axs[1].set_ylabel("|residual| (mm)")
    fig.suptitle("Residuals of the fit", fontsize=10)
    return fig_to_png(fig)


def _fmt(v: Any, nd: int = 4) -> str:
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return html.escape(str(v))


def _table(rows: list[list[Any]], head: list[str]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _matrix(m: list[list[float]]) -> str:
    return _table([[*row] for row in m], ["", "", "", ""]).replace("<thead><tr><th></th><th></th>"
                                                                   "<th></th><th></th></tr></thead>",
                                                                   "")


CSS = """
body{font-family:system-ui,sans-serif;max-width:980px;margin:2em auto;color:#222}
h1{font-size:1.5em} h2{font-size:1.15em;border-bottom:1px solid #ccc;padding-bottom:.2em}
table{border-collapse:collapse;margin:.5em 0 1em} td,th{border:1px solid #ccc;padding:.2em .5em;
font-variant-numeric:tabular-nums;text-align:right} th{background:#f3f3f3}
.pass{color:#060;font-weight:bold}.fail{color:#a00;font-weight:bold}.warn{color:#a60}
img{max-width:100%} .small{font-size:.85em;color:#555}
"""


def write_report(result: dict[str, Any], out_dir: str | Path) -> Path:
    """Write ``report.html`` and ``plots/*.png`` into ``out_dir``; return the report's path."""
    out = Path(out_dir)
    plots_dir = out / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    pngs: dict[str, bytes] = {}
    if (result.get("initial_verification") or {}).get("n_points"):
        pngs["verify_initial"] = _per_point_plot(result["initial_verification"],
                                                 "Initial transform (R0 from axis moves): error per "
                                                 "verification point (cf. paper Fig. 4)")
    if (result.get("verification") or {}).get("n_points"):
        pngs["verify_optimized"] = _per_point_plot(result["verification"],
                                                   "Calibrated transform: error per verification "
                                                   "point (cf. paper Fig. 5)")
        pngs["rmse"] = _rmse_plot(result)
    pngs["residuals"] = _residual_plot(result)
    kv = (result.get("kinematics") or {}).get("verification") or {}
    if kv.get("points"):
        pngs["verify_base_tcp"] = _per_point_plot(kv["base_tcp_only"], "Base + TCP only (nominal arm): "
                                                  "error per verification point")
        pngs["verify_kinematics"] = _per_point_plot(kv["identified"], "With the identified kinematics: "
                                                    "error per verification point")
    for name, data in pngs.items():
        (plots_dir / f"{name}.png").write_bytes(data)

    def img(name: str) -> str:
        if name not in pngs:
            return ""
        b64 = base64.b64encode(pngs[name]).decode()
        return f'<p><img alt="{name}" src="data:image/png;base64,{b64}"></p>'

    v = result.get("verification") or {}
    verdict = ""
    if v.get("n_points"):
        ok = v.get("passed")
        tol = v.get("tolerance_mm")
        tol_s = "no tolerance set" if tol is None else f"tolerance {tol:.3f} mm on every point"
        verdict = (f'<p class="{"pass" if ok else "fail"}">Verification {"PASSED" if ok else "FAILED"}:'
                   f' 3D RMSE {v["rmse_mm"]:.4f} mm, max {v["max_error_mm"]:.4f} mm on {v["n_points"]} points'
                   f' ({tol_s})</p>')
    unc = result.get("uncertainty") or {}
    from robcal.procedure.outputs.exports import coverage_factor

    k_value = coverage_factor(result)
    k = "?" if k_value is None else f"{k_value:.2f}"  # the k the expanded figures were computed at
    unc_rows = []
    for std_key, exp_key, label, unit, scale in (
            ("translation_std_mm", "translation_expanded_mm", "base origin (tracker frame)", "mm", 1.0),
            ("rotation_std_arcsec", "rotation_expanded_arcsec", "rotation (about tracker axes)", "arcsec", 1.0),
            ("rotation_std_arcsec", "rotation_expanded_arcsec", "rotation (about tracker axes)", "mdeg", 1 / 3.6),
            ("tcp_std_mm", "tcp_expanded_mm", "TCP (flange frame)", "mm", 1.0)):
        if unc.get(std_key) is not None and unc.get(exp_key) is not None:
            unc_rows.append([label, unit, *(x * scale for x in unc[std_key]),
                             *(x * scale for x in unc[exp_key])])
    kuka = result.get("tracker_from_base_kuka", {})
    dry = result.get("dry_run")
    dry_html = ""
    if dry:
        inside = dry.get("truth_inside_95")
        dry_html = (
            "<h2>Dry run: comparison with the simulated truth</h2>"
            + _table([["base position error", "mm", dry.get("base_error_mm")],
                      ["base rotation error", "arcsec", dry.get("base_error_arcsec")],
                      ["TCP error", "mm", dry.get("tcp_error_mm")],
                      ["squared Mahalanobis distance of the truth (9 dof)", "", dry.get("mahalanobis_d2")],
                      ["limit of the reported 95 % region", "", dry.get("region_d2_95")],
                      ["truth inside the reported 95 % region", "", str(inside)]],
                     ["quantity", "unit", "value"]))
    outliers = result.get("outlier_points", [])
    rejected = "excluded from the fit" if result.get("reject_outliers") else "kept in the fit"
    out_html = ("<p>No gross errors flagged.</p>" if not outliers else
                f"<p>{len(outliers)} point(s) flagged as gross errors ({rejected}):</p>"
                + _table([[o.get("label", ""), o.get("phase", "")] for o in outliers],
                         ["point", "phase"]))
    faults = result.get("faults", [])
    fault_html = "" if not faults else (
        "<h2>Faults met during the run</h2>"
        + _table([[f.get("during", ""), f.get("error", ""), f.get("message", "")] for f in faults],
                 ["during", "error", "message"]))
    pre = result.get("preflight", [])
    pre_html = "" if not pre else "<ul>" + "".join(
        f'<li class="warn">{html.escape(f["message"])}</li>' for f in pre) + "</ul>"
    cross = result.get("cross_check") or {}
    cross_html = ""
    if cross:
        tcp_d = result.get("tcp_difference_paper_mm")
        rows = [["rotation difference", "arcsec", cross.get("angle_difference_arcsec")],
                ["translation difference", "mm",
                 float(np.linalg.norm(cross.get("translation_difference_mm") or [np.nan]))],
                ["TCP difference", "mm", float(np.linalg.norm(tcp_d)) if tcp_d else "n/a"],
                ["test statistic / 99 % limit", "", f"{cross.get('statistic', float('nan')):.2f} / "
                                                    f"{cross.get('threshold', float('nan')):.2f}"],
                ["consistent with the noise", "", str(cross.get("consistent"))]]
        cross_html = (f"<h2>Cross-check: the paper's method ({html.escape(str(cross.get('other')))}) "
                      f"against {html.escape(str(cross.get('reference')))}</h2>"
                      + _table(rows, ["quantity", "unit", "value"]))
        if cross.get("error"):
            cross_html += f"<p class='warn'>{html.escape(str(cross['error']))}</p>"
    prov = result.get("provenance", {})
    doc = f"""<!doctype html><html><head><meta charset="utf-8">
<title>robcal report: {html.escape(str(result.get('name', '')))}</title><style>{CSS}</style></head><body>
<h1>robcal calibration report: {html.escape(str(result.get('name', '')))}</h1>
<p class="small">{html.escape(str(result.get('created_utc', '')))} · robcal {html.escape(str(result.get('robcal_version', '')))} ·
config {html.escape(str(prov.get('config_path', '')))} (sha256 {html.escape(str(prov.get('config_sha256', ''))[:16])}…)</p>
{verdict}
<h2>Result</h2>
<p><b>tracker_from_base</b> maps robot-base coordinates (mm) into the tracker frame:
p_tracker = R · p_base + t.</p>
{_matrix(result.get('tracker_from_base', [[0] * 4] * 4))}
<p>tracker_from_base as X, Y, Z (mm), A, B, C (deg, KUKA Rz·Ry·Rx): {html.escape(', '.join(f'{k_}={v_:.4f}' for k_, v_ in kuka.items()))}</p>
{_controller_html(result)}
<p><b>TCP</b> (reflector centre in the flange frame): {html.escape(', '.join(f'{c:.4f}' for c in result.get('tcp_mm', [])))} mm</p>
<h2>Uncertainty</h2>
{_table(unc_rows, ['parameter', 'unit', '1σ x', '1σ y', '1σ z', f'k={k} x', f'k={k} y', f'k={k} z'])}
<p class="small">{html.escape(str(unc.get('basis', '')))}</p>
{_chi2_html(result)}
{_self_check_html(result)}
{dry_html}
<h2>Verification</h2>
{img('verify_initial')}{img('verify_optimized')}{img('rmse')}
<h2>Fit residuals and gross errors</h2>
{img('residuals')}{out_html}
{_kinematics_html(result, img('verify_base_tcp') + img('verify_kinematics'))}
{cross_html}
{('<h2>Pre-flight warnings</h2>' + pre_html) if pre_html else ''}
{fault_html}
<h2>Devices</h2>
<pre>{html.escape(_devices_text(result.get('devices', {})))}</pre>
</body></html>"""
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path


def _kinematics_html(result: dict[str, Any], plots: str) -> str:
    """``[procedure.kinematics]``: identified zero offsets, what was fixed, verification both ways."""
    k = result.get("kinematics")
    if not k:
        return ""
    sig = k.get("joint_zero_offsets_sigma_deg") or []
    rows = [[f"A{i + 1}", _fmt(v, 5), "fixed" if i >= len(sig) or sig[i] is None else _fmt(sig[i], 5)]
            for i, v in enumerate(k.get("joint_zero_offsets_deg", []))]
    fixed = ", ".join(f"{n} ({why})" for n, why in (k.get("fixed") or {}).items())
    from robcal.procedure.outputs.summary import kinematics_region_lines

    regions = "".join(f"<li>{html.escape(line.strip())}</li>" for line in kinematics_region_lines(k))
    gain = ((k.get("design") or {}).get("summary") or "")
    return (f"<h2>Kinematic identification</h2><p>{html.escape(str(k.get('summary', '')))}</p>"
            + (f"<p>Design: {html.escape(gain)}</p>" if gain else "")
            + f"<p>Identified base and TCP, expanded uncertainty in both frames:</p><ul>{regions}</ul>"
            + _table(rows, ["axis", "zero offset (deg)", "1σ (deg)"])
            + f'<p class="small">fixed to nominal: {html.escape(fixed)}</p>' + plots)


def _chi2_html(result: dict[str, Any]) -> str:
    chi2 = (result.get("fit") or {}).get("chi2")
    if not chi2:
        sigma0 = (result.get("fit") or {}).get("sigma0_mm")
        return "" if sigma0 is None else f"<p>No noise model given: a-posteriori σ0 = {sigma0:.4f} mm per axis.</p>"
    vf = chi2.get("variance_factor", float("nan"))
    if chi2.get("passed"):
        return f"<p>χ² test of the noise model passed (variance factor {vf:.2f}).</p>"
    return (f'<p class="warn">χ² test: the residuals are {np.sqrt(vf):.1f}× larger than the tracker noise '
            "model explains (variance factor "
            f"{vf:.2f}). On an uncalibrated robot this is its own positioning error; the uncertainty "
            "above accounts for it as stated in its basis.</p>")


def _self_check_html(result: dict[str, Any]) -> str:
    """What the residuals said about the uncertainty budget (docs/solver.md)."""
    sc = result.get("uncertainty_self_check")
    if not sc:
        return ""
    rows = []
    for key, name in (("noise", "tracker noise model (+ repeatability)"), ("robot_prior", "robot kinematic prior")):
        t = sc.get(key) or {}
        if not t:
            continue
        lo, hi = (float("nan") if v is None else v for v in (t.get("interval_95") or [None, None])[:2])
        p = t.get("p_value")
        rows.append([name, t.get("estimate"), f"{lo:.3g} … {hi:.3g}", t.get("dof"),
                     "—" if p is None else f"{p:.3g}",
                     "disagrees" if t.get("rejected") else "agrees", t.get("scale_used")])
    cls = "warn" if (not sc.get("coverage_claimed", True)
                     or any((sc.get(k) or {}).get("rejected") for k in ("noise", "robot_prior"))) else "pass"
    dof = sc.get("dof_eff")
    return (f"<h2>The uncertainty checked against the residuals</h2>"
            f"<p>Expected weighted residual sum under the stated noise model and robot prior: "
            f"{sc.get('expected_weighted_cost', float('nan')):.1f}; observed: "
            f"{sc.get('observed_weighted_cost', float('nan')):.1f} ({sc.get('dof_residuals')} dof, "
            f"{sc.get('dof_outside_prior')} of them out of the prior's reach). Each variance scale is "
            f"tested against 1 (likelihood ratio, level {sc.get('alpha')}) and estimated from the "
            "residuals; the reported covariance uses the estimates.</p>"
            + _table(rows, ["term", "variance scale (1 = as stated)", "95 % interval", "dof",
                            "p (scale = 1)", "test", "scale used"])
            + f'<p class="{cls}">{html.escape(sc.get("verdict", ""))}. Coverage factor k = {sc.get("k", 2):.2f}'
            + ("" if dof is None else f" (Student t, {dof:.1f} effective dof)")
            + f"; the 95 % region of the 9 parameters is d² ≤ {sc.get('region_d2_95', float('nan')):.1f}"
            + ("" if sc.get("coverage_claimed", True) else "; NO coverage probability is claimed")
            + ".</p>")


def _controller_html(result: dict[str, Any]) -> str:
    frames = result.get("controller_frames") or {}
    if not frames:
        return ""
    labels = {"kuka_base_data_tracker_frame": "KUKA BASE_DATA: the tracker frame in the robot base "
                                              "(base_from_tracker)",
              "kuka_tool_data_reflector": "KUKA TOOL_DATA: the reflector on the flange",
              "ur_feature_tracker_frame": "UR feature: the tracker frame in the robot base (m, rotation vector)",
              "ur_tcp_reflector": "UR set_tcp: the reflector on the flange (m)"}
    rows = "".join(f"<li>{html.escape(labels.get(k, k))}: <code>{html.escape(v)}</code></li>"
                   for k, v in frames.items())
    return (f"<p>For the controllers (<code>robcal export RUN_DIR --format kuka|ur|abb|fanuc|ros</code> "
            f"writes complete files):</p><ul>{rows}</ul>")


def _devices_text(devices: dict[str, Any]) -> str:
    lines = []
    for kind, ident in devices.items():
        lines.append(f"{kind}: " + ", ".join(f"{k}={v}" for k, v in dict(ident).items()))
    return "\n".join(lines)
