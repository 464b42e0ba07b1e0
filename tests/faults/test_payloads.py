"""Malformed payloads on every key of the contract (garbage bytes, wrong JSON, wrong types, out-of-range
values, a 50 MB payload) from a rogue client, while two stations run: their runs are filed, nothing of the
rogue's is, every service keeps running and answers with a reason (no traceback in any log)."""

from __future__ import annotations

import json
import re
from collections.abc import Callable

import numpy as np

from services.results.store import RECORD_FILE
from shared.bus import BusConfig, open_session
from shared.wire.keys import LineKeys
from shared.wire.samples import MAGIC, SampleBlockHeader, encode_block
from tests.faults.line import STARTED, Line, Outcome
from tests.services.results.units import store_request

Record = Callable[[Outcome], Outcome]
KEYS = LineKeys("line-a")
ROGUE = "rogue"
BIG_BYTES = 50 * 1024 * 1024


def _json(doc: object) -> bytes:
    return json.dumps(doc).encode()


def _malformed(victim_run: str) -> list[bytes]:
    """Payloads no receiver may accept (or, accepted, must not touch another station's run)."""
    header = SampleBlockHeader(station="sim-01", run_id=victim_run, slot=0, unit_serial="SIM-sim-01-000-0",
                               block=0, count=2, rate_hz=256.0, t0_s=0.0)
    block = encode_block(header, np.arange(2), np.zeros((2, 9), dtype=np.int32))
    return [
        b"\x00\xff garbage \xfe",
        b"",
        b"{not json",
        _json([1, 2, 3]),
        _json({"type": "run_started", "station": 7, "run_id": None}),  # wrong types
        _json({"type": "segment", "run_id": victim_run, "index": -1, "step": -5, "kind": "static",
               "pose": {}, "ranges": []}),  # out of range, naming another station's run
        _json({"type": "run_completed", "run_id": victim_run, "ended_at": "x", "segments": 1,
               "blocks": {"0": 1}}),  # another station's run "completed" from the wrong key
        _json({"type": "run_aborted", "run_id": victim_run, "ended_at": "x", "reason": "forged"}),
        MAGIC + b"\xff\xff\xff\x7f",  # a header length far past the payload
        block,  # a well-formed block of another station's run, published under the rogue's key
        block[:-3],
        b"\x00" * BIG_BYTES,
    ]


def _store_payloads() -> list[bytes]:
    good = json.loads(store_request("ROGUE-1").model_dump_json())
    wrong_type = {**good, "files": 5}
    out_of_range = {**good, "record": {**good["record"], "slot": -3, "unit_serial": "../../etc"}}
    return [b"\xff\xfe", b"{", _json({"record": 1}), _json(wrong_type), _json(out_of_range),
            b"{" + b" " * BIG_BYTES + b"}"]


def test_malformed_payloads_on_every_key_while_stations_run(line: Line, record: Record) -> None:
    line.start_server()
    stations = line.two_stations(started=False)
    victim_run = re.search(r"run (\S+) started", stations[0].wait_for(STARTED)).group(1)  # type: ignore[union-attr]
    rogue = open_session(BusConfig(connect=[f"tcp/127.0.0.1:{line.port}"]))
    answers: list[str] = []
    try:
        token = rogue.liveliness().declare_token(KEYS.station(ROGUE, "alive"))
        for payload in _malformed(victim_run):
            for leaf in ("samples", "events", "state"):
                rogue.put(KEYS.station(ROGUE, leaf), payload)
            rogue.put(KEYS.solver_reports, payload)  # the stations listen here for their runs' reports
        for payload in [*_malformed(victim_run)[:5], *_store_payloads()]:
            for key in (KEYS.results_store, KEYS.results_latest("SIM-sim-01-000-0"), KEYS.solver_status):
                for reply in rogue.get(key, payload=payload, timeout=30.0):
                    if reply.ok is not None:
                        answers.append(reply.ok.payload.to_string()[:200])
                    elif reply.err is not None:
                        answers.append("error: " + reply.err.payload.to_string()[:200])
        for bad in ("..", "a b", "*"):  # look-ups of names that are no serial
            for reply in rogue.get(f"{KEYS.base}/results/latest/{bad}", timeout=10.0):
                if reply.err is not None:
                    answers.append("error: " + reply.err.payload.to_string()[:200])
        token.undeclare()
    finally:
        rogue.close()
    codes = line.wait_stations()
    services = [p for p in (line.router, line.solver, line.results) if p is not None]
    still_running = all(p.p.poll() is None for p in services)
    line.close()
    tracebacks = [f"{p.name}: {ln}" for p in line.procs for ln in p.lines
                  if "Traceback" in ln or "callback error" in ln.lower()]
    rogue_filed = sorted(str(p.relative_to(line.out)) for p in line.out.glob(f"ROGUE*/*/{RECORD_FILE}"))
    rogue_filed += sorted(str(p) for p in line.out.rglob(RECORD_FILE) if "etc" in p.parts)
    stored_ok = [a for a in answers if '"status":"stored"' in a.replace(" ", "")]
    note = (f"{len(answers)} answers to the rogue's queries, {len(stored_ok)} stored; "
            f"{len(tracebacks)} tracebacks in the logs")
    outcome = line.account("malformed payloads, 50 MB included", others=["sim-01", "sim-02"], note=note)
    outcome.problems += tracebacks + [f"filed from the rogue: {p}" for p in rogue_filed]
    if tracebacks or rogue_filed or not still_running:
        outcome.half_written += len(rogue_filed)
        outcome.others_ok = outcome.others_ok and still_running and not tracebacks
    record(outcome)
    assert codes == {"sim-01": 0, "sim-02": 0}, "\n".join(line.stations["sim-01"][-1].lines[-20:])
    assert still_running, [p.lines[-10:] for p in services]
    assert not tracebacks, tracebacks
    assert not rogue_filed and not stored_ok, (rogue_filed, stored_ok)
    assert outcome.meets_target and outcome.filed == outcome.expected == 2, outcome
