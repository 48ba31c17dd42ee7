"""``swarm info``, ``swarm echo`` and ``swarm hz``: what a log holds and what a running
swarm says, in the habits of ``ros2 bag info`` and ``ros2 topic echo / hz``.

``echo`` and ``hz`` are Zenoh clients of the swarm's hub: KEY is a key expression under
the prefix (``robot/3/state``, ``group/*/abstract``, ``event/*``; the prefix itself may be
given too), and everything below it is heard (a robot's state comes under a key per cell).
Messages are decoded and validated as every receiver does: an invalid one is counted
and said on stderr, never printed as if it were good.  A robot state heard twice (the
copy a robot sends to its old cell) is shown and counted once.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time

from swarm.launch.common import (
    EXIT_FAIL,
    EXIT_OK,
    UsageError,
    connect_endpoints,
    net_options,
    positive_float,
    write_json,
)

__all__ = ["add_inspect_subcommands", "cmd_info", "cmd_echo", "cmd_hz", "subscription"]


# --- info ------------------------------------------------------------------------------

def cmd_info(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from swarm.log.inspect import log_info
    from swarm.log.mcaplog import LogError

    try:
        info = log_info(args.file, allow_truncated=args.truncated)
    except LogError as exc:
        raise UsageError(" ".join(str(exc).split())) from None
    write_json(args.json, info)
    console = Console(file=sys.stdout, soft_wrap=True)
    md = info["metadata"].get("swarm", {})
    head = Table(title=f"swarm info: {args.file}", show_header=False, title_justify="left")
    head.add_column("key", style="bold")
    head.add_column("value")
    rows = [
        ("layout", "raw log (wire keys, msgpack)" if info["layout"] == "raw"
         else "viewer file (Foxglove, Lichtblick)"),
        ("size", f"{info['bytes'] / 1e6:.2f} MB"),
        ("duration", f"{info['duration_s']:.3f} s"),
        ("messages", str(info["messages"])),
        ("robots", f"{len(info['robots'])}: {_ranges(info['robots'])}"),
        ("groups", f"{len(info['groups'])}: {_ranges(info['groups'])}"),
        ("channels", f"{len(info['channels'])} ({len(info['streams'])} streams)"),
    ]
    if info["truncated"]:
        rows.append(("truncated", "yes (read up to the damage)"))
    for k in ("scenario", "mode", "seed", "prefix", "command", "started_utc", "version_swarm",
              "raw_log"):
        if k in md:
            rows.append((k, md[k]))
    for k, v in rows:
        head.add_row(k, v)
    console.print(head)
    rows_src = info["channels"] if args.all_channels or info["layout"] != "raw" \
        else info["streams"]
    ct = Table(title="channels" if rows_src is info["channels"] else
               "streams (a robot's cells folded; --all-channels for every key)",
               title_justify="left")
    for col in ("topic", "messages", "rate Hz"):
        ct.add_column(col, justify="left" if col == "topic" else "right")
    if rows_src is info["channels"]:
        ct.add_column("schema")
    else:
        ct.add_column("keys", justify="right")
    for t, c in sorted(rows_src.items()):
        rate = "-" if c["rate_hz"] is None else f"{c['rate_hz']:.2f}"
        last = c.get("schema", "") if rows_src is info["channels"] else str(c["topics"])
        ct.add_row(t, str(c["count"]), rate, last)
    console.print(ct)
    if info["faults"]:
        ft = Table(title="faults", title_justify="left")
        for col in ("t s", "kind", "what"):
            ft.add_column(col)
        for f in info["faults"]:
            ft.add_row(f"{f['t_s']:.3f}", f["kind"], f["text"])
        console.print(ft)
    else:
        console.print("faults: none")
    others = {k: v for k, v in md.items() if k not in {r[0] for r in rows}}
    if args.metadata:
        mt = Table(title="metadata", show_header=False, title_justify="left")
        mt.add_column("key", style="bold")
        mt.add_column("value")
        for name, rec in info["metadata"].items():
            for k, v in (others if name == "swarm" else rec).items():
                mt.add_row(f"{name}.{k}", v if len(v) < 200 else v[:197] + "...")
        console.print(mt)
    else:
        console.print(f"metadata: {sum(len(r) for r in info['metadata'].values())} entries "
                      "(--metadata shows them)")
    return EXIT_OK


def _ranges(ids: list[int]) -> str:
    """[0, 1, 2, 5] -> "0-2, 5"."""
    out, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ", ".join(out) or "-"


# --- echo and hz ---------------------------------------------------------------------------

def subscription(prefix: str, key: str) -> str:
    """The key expression ``echo`` and ``hz`` subscribe to: KEY under the prefix (unless
    it starts with it), and everything below it."""
    key = key.strip("/")
    if not key:
        raise UsageError("KEY must name something under the prefix, e.g. robot/3/state")
    if any(c in key for c in "$?#"):
        raise UsageError(f"KEY must be a key expression such as group/*/abstract (got {key!r})")
    full = key if key == prefix or key.startswith(prefix + "/") else f"{prefix}/{key}"
    return full if full.endswith("/**") else f"{full}/**"


class _Listener:
    """A client that hears a key expression and queues each valid message, decoded."""

    def __init__(self, args: argparse.Namespace) -> None:
        from swarm.log.summary import RecentSeqs

        self.prefix = args.prefix
        self.expr = subscription(args.prefix, args.key)
        self.connect = connect_endpoints(args)
        self.q: queue.Queue = queue.Queue(maxsize=100_000)
        self.seen = RecentSeqs()
        self.invalid = 0
        self.copies = 0
        self.last_error = ""
        self.lock = threading.Lock()

    def on_sample(self, key: str, data: bytes, recv_ns: int) -> None:
        from swarm.wire import WireError, decode, kind_of_key

        kind = kind_of_key(key)
        if kind is None:
            return
        try:
            m = decode(data, kind, key)
        except WireError as exc:
            with self.lock:
                self.invalid += 1
                self.last_error = f"{key}: invalid {kind} ({exc})"
            return
        if kind == "robot_state" and not self.seen.first(m["id"], m["seq"]):
            self.copies += 1
            return
        try:
            self.q.put_nowait((key, kind, m, recv_ns))
        except queue.Full:  # a reader that cannot keep up loses the newest
            pass

    def open(self):
        from swarm.observer.recorder import open_bus

        try:
            bus = open_bus(self.prefix, self.connect)
        except ConnectionError as exc:
            raise UsageError(str(exc)) from None
        bus.subscribe_raw(self.expr, self.on_sample)
        return bus


def _until(args: argparse.Namespace) -> float:
    return math.inf if args.duration is None else time.monotonic() + args.duration


def cmd_echo(args: argparse.Namespace) -> int:
    from swarm.net.signals import install_stop_handlers

    lis = _Listener(args)
    stop = threading.Event()
    restore = install_stop_handlers(stop)
    shown = 0
    reported = 0
    end = _until(args)
    print(f"echo {lis.expr} from {', '.join(lis.connect)} (Ctrl-C stops)", file=sys.stderr,
          flush=True)
    bus = lis.open()
    try:
        while not stop.is_set() and time.monotonic() < end and (
                args.count is None or shown < args.count):
            try:
                key, _kind, m, _t = lis.q.get(timeout=0.1)
            except queue.Empty:
                pass
            else:
                text = json.dumps(m, indent=2 if args.pretty else None)
                print(f"--- {key}\n{text}" if args.pretty else f"{key} {text}", flush=True)
                shown += 1
            with lis.lock:
                if lis.invalid > reported:
                    print(f"dropped {lis.invalid - reported} invalid: {lis.last_error}",
                          file=sys.stderr, flush=True)
                    reported = lis.invalid
    finally:
        bus.close()
        restore()
    if args.count is not None and shown < args.count:
        print(f"echo: {shown} of {args.count} messages heard", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK


def cmd_hz(args: argparse.Namespace) -> int:
    from swarm.net.signals import install_stop_handlers

    lis = _Listener(args)
    stop = threading.Event()
    restore = install_stop_handlers(stop)
    end = _until(args)
    times: list[int] = []
    per_key: dict[str, int] = {}
    total = 0
    t_first = None
    report = {}
    print(f"hz {lis.expr} from {', '.join(lis.connect)} (Ctrl-C stops)", file=sys.stderr,
          flush=True)
    bus = lis.open()
    next_print = time.monotonic() + args.every
    try:
        while not stop.is_set() and time.monotonic() < end:
            try:
                key, kind, m, recv_ns = lis.q.get(timeout=0.05)
            except queue.Empty:
                pass
            else:
                stream = key if kind != "robot_state" else f"robot/{m['id']}/state"
                per_key[stream] = per_key.get(stream, 0) + 1
                times.append(recv_ns)
                total += 1
                t_first = recv_ns if t_first is None else t_first
                if len(times) > args.window:
                    del times[0]
            if time.monotonic() >= next_print:
                next_print += args.every
                report = _hz_report(times, total, per_key, t_first, lis)
                if report["rate_hz"] is None:
                    print("no messages yet", flush=True)
                else:
                    print(f"average rate: {report['rate_hz']:.3f} Hz  min {report['min_s']:.4f} "
                          f"s  max {report['max_s']:.4f} s  std dev {report['std_s']:.5f} s  "
                          f"window: {report['window']}  streams: {len(per_key)}", flush=True)
    finally:
        bus.close()
        restore()
    report = _hz_report(times, total, per_key, t_first, lis)
    write_json(args.json, report)
    return EXIT_OK if total else EXIT_FAIL


def _hz_report(times: list[int], total: int, per_key: dict[str, int], t_first, lis) -> dict:
    import numpy as np

    out: dict = {"key": lis.expr, "messages": total, "rate_hz": None, "window": len(times),
                 "invalid": lis.invalid, "copies": lis.copies, "streams": dict(per_key)}
    if len(times) >= 2:
        d = np.diff(np.asarray(sorted(times), dtype=np.int64)) * 1e-9
        span = (max(times) - min(times)) * 1e-9
        out.update(rate_hz=(len(times) - 1) / span if span > 0 else None,
                   min_s=float(d.min()), max_s=float(d.max()), std_s=float(d.std()))
    return out


def add_inspect_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register info, echo and hz on the ``swarm`` parser."""
    p = sub.add_parser("info", help="what a log holds: duration, robots, channels, faults",
                       description="Duration, robots, groups, every channel with its count "
                                   "and rate, the metadata and the faults of an MCAP log "
                                   "(a raw log or a viewer file).")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--all-channels", action="store_true",
                   help="list every key of a raw log, not one stream per robot")
    p.add_argument("--metadata", action="store_true", help="show every metadata entry")
    p.add_argument("--json", metavar="PATH", help="write what is shown as JSON")
    p.add_argument("--truncated", action="store_true",
                   help="read the complete chunks of a truncated file")
    p.set_defaults(func=cmd_info)

    for name, func, what in (("echo", cmd_echo, "print each message, decoded"),
                             ("hz", cmd_hz, "the rate at which messages arrive")):
        p = sub.add_parser(name, help=f"{what}, on a live swarm (KEY: robot/3/state, "
                                      f"group/*/abstract, event/*)",
                           description=f"Subscribe to PREFIX/KEY and below on the hub and "
                                       f"{what}; every message is validated, and a robot "
                                       f"state sent twice (a cell change) counts once.")
        p.add_argument("key", metavar="KEY")
        net_options(p)
        p.add_argument("--duration", type=positive_float, metavar="SECONDS",
                       help="stop after this long")
        if name == "echo":
            p.add_argument("-n", "--count", type=int, metavar="N",
                           help="stop after N messages (exit 1 if fewer came)")
            p.add_argument("--pretty", action="store_true", help="indented JSON")
        else:
            p.add_argument("--window", type=int, default=1000, metavar="N",
                           help="messages in the rate's window (default 1000)")
            p.add_argument("--every", type=positive_float, default=1.0, metavar="SECONDS",
                           help="print the rate this often (default 1)")
            p.add_argument("--json", metavar="PATH", help="write the last report as JSON")
        p.set_defaults(func=func)
