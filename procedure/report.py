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

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

AXES = ("x", "y", "z")


def _fig_to_png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _per_point_plot(ver: dict[str, Any], title: str) -> bytes:
    pts = ver.get("per_point", [])
    fig, ax = plt.subplots(figsize=(8, 3.2))
    if pts:
        err = np.array([p["error_mm"] for p in pts])
        idx = np.arange(1, len(pts) + 1)
        w = 0.22
        for k, axis in enumerate(AXES):
            ax.bar(idx + (k - 1) * w, err[:, k], width=w, label=f"Δ{axis}")
        ax.plot(idx, np.linalg.norm(err, axis=1), "k.-", lw=0.8, label="|Δ|")
        ax.set_xticks(idx)
        ax.tick_params(axis="x", labelsize=7)
    ax.axhline(0.0, color="0.5", lw=0.5)
    ax.set_xlabel("verification point")
    ax.set_ylabel("measured − transformed (mm, tracker frame)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=4)
    return _fig_to_png(fig)


def _rmse_plot(result: dict[str, Any]) -> bytes:
    rows = []
    for key, name in (("verification_initial", "initial R0 (paper eq. 1)"),
                      ("paper_verification", "paper method (Cayley)"),
                      ("verification", f"robcal ({result.get('fit', {}).get('method', 'optimal')})")):
        v = result.get(key)
        if v and v.get("n", 0):
            rows.append((name, v["rmse_axis_mm"], v["rmse_mm"]))
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    w = 0.2
    for i, (name, axis_rmse, rmse3) in enumerate(rows):
        vals = [*axis_rmse, rmse3]
        ax.bar(np.arange(4) + (i - (len(rows) - 1) / 2) * w, vals, width=w, label=name)
    ax.set_xticks(range(4), ["x", "y", "z", "3D"])
    ax.set_ylabel("RMSE on verification points (mm)")
    ax.set_title("RMSE comparison (cf. paper Fig. 6)", fontsize=10)
    ax.legend(fontsize=7)
    return _fig_to_png(fig)


def _residual_plot(result: dict[str, Any]) -> bytes:
    fit = result.get("fit", {})
    res = np.array(fit.get("residuals_mm", []), dtype=float).reshape(-1, 3)
    fig, axs = plt.subplots(1, 2, figsize=(8, 3.0))
    if len(res):
        for k, axis in enumerate(AXES):
            axs[0].hist(res[:, k], bins=min(20, max(5, len(res) // 2)), alpha=0.5, label=axis)
        axs[1].plot(np.linalg.norm(res, axis=1), "o", ms=3)
        for i in result.get("outliers_index", []):
            if 0 <= i < len(res):
                axs[1].plot(i, np.linalg.norm(res[i]), "rx", ms=8)
    axs[0].set_xlabel("fit residual per axis (mm, tracker frame)")
    axs[0].legend(fontsize=7)
    axs[1].set_xlabel("fit point (x: flagged outlier)")
    axs[1].set_ylabel("|residual| (mm)")
    fig.suptitle("Residuals of the fit", fontsize=10)
    return _fig_to_png(fig)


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
    if result.get("verification_initial", {}).get("n"):
        pngs["verify_initial"] = _per_point_plot(result["verification_initial"],
                                                 "Initial transform (R0 from axis moves): error per "
                                                 "verification point (cf. paper Fig. 4)")
    if result.get("verification", {}).get("n"):
        pngs["verify_optimized"] = _per_point_plot(result["verification"],
                                                   "Calibrated transform: error per verification "
                                                   "point (cf. paper Fig. 5)")
        pngs["rmse"] = _rmse_plot(result)
    pngs["residuals"] = _residual_plot(result)
    for name, data in pngs.items():
        (plots_dir / f"{name}.png").write_bytes(data)

    def img(name: str) -> str:
        if name not in pngs:
            return ""
        b64 = base64.b64encode(pngs[name]).decode()
        return f'<p><img alt="{name}" src="data:image/png;base64,{b64}"></p>'

    v = result.get("verification", {})
    verdict = ""
    if v.get("n"):
        ok = v.get("pass")
        verdict = (f'<p class="{"pass" if ok else "fail"}">Verification {"PASSED" if ok else "FAILED"}:'
                   f' 3D RMSE {v["rmse_mm"]:.4f} mm, max {v["max_error_mm"]:.4f} mm on {v["n"]} points'
                   f' (tolerance {v.get("tolerance_mm", float("nan")):.3f} mm on the max error)</p>')
    unc = result.get("uncertainty", {})
    unc_rows = []
    for key, label, unit in (("translation_mm", "translation (tracker frame)", "mm"),
                             ("rotation_arcsec", "rotation (about tracker axes)", "arcsec"),
                             ("rotation_mdeg", "rotation (about tracker axes)", "mdeg"),
                             ("tcp_mm", "TCP (flange frame)", "mm")):
        u = unc.get(key)
        if u:
            unc_rows.append([label, unit, *u["one_sigma"], *u["expanded"]])
    k = unc.get("k", 2)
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
                      ["truth inside the reported 95 % region", "", str(inside)]],
                     ["quantity", "unit", "value"]))
    outliers = result.get("outliers", [])
    out_html = ("<p>No gross errors flagged.</p>" if not outliers else
                _table([[o.get("label", ""), o.get("phase", ""), o.get("normalized_residual", "")]
                        for o in outliers], ["point", "phase", "normalized residual"]))
    faults = result.get("faults", [])
    fault_html = "" if not faults else (
        "<h2>Faults met during the run</h2>"
        + _table([[f.get("during", ""), f.get("error", ""), f.get("message", "")] for f in faults],
                 ["during", "error", "message"]))
    pre = result.get("preflight", [])
    pre_html = "" if not pre else "<ul>" + "".join(
        f'<li class="warn">{html.escape(f["message"])}</li>' for f in pre) + "</ul>"
    cross = result.get("paper_method", {})
    cross_html = ""
    if cross:
        cross_html = ("<h2>Cross-check: the paper's method</h2>"
                      + _table([["rotation difference", "arcsec", cross.get("rotation_diff_arcsec")],
                                ["translation difference", "mm", cross.get("translation_diff_mm")],
                                ["TCP difference", "mm", cross.get("tcp_diff_mm")],
                                ["consistent with the noise", "", str(cross.get("agrees"))]],
                               ["quantity", "unit", "value"]))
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
<p>As a KUKA frame (X, Y, Z mm; A, B, C deg, Rz·Ry·Rx): {html.escape(', '.join(f'{k_}={v_:.4f}' for k_, v_ in kuka.items()))}</p>
<p><b>TCP</b> (reflector centre in the flange frame): {html.escape(', '.join(f'{c:.4f}' for c in result.get('tcp_mm', [])))} mm</p>
<h2>Uncertainty</h2>
{_table(unc_rows, ['parameter', 'unit', '1σ x', '1σ y', '1σ z', f'k={k} x', f'k={k} y', f'k={k} z'])}
<p class="small">{html.escape(str(unc.get('basis', '')))}</p>
{dry_html}
<h2>Verification</h2>
{img('verify_initial')}{img('verify_optimized')}{img('rmse')}
<h2>Fit residuals and gross errors</h2>
{img('residuals')}{out_html}
{cross_html}
{('<h2>Pre-flight warnings</h2>' + pre_html) if pre_html else ''}
{fault_html}
<h2>Devices</h2>
<pre>{html.escape(_devices_text(result.get('devices', {})))}</pre>
</body></html>"""
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path


def _devices_text(devices: dict[str, Any]) -> str:
    lines = []
    for kind, ident in devices.items():
        lines.append(f"{kind}: " + ", ".join(f"{k}={v}" for k, v in dict(ident).items()))
    return "\n".join(lines)
