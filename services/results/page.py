"""A unit's one-page HTML summary, ``report.html``: verdict, gains and biases with their sds, every check with
its limits, and the plots (the paper's figures 5-9).

The plot worker writes it beside the plots it draws (``UnitFolder.draw``), linking them by name, so it is
filed with them (written atomically, its digest kept, redrawn if a stop interrupted it). ``linecal results
report`` writes the same page elsewhere with the plots embedded (``UnitFolder.page``), so it stands alone.
"""

from __future__ import annotations

import base64
from html import escape

from services.results.record_text import budget_line, with_U
from shared.records import CalibrationRecord, FitFailure, LimitCheck, SensorCalibration
from shared.sensor_model import GainModel, SensorKind

#: The page's file name in a unit's folder (the name operators know it by).
PAGE_FILE = "report.html"
#: The plots in the order the page shows them, with their captions.
PLOTS = (("accel.png", "accelerometer (fig. 5)"), ("mag.png", "magnetometer (fig. 6)"),
         ("gyroX.png", "gyroscope x (fig. 7)"), ("gyroY.png", "gyroscope y (fig. 8)"),
         ("gyroZ.png", "gyroscope z (fig. 9)"))
_NAMES = {SensorKind.ACCEL: "accelerometer", SensorKind.MAG: "magnetometer", SensorKind.GYRO: "gyroscope"}

_STYLE = """
body { font: 12px/1.35 sans-serif; margin: 1.2em; color: #222; }
h1 { font-size: 18px; margin: 0 0 .3em; } h2 { font-size: 14px; margin: .9em 0 .3em; }
table { border-collapse: collapse; margin-bottom: .4em; } td, th { border: 1px solid #ccc; padding: 1px 6px; }
th { background: #f2f2f2; text-align: left; } td.num { text-align: right; font-family: monospace; }
.PASS { color: #176c2c; font-weight: bold; } .FAIL, .ERROR { color: #b00020; font-weight: bold; }
.UNRATED, .na { color: #8a6100; font-weight: bold; }
.checks { display: grid; grid-template-columns: repeat(2, auto); gap: 0 8px; align-items: start; }
.checks td, .checks th { font-size: 10px; } td.detail { max-width: 22em; font-size: 9px; }
.plots { display: grid; grid-template-columns: repeat(3, 1fr); gap: 4px; }
.plots figure { margin: 0; } .plots img { width: 100%; } figcaption { font-size: 10px; color: #555; }
@page { size: A4 landscape; margin: 8mm; }
"""


def _num(value: float | None, fmt: str = ".6g") -> str:
    return "" if value is None else format(value, fmt)


def _status(check: LimitCheck) -> str:
    if check.passed is None:
        return '<td class="na">not checked</td>'
    return '<td class="PASS">pass</td>' if check.passed else '<td class="FAIL">FAIL</td>'


def _checks_table(where: str, checks: list[LimitCheck]) -> str:
    """One group's checks (``unit`` or a sensor), each as ``where.name`` with its value, window and result."""
    rows = [f"<tr><td>{escape(where)}.{escape(c.name)}</td><td class=num>{_num(c.value)}</td>"
            f"<td class=num>{_num(c.low, 'g')}</td><td class=num>{_num(c.high, 'g')}</td><td>{escape(c.unit)}</td>"
            f"{_status(c)}<td class=detail>{escape(c.detail)}</td></tr>" for c in checks]
    return ("<table><tr><th>check</th><th>value</th><th>low</th><th>high</th><th>unit</th><th>result</th>"
            "<th>detail</th></tr>" + "".join(rows) + "</table>")


def _sensor_rows(cal: SensorCalibration | FitFailure) -> list[str]:
    name = _NAMES[cal.sensor]
    if isinstance(cal, FitFailure):
        return [f'<tr><td>{name}</td><td>{cal.model.value}</td><td class="ERROR">ERROR</td>'
                f'<td colspan=5>no numbers: {escape(cal.reason)}</td></tr>']
    q = cal.quality
    out = []
    for a, axis in enumerate("xyz"):
        if cal.model is GainModel.FULL:
            row = cal.gain[a]
            sds = q.gain_std[a]
            gain = "[" + ", ".join(with_U(float(v), s) for v, s in zip(row, sds, strict=True)) + "]"  # type: ignore
        else:
            g = cal.gain[a]
            gain = with_U(None if g is None else float(g), q.gain_std[a])  # type: ignore[arg-type]
        head = (f"<td rowspan=3>{name}</td><td rowspan=3>{cal.model.value}</td>"
                f'<td rowspan=3 class="{cal.verdict.value}">{cal.verdict.value}</td>') if a == 0 else ""
        tail = (f"<td rowspan=3>rms {q.rms:.3g}, max {q.max_abs_residual:.3g} {escape(q.residual_unit)}<br>"
                f"{q.n_samples} {'samples' if cal.sensor is SensorKind.GYRO else 'poses'}, "
                f"{escape(q.solver_status)} in {q.iterations} it.<br>{escape(budget_line(cal))}</td>") if a == 0 else ""
        out.append(f"<tr>{head}<td>{axis}</td><td class=num>{escape(gain)}</td>"
                   f"<td class=num>{escape(with_U(cal.bias[a], q.bias_std[a]))}</td>"
                   f"<td class=num>{cal.bias_raw[a]:.6g}</td>{tail}</tr>")
    return out


