"""The one batch rule (``SLOT=SERIAL``) as the command line and the batch file give it: serials checked where
they are typed, slots of the station, each once, an empty slot in a file."""

from __future__ import annotations

import re

import pytest

from shared.batch import parse_batch_file as parse_batch
from shared.batch import parse_serial_args
from shared.errors import DataError


def test_serial_arguments_follow_the_rule_and_the_station_slots() -> None:
    assert parse_serial_args(["0=IMU-0042", "1=IMU-0043"], [0, 1]) == {0: "IMU-0042", 1: "IMU-0043"}
    for bad, says in ((["0=../../x"], "'../../x'"), (["0=IMU 0044"], "'IMU 0044'"), (["5=IMU-1"], "slot 5"),
                      (["0=A", "0=B"], "twice"), (["0=A", "1=A"], "'A' is given for slots 0 and 1"),
                      (["IMU-1"], "SLOT=SERIAL"), (["0="], "SLOT=SERIAL"), (["0=abc\n"], "'abc\\n'")):
        with pytest.raises(DataError, match=re.escape(says)):
            parse_serial_args(bad, [0, 1])


def test_a_batch_file_with_an_empty_slot_means_no_unit_there() -> None:
    batch = parse_batch("# scanned 10:42\n0=IMU-0042\n\n1=\n", [0, 1], "next-batch")
    assert batch.serials == {0: "IMU-0042"} and batch.empty == [1]
    for text, says in (("0=IMU-1\n0=IMU-2\n", "line 2: slot 0 is given twice"), ("0=../x\n", "line 1"),
                       ("2=IMU-1\n", "slot 2 is not a slot"), ("garbage\n", "line 1"), ("", "no unit")):
        with pytest.raises(DataError, match=says):
            parse_batch(text, [0, 1], "next-batch")
