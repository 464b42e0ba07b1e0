"""The station's link to the bus, both ways: what it puts there (sample blocks, events, gimbal state, its
liveliness token), what it hears (the solver's run reports, which it waits on) and what it answers (the runs
it retains until the solver's final report, ``stations.retention``)."""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections import OrderedDict
from contextlib import suppress

import numpy as np
import zenoh
from pydantic import ValidationError

from shared.errors import BusError, DataError
from shared.logtext import LOGGED_REASON, printable
from shared.wire.keys import LineKeys
from shared.wire.messages import (
    ENCODING_JSON,
    GimbalState,
    RunAborted,
    RunCompleted,
    RunStarted,
    RunVerified,
    Segment,
)
from shared.wire.results import RetainedRuns, RetentionNotice, RunReport, RunSelection, RunsInProgress
from shared.wire.samples import ENCODING as SAMPLES_ENCODING
from shared.wire.samples import SampleBlockHeader, block_header, encode_block
from stations.retention import MessageKind, RetentionConfig, RunRetention

log = logging.getLogger("linecal.station")

#: Run queries waiting for the replay thread; one more is answered "busy" (the solver asks again).
QUERY_QUEUE = 16
#: Run ids this process published, remembered (far more than a retention holds).
OWN_RUNS_KEPT = 1024


def _wanted(selection: RunSelection, kind: MessageKind, payload: bytes) -> bool:
    """Whether a retained message is in the part of the run a solver asked for."""
    if kind == "samples":
        try:
            header, _ = block_header(payload)
        except DataError:
            return True  # not ours to judge here: the solver's intake says what is wrong with it
        return selection.wants_block(header.slot, header.block)
    if selection.held_segments:
        with suppress(ValueError):
            doc = json.loads(payload)
            if isinstance(doc, dict) and doc.get("type") == "segment" and isinstance(doc.get("index"), int):
                return selection.wants_segment(doc["index"])
    return True


