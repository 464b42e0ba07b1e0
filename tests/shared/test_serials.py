"""One serial rule: what names a directory, a spool file and a bus key."""

from __future__ import annotations

import pytest

from shared.errors import DataError
from shared.serials import check_run_id, check_serial, is_valid_serial

BAD = ["../x", "a/b", "", "x" * 10_000, "IMÜ-1", "abc\n", "IMU 0044", ".hidden", "..", "-x", "a\x00b", "a" * 65, 7]


@pytest.mark.parametrize("serial", ["IMU-0042", "a", "A" * 64, "u1.b_c-d", "0044"])
def test_valid_serials(serial: str) -> None:
    assert is_valid_serial(serial)
    assert check_serial(serial) == serial


@pytest.mark.parametrize("serial", BAD, ids=lambda s: repr(s)[:24])
def test_invalid_serials_are_refused_naming_them(serial: object) -> None:
    assert not is_valid_serial(serial)
    with pytest.raises(DataError, match="is not a valid unit serial") as err:
        check_serial(serial, "--serial")
    text = str(err.value)
    assert text.startswith("--serial ") and "\n" not in text
    assert len(text) < 300  # a 10,000-character serial is shortened in the message
    if serial == "x" * 10_000:
        assert "(10000 characters)" in text


def test_run_ids_may_be_longer_but_not_a_path() -> None:
    assert check_run_id("s" * 64 + "-20250101T000000-abcdef")
    assert check_run_id("r" * 128)
    for bad in ("r" * 129, "../r", "r\n", ""):
        with pytest.raises(DataError):
            check_run_id(bad)
