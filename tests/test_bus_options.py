"""Every command that joins the bus takes the client file it joins with the same way, ``--zenoh-config FILE``
(beside ``--connect``): the commands are found by walking ``linecal``'s parser, and each one given a file that
does not exist says so (exit 2) before any session is opened."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import pytest

from linecal.cli import build_parser, main
from shared.client import CLIENT_FILE_OPTION

DEPLOY = Path(__file__).parents[1] / "deploy"
#: The commands that open a session on the line's router, with what each needs besides the client file.
BUS_COMMANDS: dict[tuple[str, ...], list[list[str]]] = {
    ("station",): [["--config", str(DEPLOY / "station-sim.toml"), "--runs", "1"]],
    ("command",): [["--line", "line-a", "--station", "gimbal-01", *action] for action in
                   (["start", "0=IMU-0042"], ["abort"], ["home"], ["jog", "--pan", "10"])],
    ("solver",): [[], ["--status", "--line", "line-a"], ["--config", str(DEPLOY / "solver.toml"), "--status"]],
    ("results",): [["--out", "{tmp}"], ["--config", str(DEPLOY / "results.toml"), "--state-dir", "{tmp}"]],
    ("results", "show"): [["U1", "--line", "line-a"]],
    ("console",): [["--config", str(DEPLOY / "console.toml"), "--host", "127.0.0.1", "--no-auth"]],
}


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[
        tuple[tuple[str, ...], argparse.ArgumentParser]]:
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {opt for action in parser._actions for opt in action.option_strings}


def test_every_command_on_the_bus_takes_a_client_file() -> None:
    commands = dict(_commands(build_parser()))
    on_the_bus = {path for path, p in commands.items() if "--connect" in _options(p)}
    assert on_the_bus == set(BUS_COMMANDS)  # a new command on the bus is listed here, and so checked below
    with_file = {path for path, p in commands.items() if CLIENT_FILE_OPTION in _options(p)}
    assert with_file == on_the_bus
    # the gimbal's commands speak to its Maestro, the router listens, the demo runs its own line: none joins a bus
    assert not {("gimbal", "move"), ("gimbal", "status"), ("router",), ("demo",)} & on_the_bus


@pytest.mark.parametrize("path", sorted(BUS_COMMANDS), ids=" ".join)
def test_a_client_file_that_is_not_there_is_named_before_the_bus(path: tuple[str, ...], tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("zenoh.open", lambda *_: pytest.fail(f"linecal {' '.join(path)} opened a session"))
    missing = tmp_path / "client-nobody.json5"
    for rest in BUS_COMMANDS[path]:
        args = [a.replace("{tmp}", str(tmp_path / "state")) for a in rest]
        # options of the command itself come before a sub-action (start, abort...) and a positional's place
        at = 1 if path == ("results", "show") else 0
        argv = [*path, *args[:at], CLIENT_FILE_OPTION, str(missing), *args[at:]]
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert f"{CLIENT_FILE_OPTION} {missing}: no such file" in err and "linecal deploy certs" in err, (argv, err)
