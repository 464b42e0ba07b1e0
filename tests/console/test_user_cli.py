"""``linecal console user add|passwd|remove|list``: accounts hashed with argon2id in a private file beside the
console's file, weak passwords refused, every change in the audit trail with who made it."""

from __future__ import annotations

import io
import os
from pathlib import Path

import pytest
from argon2 import PasswordHasher

from linecal.cli import main
from linecal.console.users import Accounts, read_accounts
from services.results.audit import AuditTrail
from shared.errors import ConfigError


@pytest.fixture
def config(tmp_path: Path) -> Path:
    (tmp_path / "results").mkdir()
    path = tmp_path / "console.toml"
    path.write_text('line = "l"\nresults_dir = "results"\n[bus]\nconnect = ["tcp/127.0.0.1:1"]\n')
    return path


def _user(config: Path, monkeypatch: pytest.MonkeyPatch, *argv: str, password: str = "") -> int:
    monkeypatch.setattr("sys.stdin", io.StringIO(password + "\n"))
    return main(["console", "user", *argv, "--config", str(config)]
                + (["--password-stdin"] if argv[0] in ("add", "passwd") else []))


def test_accounts_are_added_changed_and_removed_hashed_in_a_private_file(
        config: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    users = config.parent / "console-users.json"
    assert _user(config, monkeypatch, "add", "alice", "--role", "operator", password="four unrelated words") == 0
    assert "added alice (operator)" in capsys.readouterr().out
    assert _user(config, monkeypatch, "add", "bob", "--role", "engineer", password="gimbal tilts at dawn 9") == 0
    assert os.stat(users).st_mode & 0o777 == 0o600
    text = users.read_text()
    assert "four unrelated words" not in text and "$argon2id$" in text  # a hash, never the password
    accounts = read_accounts(users)
    assert {n: a.role.value for n, a in accounts.items()} == {"alice": "operator", "bob": "engineer"}
    on_file = Accounts.load(users)
    assert on_file.verify("alice", "four unrelated words") is not None
    assert on_file.verify("alice", "four unrelated word") is None and on_file.verify("carol", "x" * 12) is None
    assert _user(config, monkeypatch, "passwd", "alice", password="new words for alice?") == 2  # her name in it
    assert "contains the user name" in capsys.readouterr().err
    assert _user(config, monkeypatch, "passwd", "alice", password="another four words") == 0
    assert Accounts.load(users).verify("alice", "another four words") is not None
    assert _user(config, monkeypatch, "add", "alice", "--role", "viewer", password="whatever it is 12") == 2
    assert "already has an account" in capsys.readouterr().err
    assert _user(config, monkeypatch, "remove", "bob") == 0
    assert _user(config, monkeypatch, "remove", "bob") == 2 and "has no account" in capsys.readouterr().err
    capsys.readouterr()
    assert _user(config, monkeypatch, "list") == 0
    assert capsys.readouterr().out.startswith("alice\toperator\tpassword set ")
    with AuditTrail(config.parent / "results" / "audit.sqlite") as trail:
        rows = trail.entries()
        assert [(r.action, r.target, r.outcome, r.source) for r in rows] == [
            ("user.add", "alice", "ok", "cli"), ("user.add", "bob", "ok", "cli"), ("user.passwd", "alice", "ok", "cli"),
            ("user.remove", "bob", "ok", "cli")]
        assert rows[0].detail == "role operator" and rows[0].user  # the login name of whoever ran it
        assert trail.verify().ok


@pytest.mark.parametrize("password", ["password", "password1234", "Passw0rd!!!!", "short-1", "aaaaaaaaaaaaaaa",
                                      "linecal-linecal", "QWERTYUIOP12"])
def test_weak_passwords_are_refused(config: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str], password: str) -> None:
    assert _user(config, monkeypatch, "add", "carol", "--role", "viewer", password=password) == 2
    err = capsys.readouterr().err
    assert "at least 12" in err or "first an attacker tries" in err, err
    assert not (config.parent / "console-users.json").exists()


def test_a_users_file_others_may_read_is_refused_saying_how_to_fix_it(
        config: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    users = config.parent / "console-users.json"
    assert _user(config, monkeypatch, "add", "alice", "--role", "operator", password="four unrelated words") == 0
    for mode in (0o644, 0o640, 0o604):
        users.chmod(mode)
        with pytest.raises(ConfigError, match=rf"is mode 0{mode:o}: others than its owner .*chmod 600 {users}"):
            Accounts.load(users)
        assert _user(config, monkeypatch, "add", "bob", "--role", "viewer", password="gimbal tilts at dawn 9") == 2
        assert "chmod 600" in capsys.readouterr().err
    users.chmod(0o600)
    assert Accounts.load(users, PasswordHasher()).names() == ["alice"]


def test_bad_names_and_a_missing_trail_folder_change_nothing(config: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert _user(config, monkeypatch, "add", "al ice", "--role", "viewer", password="four unrelated words") == 2
    assert "is not a user name" in capsys.readouterr().err
    (config.parent / "results").rmdir()  # no results directory yet: the change could not be audited
    assert _user(config, monkeypatch, "add", "alice", "--role", "viewer", password="four unrelated words") == 2
    assert "start the results service first" in capsys.readouterr().err
    assert not (config.parent / "console-users.json").exists()
