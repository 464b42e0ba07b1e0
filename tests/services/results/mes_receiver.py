"""A plant MES stand-in: a real HTTP server on loopback that takes pushed records, keeps each record id once,
and can be told to answer 503 for a while or to refuse some records for good (422)."""

from __future__ import annotations

import json
import threading
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", "0")))
        key = self.headers.get("Idempotency-Key", "")
        status, text = self.server.receiver.take(key, body)
        data = text.encode()
        self.send_response(status)
        self.send_header("Content-Type", "text/plain")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, format: str, *args: Any) -> None:  # quiet in the test's output
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, port: int, receiver: MesReceiver) -> None:
        self.receiver = receiver
        super().__init__(("127.0.0.1", port), _Handler)


class MesReceiver:
    """``start`` serves on ``port``; before it, and after ``stop``, connections are refused. The first
    ``unavailable`` requests are answered 503; a record whose serial is in ``refuse`` is answered 422."""

    def __init__(self, port: int, unavailable: int = 0, refuse: frozenset[str] = frozenset()) -> None:
        self.port = port
        self.url = f"http://127.0.0.1:{port}/calibrations"
        self.unavailable = unavailable
        self.refuse = refuse
        self._lock = threading.Lock()
        self.changed = threading.Condition(self._lock)
        #: Record id -> the record, as first accepted.
        self.records: dict[str, dict[str, Any]] = {}
        #: Record id -> times it was answered 2xx (a push after the first would be a second acceptance).
        self.accepted: Counter[str] = Counter()
        self.answers: Counter[int] = Counter()
        self.mismatched: list[str] = []  # requests whose header and body named different records
        self._server: _Server | None = None

    def take(self, key: str, body: bytes) -> tuple[int, str]:
        with self._lock:
            status, text = self._answer(key, body)
            self.answers[status] += 1
            self.changed.notify_all()
            return status, text

    def _answer(self, key: str, body: bytes) -> tuple[int, str]:
        if self.unavailable > 0:
            self.unavailable -= 1
            return 503, "MES in maintenance"
        doc = json.loads(body)
        if doc.get("record_id") != key:
            self.mismatched.append(key)
        if doc["record"]["unit_serial"] in self.refuse:
            return 422, f"unit {doc['record']['unit_serial']} is not in the work order"
        self.accepted[key] += 1
        self.records.setdefault(key, doc["record"])
        return 200, "accepted"

    def wait(self, predicate: Any, timeout_s: float = 60.0) -> bool:
        with self.changed:
            return bool(self.changed.wait_for(lambda: predicate(self), timeout_s))

    def start(self) -> None:
        self._server = _Server(self.port, self)
        threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True).start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
