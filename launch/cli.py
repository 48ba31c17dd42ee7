"""The ``swarm`` command line.

Argument parsing lives only here; every subcommand calls a typed ``main``-style
function that the tests call directly too.  Bad input gives one line on stderr
and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from swarm.launch.faults import FaultError

from swarm import __version__
from swarm.mission.scenario import (
    EXAMPLES_DIR,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_goal,
    parse_rate,
)

DEFAULT_SCENARIO = "paper-20-robots"
EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        raise UsageError(f"{self.prog}: {message}")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _int_at_least(k: int):
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < k:
            raise argparse.ArgumentTypeError(f"must be >= {k}, got {v}")
        return v
    return conv


def scenario_options() -> argparse.ArgumentParser:
    """Options shared by ``swarm sim`` and ``swarm launch`` (one place for them)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario TOML file or example name (default: {DEFAULT_SCENARIO}; "
                        f"examples in {EXAMPLES_DIR})")
    p.add_argument("-n", "--robots", type=_int_at_least(3), help="number of robots (>= 3)")
    p.add_argument("--seed", type=int, help="random seed (start poses, robot rates and phases)")
    p.add_argument("--goal", metavar="MU1,MU2,THETA,S1,S2", help="desired abstract state")
    p.add_argument("--duration", type=_positive_float, metavar="SECONDS",
                   help="stop after this many seconds")
    p.add_argument("--rate", metavar="LO:HI",
                   help="each robot draws its control rate in Hz from [LO, HI]")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON to PATH")
    return p


def resolve_scenario(args: argparse.Namespace) -> Scenario:
    """Load the scenario and apply the command-line overrides (raises ScenarioError)."""
    sc = load_scenario(args.scenario)
    return sc.with_overrides(
        robots=args.robots,
        seed=args.seed,
        goal=parse_goal(args.goal) if args.goal else None,
        duration_s=args.duration,
        rate_hz=parse_rate(args.rate) if args.rate else None,
    )


def write_json(path: str | None, summary: dict) -> None:
    if path:
        try:
            Path(path).write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc.strerror}") from None


def run_ok(summary: dict) -> bool:
    """Converged with no collision (exit status 0)."""
    return bool(summary.get("converged")) and summary.get("collisions", 1) == 0 and \
        summary.get("collisions_true", 0) == 0


# --- subcommands ---------------------------------------------------------------------

def cmd_sim(args: argparse.Namespace) -> int:
    from swarm.launch.report import print_summary, progress_printer

    from swarm.sim.twin import run_twin

    sc = resolve_scenario(args)
    sink = None
    recorder = None
    if getattr(args, "record", None):
        from swarm.log.mcaplog import McapRecorder, run_metadata

        recorder = McapRecorder(args.record, metadata=run_metadata(sc, sys.argv, "sim"))
        sink = recorder.write_message
    progress = None if args.quiet else progress_printer(sc)
    try:
        result = run_twin(sc, sink=sink, progress=progress)
    finally:
        if recorder is not None:
            recorder.close()
    summary = result.summary
    if recorder is not None:
        summary["record"] = str(args.record)
    write_json(args.json, summary)
    print_summary(summary, title=f"swarm sim: {sc.name} ({sc.robots} robots, seed {sc.seed})")
    return EXIT_OK if run_ok(summary) else EXIT_FAIL


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="swarm", description=(
        "Distributed, asynchronous swarm emulator for ensemble shape control "
        "(Michael & Kumar, RSS 2008)."))
    parser.add_argument("--version", action="version", version=f"swarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    common = scenario_options()

    p = sub.add_parser("sim", parents=[common], help="run a scenario in the lockstep twin",
                       description="Run all robots in one process on a fixed time step, "
                                   "through the same control code as the agent processes.")
    p.add_argument("--record", metavar="FILE.mcap", help="record every message to an MCAP file")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=cmd_sim)

    from swarm.launch import commands

    commands.add_subcommands(sub, common)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return EXIT_USAGE
        return int(args.func(args))
    except (UsageError, ScenarioError, FaultError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Run the *imported* module's main: under `python -m swarm.launch.cli` this file is
    # __main__, and the UsageError that swarm.launch.commands raises is swarm.launch.cli's class.
    from swarm.launch import cli as _cli

    sys.exit(_cli.main())
