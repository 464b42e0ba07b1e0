"""Serve a simulated device on a pseudo-terminal, so it looks like ``/dev/ttyACM0`` to any program."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty

from stations.sim.world import SimDevice


class PtyServer:
    """A thread moving bytes between the pty's controller side and the device. ``path`` is the port."""

    def __init__(self, device: SimDevice, poll_s: float = 0.001) -> None:
        self.device = device
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self._poll_s = poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pty {self.path}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], self._poll_s)
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    return
                self.device.write(data)
            out = self.device.read_available()
            if out:
                os.write(self._master, out)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
