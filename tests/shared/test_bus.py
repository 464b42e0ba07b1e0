"""The bus session's configuration: Zenoh's shared-memory transport is off for every session linecal opens.

With it on (Zenoh's default), a process sending a message over 3 KB to another on the same machine puts it in
a 16 MiB pool of its own in /dev/shm, and every process that receives from it maps that pool. A sender killed
(``kill -9``, a crash) leaves its pool in /dev/shm and mapped in every receiver; started again it makes a new
one, which they map as well: each restart of a station or service grew every other process of the line by
16 MiB, without bound (the chaos soak, ``make test-soak``, found it)."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
from pathlib import Path
from typing import Literal

import zenoh

from shared.bus import BusConfig
from tests.conftest import free_endpoint

DEPLOY = Path(__file__).parents[2] / "deploy"

#: Publishes a 64 KiB payload, its pid first, every 0.1 s until killed.
_SENDER = """
import os, sys, threading
from shared.bus import BusConfig, open_session
session = open_session(BusConfig(connect=[sys.argv[1]]))
payload = str(os.getpid()).encode().ljust(65536, b" ")
while not threading.Event().wait(0.1):
    session.put("linecal-test/big", payload)
"""

#: A router with a subscriber in it: prints, for every payload, its sender's pid and how many Zenoh shared
#: memory pools this process maps.
_RECEIVER = """
import sys, threading
from pathlib import Path
from typing import Literal
from shared.bus import BusConfig, open_session
session = open_session(BusConfig(mode="router", listen=[sys.argv[1]]))
def heard(sample):
    pools = sum(line.endswith(".zenoh") for line in Path("/proc/self/maps").read_text().splitlines())
    print(sample.payload.to_bytes()[:16].decode().strip(), pools, flush=True)
sub = session.declare_subscriber("linecal-test/big", heard)
print("ready", flush=True)
threading.Event().wait()
"""


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    out: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            out.put(line.strip())

    threading.Thread(target=pump, daemon=True).start()
    return out


def _heard_from(lines: queue.Queue[str], pid: int, timeout_s: float = 60.0) -> list[int]:
    """The pool counts the receiver printed until it heard from ``pid`` (that count included)."""
    counts = []
    while True:
        sender, pools = lines.get(timeout=timeout_s).split()
        counts.append(int(pools))
        if int(sender) == pid:
            return counts


def test_every_session_has_shared_memory_off() -> None:
    modes: list[Literal["router", "peer", "client"]] = ["router", "peer", "client"]
    for mode in modes:
        conf = BusConfig(mode=mode, connect=["tcp/127.0.0.1:7447"]).zenoh_config()
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False, mode
    # the shipped files say so too, for zenohd and any Zenoh program that reads them
    for name in ("router.json5", "zenoh-client.json5"):
        conf = zenoh.Config.from_file(str(DEPLOY / name))
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False, name
    with_file = BusConfig(config_file=DEPLOY / "zenoh-client.json5").zenoh_config()
    assert json.loads(with_file.get_json("transport/shared_memory/enabled")) is False


def test_a_sender_killed_and_started_again_leaves_no_memory_mapped_in_its_receiver() -> None:
    endpoint = free_endpoint()
    cmd = [sys.executable, "-c"]
    receiver = subprocess.Popen([*cmd, _RECEIVER, endpoint], stdout=subprocess.PIPE, text=True)
    senders: list[subprocess.Popen[str]] = []
    try:
        heard = _lines(receiver)
        assert heard.get(timeout=60) == "ready"
        senders.append(subprocess.Popen([*cmd, _SENDER, endpoint], stdout=subprocess.DEVNULL, text=True))
        counts = _heard_from(heard, senders[-1].pid)
        senders[-1].kill()  # kill -9: nothing of it is cleaned up
        senders[-1].wait(timeout=20)
        senders.append(subprocess.Popen([*cmd, _SENDER, endpoint], stdout=subprocess.DEVNULL, text=True))
        counts += _heard_from(heard, senders[-1].pid)
        counts += _heard_from(heard, senders[-1].pid)  # and a message after that one
    finally:
        for p in [*senders, receiver]:
            p.kill()
            p.wait(timeout=20)
    assert max(counts) == 0, f"shared-memory pools mapped by the receiver, message by message: {counts}"
