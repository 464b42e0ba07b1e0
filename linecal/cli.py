"""The ``linecal`` command. Each part registers its own sub-commands; heavy imports (CasADi, plotting)
happen only when a command that needs them runs, so a station PC without them can run its commands."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence

from linecal import __version__
from shared.errors import LinecalError

#: Exit codes of every command: 2 a refusal or bad input (one line on stderr), 3 no answer (no router, no
#: service answered); 0 ok or PASS, 1 FAIL and 3 UNRATED come from the commands themselves.
EXIT_BAD_INPUT = 2
EXIT_NO_ANSWER = 3

#: Modules with a ``register(subparsers)`` function, in the order of ``linecal --help``.
_COMMAND_MODULES = (
    "services.calibration.cli",
    "stations.cli",
    "linecal.routine_cli",
    "services.cli",
    "linecal.apply_cli",
    "linecal.demo_cli",
    "linecal.deploy_cli",
    "linecal.console.cli",
    "linecal.audit_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="linecal", description="Production-line calibration of IMUs on motorised gimbals."
    )
    parser.add_argument("--version", action="version", version=f"linecal {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that part is not built yet in this tree
                continue
            raise
        module.register(sub)
    return parser


#: Options whose value may start with "-" (``--range -32768:32767``), which argparse would take for an option.
_SIGNED_VALUE_OPTIONS = frozenset({"--range"})


def _join_signed_values(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    it = iter(argv)
    for arg in it:
        if arg in _SIGNED_VALUE_OPTIONS:
            value = next(it, None)
            out.append(arg if value is None else f"{arg}={value}")
        else:
            out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_signed_values(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stdout,
    )
    handler: Callable[[argparse.Namespace], int] = args.handler
    try:
        code = handler(args)
        sys.stdout.flush()  # a reader gone (``| head``) shows here, not at exit
        return code
    except LinecalError as exc:
        from shared.wire.commands import NoAnswerError

        print(f"linecal {args.command}: {exc}", file=sys.stderr)
        return EXIT_NO_ANSWER if isinstance(exc, NoAnswerError) else EXIT_BAD_INPUT
    except BrokenPipeError:
        # the reader (``| head``) is gone: nothing more can be said; keep Python's flush at exit from
        # raising again by pointing stdout at nothing
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except (OSError, ValueError):  # stdout is not a file (captured)
            pass
        return 0
    except KeyboardInterrupt:
        print(f"linecal {args.command}: interrupted", file=sys.stderr)
        return 130
