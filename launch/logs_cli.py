"""Subcommands for logs: ``swarm record``, ``replay``, ``analyze``, ``recover``, ``export``.

Bad input (a missing, empty, non-MCAP, corrupt or truncated file) gives one line
on stderr and exit status 2 (:class:`swarm.launch.cli.UsageError`).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from swarm.launch.common import (
    EXIT_FAIL,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    check_prefix,
    connect_endpoints,
    net_options,
    positive_float,
    write_json,
)
from swarm.launch.viewing import foxglove_options
from swarm.net.signals import install_stop_handlers

__all__ = ["add_log_subcommands", "cmd_record", "cmd_replay", "cmd_analyze", "cmd_recover",
           "cmd_export", "default_recovered_path"]


def _one_line_errors(cmd):
    """Report a UsageError or LogError as one line on stderr and exit status 2 (here, so
    that a LogError needs no special case in swarm.launch.cli.main)."""

    @functools.wraps(cmd)
    def run(args: argparse.Namespace) -> int:
        from swarm.log.mcaplog import LogError

        try:
            return cmd(args)
        except (UsageError, LogError) as exc:
            print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
            return EXIT_USAGE

    return run


def _log_error(exc: Exception) -> UsageError:
    return UsageError(" ".join(str(exc).split()))


def default_recovered_path(path: str) -> str:
    """FILE.mcap -> FILE.recovered.mcap"""
    p = Path(path)
    stem = p.name[:-5] if p.name.endswith(".mcap") else p.name
    return str(p.with_name(f"{stem}.recovered.mcap"))


# --- record ----------------------------------------------------------------------------

@_one_line_errors
def cmd_record(args: argparse.Namespace) -> int:
    from swarm.launch.common import identity_of, zenoh_overrides
    from swarm.launch.viewing import check_view_port, live_address
    from swarm.log.mcaplog import run_metadata
    from swarm.log.viewer import viewer_path_for
    from swarm.observer.recorder import run_recorder

    connect = connect_endpoints(args)
    live = live_address(args)
    if args.file is None and live is None:
        raise UsageError("give FILE.mcap, --foxglove [PORT], or both")
    from swarm.net.ports import reachable

    if not reachable(connect):
        raise UsageError(f"no hub answers at {', '.join(connect)}: start one there "
                         f"(swarm hub --port PORT), or record a swarm launch (it records "
                         f"by default)")
    identity = identity_of(args, "recorder")
    overrides = zenoh_overrides(args)
    md = run_metadata(None, sys.argv, "record", prefix=args.prefix)
    if args.metadata:
        try:
            extra = json.loads(args.metadata)
        except ValueError:
            raise UsageError("--metadata must be a JSON object of strings") from None
        if not isinstance(extra, dict):
            raise UsageError("--metadata must be a JSON object of strings")
        md.update({str(k): str(v) for k, v in extra.items()})
    viewer = None
    if args.file is not None:
        if Path(args.file).is_dir():
            raise UsageError(f"cannot write {args.file}: is a directory")
        if not args.no_viewer:
            viewer = args.viewer or viewer_path_for(args.file)
    elif args.viewer:
        viewer = args.viewer
    if live is not None:
        check_view_port(*live)
    if not args.quiet:
        to = ", ".join(str(p) for p in (args.file, viewer) if p)
        print(f"recording {args.prefix}/** from {', '.join(connect)}"
              f"{' to ' + to if to else ''}", file=sys.stderr, flush=True)

    def on_live(url: str) -> None:
        print(f"live view: open {url} in Foxglove or Lichtblick", file=sys.stderr, flush=True)

    try:
        stats = run_recorder(args.prefix, connect, args.file, metadata=md, viewer_path=viewer,
                             live=live, on_live=on_live, identity=identity,
                             overrides=overrides)
    except ConnectionError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot write {args.file or viewer}: {exc.strerror or exc}") from None
    except RuntimeError as exc:  # the live view's server (LiveViewError)
        raise UsageError(str(exc)) from None
    if not args.quiet:
        said = [f"recorded {stats['messages']} messages to {args.file}"] if args.file else []
        if viewer or live is not None:
            said.append(f"{stats['viewer_messages']} viewer messages"
                        + (f" to {viewer}" if viewer else " served live")
                        + (f" ({stats['viewer_invalid']} invalid messages left out)"
                           if stats["viewer_invalid"] else ""))
        print("; ".join(said), file=sys.stderr)
    return EXIT_OK


# --- replay ----------------------------------------------------------------------------

def _replay_prefix(raw, recorded: str | None) -> str | None:
    """The prefix the log was recorded under (metadata, else read off the keys)."""
    if recorded:
        return recorded
    from swarm.wire import prefix_of_key

    for topic in raw.topics:
        prefix = prefix_of_key(topic)
        if prefix is not None:
            return prefix
    return None


class ReplayView:
    """What the replay's dashboard shows, fed with the messages replayed: each group's
    abstract state x (the state, not the error: the error's norm is its own column), and
    each robot as the launch dashboard shows it (swarm.launch.report.robot_status:
    dropped or frozen from the log's fault events, silent, or its mode)."""

    KINDS = ("abstract", "goal", "robot_state", "event")

    def __init__(self) -> None:
        self.groups: dict[int, dict] = {}
        self.goals: dict[int, list[float]] = {}
        self.robots: dict[int, dict] = {}
        self.gone: dict[int, str] = {}  # robots a fault event stopped
        self.now_ns = 0  # the newest t_ns seen: the senders' clock

    def feed(self, kind: str | None, m: dict) -> None:
        from swarm.launch.report import fault_status

        self.now_ns = max(self.now_ns, m["t_ns"])
        if kind == "abstract":
            self.groups[m["group"]] = m
        elif kind == "goal":
            self.goals[m["group"]] = m["x"]
        elif kind == "event":
            if m["kind"] in ("drop", "freeze", "stall-robot") and \
                    isinstance(m.get("robot"), int):
                self.gone[m["robot"]] = fault_status(m["kind"])
            elif m["kind"] == "resume-robot" and self.gone.get(m.get("robot")) == "stalled":
                del self.gone[m["robot"]]
        elif kind == "robot_state":
            self.robots[m["id"]] = m

    def render(self, t_log: float, sent: int):
        import numpy as np
        from rich.console import Group
        from rich.table import Table

        from swarm.core.abstraction import abstract_error
        from swarm.launch.report import robot_status

        gt = Table(title=f"replay: t = {t_log:6.1f} s, {sent} messages    groups: state x",
                   title_justify="left")
        for col in ("group", "n", "mu1 m", "mu2 m", "theta rad", "s1 m2", "s2 m2", "|err|"):
            gt.add_column(col, justify="right")
        for g, m in sorted(self.groups.items()):
            x = m["x"]
            err = "-"
            if g in self.goals:
                e = abstract_error(np.asarray(self.goals[g]), np.asarray(x))
                err = f"{float(np.linalg.norm(e)):.3f}"
            gt.add_row(str(g), str(m["n"]), *(f"{v:+.3f}" for v in x), err)
        rt = Table(title="robots", title_justify="left")
        for col in ("id", "x m", "y m", "v m/s", "omega rad/s", "mode", "qp"):
            rt.add_column(col, justify="right")
        for rid, m in sorted(self.robots.items())[:30]:
            status = robot_status(m, self.now_ns, self.gone.get(rid))
            moving = status not in ("dropped", "frozen", "silent")
            rt.add_row(str(rid), f"{m['p'][0]:+.2f}", f"{m['p'][1]:+.2f}",
                       f"{m['v_mps']:+.2f}" if moving else "-",
                       f"{m['omega_radps']:+.2f}" if moving else "-", status,
                       m["qp"]["status"] if moving else "-")
        if len(self.robots) > 30:
            rt.caption = f"{len(self.robots) - 30} more robots not shown"
        return Group(gt, rt)


def refuse_viewer_file(raw, path: str, command: str) -> None:
    """A viewer file has no wire messages: name the raw log instead (one line)."""
    from swarm.log.viewer import LAYOUT_KEY, LAYOUT_NAME

    if raw.info.get(LAYOUT_KEY) == LAYOUT_NAME:
        src = raw.info.get("raw_log")
        raise UsageError(f"{path}: is a viewer file (for Foxglove, Lichtblick); swarm {command} "
                         f"reads the raw log{f' ({src})' if src else ''}")


@_one_line_errors
def cmd_replay(args: argparse.Namespace) -> int:
    """``swarm replay``: the log read and checked, a hub started or joined (or the live
    view alone), the messages republished with their recorded timing, a summary."""
    from swarm.launch.viewing import check_view_port, live_address

    _check_replay_args(args)
    view_at = live_address(args)
    # with --foxglove alone, the log is shown, not republished: no hub is needed
    publish = not (view_at is not None and args.port is None and not args.connect)
    if view_at is not None:
        check_view_port(*view_at)
    raw, topics = _replay_log(args)
    order = raw.order()
    stop = threading.Event()
    restore_signals = install_stop_handlers(stop)
    wall0 = time.monotonic()
    hub = view = None
    try:
        view, feed = _replay_view(view_at, raw)
        hub, connect = _replay_hub(args) if publish else (None, None)
        with _replay_bus(args, connect, len(order)) as bus:
            stop.wait(args.wait)  # let subscribers of a fresh hub (or a viewer) be matched
            sent, counts = _replay_loop(args, raw, order, topics, bus, feed, stop)
            time.sleep(0.2)  # let the last messages leave before the session closes
    finally:
        if view is not None:
            view.close()
        if hub is not None:
            _end_hub(hub)
        restore_signals()
    return _replay_summary(args, raw, len(order), sent, counts, view, stop, wall0)


def _check_replay_args(args: argparse.Namespace) -> None:
    if args.port is not None and args.connect:
        raise UsageError("give --port (start a hub) or --connect (use one), not both")
    if args.port is not None and not 0 <= args.port < 65536:
        raise UsageError(f"--port must be in 0..65535, 0 for a free one (got {args.port})")
    if args.prefix is not None:
        check_prefix(args.prefix)


def _replay_log(args: argparse.Namespace):
    """The log, and each channel's topic under the prefix the replay publishes to."""
    from swarm.log.mcaplog import LogError, read_raw

    try:
        raw = read_raw(args.file, allow_truncated=args.truncated)
    except LogError as exc:
        raise _log_error(exc) from None
    refuse_viewer_file(raw, args.file, "replay")
    if len(raw) == 0:
        raise UsageError(f"{args.file}: no messages to replay")
    old = _replay_prefix(raw, raw.info.get("prefix"))
    new = args.prefix or old or "swarm"
    args.prefix = new  # for _connect's check
    topics = list(raw.topics)
    if old is not None and old != new:
        topics = [new + t[len(old):] if t.startswith(old + "/") else t for t in topics]
    return raw, topics


def _replay_view(view_at, raw):
    """The live view (--foxglove) and the viewer feed into it, or (None, None)."""
    if view_at is None:
        return None, None
    from swarm.log.viewer import SceneInfo, ViewerFeed, channel_schemas, expected_topics
    from swarm.net.foxglove_ws import LiveView, LiveViewError

    try:
        view = LiveView(view_at[0], view_at[1], channel_schemas,
                        topics=expected_topics(raw.info))
    except LiveViewError as exc:
        raise UsageError(str(exc)) from None
    print(f"live view: open {view.url} in Foxglove or Lichtblick", file=sys.stderr, flush=True)
    return view, ViewerFeed(SceneInfo.from_metadata(raw.info), [view])


def _replay_hub(args: argparse.Namespace):
    """A hub of its own (--port) or the one to join (--connect): (process or None,
    endpoints)."""
    from swarm.net.ports import free_port, reachable, wait_for_port

    if args.port is not None:
        port = args.port or free_port()
        hub = subprocess.Popen([sys.executable, "-m", "swarm", "hub", "--port", str(port)],
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        if not wait_for_port("127.0.0.1", port, 15.0):
            _end_hub(hub)
            raise UsageError(f"the hub did not listen on port {port} within 15 s")
        return hub, [f"tcp/127.0.0.1:{port}"]
    connect = connect_endpoints(args)
    if not reachable(connect):
        raise UsageError(f"no hub answers at {', '.join(connect)}: start one there (swarm "
                         f"hub), or give --port 0 to replay into a hub of its own")
    return None, connect


def _replay_bus(args: argparse.Namespace, connect, n: int) -> contextlib.AbstractContextManager:
    """The session the replay publishes on (closed at the end), or none: the view alone."""
    from swarm.observer.recorder import open_bus

    if connect is None:
        print(f"replaying {n} messages of {args.file} at x{args.speed:g} to the live view "
              f"only", file=sys.stderr, flush=True)
        return contextlib.nullcontext(None)
    print(f"replaying {n} messages of {args.file} at x{args.speed:g} to "
          f"{', '.join(connect)} (prefix {args.prefix})", file=sys.stderr, flush=True)
    try:
        return contextlib.closing(open_bus(args.prefix, connect))  # open already
    except ConnectionError as exc:
        raise UsageError(str(exc)) from None


def _end_hub(hub: subprocess.Popen) -> None:
    hub.terminate()
    try:
        hub.wait(timeout=5)
    except subprocess.TimeoutExpired:
        hub.kill()
        hub.wait(timeout=5)


def _replay_loop(args: argparse.Namespace, raw, order, topics: list[str], bus, feed,
                 stop: threading.Event):
    """Every message at its recorded time (scaled by --speed), to the bus and the view;
    the dashboard (--dashboard) drawn 4 times a second.  Returns (sent, counts by kind)."""
    from collections import Counter

    from swarm.wire import decode

    counts: Counter[str] = Counter()
    sent = 0
    dashboard = None
    if args.dashboard:
        from rich.console import Console
        from rich.live import Live

        dashboard = Live(console=Console(stderr=True), refresh_per_second=4)
        dashboard.start()
    try:
        view_state = ReplayView()
        t_first = int(raw.log_time[order[0]])
        lt = raw.log_time[order].tolist()
        ch = raw.channel[order].tolist()
        kinds, data = raw.kinds, raw.data
        start = time.monotonic()
        next_draw = 0.0
        for i, c, t in zip(order.tolist(), ch, lt, strict=True):
            due = (t - t_first) * 1e-9 / args.speed
            wait = due - (time.monotonic() - start)
            if wait > 0.001 and stop.wait(wait):
                break
            if stop.is_set():
                break
            if bus is not None:
                bus.put_bytes(topics[c], data[i])
            if feed is not None:
                feed.feed_raw(topics[c], data[i], t)
            sent += 1
            kind = kinds[c]
            counts[kind or "unknown"] += 1
            if dashboard is not None and kind in ReplayView.KINDS:
                try:
                    m = decode(data[i], kind)
                except Exception:
                    m = None
                if m is not None:
                    view_state.feed(kind, m)
                now = time.monotonic()
                if now >= next_draw:
                    next_draw = now + 0.25
                    dashboard.update(view_state.render((t - t_first) * 1e-9, sent))
        if dashboard is not None:
            dashboard.update(view_state.render((lt[-1] - t_first) * 1e-9, sent))
    finally:
        if dashboard is not None:
            dashboard.stop()
    return sent, counts


def _replay_summary(args: argparse.Namespace, raw, n: int, sent: int, counts, view,
                    stop: threading.Event, wall0: float) -> int:
    from swarm.launch.report import print_summary

    span = (int(raw.log_time.max()) - int(raw.log_time.min())) * 1e-9
    summary = {"file": args.file, "messages_replayed": sent, "messages_in_log": n,
               "by_kind": dict(sorted(counts.items())), "log_span_s": round(span, 3),
               "speed": args.speed, "wall_time_s": round(time.monotonic() - wall0, 3),
               "interrupted": stop.is_set()}
    if view is not None:
        summary["live_view"] = view.url
        summary["viewer_messages"] = view.messages
    print_summary(summary, title=f"swarm replay: {args.file}")
    return EXIT_OK if sent == n else EXIT_FAIL


class _ProgressBar:
    """A rich progress bar on stderr for mcaplog's progress(stage, done, total), started
    on the first report (so an unreadable file gives its one error line and nothing
    else)."""

    _NAMES = {"read": "reading chunks", "decode": "decoding + summary"}

    def __init__(self) -> None:
        self.bar = None
        self.tasks: dict[str, int] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.bar is None:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(),
                                MofNCompleteColumn(), console=Console(stderr=True),
                                transient=True)
            self.bar.start()
        if stage not in self.tasks:
            self.tasks[stage] = self.bar.add_task(self._NAMES.get(stage, stage), total=total)
        self.bar.update(self.tasks[stage], completed=done, total=total)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()


@_one_line_errors
def cmd_analyze(args: argparse.Namespace) -> int:
    from swarm.launch.report import print_summary
    from swarm.log.analysis import analyze
    from swarm.log.figures import draw_figures
    from swarm.log.mcaplog import LogError

    bar = _ProgressBar()
    try:
        summary, traces = analyze(args.file, progress=None if args.quiet else bar,
                                  allow_truncated=args.truncated)
    except LogError as exc:
        raise _log_error(exc) from None
    finally:
        bar.stop()
    if args.plots:
        try:
            files = draw_figures(traces, args.plots, robot=args.robot, fmt=args.format)
        except OSError as exc:
            raise UsageError(f"cannot write figures to {args.plots}: {exc.strerror}") from None
        summary["figures"] = [str(f) for f in files]
    write_json(args.json, summary)
    print_summary(summary, title=f"swarm analyze: {args.file}")
    return EXIT_OK


@_one_line_errors
def cmd_recover(args: argparse.Namespace) -> int:
    from swarm.log.mcaplog import LogError, is_truncated, recover

    out = args.out or default_recovered_path(args.file)
    try:
        truncated = is_truncated(args.file)
        n = recover(args.file, out)
    except LogError as exc:
        raise _log_error(exc) from None
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror}") from None
    state = "truncated" if truncated else "complete"
    print(f"recovered {n} messages from {args.file} ({state}) into {out}")
    return EXIT_OK


@_one_line_errors
def cmd_export(args: argparse.Namespace) -> int:
    from swarm.log.mcaplog import LogError
    from swarm.log.viewer import export_viewer, viewer_path_for

    out = args.out or viewer_path_for(args.file)
    try:
        n = export_viewer(args.file, out, allow_truncated=args.truncated)
    except LogError as exc:
        raise _log_error(exc) from None
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror}") from None
    left = f"; {n['invalid']} invalid messages left out" if n["invalid"] else ""
    print(f"exported {args.file} for Foxglove and Lichtblick into {out}: {n['messages']} "
          f"messages{left}")
    return EXIT_OK


