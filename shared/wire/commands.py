"""Commands to a station over the bus (wire version ``v1``): start a batch, abort it, Go Home, jog.

Key: ``linecal/v1/<line>/station/<sid>/command``, a queryable the station agent declares. The query's
payload is one JSON object with a ``command`` discriminator::

    {"command": "start", "serials": {"0": "SN-1", "1": ""}}           slot -> unit serial; "" or missing = empty
    {"command": "abort", "reason": "operator"}                         abort the running batch
    {"command": "home"}                                                Go Home (only when idle)
    {"command": "jog", "pan_deg": 10, "roll_deg": 0, "tilt_deg": -5}   absolute target angles (only when idle)

Every command may name its sender, ``"user": "alice"`` (the console's account, ``linecal command --user``):
1-64 ASCII letters, digits, ``.``, ``_``, ``@`` or ``-``, starting with a letter or digit. The station logs
it with the command and an abort's reason names it; a command without it (an older sender) is taken as before.

The station answers every query with one JSON reply::

    {"accepted": true|false, "reason": "...", "run_id": "..."}

``reason`` says why a command was refused (what happened, what was expected, how to fix it) and is empty
or informative when it was accepted; ``run_id`` is the id of the run a ``start`` was accepted for (the id
its events and records will carry) or the run an ``abort`` stops, else ``""``. A refused ``start`` moves
nothing: its serials are checked with the rule of ``shared.serials`` (the one of ``--serial`` and the
batch file), each serial once, slots of the station only, at least one unit. A ``start`` while a batch is
running or waiting to run, or while a device of the station is down, is refused with the reason; so are
``home`` and ``jog`` while a batch runs, and a ``jog`` outside the gimbal's configured range (naming the
axis and its range). A payload that is not one of these commands is refused, never an error of the
station. The station replies once the work is queued: a ``jog`` reply means the move is on its way, not
done; the station's ``state`` key shows the gimbal moving, then idle (``run_id`` null, ``moving`` false).

What a viewer reads in the station's ``GimbalState``: ``run_id`` is set while a batch runs (from its
``starting`` phase, while it waits for its devices and a solver, to ``done``) and null otherwise;
``phase`` is ``idle`` while the station waits for a batch, ``jog`` or ``home`` while it moves by hand,
``static``, ``still`` or ``rotation <axis>`` during a run; ``health`` is ``degraded`` (with
``degraded_reason``) while a device is down, when a start is refused.

A console or a command line uses :func:`send_command`.
"""

from __future__ import annotations

from typing import Annotated, Literal

import zenoh
from pydantic import Field, TypeAdapter, ValidationError

from shared.errors import BusError
from shared.frozen import Frozen
from shared.wire.keys import LineKeys
from shared.wire.messages import ENCODING_JSON, Pose

#: A sender's name: what ``user`` of a command may hold (the console's account names follow it too).
USER_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._@-]{0,63}$"
USER_NAME_RULE = "1-64 ASCII letters, digits, '.', '_', '@' or '-', starting with a letter or digit"


class CommandBase(Frozen):
    """What every command carries besides its own fields: who sent it, if the sender says."""

    user: str | None = Field(default=None, pattern=USER_NAME_PATTERN)

    def sender(self) -> str:
        """``from <user>`` for a log line or a reason, ``""`` without a user."""
        return f" from {self.user}" if self.user else ""


class StartCommand(CommandBase):
    """Run the routine once for the units given; a slot missing or given ``""`` is empty."""

    command: Literal["start"] = "start"
    #: Slot number (as a string: JSON object keys) -> unit serial.
    serials: dict[str, str]


class AbortCommand(CommandBase):
    """Abort the batch that runs (or is about to run); its run ends ``run_aborted`` with the reason."""

    command: Literal["abort"] = "abort"
    reason: str = Field(default="operator", max_length=500)


class HomeCommand(CommandBase):
    """Send the Maestro's Go Home (every channel to its home position), only when no batch runs."""

    command: Literal["home"] = "home"


class JogCommand(CommandBase):
    """Move the idle gimbal to these absolute angles (deg)."""

    command: Literal["jog"] = "jog"
    pan_deg: float = 0.0
    roll_deg: float = 0.0
    tilt_deg: float = 0.0

    def pose(self) -> Pose:
        return Pose(pan_deg=self.pan_deg, roll_deg=self.roll_deg, tilt_deg=self.tilt_deg)


Command = Annotated[StartCommand | AbortCommand | HomeCommand | JogCommand, Field(discriminator="command")]
COMMAND: TypeAdapter[StartCommand | AbortCommand | HomeCommand | JogCommand] = TypeAdapter(Command)
COMMAND_NAMES = ("start", "abort", "home", "jog")


class CommandReply(Frozen):
    accepted: bool
    reason: str = ""
    #: ``start``: the id of the accepted run; ``abort``: the run being aborted; else "".
    run_id: str = ""


class NoAnswerError(BusError):
    """No station answered a command (not running, not on the bus, or another line name)."""


def parse_command(payload: bytes | None) -> StartCommand | AbortCommand | HomeCommand | JogCommand | str:
    """The command in a query's payload, or a sentence saying why it is not one (never raises)."""
    if not payload:
        return (f"the command query has no payload; expected a JSON object with \"command\" one of "
                f"{', '.join(COMMAND_NAMES)}")
    try:
        return COMMAND.validate_json(payload)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        return (f"the command is not valid ({where}: {first['msg']}); expected a JSON object with \"command\" "
                f"one of {', '.join(COMMAND_NAMES)} and its fields (see shared/wire/commands.py)")


def send_command(session: zenoh.Session, line: str, sid: str,
                 command: StartCommand | AbortCommand | HomeCommand | JogCommand,
                 timeout_s: float = 5.0) -> CommandReply:
    """Send ``command`` to station ``sid`` of ``line`` and return its reply; ``NoAnswerError`` if no
    station answered within ``timeout_s``, ``BusError`` if the answer is not a reply of this contract."""
    key = LineKeys(line).station_command(sid)
    errors: list[str] = []
    try:
        replies = session.get(key, payload=command.model_dump_json().encode(),
                              encoding=zenoh.Encoding(ENCODING_JSON), timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return CommandReply.model_validate_json(reply.ok.payload.to_bytes())
                except ValidationError as exc:
                    raise BusError(f"station {sid} of line {line} answered {command.command!r} with something "
                                   f"that is not a command reply ({exc.errors(include_url=False)[0]['msg']}); "
                                   "is it running the same linecal version?") from exc
            if reply.err is not None:
                errors.append(reply.err.payload.to_string())
    except zenoh.ZError as exc:
        raise BusError(f"sending {command.command!r} to station {sid} of line {line} failed: {exc}") from exc
    if errors:
        raise BusError(f"station {sid} of line {line} answered {command.command!r} with an error: "
                       + "; ".join(errors))
    raise NoAnswerError(f"no answer from station {sid} of line {line} to {command.command!r} within {timeout_s:g} s "
                        f"(key {key}); is the station running, on this router, with this line name and station id?")
