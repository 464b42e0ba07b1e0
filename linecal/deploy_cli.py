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
    c.add_argument("--line", required=True, help="line name (the <line> of the bus keys), e.g. line-a")
    c.add_argument("--stations", required=True,
                   help="the line's station ids, comma-separated, e.g. gimbal-01,gimbal-02")
    c.add_argument("--out", type=Path, required=True, help="directory to write (must not hold a CA yet)")
    c.add_argument("--host", default=DEFAULT_ROUTER_HOST,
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


def _run_certs(args: argparse.Namespace) -> int:
    from shared.security import DEFAULT_VALID_DAYS, make_line_security

    stations = [s.strip() for s in args.stations.split(",") if s.strip()]
    made = make_line_security(args.line, stations, args.out, router_host=args.host,
                              install_dir=args.install_dir, port=args.port,
                              valid_days=args.days or DEFAULT_VALID_DAYS, console_hosts=args.console_host)
    print(f"router: {made.router_file} (with {made.dictionary_file.name}; both secret, 0600)")
    for name, path in made.client_files.items():
        print(f"client {name}: {path} (secret, 0600)")
    print(f"console HTTPS: {made.console_cert} and {made.console_key} (the key secret, 0600): the console's "
          "tls_cert_file and tls_key_file")
    print(f"CA certificate: {made.ca_file} (operators' browsers trust it); CA key: {made.out / 'ca.key'} (keep it "
          "off the line)")
    return 0


def _run_console_cert(args: argparse.Namespace) -> int:
    from shared.security import DEFAULT_VALID_DAYS, issue_console_certificate

    cert, key = issue_console_certificate(args.ca_dir, args.console_host, args.days or DEFAULT_VALID_DAYS, args.out)
    print(f"console HTTPS: {cert} and {key} (the key secret, 0600) for {', '.join(args.console_host)}")
    return 0
