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
    c.set_defaults(handler=_run_certs)


def _run_certs(args: argparse.Namespace) -> int:
    from shared.security import DEFAULT_VALID_DAYS, make_line_security

    stations = [s.strip() for s in args.stations.split(",") if s.strip()]
    made = make_line_security(args.line, stations, args.out, router_host=args.host,
                              install_dir=args.install_dir, port=args.port,
                              valid_days=args.days or DEFAULT_VALID_DAYS)
    print(f"router: {made.router_file} (with {made.dictionary_file.name}; both secret, 0600)")
    for name, path in made.client_files.items():
        print(f"client {name}: {path} (secret, 0600)")
    print(f"CA certificate: {made.ca_file}; CA key: {made.out / 'ca.key'} (keep it off the line)")
    return 0