class StationLink:
    def __init__(self, session: zenoh.Session, line: str, station: str,
                 retention: RetentionConfig | None = None) -> None:
        keys = LineKeys(line)
        self.keys = keys
        self._session = session
        self.station = station
        #: From disk, if the station keeps its runs there: what it held when it stopped.
        self.retention = RunRetention(retention, self._on_drop, station)
        #: Runs this process published (bounded): a retained run of another (kept from before a restart) is
        #: not made any more.
        self._own_runs: OrderedDict[str, None] = OrderedDict()
        self._queries: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=QUERY_QUEUE)
        self._replayer = threading.Thread(target=self._serve_queries, name=f"station {station} runs", daemon=True)
        self._replayer.start()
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
            # The solver's word on this station's runs: a run is only done once it is filed (or failed).
            self._reports: dict[str, RunReport] = self._kept_reports()
            self._reported = threading.Condition()
            self._report_sub = session.declare_subscriber(keys.solver_reports, self._on_report)
            self._notices = session.declare_publisher(
                keys.station(station, "retention"), encoding=zenoh.Encoding(ENCODING_JSON),
                congestion_control=zenoh.CongestionControl.DROP)
            # `runs/**` matches `runs` itself too: the listing and every run's replay
            self._runs = session.declare_queryable(keys.station(station, "runs/**"), self._on_query)
            # declared last: a solver that sees the token (and asks for the retained runs, or sends a report)
            # finds the station listening
            self._token = session.liveliness().declare_token(keys.station(station, "alive"))
        except zenoh.ZError as exc:
            raise BusError(f"station {station}: cannot declare its publishers: {exc}") from exc

    def _kept_reports(self) -> dict[str, RunReport]:
        """The ``fitted`` reports kept on disk with runs whose verification a restart interrupted."""
        out: dict[str, RunReport] = {}
        for run in self.retention.interrupted():
            if run.report is not None:
                with suppress(ValueError):  # a report it cannot read is none: the solver sends it again
                    out[run.run_id] = RunReport.model_validate_json(run.report)
        return out

    def _on_report(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            report = RunReport.model_validate_json(payload)
        except ValueError:
            return  # not ours to judge; the solver's own status counts its messages
        if report.station != self.station:
            return
        if report.final:
            self.retention.release(report.run_id)
            if report.status == "failed" and report.run_id not in self._own_runs:  # nobody here waits for it
                log.error("run %s of station %s (run before this station process started) failed in solver %s: %s",
                          report.run_id, self.station, report.worker or "?", printable(report.reason, LOGGED_REASON))
        else:  # its parameters, kept for a verification that a restart would interrupt
            self.retention.note_report(report.run_id, payload)
        with self._reported:
            known = self._reports.get(report.run_id)
            if known is not None and known.final and not report.final:
                return  # a fitted report sent again (the station was away) after the final word came
            self._reports[report.run_id] = report
            while len(self._reports) > 64:  # only the latest runs are waited for
                del self._reports[next(iter(self._reports))]
            self._reported.notify_all()

    def wait_run_report(self, run_id: str, timeout_s: float, final: bool = True) -> RunReport | None:
        """The solver's latest report on run ``run_id`` once it is final (``final``) or any report came; the
        latest one (perhaps only ``fitted``), or None, if none that would do came within ``timeout_s``."""
        with self._reported:
            self._reported.wait_for(lambda: run_id in self._reports and (not final or self._reports[run_id].final),
                                    timeout_s)
            return self._reports.get(run_id)

    def _on_drop(self, run_id: str, reason: str, retained: list[str]) -> None:
        notice = RetentionNotice(station=self.station, dropped_run_id=run_id, reason=reason, retained=retained)
        with suppress(zenoh.ZError, AttributeError):  # AttributeError: dropped while the publishers are declared
            self._notices.put(notice.model_dump_json().encode())

    def _on_query(self, query: zenoh.Query) -> None:
        """From Zenoh's thread: only queue the query; a replay is long (hundreds of blocks)."""
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            with suppress(zenoh.ZError):
                query.reply_err(f"station {self.station} busy answering {QUERY_QUEUE} run queries; ask again".encode())
                query.drop()

    def _serve_queries(self) -> None:
        while (query := self._queries.get()) is not None:
            try:
                self._answer(query)
            except zenoh.ZError as exc:  # the querier or the session went away: nothing to answer
                log.debug("station %s: answering %s failed: %s", self.station, query.key_expr, exc)
            finally:
                with suppress(zenoh.ZError):
                    query.drop()

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        base = self.keys.station_runs(self.station)
        if key == base or key.endswith("/runs"):
            runs = self.retention.listing()
            listing = RetainedRuns(station=self.station, runs=runs)
            making = RunsInProgress(running=[r.run_id for r in runs if not r.complete and r.run_id in self._own_runs])
            # defaults left out: a solver from before ``state`` and ``reason`` reads the listing of ordinary runs
            query.reply(base, listing.model_dump_json(exclude_defaults=True).encode(),
                        encoding=zenoh.Encoding(ENCODING_JSON), attachment=making.model_dump_json().encode())
            return
        run_id = key.rsplit("/", 1)[-1]
        messages = self.retention.messages(run_id)
        if messages is None:
            query.reply_err(f"station {self.station} retains no run {run_id!r} (filed, dropped or never run); "
                            f"`{base}` lists the runs it retains".encode())
            return
        asked = query.payload.to_bytes() if query.payload is not None else b""
        try:
            wanted = RunSelection.model_validate_json(asked) if asked else None
        except ValidationError as exc:
            query.reply_err(f"station {self.station}: the query's selection of run {run_id} is not a RunSelection "
                            f"({exc.errors()[0]['msg']}); send none for the whole run".encode())
            return
        places = [i for i, (kind, payload) in enumerate(messages) if wanted is None or _wanted(wanted, kind, payload)]
        if not places:
            query.reply_err(f"station {self.station} retains nothing of run {run_id} beyond what the query holds "
                            f"({len(messages)} messages retained)".encode())
            return
        reply_key = self.keys.station_run(self.station, run_id)
        n = len(messages)
        for i in places:
            kind, payload = messages[i]
            # the attachment says where the message goes, its place in the run and how many are sent: the
            # querier restores the order and knows when it has them all
            query.reply(reply_key, payload, attachment=json.dumps({"i": i, "n": n, "kind": kind,
                                                                   "sent": len(places)}).encode(),
                        encoding=zenoh.Encoding(SAMPLES_ENCODING if kind == "samples" else ENCODING_JSON))

    def solver_present(self, timeout_s: float = 2.0) -> bool:
        """Is a solver on the bus? A run published to nobody would be lost."""
        try:
            replies = self._session.liveliness().get(self.keys.solvers_alive, timeout=timeout_s)
            return any(r.ok is not None for r in replies)
        except zenoh.ZError:
            return False

    def samples(self, header: SampleBlockHeader, seq: np.ndarray, data: np.ndarray) -> None:
        self._publish(header.run_id, "samples", encode_block(header, seq, data))

    def event(self, event: RunStarted | Segment | RunCompleted | RunAborted | RunVerified,
              ends_run: bool = True) -> None:
        """Publish (and retain) a run event. ``ends_run=False``: a ``RunCompleted`` after which the run's
        verification follows (its ``RunVerified`` ends the run)."""
        ends = isinstance(event, RunAborted | RunVerified) or (isinstance(event, RunCompleted) and ends_run)
        self._publish(event.run_id, "events", event.model_dump_json().encode(), ends_run=ends,
                      verify_next=isinstance(event, RunCompleted) and not ends_run)

    def _publish(self, run_id: str, kind: MessageKind, payload: bytes, ends_run: bool = False,
                 verify_next: bool = False) -> None:
        if run_id not in self._own_runs:
            self._own_runs[run_id] = None
            while len(self._own_runs) > OWN_RUNS_KEPT:
                self._own_runs.popitem(last=False)
        # kept first (on disk too, with a retention dir): a message the bus failed to carry can still be fetched
        self.retention.add(run_id, kind, payload, ends_run=ends_run, verify_next=verify_next)
        self._put(self._samples if kind == "samples" else self._events, payload)

    def state(self, state: GimbalState) -> None:
        self._put(self._state, state.model_dump_json().encode())

    def _put(self, pub: zenoh.Publisher, payload: bytes) -> None:
        try:
            pub.put(payload)
        except RuntimeError as exc:  # zenoh-python: another thread is undeclaring it (the station is closing)
            raise BusError(f"station {self.station}: publishing failed while the station closes: {exc}") from exc
        except zenoh.ZError as exc:
            try:
                where = f" on {pub.key_expr}"
            except zenoh.ZError:  # an undeclared publisher (the station is closing) cannot even name its key
                where = ""
            raise BusError(f"station {self.station}: publishing{where} failed: {exc}") from exc

    def close(self) -> None:
        pause = threading.Event()
        for entity in (self._token, self._samples, self._events, self._state, self._report_sub, self._runs,
                       self._notices):
            for _ in range(50):  # zenoh-python refuses ("Already borrowed") while another thread puts on it
                try:
                    entity.undeclare()
                    break
                except zenoh.ZError:  # the session is already closed
                    break
                except RuntimeError:
                    pause.wait(0.01)
        with suppress(queue.Full):
            self._queries.put(None, timeout=5)
        self._replayer.join(timeout=5)
        self.retention.close()