def _verification(r: CalibrationRecord) -> list[str]:
    """The verification poses as the unit read them back (the ``verify_*`` checks are in the checks)."""
    v = r.verification
    if v is None:
        return []
    how = (f"read from the unit after the write ({escape(v.writer)})" if v.output == "unit" else
           "the new calibration applied on the line to raw counts (the product names no writer)")
    out = ["<h2>Verification: the calibration written into the unit, read back at poses the fit did not use</h2>",
           f"<p>{how}{'; ' + escape(v.reason) if v.reason else ''}</p>"]
    if v.poses:
        rows = [f"<tr><td class=num>{', '.join(f'{a:g}' for a in p.pose_deg)}</td>"
                f"<td class=num>{p.accel_magnitude_error_rel * 100:+.3f}</td>"
                f"<td class=num>{p.mag_magnitude_error_rel * 100:+.3f}</td><td class=num>{p.gravity_angle_deg:.2f}</td>"
                f"<td class=num>{p.dip_deg:.2f}</td><td class=num>{_num(p.move_angle_deg, '.2f')}</td>"
                f"<td class=num>{_num(p.move_gyro_deg, '.2f')}</td></tr>" for p in v.poses]
        out.append("<table><tr><th>pose (pan, roll, tilt) deg</th><th>|a| error %</th><th>|m| error %</th>"
                   "<th>gravity direction error deg</th><th>dip deg</th><th>move deg (gimbal)</th>"
                   "<th>move deg (gyro)</th></tr>" + "".join(rows) + "</table>")
    return out


def _img(name: str, images: dict[str, bytes], embed: bool) -> str:
    if embed:
        return "data:image/png;base64," + base64.b64encode(images[name]).decode()
    return escape(name)


def unit_page(record: CalibrationRecord, images: dict[str, bytes], embed: bool = False) -> str:
    """The page. ``images``: the unit's plots by file name (those missing are left out); ``embed`` puts
    them in the page as data URLs, else it links them by name (the page sits beside them)."""
    r = record
    cals = (r.accel, r.mag, r.gyro)
    units = {c.sensor: c.output_unit for c in cals if isinstance(c, SensorCalibration)}
    failed = r.failed_checks()
    verdict_note = f" (failed: {', '.join(failed)})" if failed else \
        " (no product limits: not a PASS against nothing)" if r.verdict.value == "UNRATED" else ""
    checks = [_checks_table("unit", r.checks)] if r.checks else []
    checks += [_checks_table(c.sensor.value, c.checks) for c in cals if isinstance(c, SensorCalibration) and c.checks]
    plots = [f'<figure><img src="{_img(name, images, embed)}" alt="{escape(caption)} of {escape(r.unit_serial)}">'
             f"<figcaption>{escape(caption)}</figcaption></figure>" for name, caption in PLOTS if name in images]
    product = "none" if r.product_name is None else f"{escape(r.product_name)} ({escape(r.product_hash or '')})"
    gain_units = "; ".join(f"{k.value}: {escape(u)} per count" for k, u in units.items())
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(r.unit_serial)}: {r.verdict.value} calibration, run {escape(r.run_id)}</title>",
        f"<style>{_STYLE}</style></head><body>",
        f'<h1>Unit {escape(r.unit_serial)}: <span class="{r.verdict.value}">{r.verdict.value}</span>'
        f"{escape(verdict_note)}</h1>",
        f"<p>run {escape(r.run_id)}, station {escape(r.station)} slot {r.slot}, line {escape(r.line)}; "
        f"{escape(r.started_at)} to {escape(r.ended_at)}<br>routine {escape(r.routine_name)} "
        f"({escape(r.routine_hash)}), product {product}<br>station software {escape(r.software_version)}, solver "
        f"{escape(r.solver_version)}, record {escape(r.format)} version {r.format_version}</p>",
        "<h2>Calibration: c = K u - b (eq. 1)</h2>",
        "<table><tr><th>sensor</th><th>model</th><th>verdict</th><th>axis</th><th>gain K (row) ± U (k = 2)</th>"
        "<th>bias b ± U (k = 2)</th><th>bias in counts B</th><th>fit</th></tr>",
        *(row for c in cals for row in _sensor_rows(c)), "</table>",
        f"<p>gains in {gain_units}; biases in the sensor's unit</p>" if units else "",
        *_verification(r),
        "<h2>Checks</h2>",
        f'<div class="checks">{"".join(checks)}</div>' if checks else "<p>no checks were made</p>",
        "<h2>Plots</h2>",
        f'<div class="plots">{"".join(plots)}</div>' if plots else "<p>no plots were drawn for this unit</p>",
        "</body></html>", "",
    ]
    return "\n".join(parts)

