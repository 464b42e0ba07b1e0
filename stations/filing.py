"""What ``linecal station`` waits for after each run: the solver's final word, each unit filed or lost."""

from __future__ import annotations

import logging

from shared.logtext import LOGGED_REASON, printable
from stations.runner import Station

log = logging.getLogger("linecal.station")


def wait_filed(station: Station, run_id: str, timeout_s: float) -> bool:
    """Wait for the solver's final report on a completed run (every unit filed by the results service, or
    the run failed) and log per unit what became of it: filed, failed (or rejected), or lost (no final word
    in time). False unless every unit was filed. The session stays open meanwhile, so nothing unsent is
    dropped, and the run stays retained for a solver that takes it over."""
    if timeout_s <= 0:
        return True
    report = station.agent.link.wait_run_report(run_id, timeout_s)
    serials = [station.serials[s] for s in sorted(station.serials)]
    if report is None or not report.final:
        got = f"only a {report.status!r} report" if report is not None else "no report"
        log.error("run %s: %s from the solver within %g s; units lost (not known to be filed): %s. Look at the "
                  "solver's log and `linecal solver --status`; the station keeps the run for a solver to fetch "
                  "while it runs", run_id, got, timeout_s, ", ".join(serials) or "?")
        return False
    units = {u.unit_serial: u for u in report.units}
    for serial in serials or list(units):
        u = units.get(serial)
        if u is None:
            log.error("run %s unit %s failed: %s", run_id, serial,
                      printable(report.reason, LOGGED_REASON) or "the solver reported no record")
        elif u.status == "filed":
            log.info("run %s unit %s filed: %s (%s)", run_id, serial, u.verdict.value, u.ack)
        else:
            log.error("run %s unit %s %s: %s", run_id, serial, u.status,
                      printable("; ".join(u.reasons) or report.reason, LOGGED_REASON))
    if report.status != "filed":
        what = "fitted" if not report.units else "filed"  # no units: the run never reached the fits
        log.error("run %s was not %s: %s; run the failed units again", run_id, what,
                  printable(report.reason, LOGGED_REASON))
        return False
    log.info("run %s fitted: %s; every unit filed (solver %s)", run_id,
             ", ".join(f"{u.unit_serial} {u.verdict.value}" for u in report.units), report.worker or "?")
    return True
