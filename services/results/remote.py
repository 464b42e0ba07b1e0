"""A unit's latest calibration asked of the results service(s) on the bus (``linecal results show --connect``)."""

from __future__ import annotations

from pydantic import ValidationError

from shared.bus import BusConfig
from shared.client import bus_where, open_client
from shared.errors import DataError
from shared.records import CalibrationRecord, load_record
from shared.wire.commands import NoAnswerError
from shared.wire.keys import ROOT, LineKeys


def fetch_latest(serial: str, bus: BusConfig, line: str | None) -> tuple[CalibrationRecord, str]:
    """The unit's latest record from the results service(s) on the bus of ``bus``, and where it is stored."""
    key = LineKeys(line).results_latest(serial) if line else f"{ROOT}/*/results/latest/{serial}"
    session = open_client(bus)
    found: list[tuple[CalibrationRecord, str, str]] = []
    errors: list[str] = []
    try:
        for reply in session.get(key, timeout=5.0):
            if reply.ok is not None:
                try:
                    record = load_record(reply.ok.payload.to_bytes())
                except ValidationError as exc:
                    raise DataError(f"the results service sent an unreadable record of {serial!r}: "
                                    f"{exc.errors(include_url=False)[0]['msg']}") from exc
                att = reply.ok.attachment
                found.append((record, att.to_string() if att is not None else "", str(reply.ok.key_expr)))
            elif reply.err is not None:
                errors.append(reply.err.payload.to_string())
    finally:
        session.close()
    if found:
        record, path, _ = max(found, key=lambda f: f[0].ended_at)
        return record, path
    where = f"line {line!r}" if line else "any line"
    if errors:
        raise DataError("; ".join(sorted(set(errors))))
    raise NoAnswerError(f"no results service of {where} answered on {bus_where(bus)}; is it running"
                        + (", and is the line name right (--line)?" if line else
                           "? A secure line's router answers only queries that name its line: give --line LINE"))
