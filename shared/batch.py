"""A batch of units: which unit is in which slot of a station. One rule for every way a batch is given (a batch
file's lines, ``linecal station --serial``, ``linecal command start``, a start command on the bus, the
console's form):

- each entry is ``SLOT=SERIAL``: a slot number and a unit serial, ``SLOT=`` (no serial) an empty slot;
- a slot is one of the station's, and given once;
- a serial follows the rule of ``shared.serials``, and names one slot only;
- a batch names at least one unit.

``batch_problems`` says what is wrong with each entry (the console shows it beside the slot); ``read_batch``
raises the first problem as a ``DataError`` (the commands and the station refuse the batch with it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from shared.errors import DataError
from shared.serials import InvalidSerialError, check_serial, is_valid_serial, shown


@dataclass(frozen=True)
class Entry:
    """One ``SLOT=SERIAL`` as given; ``where`` names it in a message (``"next-batch line 3"``, ``"start"``)."""

    slot: str
    serial: str
    where: str = ""


@dataclass(frozen=True)
class Batch:
    """The units of one run: serial per slot, and the slots left empty (no unit there)."""

    serials: dict[int, str]
    empty: list[int]
    #: Per entry (by its index), what is wrong with it; a batch with any problem is not run.
    problems: dict[int, str] = field(default_factory=dict)


def split_entry(text: str, where: str, empty_allowed: bool = True) -> Entry:
    """``SLOT=SERIAL`` text as an entry (split at its first ``=``), or ``DataError`` naming ``where``."""
    slot, sep, serial = text.partition("=")
    if not sep or not slot.strip() or (not serial and not empty_allowed):
        example = "0=IMU-00042" + ("; 1= for an empty slot" if empty_allowed else "")
        raise DataError(f"{where}: {shown(text)} is not SLOT=SERIAL (expected SLOT=SERIAL, e.g. {example})")
    return Entry(slot.strip(), serial.strip() if empty_allowed else serial, where)


def _prefix(where: str) -> str:
    return f"{where}: " if where else ""


def batch_problems(entries: Sequence[Entry], slots: Sequence[int] | None, station: str = "this station",
                   judge_serials: bool = True) -> Batch:
    """The batch the entries give, with what is wrong with each. ``slots``: the station's (None: any slot
    number); ``judge_serials`` False leaves the serials to the station that runs the batch."""
    serials: dict[int, str] = {}
    empty: list[int] = []
    problems: dict[int, str] = {}
    where_slot: dict[int, int] = {}
    for i, e in enumerate(entries):
        at = _prefix(e.where)
        if not (e.slot.isascii() and e.slot.isdigit()):
            problems[i] = (f"{at}slot {shown(e.slot)} is not a slot number (expected SLOT=SERIAL, e.g. "
                           f"0=IMU-00042)")
            continue
        slot = int(e.slot)
        if slots is not None and slot not in slots:
            problems[i] = f"{at}slot {slot} is not a slot of {station} (its slots: {', '.join(map(str, slots))})"
            continue
        if slot in where_slot:
            again = f" ({shown(e.slot)})" if e.slot != str(slot) else ""
            problems[i] = f"{at}slot {slot} is given twice{again}; give each slot once"
            continue
        where_slot[slot] = i
        if e.serial == "":
            empty.append(slot)
            continue
        if judge_serials and not is_valid_serial(e.serial):
            try:  # the serial rule's own words
                check_serial(e.serial, f"{at}serial of slot {slot}")
            except InvalidSerialError as exc:
                problems[i] = str(exc)
            continue
        other = next((s for s, known in serials.items() if known == e.serial), None)
        if other is not None:
            problems[i] = (f"{at}unit serial {e.serial!r} is given for slots {other} and {slot}: it is already in "
                           f"slot {other}, and a unit can be in one slot only")
            continue
        serials[slot] = e.serial
    return Batch(serials, sorted(empty), problems)


def read_batch(entries: Sequence[Entry], slots: Sequence[int] | None, no_unit: str, station: str = "this station",
               judge_serials: bool = True) -> Batch:
    """The batch the entries give, or the first problem as a ``DataError``; ``no_unit`` is the message for a
    batch that names no unit."""
    batch = batch_problems(entries, slots, station, judge_serials)
    if batch.problems:
        raise DataError(batch.problems[min(batch.problems)])
    if not batch.serials:
        raise DataError(no_unit)
    return batch


def parse_batch_file(text: str, slots: Sequence[int], name: str) -> Batch:
    """A batch file: one ``SLOT=SERIAL`` line per slot; ``SLOT=`` (nothing after ``=``) means no unit in
    that slot; blank lines and ``#`` comments are ignored."""
    entries = [split_entry(line.strip(), f"{name} line {n}") for n, line in enumerate(text.splitlines(), start=1)
               if line.strip() and not line.strip().startswith("#")]
    return read_batch(entries, slots, f"{name} names no unit (no SLOT=SERIAL line with a serial)")


def parse_serial_args(items: Sequence[str], slots: Sequence[int]) -> dict[int, str]:
    """``--serial SLOT=SERIAL`` items: a serial for each slot given (no empty slot)."""
    entries = [split_entry(item, f"--serial {shown(item)}", empty_allowed=False) for item in items]
    return read_batch(entries, slots, "--serial names no unit").serials


def start_entries(serials: dict[str, str], where: str = "start") -> list[Entry]:
    """A start command's ``{"slot": "serial"}`` as entries (``""``: an empty slot)."""
    return [Entry(slot, serial, where) for slot, serial in serials.items()]


def start_serials(serials: dict[str, str], slots: Sequence[int], station: str) -> dict[int, str]:
    """The units of a start command, slot -> serial; ``DataError`` says what is wrong."""
    return read_batch(start_entries(serials), slots, f"start names no unit: give at least one slot of station "
                      f"{station} ({', '.join(map(str, slots))}) a serial", f"station {station}").serials


def parse_start_items(items: Sequence[str]) -> dict[str, str]:
    """``linecal command start`` items, ``SLOT=SERIAL`` (``SLOT=`` an empty slot), each slot once: the
    station judges its slots and the serials."""
    entries = [split_entry(item, f"start {shown(item)}") for item in items]
    read_batch(entries, None, "start names no unit", judge_serials=False)
    return {e.slot: e.serial for e in entries}