def add_log_subcommands(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Register record, replay, analyze, recover and export on the ``swarm`` parser."""
    p = sub.add_parser("record", help="record every message under the prefix to an MCAP file",
                       description="Subscribe to PREFIX/** on the hub and write every message "
                                   "(bytes as they came) to FILE.mcap until Ctrl-C/SIGTERM, "
                                   "and what the viewers show to FILE.foxglove.mcap "
                                   "(Foxglove, Lichtblick); --foxglove serves it live too.")
    p.add_argument("file", metavar="FILE.mcap", nargs="?",
                   help="the raw log (none: only the live view of --foxglove)")
    net_options(p)
    p.add_argument("--metadata", metavar="JSON",
                   help="extra entries for the log's metadata record (a JSON object)")
    p.add_argument("--viewer", metavar="PATH",
                   help="write the viewer file here (default FILE.foxglove.mcap)")
    p.add_argument("--no-viewer", action="store_true", help="write no viewer file")
    foxglove_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no messages on stderr")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="republish a log with its recorded timing",
                       description="Republish every message of FILE.mcap with its recorded "
                                   "timing (scaled by --speed) to a hub.")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--speed", type=positive_float, default=1.0,
                   help="time scale: 2 replays twice as fast (default 1)")
    p.add_argument("--port", type=int,
                   help="start a hub on this port (0: a free one) and replay into it")
    p.add_argument("--connect", action="append", metavar="tcp/HOST:PORT",
                   help="hub endpoint (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--prefix", help="publish under this prefix (default: the log's)")
    p.add_argument("--dashboard", action="store_true",
                   help="show the replayed abstract states and robots")
    p.add_argument("--wait", type=float, default=0.5, metavar="SECONDS",
                   help="wait this long after connecting before the first message (0.5)")
    p.add_argument("--truncated", action="store_true",
                   help="replay the complete chunks of a truncated file")
    foxglove_options(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("analyze", help="summary and figures of a run from its log",
                       description="Compute the run summary (as swarm launch/sim print it) "
                                   "from FILE.mcap alone; --plots draws the paper's figures.")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON to PATH")
    p.add_argument("--plots", metavar="DIR", help="write the figures into DIR")
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png",
                   help="the figures' file format (default png, 150 dpi; svg and pdf are "
                        "vector)")
    p.add_argument("--robot", type=int, metavar="ID",
                   help="the robot of the u/u* and v/omega figures (default: the one whose "
                        "QP departed most from u*)")
    p.add_argument("--truncated", action="store_true",
                   help="analyze the complete chunks of a truncated file")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("recover", help="rewrite the complete chunks of a truncated log",
                       description="Rewrite every complete chunk of FILE.mcap (a recorder that "
                                   "was killed) into a valid, indexed OUT.mcap "
                                   "(default FILE.recovered.mcap).")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("out", metavar="OUT.mcap", nargs="?")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("export", help="the viewer file of a raw log (Foxglove, Lichtblick)",
                       description="Write the viewer file of FILE.mcap, as the recorder writes "
                                   "it live: the 3D scene, one topic per robot and per group, "
                                   "the events, all JSON with schemas the viewers parse "
                                   "(default OUT: FILE.foxglove.mcap).")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("out", metavar="OUT.mcap", nargs="?")
    p.add_argument("--truncated", action="store_true",
                   help="export the complete chunks of a truncated file")
    p.set_defaults(func=cmd_export)
