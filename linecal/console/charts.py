"""The rig's control charts: per station, each of its rig checks run by run, with the centre line and control
limits of the station's own baseline, and the Western Electric rules (``control.py``) that fired.

A run's value is the mean over the run's units of the check's value in their records (the rotation angles
are the gimbal's own, the same turn seen by every unit on it; the pose, noise and verification figures are
the unit's and the rig's together). A station's **baseline** is its first ``baseline_runs`` runs on file
(or after the time in ``baseline_from``: a serviced gimbal starts again): their values set the centre line
(mean) and sigma (average moving range / 1.128) and are not judged; every run after them is judged by the
four rules. A chart shows the baseline and the latest ``history_runs`` runs after it; a rule that fired at
one of the station's latest ``recent_runs`` runs flags the station. Until a station has its baseline, its
charts show their values without limits.

Pure functions of the index rows and the records' values; ``chart_store.py`` reads them from the store.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from linecal.console.config import ControlCharts
from linecal.console.control import RULES, Limits, individuals_limits, western_electric, z_scores
from linecal.console.rig_checks import RIG_CHECKS, RigCheck
from services.results.reader import record_time
from services.results.store import IndexRow
from shared.records import CalibrationRecord, SensorCalibration

_KEYS = frozenset(c.key for c in RIG_CHECKS)


def rig_values(record: CalibrationRecord) -> dict[str, float]:
    """The charted checks' values of one record (a check not measured has none)."""
    named = [(f"unit.{c.name}", c.value) for c in record.checks]
    for result in (record.accel, record.mag, record.gyro):
        if isinstance(result, SensorCalibration):
            named += [(f"{result.sensor.value}.{c.name}", c.value) for c in result.checks]
    return {k: v for k, v in named if k in _KEYS and v is not None and math.isfinite(v)}


@dataclass
class Run:
    """One run of a station: its units' index rows, ended when its last unit's calibration did."""

    run_id: str
    ended: datetime
    rows: list[IndexRow] = field(default_factory=list)


def station_runs(rows: Iterable[IndexRow], baseline_from: Mapping[str, datetime] | None = None) -> dict[str, list[Run]]:
    """Each station's runs, oldest first; a station's runs before its ``baseline_from`` time are left out."""
    by_key: dict[tuple[str, str], Run] = {}
    for r in rows:
        t = record_time(r.ended_at, r.path)
        run = by_key.setdefault((r.station, r.run_id), Run(r.run_id, t))
        run.rows.append(r)
        run.ended = max(run.ended, t)
    # a time without an offset is UTC, as in the records
    starts = {sid: t if t.tzinfo is not None else t.replace(tzinfo=UTC) for sid, t in (baseline_from or {}).items()}
    out: dict[str, list[Run]] = {}
    for (sid, _), run in by_key.items():
        if sid not in starts or run.ended >= starts[sid]:
            out.setdefault(sid, []).append(run)
    return {sid: sorted(runs, key=lambda r: (r.ended, r.run_id)) for sid, runs in sorted(out.items())}


def shown_runs(runs: list[Run], cfg: ControlCharts) -> list[tuple[int, Run]]:
    """The runs a station's charts show, with their positions among its runs: the baseline and the latest."""
    latest = max(cfg.baseline_runs, len(runs) - cfg.history_runs)
    return [(i, r) for i, r in enumerate(runs) if i < cfg.baseline_runs or i >= latest]


@dataclass(frozen=True)
class RunValues:
    """One shown run's figures: per check, the mean over its units that measured it and how many did."""

    pos: int
    run: Run
    passed: int
    means: dict[str, tuple[float, int]]


def run_values(shown: list[tuple[int, Run]], values: Mapping[str, Mapping[str, float]]) -> list[RunValues]:
    out = []
    for pos, run in shown:
        got: dict[str, list[float]] = {}
        for r in run.rows:
            for key, v in values.get(r.path, {}).items():
                got.setdefault(key, []).append(v)
        out.append(RunValues(pos, run, sum(r.verdict == "PASS" for r in run.rows),
                             {k: (math.fsum(vs) / len(vs), len(vs)) for k, vs in got.items()}))
    return out


