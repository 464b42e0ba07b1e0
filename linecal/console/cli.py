"""``linecal console --config console.toml``: the operator's console on the line server; ``linecal console user``
its accounts (``user_cli``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from linecal.console import user_cli
from shared.client import add_client_file_option, with_client_file

if TYPE_CHECKING:
    from linecal.console.config import ConsoleConfig
    from linecal.console.users import Accounts


def register(sub: Any) -> None:
    c = sub.add_parser("console", help="the operator's web console: line, batches, units, results, manual control",
                       usage="linecal console --config FILE [options]\n       linecal console user ACTION ...",
                       description="Without an ACTION, serve the console until SIGINT or SIGTERM. `linecal console "
                                   "user` adds, changes and removes its accounts.")
    c.add_argument("--config", type=Path, help="console configuration (TOML), e.g. deploy/console.toml")
    c.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint (instead of the file's)")
    c.add_argument("--results-dir", type=Path, metavar="DIR", help="the results directory (instead of the file's)")
    c.add_argument("--port", type=int, help="port to serve (instead of the file's)")
    c.add_argument("--line", help="line name (instead of the file's), e.g. the demo's `demo`")
    c.add_argument("--host", help="address to bind (instead of the file's), e.g. 127.0.0.1 to try it locally")
    c.add_argument("--no-auth", action="store_true",
                   help="serve without logins (every action recorded as user `local`): allowed only on a loopback "
                        "host (with --host 127.0.0.1 for the shipped file), refused otherwise")
    add_client_file_option(c, "client-console.json5, the console service's alone; the file's bus.config_file "
                              "is read relative to the console file's own folder")
    acts = c.add_subparsers(dest="console_action", metavar="ACTION")
    user_cli.register(acts)
    c.set_defaults(handler=_run_console)


def console_config(args: argparse.Namespace) -> tuple[ConsoleConfig, Accounts | None]:
    """The console file with the command line's overrides, checked (accounts and TLS off loopback, the Zenoh
    file), and the accounts it serves (None with ``--no-auth``)."""
    from linecal.console.config import check_exposure, is_loopback, load_console
    from linecal.console.users import Accounts
    from shared.errors import ConfigError

    if args.config is None:
        raise ConfigError("give the console's file: linecal console --config console.toml (deploy/console.toml "
                          "is the shipped one)")
    cfg = load_console(args.config)
    update: dict[str, Any] = {}
    bus = with_client_file(cfg.bus, args.connect, args.zenoh_config, keeps_connect=True)
    if bus is not cfg.bus:
        update["bus"] = bus
    if args.results_dir:
        update["results_dir"] = args.results_dir.resolve()
    if args.port is not None:
        update["port"] = args.port
    if args.host is not None:
        update["host"] = args.host
    if args.line is not None:
        update["line"] = args.line
    host = update.get("host", cfg.host)
    if args.no_auth and not is_loopback(host):
        raise ConfigError(f"--no-auth is refused on {host}: only a console bound to loopback may serve without "
                          "logins; add --host 127.0.0.1, or drop --no-auth and give the console its accounts")
    cfg = cfg.model_copy(update=update) if update else cfg
    zenoh_file = cfg.bus.config_file
    if zenoh_file is not None and not zenoh_file.is_file():
        raise ConfigError(f"the bus's Zenoh configuration {zenoh_file} does not exist: {args.config}'s "
                          "bus.config_file is read relative to that file's folder; copy the json5 file beside it "
                          "(deploy/zenoh-client.json5 for the shipped one) or give --zenoh-config FILE")
    check_exposure(cfg, accounts=not args.no_auth)  # before anything joins the bus
    if args.no_auth:
        return cfg, None
    if cfg.users_file is None:
        raise ConfigError("the console's file names no users_file; add users_file = \"console-users.json\"")
    return cfg, Accounts.load(cfg.users_file)


def _run_console(args: argparse.Namespace) -> int:
    from shared.errors import ConfigError

    try:
        from linecal.console.server import Console
    except ModuleNotFoundError as exc:  # a station PC's install has no web server
        raise ConfigError(f"the console needs {exc.name}, which is not installed here: install the line server's "
                          "profile, pip install 'linecal[server]'") from exc

    cfg, accounts = console_config(args)
    console = Console(cfg, accounts)
    try:
        console.serve_forever()
    finally:
        console.close()
    return 0
