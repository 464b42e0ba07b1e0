"""Free text from outside (the bus, a browser) made safe for a log line.

A reason, a serial, a user or station name that came over the bus is data, not the log's own words: written as
it came, a newline in it starts a line that looks like the program's (a forged "calibration PASS"), and a
terminal's control sequences in it act on whoever reads the log. ``printable`` escapes every character that is
not printable (newlines as ``\\n``, other controls as ``\\xNN`` / ``\\uNNNN``, backslashes doubled, so the
escaped text is read back unambiguously) and bounds the length, saying how much was left out.
"""

from __future__ import annotations

#: Characters of free text one log line keeps by default (a name, a serial, a short reason).
DEFAULT_LIMIT = 300
#: For a reason that is partly the program's own sentence around a sender's text (an abort, a report).
LOGGED_REASON = 1000

_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t", "\\": "\\\\"}


def _escaped(ch: str) -> str:
    named = _NAMED.get(ch)
    if named is not None:
        return named
    if ch.isprintable():
        return ch
    code = ord(ch)
    return f"\\x{code:02x}" if code < 0x100 else (f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}")


def printable(text: object, limit: int = DEFAULT_LIMIT) -> str:
    """``text`` (``str()`` of anything else) on one printable line of at most about ``limit`` characters:
    controls escaped, the rest cut with ``...(N more characters)``."""
    if limit < 1:
        raise ValueError(f"limit must be at least 1 character, not {limit}")
    raw = text if isinstance(text, str) else str(text)
    out: list[str] = []
    size = 0
    for i, ch in enumerate(raw):
        part = _escaped(ch)
        if size + len(part) > limit:
            return "".join(out) + f"...({len(raw) - i} more characters)"
        out.append(part)
        size += len(part)
    return "".join(out)
