"""Recorder throughput (README, "Benchmarks": >= 50,000 messages/s without loss).

1. In process: McapRecorder.write_raw in a loop on robot-state-sized payloads (and
   with the recorder's per-message work: reading t_ns), then the file read back.
2. End to end: a hub and a ``swarm record`` subprocess; this process publishes
   robot states of 20 robots at increasing rates, each rate on its own key prefix,
   then stops the recorder with SIGINT and counts what reached the file.

Usage: python bench/bench_recorder.py [--rates 10000,25000,50000,75000] [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from swarm.core.qp import QPReport  # noqa: E402
from swarm.core.tick import TickResult  # noqa: E402
from swarm.log.mcaplog import McapRecorder, read_raw  # noqa: E402
from swarm.net.ports import free_port, wait_for_port  # noqa: E402
from swarm.net.zenoh_bus import Bus  # noqa: E402
from swarm.observer.recorder import publish_time_of  # noqa: E402
from swarm.wire import encode, keys, robot_state_msg  # noqa: E402


def state_payload(rid: int, seq: int) -> bytes:
    """A robot state as the robots send it (about 480 bytes of msgpack)."""
    a = 0.001 * seq
    tick = TickResult(0.2891, -0.4123, np.array([0.123456789, -0.0456789]),
                      np.array([0.98765, 1.23456]), np.array([0.1111, 0.0222]),
                      np.array([0.3333, 0.4444]),
                      QPReport("solved", True, True, False, 2, False, 0.0, 0.0, 12), 3, 0.0456,
                      0.01, False, "run")
    return encode(robot_state_msg(
        rid, seq, time.time_ns(), 0, [1.234567 + a, -2.345678 - a, 0.456789],
        [1.3345 + a, -2.2456 + a], tick, 0.0833, 0.0834, 0.0213, 0.0456,
        extra={"lat_abstract_ms": 0.81, "lat_neighbour_ms": 0.93, "tick_ms": 0.6, "missed": 0,
               "invalid": 0, "pid": 12345, "lost": 0}))


def bench_write(n: int, tmp: Path) -> None:
    payloads = [(keys.robot_state("swarm", i % 20), state_payload(i % 20, i))
                for i in range(2000)]
    size = len(payloads[0][1])
    for label, with_t in (("write_raw", False), ("write_raw + t_ns lookup", True)):
        path = tmp / "write.mcap"
        rec = McapRecorder(path)
        t0 = time.perf_counter()
        for i in range(n):
            key, data = payloads[i % 2000]
            pt = publish_time_of(data, i) if with_t else i
            rec.write_raw(key, data, i, pt)
            if i % 50000 == 49999:
                rec.flush()
        rec.close()
        dt = time.perf_counter() - t0
        mb = path.stat().st_size / 1e6
        print(f"{label:28s} {n / dt:10,.0f} msg/s  ({n} x {size} B in {dt:.2f} s, "
              f"file {mb:.1f} MB)")
    t0 = time.perf_counter()
    raw = read_raw(path)
    dt = time.perf_counter() - t0
    print(f"{'read back (bulk, unsorted)':28s} {len(raw) / dt:10,.0f} msg/s")


def _publish_at(bus: Bus, prefix: str, rate: float, seconds: float) -> tuple[int, float]:
    """Publish robot states of 20 robots at ``rate`` msg/s; returns (sent, achieved rate)."""
    total = int(rate * seconds)
    payloads = [state_payload(i % 20, i) for i in range(400)]
    keys_ = [keys.robot_state(prefix, i) for i in range(20)]
    sent = 0
    t0 = time.perf_counter()
    while sent < total:
        due = min(total, int((time.perf_counter() - t0) * rate) + 1)
        while sent < due:
            bus.put_bytes(keys_[sent % 20], payloads[sent % 400])
            sent += 1
        if sent < total:
            time.sleep(0.0005)
    return sent, sent / (time.perf_counter() - t0)


_COUNTER = """
import sys, threading
sys.path.insert(0, sys.argv[4])
from swarm.net.signals import stop_on_signals
from swarm.net.zenoh_bus import Bus
stop = stop_on_signals()
counts = {}
def on_sample(key, data, recv_ns):
    p = key.rsplit("/", 3)[0]
    counts[p] = counts.get(p, 0) + 1
with Bus(sys.argv[2], connect=[sys.argv[1]]) as bus:
    bus.subscribe_raw(sys.argv[2] + "/**", on_sample)
    bus.declare_alive("recorder", 0)
    while not stop.wait(0.1):
        pass
open(sys.argv[3], "w").write(repr(counts))
"""


def bench_end_to_end(rates: list[float], seconds: float, tmp: Path, baseline: bool) -> None:
    """Publish at each rate through a hub to ``swarm record`` (or, as a baseline, to a
    subscriber that only counts: the ceiling of Zenoh's Python callbacks here)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    path = tmp / ("count.txt" if baseline else "e2e.mcap")
    cmd = [sys.executable, "-m", "swarm"]
    hub = subprocess.Popen([*cmd, "hub", "--port", str(port)], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rec = None
    sent: dict[str, tuple[int, float, float]] = {}
    try:
        if not wait_for_port("127.0.0.1", port, 20):
            raise SystemExit("the hub did not start")
        if baseline:
            rec = subprocess.Popen([sys.executable, "-c", _COUNTER, endpoint, "bench", str(path),
                                    str(ROOT)], cwd=ROOT)
        else:
            rec = subprocess.Popen([*cmd, "record", str(path), "--connect", endpoint,
                                    "--prefix", "bench", "--quiet"], cwd=ROOT,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with Bus("bench", connect=[endpoint]) as bus:
            up = threading.Event()
            bus.watch_alive("recorder", lambda _i, alive: up.set() if alive else None)
            if not up.wait(20):
                raise SystemExit("the subscriber did not start")
            for k, rate in enumerate(rates):
                prefix = f"bench/r{k}"
                n, achieved = _publish_at(bus, prefix, rate, seconds)
                sent[prefix] = (n, rate, achieved)
                time.sleep(1.5)  # let the subscriber drain before the next rate
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
    finally:
        for p in (rec, hub):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    if baseline:
        import ast

        got_by = ast.literal_eval(path.read_text())
        print(f"baseline: publisher -> hub -> subscriber that only counts ({seconds:g} s per "
              "rate)")
    else:
        counts = read_raw(path).counts()
        got_by = {}
        for t, c in counts.items():
            p = t.rsplit("/", 3)[0]
            got_by[p] = got_by.get(p, 0) + c
        print(f"end to end: publisher -> hub -> swarm record -> MCAP ({seconds:g} s per rate)")
    print(f"{'target msg/s':>14} {'sent msg/s':>12} {'sent':>9} {'received':>9} {'lost':>7}")
    for prefix, (n, rate, achieved) in sent.items():
        got = got_by.get(prefix, 0)
        print(f"{rate:14,.0f} {achieved:12,.0f} {n:9d} {got:9d} {n - got:7d}"
              f"  ({(n - got) / n:.2%})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="10000,25000,50000,75000")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the counting-subscriber baseline")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("-n", type=int, default=200_000, help="messages for the in-process loop")
    args = ap.parse_args()
    print(f"bench_recorder: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as d:
        bench_write(args.n, Path(d))
        rates = [float(r) for r in args.rates.split(",")]
        bench_end_to_end(rates, args.seconds, Path(d), baseline=False)
        if not args.no_baseline:
            bench_end_to_end(rates, args.seconds, Path(d), baseline=True)


if __name__ == "__main__":
    main()