def check_chart(check: RigCheck, shown: list[RunValues], n_runs: int, cfg: ControlCharts) -> dict[str, Any] | None:
    """One check's chart over a station's shown runs, as JSON; None when no run measured it."""
    points: list[dict[str, Any]] = []
    for rv in shown:
        if check.key in rv.means:
            mean, units = rv.means[check.key]
            points.append({"run": rv.pos, "run_id": rv.run.run_id, "ended_at": rv.run.ended.isoformat(),
                           "value": mean, "units": units, "passed": rv.passed, "baseline": rv.pos < cfg.baseline_runs,
                           "rules": []})
    if not points:
        return None
    limits: Limits | None = None
    note = ""
    if n_runs < cfg.baseline_runs:
        note = f"baseline: {n_runs} of its {cfg.baseline_runs} runs on file; no limits yet"
    else:
        limits = individuals_limits([p["value"] for p in points if p["baseline"]])
        if limits is None:
            note = "fewer than 2 of the baseline's runs measured this check: no limits"
        elif not limits.sigma > 0:
            note = "the baseline's values do not scatter (sigma 0): nothing can be judged against it"
            limits = None
    judged = [p for p in points if not p["baseline"]]
    signals = []
    if limits is not None:
        for s in western_electric(z_scores([p["value"] for p in judged], limits)):
            p = judged[s.index]
            p["rules"].append(s.rule)
            signals.append({"rule": s.rule, "name": s.name, "run": p["run"], "run_id": p["run_id"],
                            "value": p["value"], "side": "above" if s.side > 0 else "below",
                            "recent": p["run"] >= n_runs - cfg.recent_runs})
    return {"check": check.key, "label": check.label, "unit": check.unit, "note": note,
            "centre": None if limits is None else limits.centre, "sigma": None if limits is None else limits.sigma,
            "ucl": None if limits is None else limits.ucl, "lcl": None if limits is None else limits.lcl,
            "points": points, "signals": signals}


def flags_of(sid: str, charts: list[dict[str, Any]], cfg: ControlCharts) -> list[dict[str, Any]]:
    """A station's flags: per chart of ``flag_checks``, the latest of the ``flag_rules`` that fired at one of its
    recent runs, worded for the page."""
    out = []
    for chart in charts:
        if chart["check"] not in cfg.flag_checks:
            continue
        recent = [s for s in chart["signals"] if s["recent"] and s["rule"] in cfg.flag_rules]
        if not recent:
            continue
        s = max(recent, key=lambda x: (x["run"], -x["rule"]))
        rules = sorted({x["rule"] for x in recent})
        out.append({"station": sid, "check": chart["check"], "label": chart["label"], "rule": s["rule"],
                    "rules": rules, "run_id": s["run_id"], "value": s["value"], "unit": chart["unit"],
                    "side": s["side"],
                    "summary": f"{chart['label']}: Western Electric rule {s['rule']} ({RULES[s['rule']]})",
                    "text": f"{chart['label']}: Western Electric rule {s['rule']} ({RULES[s['rule']]}), "
                            f"{s['side']} the centre line, at run {s['run_id']}"})
    return out


def station_charts(sid: str, runs: list[Run], values: Mapping[str, Mapping[str, float]],
                   cfg: ControlCharts) -> dict[str, Any]:
    """A station's charts and flags from its runs and its shown runs' record values (``rig_values``)."""
    shown = run_values(shown_runs(runs, cfg), values)
    charts = [c for c in (check_chart(chk, shown, len(runs), cfg) for chk in RIG_CHECKS) if c is not None]
    return {"station": sid, "runs": len(runs), "charts": charts, "flags": flags_of(sid, charts, cfg)}
