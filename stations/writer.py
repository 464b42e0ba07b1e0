"""How the station stores a unit's calibration in the unit: the product's ``[writer]`` (``shared/product.py``).

A writer is either a Python entry point ``module:function``, called as ``function(port, serial, parameters,
timeout_s)`` with the slot's ``UnitPort`` (the station's open port: send bytes, wait for reply lines) and
returning a short description of what it did, or a command run with the slot's port closed (``release``)
so that the program can open it itself; its arguments have ``{port}``, ``{serial}`` and ``{parameters}`` (a
JSON file of ``UnitParameters``) replaced. Either way a failure is a ``LinecalError`` naming the unit.
"""

from __future__ import annotations

import contextlib
import importlib
import subprocess
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from shared.errors import ConfigError, LinecalError
from shared.product import Writer
from shared.wire.results import UnitParameters
from stations.imu.base import CommandPort

#: How often ``SourcePort.reply`` looks for new replies (real seconds).
_REPLY_POLL_S = 0.005
#: Lines of a failed command's stderr quoted in the error.
_STDERR_LINES = 5


class UnitPort(Protocol):
    """A slot's port as a writer entry point sees it."""

    #: The slot's port URL or path.
    port: str

    def send(self, data: bytes) -> None:
        """Write ``data`` to the unit."""
        ...

    def reply(self, prefix: bytes, timeout_s: float) -> bytes | None:
        """The next reply line starting with ``prefix`` (without its line ending), waiting up to ``timeout_s``
        real seconds; None on timeout. Replies without the prefix are dropped."""
        ...


#: A writer entry point: ``(port, serial, parameters, timeout_s) -> description``.
EntryPoint = Callable[[UnitPort, str, UnitParameters, float], str]


class SourcePort:
    """A ``UnitPort`` over the slot's IMU adapter (``source()`` gives the current one: a reopened device
    replaces it). Its reader thread goes on reading the samples and collects the replies; this polls them."""

    def __init__(self, source: Callable[[], object], port: str, slot: int, poll_s: float = _REPLY_POLL_S) -> None:
        self._source = source
        self.port = port
        self.slot = slot
        self._poll_s = poll_s
        self._pending: deque[bytes] = deque()
        self._wake = threading.Event()  # never set: a sleep that is not time.sleep

    def _commands(self) -> CommandPort:
        source = self._source()
        if not isinstance(source, CommandPort):
            raise LinecalError(f"the IMU adapter of slot {self.slot} ({type(source).__name__} on {self.port}) cannot "
                               "send commands, so the calibration cannot be written into the unit; use an adapter "
                               "with send/take_replies (line or framed) or a writer command that opens the port itself")
        return source

    def send(self, data: bytes) -> None:
        commands = self._commands()
        # replies to earlier commands cannot answer this one
        commands.take_replies()
        self._pending.clear()
        commands.send(data)

    def reply(self, prefix: bytes, timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        while True:
            while self._pending:
                line = self._pending.popleft()
                if line.startswith(prefix):
                    return line
            self._pending.extend(self._commands().take_replies())
            if self._pending:
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._wake.wait(min(self._poll_s, remaining))


def load_entry_point(entry_point: str) -> EntryPoint:
    """The function ``module:function`` names; ``ConfigError`` saying what to fix when it is not there."""
    module_name, _, function = entry_point.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"the product's writer entry point {entry_point!r}: module {module_name!r} cannot be "
                          f"imported ({exc}); install the package that provides it on the station, or fix "
                          "[writer] entry_point in the product file") from exc
    fn = getattr(module, function, None)
    if not callable(fn):
        raise ConfigError(f"the product's writer entry point {entry_point!r}: module {module_name!r} has no "
                          f"function {function!r}; fix [writer] entry_point in the product file")
    entry: EntryPoint = fn
    return entry


