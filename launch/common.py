"""What the ``swarm`` subcommands share: exit codes, the one-line usage error, argument
types, the scenario options and their overrides, the network and fault options (one
place for each, as zenoh-python's examples keep theirs in ``common.py``)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path

from swarm.mission.scenario import (
    EXAMPLES_DIR,
    Scenario,
    load_scenario,
    parse_goal,
    parse_rate,
)
from swarm.net import DEFAULT_PORT

DEFAULT_SCENARIO = "paper-20-robots"
#: Exit statuses (docs/cli.md, "Commands"): done; the run failed (not converged, a collision,
#: a process that crashed); bad input or a known failure at start; interrupted (Ctrl-C).
EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
#: The log level a launch hands its children (they log to their own output).
LOG_LEVEL_ENV = "SWARM_LOG_LEVEL"
_LEVELS = ("debug", "info", "warning", "error")


class _Formatter(logging.Formatter):
    """``warning: ...``, ``error: ...``; info lines as they are."""

    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.levelno >= logging.WARNING or record.levelno < logging.INFO:
            return f"{record.levelname.lower()}: {msg}"
        return msg


def logging_options(p: argparse.ArgumentParser) -> None:
    """``-v`` and ``--log-level``, on every command (Python's logging, to stderr)."""
    g = p.add_argument_group("logging")
    g.add_argument("-v", "--verbose", action="count", default=0,
                   help="more detail on stderr (-v: debug)")
    g.add_argument("--log-level", choices=_LEVELS, type=str.lower,
                   help=f"the level of what is logged (default info; ${LOG_LEVEL_ENV})")
    if "-q" not in p._option_string_actions:  # (sim, record, analyze have their own -q)
        g.add_argument("-q", "--quiet", action="store_true",
                       help="log warnings and errors only")


def setup_logging(args: argparse.Namespace) -> str:
    """Configure the ``swarm`` loggers from the options (or the environment); returns the
    level's name, for the children of a launch."""
    level = getattr(args, "log_level", None) or os.environ.get(LOG_LEVEL_ENV, "").lower() \
        or "info"
    if getattr(args, "quiet", False) and not getattr(args, "log_level", None):
        level = "warning"
    if getattr(args, "verbose", 0):
        level = "debug"
    if level not in _LEVELS:
        level = "info"
    log = logging.getLogger("swarm")
    log.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    log.addHandler(handler)
    log.setLevel(level.upper())
    log.propagate = False
    return level


def warn(msg: str) -> None:
    """One warning line on stderr."""
    logging.getLogger("swarm").warning(msg)


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        raise UsageError(f"{self.prog}: {message}")


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def int_at_least(k: int):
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
    p.add_argument("-n", "--robots", type=int_at_least(3), help="number of robots (>= 3)")
    p.add_argument("--seed", type=int, help="random seed (start poses, robot rates and phases)")
    p.add_argument("--goal", metavar="MU1,MU2,THETA,S1,S2", help="desired abstract state")
    p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                   help="stop after this many seconds")
    p.add_argument("--rate", metavar="LO:HI",
                   help="each robot draws its control rate in Hz from [LO, HI]")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON to PATH")
    p.add_argument("--estimator", choices=("observer", "consensus"),
                   help="how robots learn their group's abstract state: from the observer, "
                        "or each by consensus with its neighbours (docs/consensus.md; default: "
                        "the scenario's [estimator] mode, else observer)")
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
        estimator=getattr(args, "estimator", None),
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


def net_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", metavar="tcp/HOST:PORT",
                   help=f"hub endpoint: tcp/HOST:PORT, udp/..., or tls/HOST:PORT with "
                        f"--secure (default tcp/127.0.0.1:{DEFAULT_PORT}, with --secure "
                        f"tls/127.0.0.1:{DEFAULT_PORT}; repeatable)")
    p.add_argument("--prefix", default="swarm", help="key-expression prefix (default: swarm)")
    secure_options(p)


def secure_options(p: argparse.ArgumentParser) -> None:
    """``--secure DIR`` and ``--zenoh-config FILE`` (docs/security.md)."""
    p.add_argument("--secure", metavar="DIR",
                   help="connect with this process's identity from DIR ('swarm keys init "
                        "DIR'): TLS, a certificate of the swarm's CA, the hub's access "
                        "control (docs/security.md)")
    p.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="Zenoh settings merged into this process's configuration (they win "
                        "over the project's, except mode and endpoints)")


def key_dir(args: argparse.Namespace):
    """The :class:`swarm.net.security.KeyDir` of ``--secure`` (None without it)."""
    from swarm.net.security import KeyDir

    return None if not getattr(args, "secure", None) else KeyDir.load(args.secure)


def identity_of(args: argparse.Namespace, role: str, ident: int | str = 0):
    """This process's :class:`swarm.net.security.Identity` (None without ``--secure``);
    SecurityError, one line, if the key directory lacks it."""
    kd = key_dir(args)
    return None if kd is None else kd.identity(role, ident)


def zenoh_overrides(args: argparse.Namespace) -> dict | None:
    """The settings of ``--zenoh-config`` (checked against Zenoh: ZenohConfigError)."""
    path = getattr(args, "zenoh_config", None)
    if not path:
        return None
    from swarm.net.zenoh_bus import load_zenoh_config

    return load_zenoh_config(path)


def net_fault_options(p) -> None:
    p.add_argument("--latency", metavar="MS[:JITTER]",
                   help="delay every robot state message by MS +- JITTER ms")
    p.add_argument("--loss", metavar="P", help="drop each robot state message with probability P")


