"""``linecal audit``: the audit trail (logins, station commands, exports, account changes), filtered, and
``linecal audit verify``, which walks its hash chain."""

from __future__ import annotations

import argparse
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.errors import ConfigError

#: Exit code of ``verify`` when the chain is broken.
EXIT_BROKEN = 1


def _where(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--out", type=Path, metavar="DIR", help="the results directory, whose audit.sqlite is read")
    g.add_argument("--file", type=Path, metavar="FILE", help="the audit file itself")
    g.add_argument("--config", type=Path, metavar="FILE",
                   help="the console's file (console.toml): its audit_file, or audit.sqlite of its results_dir, or its "
                        "line's trail in the plant database its `database` names")


def register(sub: Any) -> None:
    a = sub.add_parser("audit", help="who did what on the line: logins, commands, exports, account changes",
                       description="List the audit trail, oldest first (with filters), or check its hash chain "
                                   "(`linecal audit verify`). Give where it is with --out, --file or --config.")
    _where(a)
    a.add_argument("--user", help="only this user's rows")
    a.add_argument("--action", help="only this action: login, logout, start, abort, home, jog, export, user.add, "
                                    "user.passwd, user.remove")
    a.add_argument("--since", type=_parse_since, metavar="DATE",
                   help="rows at or after DATE (ISO 8601, e.g. 2026-03-01 or 2026-03-01T08:00; UTC unless it has "
                        "an offset)")
    a.add_argument("--limit", type=int, metavar="N", help="only the newest N rows")
    acts = a.add_subparsers(dest="audit_action", metavar="ACTION")
    v = acts.add_parser("verify", help="walk the hash chain: every row follows from the one before it")
    _where(v)
    v.add_argument("--head", type=_parse_head, metavar="SEQ:HASH",
                   help="also check that row SEQ still has HASH (a head printed by an earlier verify and kept "
                        "elsewhere): rows cut off or rewritten since are found too")
    v.set_defaults(handler=_run_verify)
    a.set_defaults(handler=_run_list)


def _parse_since(text: str) -> datetime:
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date; expected ISO 8601, e.g. 2026-03-01 or "
                                         "2026-03-01T08:00") from None
    return when if when.tzinfo is not None else when.replace(tzinfo=UTC)


def _parse_head(text: str) -> tuple[int, str]:
    seq, _, digest = text.partition(":")
    if not (seq.isdigit() and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a head; expected SEQ:HASH as `linecal audit verify` "
                                         "prints it, e.g. 41:3f5a...(64 hex digits)")
    return int(seq), digest


def _trail(args: argparse.Namespace) -> Any:
    """The trail the options name, opened to read: a file, or the console's (its file, or its line's in the plant
    database when console.toml names one)."""
    from services.results.audit import AUDIT_FILE, AuditTrail

    if args.file is not None:
        return AuditTrail(Path(args.file), create=False)
    if args.out is not None:
        return AuditTrail(Path(args.out) / AUDIT_FILE, create=False)
    if args.config is not None:
        from linecal.console.config import load_console

        return load_console(args.config).audit_trail(create=False)
    raise ConfigError("say where the audit trail is: --out RESULTS_DIR (its audit.sqlite), --file FILE or "
                      "--config console.toml (its audit_file, or its line's trail in its `database`)")


def _run_list(args: argparse.Namespace) -> int:
    from services.results.audit import ACTIONS
    from shared.logtext import printable

    if args.action is not None and args.action not in ACTIONS:
        raise ConfigError(f"--action {args.action!r} is not an audited action; expected one of {', '.join(ACTIONS)}")
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit {args.limit}: give a positive number of rows")
    with _trail(args) as trail:
        rows = trail.entries(user=args.user, action=args.action, since=args.since, limit=args.limit)
    print("seq\tat\tuser\trole\tsource\taction\ttarget\toutcome\tdetail")
    for r in rows:
        print("\t".join([str(r.seq), r.at, *(printable(x, 200) for x in (r.user, r.role, r.source, r.action,
                                                                          r.target, r.outcome, r.detail))]))
    return 0


def _run_verify(args: argparse.Namespace) -> int:
    with _trail(args) as trail:
        path = trail.where
        check = trail.verify()
        row = trail.row(args.head[0]) if check.ok and args.head is not None else None
    if check.ok and args.head is not None:
        seq, digest = args.head
        if row is None or row.hash != digest:
            what = "is gone (rows were cut off)" if row is None else "has another hash (rewritten)"
            print(f"audit trail {path}: the chain holds, but row {seq} of the head kept {what}; the trail now ends "
                  f"at row {check.head_seq}")
            return EXIT_BROKEN
    if not check.ok:
        print(f"audit trail {path}: the chain is broken at row {check.broken_at}: {check.reason}; rows 1-"
              f"{check.head_seq} hold (the last of them has hash {check.head_hash})")
        return EXIT_BROKEN
    print(f"audit trail {path}: {check.rows} rows, the chain holds; head {check.head_seq}:{check.head_hash} "
          "(keep it elsewhere and give it to a later `verify --head` to see rows cut off or rewritten)")
    return 0
