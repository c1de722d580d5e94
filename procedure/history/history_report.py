"""``robcal history --report FILE.html``: the trend of each cell drawn, self-contained.

Per cell, over time: the checks' verification RMSE and maximum error against the tolerance with
an EWMA control chart of the RMSE (:func:`robcal.procedure.history.history.ewma`), the change of the
base and TCP since the calibration (where the checks measured it), and ISO 9283 AP/RP (where
measured). Calibrations are drawn as vertical lines. Nothing is recomputed but the EWMA.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
from pathlib import Path
from typing import Any

from robcal import __version__
from robcal.procedure.history.history import EWMA_L, EWMA_LAMBDA, ewma
from robcal.procedure.outputs.report import fig_to_png, subplots


def _t(utc: str) -> dt.datetime:
    return dt.datetime.strptime(utc, "%Y-%m-%dT%H:%M:%SZ")


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _calibration_lines(ax: Any, cals: list[dict[str, Any]]) -> None:
    for i, c in enumerate(cals):
        ax.axvline(_t(c["utc"]), color="tab:green", lw=0.8, ls=":", label="calibration" if i == 0 else None)


def _series(rows: list[dict[str, Any]], key: str) -> tuple[list[dt.datetime], list[float]]:
    pts = [(_t(r["utc"]), float(r[key])) for r in rows if r.get(key) is not None]
    return [p[0] for p in pts], [p[1] for p in pts]


def _cell_figures(checks: list[dict[str, Any]], cals: list[dict[str, Any]]) -> list[tuple[str, bytes]]:
    figs = []
    t, rmse = _series(checks, "rmse_mm")
    if rmse:
        fig, ax = subplots(figsize=(9, 3.4))
        tm, mx = _series(checks, "max_error_mm")
        ax.plot(t, rmse, "o-", ms=3, lw=0.8, label="RMSE")
        ax.plot(tm, mx, "s", ms=3, color="tab:orange", label="max error")
        tol = [r["tolerance_mm"] for r in checks if r.get("tolerance_mm") is not None]
        if tol:
            ax.axhline(tol[-1], color="tab:red", lw=1.0, label=f"tolerance {tol[-1]:g} mm")
        e = ewma(rmse)
        ax.plot(t, e.z, color="tab:purple", lw=1.2, label=f"EWMA λ={EWMA_LAMBDA:g}")
        ax.plot(t, e.upper, color="tab:purple", lw=0.7, ls="--", label=f"EWMA limits (L={EWMA_L:g})")
        ax.plot(t, e.lower, color="tab:purple", lw=0.7, ls="--")
        if e.note:
            ax.text(0.01, 0.02, e.note, transform=ax.transAxes, fontsize=7, color="tab:purple")
        bad = [(ti, zi) for ti, zi, o in zip(t, e.z, e.out_of_control, strict=True) if o]
        if bad:
            ax.plot(*zip(*bad, strict=True), "x", color="tab:red", ms=7, label="out of control")
        _calibration_lines(ax, cals)
        ax.set_ylabel("mm")
        ax.set_title("verification error of the checks", fontsize=10)
        ax.legend(fontsize=7, ncol=3)
        fig.autofmt_xdate()
        figs.append(("verification error", fig_to_png(fig)))
    for keys, title, unit in ((("base_shift_mm", "tcp_shift_mm"), "change since the calibration (cell frame)",
                               "mm"),
                              (("base_rot_arcsec",), "base rotation change since the calibration", "arcsec"),
                              (("ap_mm", "rp_mm"), "ISO 9283 pose accuracy AP and repeatability RP", "mm")):
        series = [(k, *_series(checks, k)) for k in keys]
        if not any(s[2] for s in series):
            continue
        fig, ax = subplots(figsize=(9, 3.0))
        for k, tt, vv in series:
            if vv:
                ax.plot(tt, vv, "o-", ms=3, lw=0.8, label=k.replace("_mm", "").replace("_arcsec", ""))
        if unit == "mm":
            tol = [r["tolerance_mm"] for r in checks if r.get("tolerance_mm") is not None]
            if tol and keys[0] == "base_shift_mm":
                ax.axhline(tol[-1], color="tab:red", lw=1.0, label=f"tolerance {tol[-1]:g} mm")
        _calibration_lines(ax, cals)
        ax.set_ylabel(unit)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7)
        fig.autofmt_xdate()
        figs.append((title, fig_to_png(fig)))
    return figs


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4f}"
    return html.escape(str(v))


TABLE_COLUMNS = ("utc", "kind", "passed", "rmse_mm", "max_error_mm", "base_shift_mm", "tcp_shift_mm",
                 "ap_mm", "rp_mm", "verdict")


def write_history_report(rows: list[dict[str, Any]], path: str | Path, *, title: str = "") -> Path:
    p = Path(path)
    cells = sorted({r["cell"] for r in rows})
    parts = [f"<h1>robcal history{': ' + html.escape(title) if title else ''}</h1>",
             f"<p>{len(rows)} records, {len(cells)} cell(s); robcal {__version__}; generated "
             f"{dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M:%S')} UTC. Control limits: EWMA of the "
             f"RMSE, λ = {EWMA_LAMBDA:g}, L = {EWMA_L:g}, centre and σ from the first checks "
             "(docs/check.md).</p>"]
    for cell in cells:
        mine = [r for r in rows if r["cell"] == cell]
        checks = [r for r in mine if r["kind"] == "check"]
        cals = [r for r in mine if r["kind"] == "calibration"]
        parts.append(f"<h2>{html.escape(cell)}</h2><p>{len(cals)} calibration(s), {len(checks)} check(s)")
        if checks:
            last = checks[-1]
            parts.append(f"; last check {_fmt(last['utc'])}: {_fmt(last.get('verdict'))}")
        parts.append("</p>")
        for alt, png in _cell_figures(checks, cals):
            parts.append(_img(png, alt))
        body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in TABLE_COLUMNS) + "</tr>"
                       for r in mine[-200:])
        parts.append("<table><tr>" + "".join(f"<th>{c}</th>" for c in TABLE_COLUMNS) + f"</tr>{body}</table>")
        if len(mine) > 200:
            parts.append(f"<p>(the last 200 of {len(mine)} records)</p>")
    style = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto}img{max-width:100%}"
             "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px}")
    try:
        p.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>robcal history</title>"
                     f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n",
                     encoding="utf-8")
    except OSError as exc:
        from robcal.errors import InputFileError

        raise InputFileError(f"--report {p}: cannot write: {exc.strerror or exc}") from None
    return p