def fault_options(p: argparse.ArgumentParser, hub: bool = True) -> None:
    """The fault options of ``swarm launch`` and ``swarm sim`` (same meaning in both;
    ``hub=False``, the twin's, leaves out of the help those it has no use for: the hub,
    clock skews, a CPU load; it takes them and refuses them, in one line)."""
    f = p.add_argument_group("fault injection (times in seconds after the start)")
    net_fault_options(f)
    f.add_argument("--fault", action="append", metavar="ID:latency=MS[:J],loss=P",
                   help="network fault of one robot's state messages (repeatable)")
    f.add_argument("--drop", action="append", metavar="ID@T|random:K@T",
                   help="kill robot ID (or K robots drawn from the seed) at T; its body "
                        "stays where it stopped (repeatable)")
    f.add_argument("--freeze", action="append", metavar="ID@T",
                   help="freeze robot ID at T: alive but silent (repeatable)")
    f.add_argument("--stall", action="append", metavar="ID@T:DUR",
                   help="stop robot ID's process at T for DUR s, then let it go on (its "
                        "body drives its last command meanwhile; repeatable)")
    f.add_argument("--kill-observer", action="append", metavar="T[:DOWN]",
                   help="kill the observer at T, restart it DOWN s later (no DOWN: for good)")
    f.add_argument("--kill-hub", action="append", metavar="T[:DOWN]",
                   help="kill the hub at T, restart it DOWN s later (no DOWN: for good)" if hub
                   else argparse.SUPPRESS)
    f.add_argument("--clock-skew", action="append", metavar="ID:MS|random:K:MS",
                   help="robot ID's wall clock is MS ms off (negative: behind), or K robots "
                        "drawn from the seed, +MS and -MS in turn; the swarm's clock must "
                        "undo it (repeatable)" if hub else argparse.SUPPRESS)
    f.add_argument("--cpu-load", metavar="K",
                   help="K busy processes (0..64) beside the robots for the whole run, "
                        "each a loop that takes a core" if hub else argparse.SUPPRESS)


def fault_plan(args: argparse.Namespace, sc: Scenario):
    """The :class:`swarm.mission.faults.FaultPlan` of the fault options (FaultError, one
    line, on a bad one)."""
    from swarm.mission.faults import parse_fault_args

    return parse_fault_args(sc.robots, sc.seed, latency=args.latency, loss=args.loss,
                            faults=args.fault, drops=args.drop, freezes=args.freeze,
                            kill_observer=args.kill_observer, kill_hub=args.kill_hub,
                            clock_skew=getattr(args, "clock_skew", None),
                            stalls=getattr(args, "stall", None),
                            cpu_load=getattr(args, "cpu_load", None))


def scope_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scope", choices=("cells", "all"), default="cells",
                   help="what each robot receives: only the states in the 3 x 3 cells of 1 m "
                        "around it (cells, the default: its traffic grows with its "
                        "neighbours, not with N), or every robot's state (all)")


#: The endpoint kinds ``--connect`` takes.
PROTOCOLS = ("tcp", "udp", "tls")


def connect_endpoints(args: argparse.Namespace) -> list[str]:
    """The ``--connect`` endpoints: tcp/, udp/ or (with ``--secure``) tls/ HOST:PORT."""
    from swarm.net.ports import parse_endpoint

    secure = bool(getattr(args, "secure", None))
    eps = args.connect or [f"{'tls' if secure else 'tcp'}/127.0.0.1:{DEFAULT_PORT}"]
    for e in eps:
        try:
            proto, _, _ = parse_endpoint(e)
        except ValueError:
            proto = ""
        if proto not in PROTOCOLS:
            raise UsageError(f"--connect must look like tcp/HOST:PORT, udp/HOST:PORT or "
                             f"tls/HOST:PORT (got {e!r})")
        if secure and proto != "tls":
            raise UsageError(f"--secure connects with TLS: give tls/HOST:PORT (got {e!r})")
        if proto == "tls" and not secure:
            raise UsageError(f"{e}: a tls/ endpoint needs --secure DIR (the swarm's CA and "
                             f"this process's certificate)")
    check_prefix(args.prefix)
    return eps


def check_prefix(prefix: str) -> None:
    bad = set("*$?#") & set(prefix)
    if not prefix or bad or prefix.startswith("/") or prefix.endswith("/"):
        raise UsageError(
            f"--prefix must be a plain key expression such as 'swarm' (got {prefix!r})")


def scenario_passthrough(args: argparse.Namespace) -> list[str]:
    """The scenario and its overrides, as arguments for a child process (not the
    duration: the launcher ends its children)."""
    sc = resolve_scenario(args)
    out = [args.scenario, "-n", str(sc.robots), "--seed", str(sc.seed)]
    if args.goal:
        out += ["--goal", args.goal]
    if args.rate:
        out += ["--rate", args.rate]
    out += ["--estimator", sc.estimator]
    return out


def start_warnings(sc: Scenario, plan=None) -> None:
    """What a user should know before a run starts: goals tighter than their group can
    hold (docs/math.md section 11), faults scheduled after the run's end."""
    for w in sc.tight_goals():
        warn(w)
    if plan is not None:
        late = [f.describe() for f in plan.timed if f.t_s > sc.duration_s]
        if late:
            warn(f"after the run's end ({sc.duration_s:g} s), so never injected: "
                 f"{', '.join(late)}")


