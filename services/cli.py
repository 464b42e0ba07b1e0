"""Line-server commands: ``linecal router``, ``linecal solver``, ``linecal results``."""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from pathlib import Path
from typing import Any

from shared.client import add_client_file_option, with_client_file
from shared.signals import stop_on_signals

log = logging.getLogger("linecal")


def register(sub: Any) -> None:
    r = sub.add_parser("router", help="the line's Zenoh router (zenohd can take its place)",
                       description="Run the line's Zenoh router until SIGINT or SIGTERM. Without --config or "
                                   "--listen it listens on tcp/0.0.0.0:7447 and writes nothing.")
    r.add_argument("--listen", action="append", metavar="ENDPOINT", help="default tcp/0.0.0.0:7447")
    r.add_argument("--config", type=Path, help="Zenoh configuration file (json5), as zenohd takes it")
    r.set_defaults(handler=_run_router)

    s = sub.add_parser("solver", help="the solver service: assembles datasets and fits every unit",
                       description="Run the solver service until SIGINT or SIGTERM. Without --config it runs with "
                                   "built-in defaults: line 'line', router tcp/127.0.0.1:7447, no spool (a record "
                                   "the results service does not take is not kept) and no default product; it "
                                   "writes nothing.")
    s.add_argument("--config", type=Path, help="solver configuration (TOML)")
    s.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint")
    add_client_file_option(s, "client-solver.json5; for --status also client-lookup.json5")
    s.add_argument("--line", help="line name")
    s.add_argument("--status", action="store_true",
                   help="print the counters of the running solver (runs, fits, batch sizes, rejects, latency)")
    s.add_argument("--state-dir", type=Path, metavar="DIR",
                   help="keep the spool of records waiting for the results service in DIR/solver-spool "
                        "(instead of the file's `spool`), e.g. to try deploy/solver.toml on any machine")
    s.set_defaults(handler=_run_solver)

    res = sub.add_parser("results", help="the results service, and look-ups of stored calibrations",
                         usage="linecal results {--config FILE | --out DIR | --state-dir DIR} [--connect ENDPOINT] "
                               "[--line LINE]\n       linecal results ACTION ...",
                         description="With an ACTION, look up stored calibrations. Without one, run the results "
                                     "service until SIGINT or SIGTERM; it needs --config, --out or --state-dir "
                                     "(where it files the results), so that a bare `linecal results` starts "
                                     "nothing.")
    acts = res.add_subparsers(dest="action", metavar="ACTION")
    res.add_argument("--config", type=Path, help="results configuration (TOML)")
    res.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint")
    add_client_file_option(res, "client-results.json5")
    res.add_argument("--line", help="line name")
    res.add_argument("--out", type=Path, help="results directory")
    res.add_argument("--state-dir", type=Path, metavar="DIR",
                     help="write the results under DIR/results (instead of the file's `out`), e.g. to try "
                          "deploy/results.toml on any machine")
    res.set_defaults(handler=_run_results, action=None, usage=res.format_usage())
    ls = acts.add_parser("list", help="stored calibrations (from the results directory, or every line's from the "
                                      "plant's record database)")
    _look_up_options(ls)
    ls.add_argument("--serial", help="only this unit")
    ls.set_defaults(handler=_results_list)
    sh = acts.add_parser("show", help="the latest calibration of a unit")
    sh.add_argument("serial")
    _look_up_options(sh, line=False)
    sh.add_argument("--connect", action="append", metavar="ENDPOINT", help="ask the results service over the bus")
    add_client_file_option(sh, "client-lookup.json5, with --line")
    sh.add_argument("--line", help="the line to ask (default: every line on the bus; a secure line's router answers "
                                   "only queries that name its line); with a database, only units tested on it")
    sh.add_argument("--json", action="store_true", help="the record as JSON")
    sh.add_argument("--at", metavar="DATE", type=_parse_at,
                    help="the calibration in force at DATE (ISO 8601, UTC unless an offset is given; a date alone "
                         "is the end of that day): the latest whose run ended at or before it (with --out)")
    sh.set_defaults(handler=_results_show)
    hi = acts.add_parser("history", help="every run of a unit: date, station, verdict and failed checks")
    hi.add_argument("serial")
    _look_up_options(hi)
    hi.set_defaults(handler=_results_history)
    ex = acts.add_parser("export", help="a unit's calibration for firmware: JSON, a C header or CSV")
    ex.add_argument("serial")
    _look_up_options(ex)
    ex.add_argument("--format", choices=("json", "c-header", "csv"), default="json",
                    help="json (compact, 3x3 gains), c-header (a struct per sensor, floats) or csv (a row per "
                         "sensor axis); default json")
    ex.add_argument("--to", type=Path, metavar="PATH",
                    help="write the export here: a directory gets SERIAL.json, SERIAL.h or SERIAL.csv (default: "
                         "stdout)")
    ex.add_argument("--at", metavar="DATE", type=_parse_at, help="the calibration in force at DATE (as for show)")
    ex.add_argument("--allow-fail", action="store_true",
                    help="export the calibration of a unit that did not pass (FAIL or ERROR)")
    ex.set_defaults(handler=_results_export)
    rp = acts.add_parser("report", help="a unit's one-page HTML summary, its report.html (plots, checks, gains and "
                                              "biases)")
    rp.add_argument("serial")
    _look_up_options(rp)
    rp.add_argument("--run", metavar="RUN_ID", help="this run (default: the latest)")
    rp.add_argument("--at", metavar="DATE", type=_parse_at, help="the calibration in force at DATE (as for show)")
    rp.add_argument("--to", type=Path, metavar="PATH",
                    help="write the page here: a file, or a directory that gets SERIAL-RUN.html (default: "
                         "SERIAL-RUN.html in the current directory); the plots are embedded, so the page stands "
                         "alone")
    rp.set_defaults(handler=_results_page)
    ve = acts.add_parser("verify", help="check every record's signature, every stored file against the sha256 "
                                        "kept when it was filed, and the index's hash chain",
                         description="Exit 0 when every record is signed by the line's key and every file and index "
                                     "row is as filed; exit 1 naming each record that is not (its unit, run and "
                                     "what is wrong).")
    ve.add_argument("--config", type=Path, help="the results service's file (results.toml): its `out` and "
                                                "`record_public_key_file`")
    ve.add_argument("--out", type=Path, help="the results directory (default: the file's `out`)")
    ve.add_argument("--database", metavar="URL", help="the record database its line files into (default: the file's "
                                                      "`database`; none: the directory's index.sqlite)")
    ve.add_argument("--line", help="the line whose rows to check in the database (default: the file's `line`)")
    ve.add_argument("--public-key", type=Path, metavar="FILE",
                    help="the line's public record key, record-signing.pub from `linecal deploy certs` (default: "
                         "the file's `record_public_key_file`)")
    ve.add_argument("--allow-unsigned", action="store_true",
                    help="pass records that carry no signature (their solver had no signing key, or they were filed "
                         "before records were signed); they are still counted")
    ve.add_argument("--head", type=_parse_head, metavar="SEQ:HASH",
                    help="also check that index row SEQ still has HASH (a head an earlier verify printed, kept "
                         "elsewhere): rows cut off the end or rewritten since are found too")
    ve.set_defaults(handler=_results_verify)
    mi = acts.add_parser("migrate", help="chain the rows of an index written before they were chained (the results "
                                         "service does it when it starts)")
    mi.add_argument("--out", type=Path, help="the results directory (the service's `out`)")
    mi.add_argument("--database", metavar="URL", help="the record database: apply the migrations it lacks")
    mi.set_defaults(handler=_results_migrate)


