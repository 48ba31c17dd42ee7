"""The ``swarm`` command line: the parser and ``main``.

Argument parsing lives only in this package; every subcommand calls a typed function
that the tests call directly too.  Bad input gives one line on stderr and exit status 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from swarm import __version__
from swarm.launch import commands, inspect_cli, keys_cli, logs_cli
from swarm.launch.common import (
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    Parser,
    UsageError,
    logging_options,
    scenario_options,
    setup_logging,
)
from swarm.mission.faults import FaultError
from swarm.mission.scenario import ScenarioError
from swarm.net.errors import HubRefused, ZenohConfigError
from swarm.net.security import SecurityError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="swarm", description=(
        "Distributed, asynchronous swarm emulator for ensemble shape control "
        "(Michael & Kumar, RSS 2008)."))
    parser.add_argument("--version", action="version", version=f"swarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    common = scenario_options()

    commands.add_subcommands(sub, common)
    logs_cli.add_log_subcommands(sub, common)
    inspect_cli.add_inspect_subcommands(sub)
    keys_cli.add_keys_subcommands(sub)
    for p in sub.choices.values():  # -v and --log-level on every command
        logging_options(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return EXIT_USAGE
        setup_logging(args)
        return int(args.func(args))
    except (UsageError, ScenarioError, FaultError, SecurityError, HubRefused,
            ZenohConfigError, ConnectionError) as exc:
        # (ConnectionError: swarm.net.zenoh_bus.BusError, a session that could not open)
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
