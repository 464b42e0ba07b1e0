"""``linecal deploy certs``: the line's CA, certificates, passwords, secure router and client files."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

DEFAULT_ROUTER_HOST = "linecal-server"


def register(sub: Any) -> None:
    d = sub.add_parser("deploy", help="make what a secure line needs (credentials, router and client files)")
    acts = d.add_subparsers(dest="deploy_action", required=True, metavar="ACTION")
    c = acts.add_parser(
        "certs", help="make the line's CA, a certificate and password per identity, the secure router file "
                      "and one client file per station and service")
    c.add_argument("--line", help="line name (the <line> of the bus keys), e.g. line-a")
    c.add_argument("--stations", help="the line's station ids, comma-separated, e.g. gimbal-01,gimbal-02")
    c.add_argument("--out", type=Path, required=True,
                   help="directory to write (must not hold a CA yet); with --add-station or --revoke, the directory "
                        "an earlier `deploy certs` wrote")
    change = c.add_mutually_exclusive_group()
    change.add_argument("--add-station", metavar="NAME",
                        help="add station NAME to the line in --out: its certificate, password, client file and "
                             "access rules; every other file stays as it was")
    change.add_argument("--revoke", metavar="NAME",
                        help="revoke station NAME of the line in --out: its password and access rules removed, its "
                             "certificate listed in revoked.crl, its client file deleted; every other file stays")
    c.add_argument("--host", default=None,
                   help=f"the name or IPv4 address clients connect to (default {DEFAULT_ROUTER_HOST}); the "
                        "router's certificate carries it besides localhost and 127.0.0.1")
    c.add_argument("--port", type=int, default=7447, help="router port (default 7447)")
    c.add_argument("--install-dir", type=Path, default=None,
                   help="where the router will read users.txt from, e.g. /etc/linecal/secure "
                        "(default: --out)")
    c.add_argument("--days", type=int, default=None, help="certificate validity in days (default 3650)")
    c.add_argument("--console-host", action="append", metavar="NAME",
                   help="a name or address operators open the console under; its HTTPS certificate carries each one "
                        "given (repeat it) besides localhost and 127.0.0.1 (default: --host)")
    c.set_defaults(handler=_run_certs)
    cc = acts.add_parser("console-cert", help="issue the console's HTTPS certificate again from the kept line CA "
                                              "(other host names, or before it expires)")
    cc.add_argument("--ca-dir", type=Path, required=True,
                    help="the directory `deploy certs --out` wrote, holding ca.pem and ca.key")
    cc.add_argument("--console-host", action="append", required=True, metavar="NAME",
                    help="a name or address operators open the console under (repeat it for several)")
    cc.add_argument("--out", type=Path, help="where to write console-https.pem and .key (default: --ca-dir)")
    cc.add_argument("--days", type=int, default=None, help="certificate validity in days (default 3650)")
    cc.set_defaults(handler=_run_console_cert)
    rk = acts.add_parser("record-key", help="make the line's record signing key pair in a set made before records "
                                            "were signed (deploy certs makes it with the rest)")
    rk.add_argument("--out", type=Path, required=True, help="the directory `deploy certs --out` wrote")
    rk.set_defaults(handler=_run_record_key)


def _run_certs(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError
    from shared.security import DEFAULT_VALID_DAYS, make_line_security

    if args.add_station is not None or args.revoke is not None:
        return _change_line(args)
    if args.line is None or args.stations is None:
        raise ConfigError("a new line's credentials need --line and --stations (e.g. --line line-a --stations "
                          "gimbal-01,gimbal-02); to change an existing line give --add-station or --revoke")
    stations = [s.strip() for s in args.stations.split(",") if s.strip()]
    made = make_line_security(args.line, stations, args.out, router_host=args.host or DEFAULT_ROUTER_HOST,
                              install_dir=args.install_dir, port=args.port,
                              valid_days=args.days or DEFAULT_VALID_DAYS, console_hosts=args.console_host)
    print(f"router: {made.router_file} (with {made.dictionary_file.name}; both secret, 0600)")
    for name, path in made.client_files.items():
        print(f"client {name}: {path} (secret, 0600)")
    print(f"console HTTPS: {made.console_cert} and {made.console_key} (the key secret, 0600): the console's "
          "tls_cert_file and tls_key_file")
    print(f"record signing: {made.record_key} (secret, 0600: the solver's signing_key_file) and "
          f"{made.record_public_key} (the results' record_public_key_file, for `linecal results verify`)")
    print(f"CA certificate: {made.ca_file} (operators' browsers trust it); CA key: {made.out / 'ca.key'} (keep it "
          "off the line)")
    return 0


def _change_line(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError
    from shared.line_changes import add_station, revoke_station
    from shared.security import DEFAULT_VALID_DAYS

    given = [f"--{n.replace('_', '-')}" for n in ("line", "stations", "host", "install_dir", "console_host")
             if getattr(args, n) is not None] + (["--port"] if args.port != 7447 else [])
    if given:
        raise ConfigError(f"{', '.join(given)} cannot change an existing line (they are its set's, in --out): give "
                          "--add-station or --revoke with --out alone (and --days for a new certificate)")
    days = args.days or DEFAULT_VALID_DAYS
    if args.add_station is not None:
        change = add_station(args.out, args.add_station, days)
        print(f"station {args.add_station} added: {change.client_file} (secret, 0600) goes to its PC")
    else:
        change = revoke_station(args.out, args.revoke, days)
        print(f"station {args.revoke} revoked: its password and access rules removed, its certificate listed in "
              f"{args.out / 'revoked.crl'}; removed {', '.join(str(p) for p in change.removed)}")
    print(f"changed: {', '.join(p.name for p in change.written)}; every other file is as it was. Install the new "
          "router.json5 and users.txt on the line server and restart the router (clients reconnect by themselves)")
    return 0


def _run_console_cert(args: argparse.Namespace) -> int:
    from shared.security import DEFAULT_VALID_DAYS, issue_console_certificate

    cert, key = issue_console_certificate(args.ca_dir, args.console_host, args.days or DEFAULT_VALID_DAYS, args.out)
    print(f"console HTTPS: {cert} and {key} (the key secret, 0600) for {', '.join(args.console_host)}")
    return 0


def _run_record_key(args: argparse.Namespace) -> int:
    from shared.security import write_record_key
    from shared.signing import key_id, load_public_key

    private, public = write_record_key(args.out)
    print(f"record signing: {private} (secret, 0600: the solver's signing_key_file) and {public} (the results' "
          f"record_public_key_file); key id {key_id(load_public_key(public))}")
    return 0