def _look_up_options(p: argparse.ArgumentParser, line: bool = True) -> None:
    """Where a look-up reads: one results directory, the plant database, or what a results service's file names."""
    p.add_argument("--out", type=Path, help="the results directory (the service's `out`): its index.sqlite")
    p.add_argument("--database", metavar="URL",
                   help="the plant's record database (postgresql://USER@HOST:PORT/DBNAME): every line's records")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="a results service's file (results.toml): its `database`, or else its `out`")
    if line:
        p.add_argument("--line", help="only units tested on this line")


def _where(args: argparse.Namespace) -> Any:
    """The ``Where`` of a look-up's options."""
    from services.results.lookup import Where
    from services.results.service import ResultsConfig
    from shared.fileconfig import load_toml

    cfg = load_toml(args.config, ResultsConfig, ("out",)) if getattr(args, "config", None) else None
    database = args.database or (cfg.database if cfg is not None else None)
    out = args.out or (cfg.out if cfg is not None else None)
    return Where(out, database, getattr(args, "line", None))


def _run_router(args: argparse.Namespace) -> int:
    import zenoh

    from shared.bus import BusConfig, no_shared_memory, open_session
    from shared.errors import BusError, ConfigError

    if args.config is not None:
        try:
            conf = zenoh.Config.from_file(str(args.config))
            no_shared_memory(conf)  # as every session linecal opens
            if args.listen:
                conf.insert_json5("listen/endpoints", json.dumps(args.listen))
            session = zenoh.open(conf)
        except (zenoh.ZError, OSError) as exc:
            raise (ConfigError if isinstance(exc, OSError) else BusError)(
                f"cannot start the router from {args.config}: {one_line(str(exc))}") from exc
    else:
        session = open_session(BusConfig(mode="router", listen=args.listen or ["tcp/0.0.0.0:7447"]))
    log.info("router ready (zid %s), listening on %s", session.zid(), ", ".join(args.listen or ["config"]))
    try:
        stop_on_signals().wait()
    finally:
        session.close()
    return 0


