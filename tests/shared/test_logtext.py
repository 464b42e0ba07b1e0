"""``shared.logtext.printable``: free text from outside on one printable, bounded log line."""

from __future__ import annotations

import pytest

from shared.logtext import printable


def test_controls_are_escaped_and_the_text_stays_readable() -> None:
    assert printable("operator") == "operator"
    assert printable("a\nb\rc\td") == "a\\nb\\rc\\td"
    assert printable("\x1b[2J\x00\x7f") == "\\x1b[2J\\x00\\x7f"
    assert printable("\u2028line\u2029") == "\\u2028line\\u2029"  # Unicode line separators too
    assert printable("back\\slash") == "back\\\\slash"  # so "\\n" written by a sender reads back unambiguously
    assert printable("Grüße, 温度") == "Grüße, 温度"  # printable letters of any script stay
    assert printable(42) == "42"


def test_the_length_is_bounded_and_says_what_was_left_out() -> None:
    assert printable("x" * 10, limit=10) == "x" * 10
    assert printable("x" * 5000, limit=10) == "x" * 10 + "...(4990 more characters)"
    cut = printable("\n" * 100, limit=9)  # an escape is never cut in half
    assert cut == "\\n" * 4 + "...(96 more characters)"
    with pytest.raises(ValueError, match="at least 1"):
        printable("x", limit=0)
