"""What a station puts on the bus: sample blocks, events, gimbal state, and its liveliness token."""

from __future__ import annotations

import logging
import threading
from contextlib import suppress

import numpy as np
import zenoh

from shared.errors import BusError
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON, GimbalState, RunAborted, RunCompleted, RunStarted, Segment
from shared.wire.results import RunReport
from shared.wire.samples import ENCODING as SAMPLES_ENCODING
from shared.wire.samples import SampleBlockHeader, encode_block

log = logging.getLogger("linecal.station")


class StationPublisher:
    def __init__(self, session: zenoh.Session, line: str, station: str) -> None:
        keys = LineKeys(line)
        self.keys = keys
        self._session = session
        self.station = station
        try:
            # Samples and events must not be dropped: block the sender instead when the link is congested.
            self._samples = session.declare_publisher(
                keys.station(station, "samples"), encoding=zenoh.Encoding(SAMPLES_ENCODING),
                congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            self._events = session.declare_publisher(
                keys.station(station, "events"), encoding=zenoh.Encoding(ENCODING_JSON),
                congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            self._state = session.declare_publisher(
                keys.station(station, "state"), encoding=zenoh.Encoding(ENCODING_JSON),
                congestion_control=zenoh.CongestionControl.DROP)
            self._token = session.liveliness().declare_token(keys.station(station, "alive"))
            # The solver's word on this station's runs: a run is only done once it is filed (or failed).
            self._reports: dict[str, RunReport] = {}
            self._reported = threading.Condition()
            self._report_sub = session.declare_subscriber(keys.solver_reports, self._on_report)
        except zenoh.ZError as exc:
            raise BusError(f"station {station}: cannot declare its publishers: {exc}") from exc

    def _on_report(self, sample: zenoh.Sample) -> None:
        try:
            report = RunReport.model_validate_json(sample.payload.to_bytes())
        except ValueError:
            return  # not ours to judge; the solver's own status counts its messages
        if report.station != self.station:
            return
        with self._reported:
            self._reports[report.run_id] = report
            while len(self._reports) > 64:  # only the latest runs are waited for
                del self._reports[next(iter(self._reports))]
            self._reported.notify_all()

    def wait_report(self, run_id: str, timeout_s: float) -> RunReport | None:
        """The solver's report on run ``run_id``, or None if none came within ``timeout_s``."""
        with self._reported:
            self._reported.wait_for(lambda: run_id in self._reports, timeout_s)
            return self._reports.get(run_id)

    def solver_present(self, timeout_s: float = 2.0) -> bool:
        """Is a solver on the bus? A run published to nobody would be lost."""
        try:
            replies = self._session.liveliness().get(self.keys.solvers_alive, timeout=timeout_s)
            return any(r.ok is not None for r in replies)
        except zenoh.ZError:
            return False

    def samples(self, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> None:
        self._put(self._samples, encode_block(header, seq, data))

    def event(self, event: RunStarted | Segment | RunCompleted | RunAborted) -> None:
        self._put(self._events, event.model_dump_json().encode())

    def state(self, state: GimbalState) -> None:
        self._put(self._state, state.model_dump_json().encode())

    def _put(self, pub: zenoh.Publisher, payload: bytes) -> None:
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"station {self.station}: publishing on {pub.key_expr} failed: {exc}") from exc

    def close(self) -> None:
        for entity in (self._token, self._samples, self._events, self._state, self._report_sub):
            with suppress(zenoh.ZError):  # the session is already closed
                entity.undeclare()
