"""What the viewers cost and what they get (README, "Seeing the swarm").

    python bench/bench_viewer.py --only file        # a 10-minute, 20-robot viewer file
    python bench/bench_viewer.py --only recorder    # recorder CPU, viewer file on and off
    python bench/bench_viewer.py --only live        # a launch's CPU, live view on and off
    python bench/bench_viewer.py --only feed        # the viewer's own work per message

1. ``file``: the twin runs paper-20-robots for 10 minutes (no stop at convergence) into a
   raw log and its viewer file; printed: the scene's message rate and size per message
   (mean, p99), the file sizes, the messages per topic kind, and how fast the file's
   scene reads back (mcap's reader and json.loads: a lower bound of a viewer's work).
2. ``recorder``: paired ``swarm launch`` runs at N = 20 (recording on, stop at a fixed
   window), one with the viewer file and one without (``--no-viewer``), in alternating
   order; the recorder process's CPU (utime + stime over the window, from /proc) of
   each, and their ratio.  Target: the viewer file costs at most 20 % more.
3. ``live``: paired launches at N = 20, recording on, one with ``--foxglove`` and a
   WebSocket client subscribed to every channel (in this process, so not counted), one
   without; the CPU of every process of the launch (hub, observer, supervisor,
   recorder, agents) over the window.  Target: the live view adds under 5 %.
4. ``feed``: in one process, the recorder's drain on the messages of a twin log (raw
   writes alone, then with the viewer): CPU per message.

The machine is shared: compare the two rows of one pair, and pairs of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_emulator import _cpu_s, _cpu_times  # noqa: E402

from swarm.mission.scenario import load_scenario  # noqa: E402


def _steal(s0, s1) -> float:
    d = [b - a for a, b in zip(s0, s1, strict=True)]
    return 100.0 * d[7] / max(1, sum(d))


# --- 1. the file ---------------------------------------------------------------------------

def bench_file(minutes: float, tmp: Path) -> None:
    from mcap.reader import make_reader

    from swarm.log.mcaplog import McapRecorder, run_metadata
    from swarm.log.viewer import SceneInfo, ViewerFeed, ViewerFile
    from swarm.sim.twin import run_twin

    sc = load_scenario("paper-20-robots").with_overrides(duration_s=60.0 * minutes)
    md = run_metadata(sc, sys.argv, "sim")
    raw_p, view_p = tmp / "run.mcap", tmp / "run.foxglove.mcap"
    rec = McapRecorder(raw_p, metadata=md)
    view = ViewerFile(view_p, metadata=md)
    feed = ViewerFeed(SceneInfo.from_metadata(md), [view])
    spent = [0.0]

    def sink(key: str, msg: dict, recv_ns: int) -> None:
        rec.write_message(key, msg, recv_ns)
        t0 = time.process_time()
        feed.write_message(key, msg, recv_ns)
        spent[0] += time.process_time() - t0

    t0 = time.perf_counter()
    res = run_twin(sc, sink=sink, stop_when_converged=False)
    wall = time.perf_counter() - t0
    rec.close()
    t1 = time.process_time()
    view.close()
    spent[0] += time.process_time() - t1
    print(f"twin: {sc.robots} robots, {sc.duration_s:.0f} s simulated in {wall:.1f} s "
          f"({res.summary['robot_ticks']} robot ticks); the viewer's share "
          f"{spent[0]:.1f} s CPU")
    sizes: dict[str, list[int]] = {}
    times: dict[str, list[int]] = {}
    with open(view_p, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            kind = ch.topic if not ch.topic.startswith(("/robot/", "/group/")) else (
                "/robot/*/state" if ch.topic.startswith("/robot/") else
                "/group/*/" + ch.topic.rsplit("/", 1)[1])
            sizes.setdefault(kind, []).append(len(m.data))
            times.setdefault(kind, []).append(m.log_time)
    span = (max(max(t) for t in times.values()) - min(min(t) for t in times.values())) * 1e-9
    print(f"raw log {raw_p.stat().st_size / 1e6:.1f} MB, viewer file "
          f"{view_p.stat().st_size / 1e6:.1f} MB, span {span:.0f} s")
    print(f"{'topic':20s} {'messages':>9s} {'rate Hz':>8s} {'mean B':>8s} {'p99 B':>8s} "
          f"{'MB (raw JSON)':>14s}")
    for k in sorted(sizes):
        v = np.asarray(sizes[k])
        t = np.asarray(times[k])
        rate = (len(t) - 1) / ((t.max() - t.min()) * 1e-9) if len(t) > 1 else 0.0
        print(f"{k:20s} {len(v):9d} {rate:8.2f} {v.mean():8.0f} {np.percentile(v, 99):8.0f} "
              f"{v.sum() / 1e6:14.1f}")
    t0 = time.perf_counter()
    n = 0
    with open(view_p, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(topics=["/scene", "/tf"]):
            json.loads(m.data)
            n += 1
    dt = time.perf_counter() - t0
    print(f"read back /scene and /tf: {n} messages in {dt:.1f} s ({n / dt:,.0f} msg/s, "
          f"{n / 2 / span:.1f} scenes per second of run)")


# --- 2 and 3. launches -------------------------------------------------------------------------

class _AllTopicsClient(threading.Thread):
    """A Foxglove WebSocket client that subscribes to every channel advertised."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.messages = 0
        self.halt = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
                subs = 0
                while not self.halt.is_set():
                    try:
                        frame = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        m = json.loads(frame)
                        if m["op"] == "advertise":
                            new = []
                            for ch in m["channels"]:
                                subs += 1
                                new.append({"id": subs, "channelId": ch["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    elif frame[0] == 1:
                        self.messages += 1
        except Exception as exc:  # the launch ended
            print(f"  (client: {type(exc).__name__})", file=sys.stderr)


def _launch(window_s: float, viewer: bool, live: bool, tmp: Path, n: int = 20) -> dict:
    from rich.console import Console

    from swarm.launch.launcher import LaunchOptions, run_launch
    from swarm.net.ports import free_port, wait_for_port

    sc = load_scenario("paper-20-robots").with_overrides(robots=n, duration_s=window_s + 6.0)
    args = ["paper-20-robots", "-n", str(n), "--duration", str(window_s + 6.0)]
    view_port = free_port() if live else None
    s: dict = {"c0": None}
    client: list[_AllTopicsClient] = []

    def cpu(launcher) -> dict[str, float]:
        return {f"{c.role}-{c.ident}": _cpu_s(c.proc.pid) for c in launcher.children
                if c.proc is not None}

    def sampler(launcher, elapsed: float) -> None:
        if live and not client and wait_for_port("127.0.0.1", view_port, 0.1):
            client.append(_AllTopicsClient(f"ws://127.0.0.1:{view_port}"))
            client[0].start()
        if s["c0"] is None and elapsed >= 4.0:
            s.update(c0=cpu(launcher), t0=time.monotonic(), st0=_cpu_times())
        elif s["c0"] is not None and elapsed <= window_s + 4.0:
            s.update(c1=cpu(launcher), t1=time.monotonic(), st1=_cpu_times())

    record = tmp / f"r-{time.monotonic_ns()}.mcap"
    opts = LaunchOptions(scenario=sc, scenario_args=args, headless=True,
                         stop_when_converged=False, sampler=sampler, record=str(record),
                         viewer=viewer, live=("127.0.0.1", view_port) if live else None,
                         log_dir=tmp / "logs")
    run_launch(opts, console=Console(file=open(os.devnull, "w")))  # noqa: SIM115
    if client:
        client[0].halt.set()
    span = s["t1"] - s["t0"]
    per = {k: (s["c1"][k] - s["c0"][k]) / span for k in s["c0"] if k in s["c1"]}
    return {"recorder": per.get("recorder-0", float("nan")), "total": sum(per.values()),
            "agents": sum(v for k, v in per.items() if k.startswith("agent")),
            "steal": _steal(s["st0"], s["st1"]),
            "client_messages": client[0].messages if client else 0}


def bench_pairs(mode: str, repeat: int, window_s: float, tmp: Path) -> None:
    rows = []
    for k in range(repeat):
        order = (False, True) if k % 2 == 0 else (True, False)
        pair = {}
        for on in order:
            if mode == "recorder":
                pair[on] = _launch(window_s, viewer=on, live=False, tmp=tmp)
            else:
                pair[on] = _launch(window_s, viewer=True, live=on, tmp=tmp)
        rows.append(pair)
        key = "recorder" if mode == "recorder" else "total"
        off, on = pair[False][key], pair[True][key]
        extra = (f", client got {pair[True]['client_messages']} messages; recorder "
                 f"{pair[False]['recorder']:.4f} -> {pair[True]['recorder']:.4f} cores"
                 if mode == "live" else "")
        print(f"pair {k + 1}: {key} CPU {off:.4f} cores without, {on:.4f} with: "
              f"x{on / off:.3f} (steal {pair[False]['steal']:.1f} / "
              f"{pair[True]['steal']:.1f} %{extra})", flush=True)
    key = "recorder" if mode == "recorder" else "total"
    ratios = [r[True][key] / r[False][key] for r in rows]
    print(f"{mode}: ratio with/without over {repeat} pairs: median x{statistics.median(ratios):.3f}"
          f", min x{min(ratios):.3f}, max x{max(ratios):.3f}")


# --- 4. the feed in one process -------------------------------------------------------------------

def bench_feed(tmp: Path) -> None:
    from swarm.log.mcaplog import McapRecorder, read_raw, run_metadata
    from swarm.log.viewer import SceneInfo, ViewerFeed, ViewerFile
    from swarm.observer.recorder import publish_time_of
    from swarm.sim.twin import run_twin

    sc = load_scenario("paper-20-robots").with_overrides(duration_s=30.0)
    md = run_metadata(sc, sys.argv, "sim")
    rec = McapRecorder(tmp / "feed.mcap", metadata=md)
    run_twin(sc, sink=rec.write_message, stop_when_converged=False)
    rec.close()
    raw = read_raw(tmp / "feed.mcap")
    items = [(raw.topics[raw.channel[i]], raw.data[i], int(raw.log_time[i]))
             for i in raw.order().tolist()]
    for label, viewer in (("raw only", False), ("raw + viewer", True)) * 2:
        out = McapRecorder(tmp / "o.mcap")
        view = ViewerFile(tmp / "o.foxglove.mcap") if viewer else None
        feed = ViewerFeed(SceneInfo.from_metadata(md), [view]) if viewer else None
        t0 = time.process_time()
        for a in range(0, len(items), 1000):
            batch = [(k, d, t, publish_time_of(d, t)) for k, d, t in items[a:a + 1000]]
            out.write_raw_many(batch)
            if feed is not None:
                for k, d, t, _ in batch:
                    feed.feed_raw(k, d, t)
        out.close()
        if view is not None:
            view.close()
        dt = time.process_time() - t0
        print(f"{label:14s} {dt / len(items) * 1e6:7.1f} us CPU per message "
              f"({len(items)} messages)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("file", "recorder", "live", "feed"))
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the file run")
    ap.add_argument("--repeat", type=int, default=3, help="pairs of launches")
    ap.add_argument("--window", type=float, default=20.0, help="seconds measured per launch")
    args = ap.parse_args()
    print(f"bench_viewer: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.only in (None, "feed"):
            bench_feed(tmp)
        if args.only in (None, "file"):
            bench_file(args.minutes, tmp)
        if args.only in (None, "recorder"):
            bench_pairs("recorder", args.repeat, args.window, tmp)
        if args.only in (None, "live"):
            bench_pairs("live", args.repeat, args.window, tmp)


if __name__ == "__main__":
    main()
