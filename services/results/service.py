"""The results service: stores each unit's record (acknowledged) and answers look-ups over the bus."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from contextlib import suppress
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.results.store import ResultStore, StoreClosedError
from shared.bus import BusConfig
from shared.errors import DataError
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON
from shared.wire.results import StoreAck, StoreRequest

log = logging.getLogger("linecal.results")


class ResultsConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    line: str = "line"
    out: Path = Path("linecal-results")
    bus: BusConfig = BusConfig(connect=["tcp/127.0.0.1:7447"])
    plots: bool = True
    #: Field magnitudes drawn as "known magnitude" in the plots (the solver's settings).
    accel_field: float = Field(default=9.81, gt=0)
    mag_field: float = Field(default=1.0, gt=0)


class ResultsService:
    def __init__(self, session: zenoh.Session, config: ResultsConfig) -> None:
        self.config = config
        self.keys = LineKeys(config.line)
        self.store = ResultStore(config.out)
        self.counters: Counter[str] = Counter()
        self._plot_lock = threading.Lock()  # matplotlib is not thread-safe
        self._entities: list[Any] = [
            session.declare_queryable(self.keys.results_store, self._on_store),
            session.declare_queryable(self.keys.results_latest_all, self._on_latest),
            session.liveliness().declare_token(self.keys.results_alive),
        ]
        log.info("results service ready: line %s, writing to %s", config.line, self.store.out)

    def _on_store(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = StoreRequest.model_validate_json(payload)
        except ValidationError as exc:
            self.counters["rejected"] += 1
            log.warning("rejected a store request on %s: %s", query.key_expr, exc.errors()[0]["msg"])
            ack = StoreAck(unit_serial="?", run_id="?", status="rejected",
                           reason=f"invalid store request: {exc.errors()[0]['msg']}")
        else:
            try:
                ack = self.handle(request)
            except StoreClosedError:
                return  # no acknowledgement: the solver keeps the record and sends it again
        query.reply(query.key_expr, ack.model_dump_json().encode(), encoding=zenoh.Encoding(ENCODING_JSON))

    def handle(self, request: StoreRequest) -> StoreAck:
        rec = request.record
        try:
            files = {name: text.encode() for name, text in request.files.items()}
            if self.config.plots:
                from services.results.plots import unit_plots

                with self._plot_lock:
                    files.update(unit_plots(rec, request.files, self.config.accel_field, self.config.mag_field))
            written, path = self.store.store(rec, files)
        except DataError as exc:
            self.counters["rejected"] += 1
            log.warning("rejected the record of unit %r run %r: %s", rec.unit_serial, rec.run_id, exc)
            return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="rejected", reason=str(exc))
        self.counters["stored" if written else "duplicates"] += 1
        if written:
            log.info("stored %s %s (%s) in %s", rec.unit_serial, rec.run_id, rec.verdict.value, path)
        return StoreAck(unit_serial=rec.unit_serial, run_id=rec.run_id, status="stored" if written else "duplicate",
                        path=str(path))

    def _on_latest(self, query: zenoh.Query) -> None:
        serial = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            record = self.store.latest(serial)
        except DataError as exc:
            query.reply_err(str(exc).encode())
            return
        if record is None:
            query.reply_err(f"no calibration of unit {serial!r} is stored".encode())
        else:
            query.reply(query.key_expr, record.model_dump_json().encode(), encoding=zenoh.Encoding(ENCODING_JSON))

    def close(self) -> None:
        for e in self._entities:
            with suppress(zenoh.ZError):
                e.undeclare()
        self.store.close()