def _tail(stream: bytes | str | None) -> str:
    if not stream:
        return "(nothing on stderr)"
    text = stream.decode(errors="replace") if isinstance(stream, bytes) else stream
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return " | ".join(lines[-_STDERR_LINES:]) or "(nothing on stderr)"


#: Grace beyond a writer's own ``timeout_s`` before the station stops waiting for an entry point.
_GRACE_S = 2.0


def _within(call: Callable[[], object], timeout_s: float, what: str) -> str:
    """``call()``'s result as text, waited for at most ``timeout_s`` (and a grace): an entry point that hangs
    (a vendor library blocked on a read) must not hang the station's run. Its exceptions become
    ``LinecalError``s saying what failed."""
    out: list[object] = []
    failed: list[BaseException] = []

    def run() -> None:
        try:
            out.append(call())
        except BaseException as exc:
            failed.append(exc)

    worker = threading.Thread(target=run, name=what, daemon=True)
    worker.start()
    worker.join(timeout_s + _GRACE_S)
    if worker.is_alive():
        raise LinecalError(f"{what} failed: the product's writer entry point did not return within "
                           f"{timeout_s + _GRACE_S:g} s (its [writer] timeout_s and {_GRACE_S:g} s); the station "
                           "goes on without it: check the unit and its port")
    if failed:
        raise LinecalError(f"{what} failed: {failed[0]}") from failed[0]
    return str(out[0])


def raw_output(writer: Writer, port: UnitPort, serial: str) -> str | None:
    """Put unit ``serial`` back to raw output before its fit (a unit tested again still holds the calibration
    written last time, and would stream calibrated values): the writer's ``raw_entry_point``, called as
    ``function(port, serial, timeout_s)``; None when the writer has none."""
    if writer.raw_entry_point is None:
        return None
    fn: Callable[..., object] = load_entry_point(writer.raw_entry_point)  # function(port, serial, timeout_s)
    return _within(lambda: fn(port, serial, writer.timeout_s), writer.timeout_s,
                   f"putting unit {serial} back to raw output")


def write_unit(writer: Writer, port: UnitPort, serial: str, parameters: UnitParameters,
               release: Callable[[], contextlib.AbstractContextManager[None]]) -> str:
    """Store ``parameters`` in unit ``serial`` on ``port`` with the product's writer; returns what it did.

    ``release()`` is entered around a writer command: the station closes the slot's port there (the
    command opens it itself) and opens it again after."""
    if writer.entry_point is not None:
        fn = load_entry_point(writer.entry_point)
        return _within(lambda: fn(port, serial, parameters, writer.timeout_s), writer.timeout_s,
                       f"writing unit {serial}'s calibration")
    assert writer.command is not None  # the model holds one or the other
    with tempfile.TemporaryDirectory(prefix="linecal-writer-") as tmp:
        params_file = Path(tmp) / "parameters.json"
        params_file.write_text(parameters.model_dump_json())
        argv = [arg.replace("{port}", port.port).replace("{serial}", serial).replace("{parameters}", str(params_file))
                for arg in writer.command]
        with release():
            try:
                done = subprocess.run(argv, timeout=writer.timeout_s, capture_output=True, check=False)
            except subprocess.TimeoutExpired as exc:
                raise LinecalError(f"writing unit {serial}'s calibration failed: the writer command {argv[0]} did "
                                   f"not finish within {writer.timeout_s:g} s (the product's [writer] timeout_s); "
                                   f"its stderr: {_tail(exc.stderr)}") from exc
            except OSError as exc:
                raise ConfigError(f"writing unit {serial}'s calibration failed: the writer command {argv[0]} cannot "
                                  f"be run ({exc}); install it on the station or fix [writer] command in the "
                                  "product file") from exc
    if done.returncode != 0:
        raise LinecalError(f"writing unit {serial}'s calibration failed: the writer command {argv[0]} exited "
                           f"{done.returncode}; its stderr: {_tail(done.stderr)}")
    return f"command {argv[0]} exited 0"
