"""What the commands share for the viewers: the ``--foxglove [PORT]`` and ``--host``
options, the scenario's part of the viewer's picture (the plan's waypoints), and the
check that the live view's port is free (README, "Seeing the swarm")."""

from __future__ import annotations

import argparse
import json
import socket

from swarm.launch.common import UsageError
from swarm.net.foxglove_ws import DEFAULT_VIEW_PORT

__all__ = ["foxglove_options", "live_address", "viewer_metadata", "check_view_port"]


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v < 65536:
        raise argparse.ArgumentTypeError(f"a port is in 0..65535 (0: a free one), got {v}")
    return v


def foxglove_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--foxglove", nargs="?", type=_port, const=DEFAULT_VIEW_PORT,
                   metavar="PORT",
                   help=f"serve a live view over Foxglove's WebSocket protocol on PORT "
                        f"(default {DEFAULT_VIEW_PORT}; 0: a free one): open "
                        f"ws://HOST:PORT in Foxglove or Lichtblick")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the live view listens on (default 127.0.0.1; 0.0.0.0 "
                        "for other machines)")


def live_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """(host, port) of ``--foxglove`` (None: not asked)."""
    if getattr(args, "foxglove", None) is None:
        return None
    return args.host, int(args.foxglove)


def check_view_port(host: str, port: int) -> None:
    """UsageError (one line) if the live view could not listen there."""
    if port == 0:
        return
    s = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError as exc:
        raise UsageError(f"cannot serve the live view on {host}:{port}: "
                         f"{exc.strerror or exc} (--foxglove PORT, --host HOST)") from None
    finally:
        s.close()


def viewer_metadata(sc) -> dict[str, str]:
    """The entries of a log's metadata record that the viewer's map needs beyond
    :func:`swarm.log.mcaplog.run_metadata`: the plan's waypoints (the first group's
    planned goals) when the scenario plans."""
    if sc is None or getattr(sc, "plan", None) is None:
        return {}
    from swarm.nodes.from_scenario import first_goals

    try:
        goals = first_goals(sc)
    except ValueError:  # no plan exists: the supervisor says so; the map shows none
        return {}
    return {"plan_waypoints": json.dumps([[float(v) for v in g.x] for g in goals or ()])}