def one_line(text: str) -> str:
    """A library's multi-line message (Zenoh's json5 errors draw a caret under the line) on one line, without
    the library's own source paths."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.replace("|", " ").split())


def _bus_override(cfg: Any, args: argparse.Namespace) -> Any:
    update: dict[str, Any] = {}
    bus = with_client_file(cfg.bus, args.connect, args.zenoh_config, keeps_connect=args.config is not None)
    if bus is not cfg.bus:
        update["bus"] = bus
    if getattr(args, "line", None):
        update["line"] = args.line
    if getattr(args, "out", None):
        update["out"] = args.out
    return cfg.model_copy(update=update) if update else cfg


def _serve(cfg: Any, make: Any, who: str) -> int:
    """Run a service on its own session until SIGINT or SIGTERM."""
    from shared.bus import open_session_unless, watch_bus

    stop = stop_on_signals()
    log.info("%s connecting to the bus (%s)", who, ", ".join(cfg.bus.connect) or "its Zenoh file's endpoints")
    session = open_session_unless(cfg.bus, stop)
    if session is None:  # stopped while it waited for the router
        log.info("%s stopped before it reached the bus", who)
        return 0
    try:
        watch = watch_bus(session, who)
        service = make(session, cfg)
    except BaseException:
        session.close()
        raise
    on_fatal = getattr(service, "on_fatal", None)
    if on_fatal is not None:  # an error the service cannot recover from ends the process, non-zero
        on_fatal(stop.set)
    try:
        stop.wait()
    finally:
        service.close()
        del watch
        session.close()
    reason = getattr(service, "fatal_reason", "")
    if reason:
        log.error("%s stopped: %s; exiting with code 1 so that it is started afresh", who, reason)
        return 1
    return 0


def _run_solver(args: argparse.Namespace) -> int:
    from services.solver.service import SolverConfig, SolverService
    from services.solver.status import solver_status
    from shared.fileconfig import load_toml

    cfg = SolverConfig() if args.config is None else load_toml(args.config, SolverConfig,
                                                                 ("spool", "product_file", "signing_key_file"))
    cfg = _bus_override(cfg, args)
    if args.state_dir is not None:
        cfg = cfg.model_copy(update={"spool": args.state_dir / "solver-spool"})
    if args.status:
        for answer in solver_status(cfg.bus, cfg.line):
            print(json.dumps(answer, indent=2))
        return 0
    return _serve(cfg, SolverService, "solver")


def _run_results(args: argparse.Namespace) -> int:
    from services.results.service import ResultsConfig, ResultsService
    from services.results.store import ResultStore
    from shared.fileconfig import load_toml

    if args.config is None and args.out is None and args.state_dir is None:
        sys.stderr.write(args.usage)
        print("linecal results: give an ACTION (list, show, history, export, report, verify, migrate), or --config "
              "FILE (or --out DIR) to run the results service", file=sys.stderr)
        return 2
    cfg = load_toml(args.config, ResultsConfig, ("out", "record_public_key_file"),
                    {"mes": ("outbox_dir", "dead_letter_dir")}) if args.config else ResultsConfig()
    if args.state_dir is not None:
        cfg = cfg.model_copy(update={"out": args.state_dir / "results"})
    cfg = _bus_override(cfg, args)
    # before the bus: a directory that cannot be written is one line and exit 2, not a service that never files
    ResultStore(cfg.out, database=cfg.database, line=cfg.line).close()
    return _serve(cfg, ResultsService, "results service")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(c) for c in col) for col in zip(header, *rows, strict=True)]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in (header, *rows)]


def _results_list(args: argparse.Namespace) -> int:
    from shared.serials import check_serial

    if args.serial is not None:
        check_serial(args.serial, "--serial")
    where = _where(args)
    with where.open() as index:
        rows = index.list(args.serial, where.line)
    if rows:
        # from the plant database, each unit's folder in full: the lines' results directories differ
        folder = (lambda r: r.path) if where.database is None else (lambda r: str(Path(r.out) / r.path))
        lines = _table(["unit", "verdict", "station", "line", "ended", "run", "path"],
                       [[r.unit_serial, r.verdict, r.station, r.line, r.ended_at, r.run_id, folder(r)] for r in rows])
        print("\n".join(lines))
    print(f"{len(rows)} calibration(s) in {where}" + (f" for unit {args.serial}" if args.serial else ""))
    return 0


def _parse_head(text: str) -> tuple[int, str]:
    seq, _, digest = text.partition(":")
    if not (seq.isdigit() and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a head; expected SEQ:HASH as `linecal results verify` "
                                         "prints it, e.g. 41:3f5a...(64 hex digits)")
    return int(seq), digest


def _results_verify(args: argparse.Namespace) -> int:
    """One line per problem, naming its unit and run; exit 1 if any, else a summary and exit 0."""
    from services.results.integrity import check
    from services.results.service import ResultsConfig
    from services.results.store import ResultStore
    from shared.errors import ConfigError
    from shared.fileconfig import load_toml
    from shared.signing import key_id, load_public_key

    cfg = load_toml(args.config, ResultsConfig, ("out", "record_public_key_file")) if args.config else None
    out = args.out or (cfg.out if cfg is not None else None)
    if out is None:
        raise ConfigError("say which results directory to verify: --out DIR, or --config results.toml")
    key_file = args.public_key or (cfg.record_public_key_file if cfg is not None else None)
    if key_file is None and not args.allow_unsigned:
        raise ConfigError("give the line's public record key to check the signatures: --public-key FILE (the "
                          "record-signing.pub `linecal deploy certs` wrote), or `record_public_key_file` in "
                          "results.toml with --config; --allow-unsigned checks a line without keys")
    key = load_public_key(key_file) if key_file is not None else None
    database = args.database or (cfg.database if cfg is not None else None)
    line = args.line or (cfg.line if cfg is not None else None)
    if database is not None and line is None:
        raise ConfigError("say whose rows of the database to verify: --line LINE (the results service's `line`), or "
                          "--config results.toml")
    with ResultStore(out, create=False, database=database, line=line) as store:
        rows, kept = store.snapshot()
    verdict = check(store.out, rows, kept, key, args.head)
    bad = verdict.bad(args.allow_unsigned)
    for f in bad:
        print(f.line())
    if bad:
        units = {(f.serial, f.run_id) for f in bad if f.serial}
        print(f"{len(units)} record(s) of {verdict.records} in {store.out} are not as filed and signed "
              f"({len(bad)} problem(s)); see `linecal results verify` in deploy/README.md for what to do",
              file=sys.stderr)
        return 1
    signed = f"{verdict.signed} signed by key {key_id(key)}" if key is not None else "none signed"
    unsigned = f", {verdict.unsigned} unsigned (allowed)" if verdict.unsigned else ""
    print(f"all {verdict.records} record(s) in {store.out} are as filed ({signed}{unsigned}); the index chain "
          f"holds, head {verdict.head_seq}:{verdict.head_hash} (keep it elsewhere and give it to a later `verify "
          "--head` to see rows cut off)")
    return 0


def _results_migrate(args: argparse.Namespace) -> int:
    from services.results.database import redacted
    from services.results.index import INDEX_VERSION
    from services.results.reader import RecordIndex
    from shared.errors import ConfigError

    if args.database is not None:
        from services.results.postgres.schema import SCHEMA_VERSION

        with RecordIndex(None, args.database, migrate=True) as index:
            rows = len(index.list())
        print(f"the record database {redacted(args.database)} is at schema version {SCHEMA_VERSION}: {rows} row(s) "
              "of every line")
        return 0
    if args.out is None:
        raise ConfigError("say what to migrate: --out DIR (a results directory's index.sqlite) or --database URL")
    with RecordIndex(args.out, writer=False, migrate=True) as index:
        rows = len(index.list())
    print(f"the index of {args.out.resolve()} is format {INDEX_VERSION} (rows chained): {rows} row(s)")
    return 0


def _results_show(args: argparse.Namespace) -> int:
    from services.results.lookup import find_record
    from services.results.record_text import record_lines
    from services.results.remote import fetch_latest
    from shared.bus import BusConfig
    from shared.errors import ConfigError, DataError
    from shared.records import CalibrationRecord
    from shared.serials import check_serial

    check_serial(args.serial, "serial")
    record: CalibrationRecord | None
    path = ""
    if args.connect or args.zenoh_config is not None:
        if args.at is not None:
            raise ConfigError("--at looks in the results directory: give --out DIR instead of --connect or "
                              "--zenoh-config (the results service answers the latest calibration only)")
        bus = with_client_file(BusConfig(), args.connect, args.zenoh_config, keeps_connect=False)
        record, path = fetch_latest(args.serial, bus, args.line)
    elif args.out or args.database or args.config:
        found_path = find_record(_where(args), args.serial, args.at)
        record, path = found_path[0], str(found_path[1])
    else:
        raise ConfigError("say where to look: --out DIR (the results directory), --database URL or --config FILE "
                          "(the plant's record database), --connect ENDPOINT or --zenoh-config FILE (on a secure line "
                          "client-lookup.json5, with --line)")
    if record is None:
        raise DataError(f"no calibration of unit {args.serial!r} is stored in {args.out}")
    if args.at is not None:
        print(f"in force at {args.at.isoformat()}: the latest calibration that ended at or before it",
              file=sys.stderr)
    if args.json:
        print(record.model_dump_json(indent=2))
        return 0
    for text in record_lines(record, path):
        print(text)
    return 0


def _parse_at(text: str) -> Any:
    """``--at``: an ISO 8601 time (UTC unless it has an offset), or a date alone, meaning the end of that day
    (a calibration made that day is in force on it)."""
    from datetime import UTC, date, datetime, time

    try:
        if len(text) == 10:
            return datetime.combine(date.fromisoformat(text), time.max, tzinfo=UTC)
        t = datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a date or time: expected ISO 8601, e.g. 2026-03-01 or "
                                         "2026-03-01T14:30:00+01:00") from None
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def _results_history(args: argparse.Namespace) -> int:
    from shared.errors import DataError
    from shared.serials import check_serial

    check_serial(args.serial, "serial")
    where = _where(args)
    with where.open() as index:
        entries = index.history(args.serial, where.line)
    if not entries:
        raise DataError(f"no calibration of unit {args.serial!r} is stored in {where}; `linecal results list "
                        f"{where.options()}` lists the units there")
    lines = where.database is not None  # the plant database holds every line's runs: say which each was on
    rows = [[e.row.ended_at, *([e.row.line] if lines else []), e.row.station, e.row.verdict, e.row.run_id,
             f"unreadable: {e.problem}" if e.problem else (", ".join(e.failed_checks) or "-")] for e in entries]
    header = ["ended", *(["line"] if lines else []), "station", "verdict", "run", "failed checks"]
    print("\n".join(_table(header, rows)))
    print(f"{len(entries)} run(s) of unit {args.serial} in {where}; the last is in force now")
    return 0


def _results_export(args: argparse.Namespace) -> int:
    from services.results.export import ExportFormat, export, export_name
    from services.results.lookup import find_record
    from shared.calibration import check_usable
    from shared.serials import check_serial
    from shared.version import __version__

    check_serial(args.serial, "serial")
    record, path = find_record(_where(args), args.serial, args.at)
    check_usable(record, args.allow_fail)
    fmt = ExportFormat(args.format)
    text = export(record, fmt, __version__)
    if args.to is None:
        sys.stdout.write(text)
        return 0
    dest = _write_file(args.to, export_name(record, fmt), text)
    print(f"exported unit {record.unit_serial}, run {record.run_id} ({record.verdict.value}, ended "
          f"{record.ended_at}) from {path} as {fmt.value} to {dest}")
    return 0


def _write_file(to: Path, name: str, text: str) -> Path:
    """Write ``text`` whole (atomically) to ``to``, or to ``to/name`` when ``to`` is a folder; the path."""
    from shared.atomic import write_text_atomic
    from shared.errors import DataError

    dest = to / name if to.is_dir() else to
    try:
        write_text_atomic(dest, text)
    except OSError as exc:
        raise DataError(f"cannot write {dest}: {exc.strerror}") from exc
    return dest


def _results_page(args: argparse.Namespace) -> int:
    from services.results.lookup import find_record
    from services.results.unit_folder import UnitFolder
    from shared.serials import check_serial

    check_serial(args.serial, "serial")
    record, path = find_record(_where(args), args.serial, args.at, args.run)
    html = UnitFolder(path.parent).page(embed=True)
    dest = _write_file(args.to or Path(), f"{record.unit_serial}-{record.run_id}.html", html)
    print(f"report of unit {record.unit_serial}, run {record.run_id} ({record.verdict.value}) written to "
          f"{dest.absolute()}")
    return 0
