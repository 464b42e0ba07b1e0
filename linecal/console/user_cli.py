"""``linecal console user add|passwd|remove|list NAME``: the console's accounts, in the users file beside its
configuration (mode 0600), each change written to the audit trail with who made it (the login name)."""

from __future__ import annotations

import argparse
import getpass
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from linecal.console.config import ConsoleConfig

ROLES = ("viewer", "operator", "engineer")


def register(acts: Any) -> None:
    u = acts.add_parser("user", help="the console's accounts: add, passwd, remove, list",
                        description="Accounts of the console, one per person: a viewer looks, an operator also starts "
                                    "and aborts batches, an engineer also homes and jogs gimbals and reads the audit "
                                    "trail. Run it as the console's user (sudo -u linecal ...): the users file is "
                                    "that user's, mode 0600.")
    uacts = u.add_subparsers(dest="user_action", required=True, metavar="ACTION")

    def action(name: str, text: str, needs_name: bool = True) -> argparse.ArgumentParser:
        p: argparse.ArgumentParser = uacts.add_parser(name, help=text)
        if needs_name:
            p.add_argument("name", help="the user name, e.g. alice (letters, digits, . _ @ -)")
        p.add_argument("--config", dest="user_config", type=Path, metavar="FILE",
                       help="the console's file (its users_file and audit trail), e.g. /etc/linecal/console.toml")
        return p

    add = action("add", "add an account (asks for its password)")
    add.add_argument("--role", required=True, choices=ROLES, help="what the account may do")
    add.set_defaults(handler=_add)
    pw = action("passwd", "give an account a new password (its sessions end)")
    pw.set_defaults(handler=_passwd)
    rm = action("remove", "remove an account (its sessions end at their next request)")
    rm.set_defaults(handler=_remove)
    ls = action("list", "the accounts and their roles", needs_name=False)
    ls.set_defaults(handler=_list)
    for p in (add, pw):
        p.add_argument("--password-stdin", action="store_true",
                       help="read the password from the first line of standard input (for scripts) instead of "
                            "asking twice on the terminal")


def _config(args: argparse.Namespace) -> ConsoleConfig:
    from linecal.console.config import load_console
    from shared.errors import ConfigError

    path = args.user_config or args.config
    if path is None:
        raise ConfigError("give the console's file: linecal console user ... --config /etc/linecal/console.toml")
    cfg = load_console(path)
    if cfg.users_file is None:
        raise ConfigError(f"{path} names no users_file")
    return cfg


def _password(args: argparse.Namespace, name: str) -> str:
    from linecal.console.users import check_password
    from shared.errors import ConfigError

    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        if not sys.stdin.isatty():
            raise ConfigError("no terminal to ask the password on; give it on standard input with --password-stdin")
        password = getpass.getpass(f"password for {name}: ")
        check_password(name, password)
        if getpass.getpass(f"password for {name} again: ") != password:
            raise ConfigError("the two passwords differ; nothing was changed")
    check_password(name, password)
    return password


def _who() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "unknown"


def _change(args: argparse.Namespace, action: str, name: str) -> int:
    """Open the audit trail first (a change it cannot record is not made), change the file, record it."""
    from argon2 import PasswordHasher

    from linecal.console.users import Role, check_name, new_account, read_accounts, write_accounts
    from shared.errors import ConfigError

    cfg = _config(args)
    path = cfg.users_file
    assert path is not None
    check_name(name)
    with cfg.audit_trail() as trail:
        accounts = read_accounts(path) if path.exists() or action != "user.add" else {}
        before = accounts.get(name)
        if action == "user.add":
            if before is not None:
                raise ConfigError(f"{name} already has an account ({before.role.value}); give it a new password "
                                  f"with `linecal console user passwd {name}`, or remove it first")
            accounts[name] = new_account(name, Role(args.role), _password(args, name), PasswordHasher())
            detail = f"role {args.role}"
        elif before is None:
            raise ConfigError(f"{name} has no account in {path}; `linecal console user list` shows who has one")
        elif action == "user.passwd":
            accounts[name] = new_account(name, before.role, _password(args, name), PasswordHasher())
            detail = f"role {before.role.value}"
        else:
            del accounts[name]
            detail = f"was {before.role.value}"
        write_accounts(path, accounts)
        trail.append(user=_who(), role="", source="cli", action=action, target=name, outcome="ok", detail=detail)
    if action == "user.add":
        print(f"added {name} ({args.role}) to {path}")
    elif action == "user.passwd":
        print(f"new password for {name} in {path}; their sessions end")
    else:
        print(f"removed {name} from {path}; their sessions end")
    return 0


def _add(args: argparse.Namespace) -> int:
    return _change(args, "user.add", args.name)


def _passwd(args: argparse.Namespace) -> int:
    return _change(args, "user.passwd", args.name)


def _remove(args: argparse.Namespace) -> int:
    return _change(args, "user.remove", args.name)


def _list(args: argparse.Namespace) -> int:
    from linecal.console.users import read_accounts

    cfg = _config(args)
    assert cfg.users_file is not None
    for a in sorted(read_accounts(cfg.users_file).values(), key=lambda a: a.name):
        print(f"{a.name}\t{a.role.value}\tpassword set {a.changed_at}")
    return 0
