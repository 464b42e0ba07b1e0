"""Atomic writes leave files the line's other users can read, as a plain ``open`` would."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared.atomic import probe_writable, write_bytes_atomic, write_text_atomic


@pytest.fixture
def umask() -> Iterator[None]:
    old = os.umask(0o022)
    yield
    os.umask(old)


@pytest.mark.usefixtures("umask")
def test_written_files_are_0644_like_the_csv_beside_them(tmp_path: Path) -> None:
    write_bytes_atomic(tmp_path / "plot.png", b"\x89PNG")
    write_text_atomic(tmp_path / "report.html", "<html>")
    (tmp_path / "data.csv").write_text("a\n")
    for name in ("plot.png", "report.html", "data.csv"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_a_stricter_umask_is_respected(tmp_path: Path) -> None:
    old = os.umask(0o077)
    try:
        write_text_atomic(tmp_path / "private.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "private.json").stat().st_mode & 0o777 == 0o600


@pytest.mark.usefixtures("umask")
def test_a_secret_is_written_for_its_owner_alone_replacing_a_readable_one(tmp_path: Path) -> None:
    path = tmp_path / "line.key"
    write_bytes_atomic(path, b"old")
    write_bytes_atomic(path, b"secret", mode=0o600)
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.read_bytes() == b"secret"


def test_the_write_probe_makes_the_folder_and_leaves_nothing(tmp_path: Path) -> None:
    folder = tmp_path / "a" / "b"
    probe_writable(folder)
    assert folder.is_dir()
    assert list(folder.iterdir()) == []


def test_the_write_probe_fails_where_no_folder_can_be(tmp_path: Path) -> None:
    (tmp_path / "file").write_bytes(b"")  # a file where the folder's parent should be (root passes any mode)
    with pytest.raises(OSError):
        probe_writable(tmp_path / "file" / "folder")
