"""Zenoh's CPU per received sample, in a robot's runtime: samples spread out, and in bursts.

    python bench/bench_receive.py [--window 20] [--repeat 2]

Nothing runs but the hub (``swarm hub`` on a free loopback port), one publisher process
(20 keys at 20 Hz, 300-byte payloads with a 49-byte attachment, like robot states) and
one receiver process.  The receiver is set up as a robot is: Zenoh on one thread
(:data:`swarm.net.zenoh_bus.ONE_THREAD_RUNTIME`), 7 of the keys into ring buffers, drained
every 50 ms.  Its threads' CPU over the window, per received sample, is printed for two
publishers:

- ``spread``: each key at its own phase, as robots tick (one sample arrives at a time);
- ``burst``: the 20 keys published back to back every 50 ms (the samples arrive together).

The difference is what the wake-up per sample costs (docs/architecture.md, "Cost of a
robot").  The machine is shared: compare the rows of one run.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

KEYS = 20
RECEIVED = 7
PERIOD_S = 0.05


def _bus(endpoint: str):
    from swarm.net.zenoh_bus import Bus

    return Bus("bench", connect=[endpoint]).open()


def publish(endpoint: str, mode: str, seconds: float) -> None:
    bus = _bus(endpoint)
    keys = [f"bench/robot/{i}/state" for i in range(KEYS)]
    data, att = bytes(300), bytes(49)
    end = time.monotonic() + seconds
    due = [time.monotonic() + (0.0 if mode == "burst" else random.random() * PERIOD_S)
           for _ in range(KEYS)]
    while time.monotonic() < end:
        i = min(range(KEYS), key=due.__getitem__)
        wait = due[i] - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if mode == "burst":
            for k in keys:
                bus.put_bytes(k, data, att)
            due = [d + PERIOD_S for d in due]
        else:
            bus.put_bytes(keys[i], data, att)
            due[i] += PERIOD_S
    bus.close()


def receive(endpoint: str, window: float) -> None:
    import threading

    from swarm.net.profile import thread_ticks
    from swarm.net.zenoh_bus import ONE_THREAD_RUNTIME, use_runtime

    use_runtime(ONE_THREAD_RUNTIME)
    bus = _bus(endpoint)
    subs = [bus.subscribe_drained(f"bench/robot/{i}/state", None, 64).sub
            for i in range(RECEIVED)]
    time.sleep(2.0)  # the publisher's first samples, and the session settled
    for sub in subs:
        while sub.try_recv() is not None:
            pass
    main = threading.get_native_id()
    before, n, end = thread_ticks(main_tid=main), 0, time.monotonic() + window
    while time.monotonic() < end:
        time.sleep(PERIOD_S)
        for sub in subs:
            while sub.try_recv() is not None:
                n += 1
    after = thread_ticks(main_tid=main)
    hz = os.sysconf("SC_CLK_TCK")
    parts = {k: (v - before.get(k, 0)) * 1e6 / hz / max(n, 1) for k, v in after.items()}
    print(f"{n} {' '.join(f'{k}={v:.1f}' for k, v in sorted(parts.items()))}", flush=True)
    bus.close()


def run(mode: str, window: float) -> tuple[int, dict[str, float]]:
    from swarm.net.ports import free_port, wait_for_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    me = [sys.executable, str(Path(__file__).resolve())]
    hub = subprocess.Popen([sys.executable, "-m", "swarm", "hub", "--port", str(port)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [hub]
    try:
        if not wait_for_port("127.0.0.1", port, 15.0):
            raise SystemExit("the hub did not listen")
        procs.append(subprocess.Popen([*me, "--publish", mode, "--endpoint", endpoint,
                                       "--seconds", str(window + 6)]))
        out = subprocess.run([*me, "--receive", "--endpoint", endpoint, "--window",
                              str(window)], capture_output=True, text=True, timeout=window + 60)
        n_s, *fields = out.stdout.split()
        return int(n_s), {k: float(v) for k, v in (f.split("=") for f in fields)}
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=20.0, help="seconds measured per row")
    ap.add_argument("--repeat", type=int, default=2, help="rows per publisher, in turns")
    ap.add_argument("--publish", choices=("spread", "burst"), help=argparse.SUPPRESS)
    ap.add_argument("--receive", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        return publish(args.endpoint, args.publish, args.seconds)
    if args.receive:
        return receive(args.endpoint, args.window)
    print(f"CPU per received sample, us (a robot's runtime; {RECEIVED} of {KEYS} keys at "
          f"{1 / PERIOD_S:.0f} Hz; rings drained every {PERIOD_S * 1e3:.0f} ms)")
    print(f"{'publisher':10} {'samples':>8} {'Zenoh app':>10} {'main':>8} {'all':>8}")
    for _ in range(args.repeat):
        for mode in ("spread", "burst"):
            n, parts = run(mode, args.window)
            app = sum(v for k, v in parts.items() if k not in ("main", "python"))
            print(f"{mode:10} {n:8d} {app:10.1f} {parts.get('main', 0.0):8.1f} "
                  f"{sum(parts.values()):8.1f}", flush=True)


if __name__ == "__main__":
    main()
