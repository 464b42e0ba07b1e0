"""The one rule for unit serials, applied wherever a serial enters linecal.

A serial names a directory of the results store, a file of the solver's spool and a key chunk of the bus
(``results/latest/<serial>``), so it must be one plain name on every file system and in every key: 1-64
ASCII letters, digits, ``-``, ``_`` or ``.``, starting with a letter or digit (so never ``.``, ``..``
or a hidden file), no whitespace, no ``/``. The whole string must match (``fullmatch``: ``"abc\\n"``
is refused, which a ``$`` anchor would let through). Run ids, which name directories too, follow the
same rule with up to 128 characters (a 64-character station name and a time stamp).
"""

from __future__ import annotations

import re
from typing import TypeGuard

from shared.errors import DataError

SERIAL_MAX_CHARS = 64
RUN_ID_MAX_CHARS = 128
SERIAL_RULE = (f"1-{SERIAL_MAX_CHARS} characters: ASCII letters, digits, '-', '_' or '.', starting with a letter "
               "or digit (no spaces, no '/')")

_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]{{0,{}}}"
_SERIAL = re.compile(_NAME.format(SERIAL_MAX_CHARS - 1))
_RUN_ID = re.compile(_NAME.format(RUN_ID_MAX_CHARS - 1))


class InvalidSerialError(DataError):
    """A unit serial (or run id) that cannot name a file or a key."""


def shown(value: object, limit: int = 40) -> str:
    """``repr`` of a value for a message, shortened: a 10,000-character serial must not flood a log."""
    text = repr(value)
    if len(text) <= limit + 2:
        return text
    size = f" ({len(value)} characters)" if isinstance(value, str) else ""
    return f"{text[:limit]}...{size}"


def is_valid_serial(value: object) -> TypeGuard[str]:
    return isinstance(value, str) and _SERIAL.fullmatch(value) is not None


def check_serial(value: object, where: str = "unit serial") -> str:
    """``value`` if it is a valid serial; else ``InvalidSerialError`` naming it, ``where`` it came from and the rule."""
    if not is_valid_serial(value):
        raise InvalidSerialError(f"{where} {shown(value)} is not a valid unit serial: expected {SERIAL_RULE}, "
                                 "e.g. IMU-0042")
    return value


def check_run_id(value: object, where: str = "run id") -> str:
    if not isinstance(value, str) or _RUN_ID.fullmatch(value) is None:
        raise InvalidSerialError(f"{where} {shown(value)} is not a valid run id: expected 1-{RUN_ID_MAX_CHARS} "
                                 "ASCII letters, digits, '-', '_' or '.', starting with a letter or digit")
    return value
