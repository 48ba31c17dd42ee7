"""The floor of the emulator's latency: one message through the hub to K receivers.

    python bench/bench_fanout.py                  # K = 1, 5, 20 at 20 Hz
    python bench/bench_fanout.py --k 1 20 50 --rate 10 --window 10
    python bench/bench_fanout.py --compare --repeat 3   # plain and --secure in turns

Nothing runs but the hub (``swarm hub`` on a free loopback port), one publisher (this
process, publishing an abstract state like the observer's at ``--rate``) and K
receiver processes.  As in ``swarm launch``, receivers 0, 5, 10, ... (``--probe-every``)
subscribe the way a latency probe does (:meth:`swarm.net.zenoh_bus.Bus.subscribe`,
``direct=True``: validation and a Python handler on Zenoh's thread) and keep receive
time minus the sender's wall clock; the others read into a ring, as a robot does.
So the figures are the same quantity as ``net_latency_ms`` of ``swarm launch``,
without any control loop competing for the CPU.

- K = 1 is the cost of one hop (a robot's state to the observer);
- K = 20 is the observer's abstract state to 20 robots: every receiver's process
  wakes up for the message, and on 2 cores those wake-ups take turns, so the
  median receiver sees about half of them.

So ``K = 1`` plus ``K = N`` medians is what the robot -> observer -> robot path of
``bench_emulator.py`` costs at best on this machine, the floor under its
``r-o-r`` column.  Steal (the hypervisor's time for other guests) is printed; rows
with more than a few % are not comparable.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
try:
    import swarm  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without installing the package
    sys.path.insert(0, str(ROOT))

from _hub import running_hub  # noqa: E402 (bench/, beside this script)

from swarm.net.zenoh_bus import Bus  # noqa: E402
from swarm.wire import abstract_msg, keys  # noqa: E402

PREFIX = "fanout"


def _connect(port: int, secure: str | None) -> list[str]:
    return [f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"]


def _identity(secure: str | None, role: str, ident: int = 0):
    from swarm.net.security import KeyDir

    return None if not secure else KeyDir.load(secure).identity(role, ident)


def receiver(port: int, ident: int, probe: bool, secure: str | None = None) -> None:
    """A receiver process until its stdin closes.

    A probe records latencies and prints them as JSON at the end; the others read
    into a ring, as a robot that is not a probe does (no Python runs per message).
    Each declares a token once the first (warm-up, seq 0) message has arrived, so
    the publisher knows the path through the hub is up before it measures."""
    lat: list[float] = []
    first = threading.Event()

    def on_abstract(_key: str, m: dict, recv_ns: int) -> None:
        if m["seq"] > 0:
            lat.append((recv_ns - m["t_ns"]) * 1e-6)
        first.set()

    with Bus(PREFIX, connect=_connect(port, secure),
             identity=_identity(secure, "agent", ident)) as bus:
        key = keys.abstract(PREFIX, 0)
        if probe:
            bus.subscribe(key, on_abstract, "abstract_brief", direct=True)
            up = first.wait(60.0)
        else:
            ring = bus.subscribe_drained(key, "abstract_brief", 16)
            end = time.monotonic() + 60.0
            while not (up := ring.drain(lambda *_: None) > 0) and time.monotonic() < end:
                time.sleep(0.01)  # start-up only
        if up:
            bus.declare_alive("agent", ident)
        sys.stdin.read()  # the parent closes our stdin to end the run
    print(json.dumps(lat), flush=True)


def _steal() -> tuple[int, int]:
    v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    return v[7], sum(v)


def _message(seq: int, n: int) -> dict:
    """An abstract state of n robots, as the observer publishes it (n >= 3: fewer is
    not a valid abstract state)."""
    return abstract_msg(0, seq, time.time_ns(), [1.0, 2.0, 0.3, 0.5, 0.2], range(n),
                        lat_in_ms=0.5)


def run(port: int, k: int, rate_hz: float, window_s: float, probe_every: int,
        secure: str | None = None) -> dict:
    """K receivers (receivers 0, probe_every, ... probes), one publisher at ``rate_hz``
    for ``window_s``; the probes' latencies."""
    procs: list[subprocess.Popen] = []
    alive: set[str] = set()
    all_here = threading.Event()

    def on_alive(ident: str, up: bool) -> None:
        (alive.add if up else alive.discard)(ident)
        if len(alive) >= k:
            all_here.set()

    try:
        with Bus(PREFIX, connect=_connect(port, secure),
                 identity=_identity(secure, "observer")) as bus:
            bus.watch_alive("agent", on_alive)
            procs = [subprocess.Popen([sys.executable, __file__, "--receiver", str(port), str(i),
                                       str(int(i % probe_every == 0)), *([secure] if secure
                                                                        else [])],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                     for i in range(k)]
            key, period, seq = keys.abstract(PREFIX, 0), 1.0 / rate_hz, 0
            deadline = time.monotonic() + 60.0
            while not all_here.wait(period):  # warm-up (seq 0) until every one has one
                if time.monotonic() > deadline:
                    raise RuntimeError(f"only {len(alive)} of {k} receivers came up in 60 s")
                bus.put(key, _message(0, max(3, k)))
            s0 = _steal()
            nxt = time.monotonic()
            end = nxt + window_s
            while nxt < end:
                nxt += period
                time.sleep(max(0.0, nxt - time.monotonic()))
                seq += 1
                bus.put(key, _message(seq, max(3, k)))
            s1 = _steal()
            time.sleep(0.2)  # the last messages are still on their way
        per: list[list[float]] = []
        for p in procs:
            out, _ = p.communicate("", timeout=30)
            per.append(json.loads(out) if out.strip() else [])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
    pooled = sorted(v for lat in per for v in lat)
    return {"k": k, "sent": seq, "received": len(pooled),
            "median": statistics.median(pooled) if pooled else float("nan"),
            "p99": pooled[int(0.99 * (len(pooled) - 1))] if pooled else float("nan"),
            "receiver_medians": sorted(statistics.median(v) for v in per if v),
            "steal": (s1[0] - s0[0]) / max(1, s1[1] - s0[1])}


def main() -> None:
    if len(sys.argv) in (5, 6) and sys.argv[1] == "--receiver":
        receiver(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1",
                 sys.argv[5] if len(sys.argv) == 6 else None)
        return
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k", type=int, nargs="+", default=[1, 5, 20], help="receivers per row")
    ap.add_argument("--rate", type=float, default=20.0, help="messages per second (Hz)")
    ap.add_argument("--probe-every", type=int, default=5, metavar="P",
                    help="receivers 0, P, 2P, ... time each message, the others only read "
                         "it into a ring, as in swarm launch (default 5; 1: all time it)")
    ap.add_argument("--window", type=float, default=10.0, help="seconds measured per row")
    ap.add_argument("--compare", action="store_true",
                    help="plain and secure (mutual TLS + access control) hubs in turns")
    ap.add_argument("--repeat", type=int, default=3, help="pairs per K with --compare")
    args = ap.parse_args()
    if args.probe_every < 1 or min(args.k) < 1 or args.rate <= 0 or args.window <= 0:
        ap.error("--k and --probe-every need integers >= 1, --rate and --window > 0")
    if args.compare:
        compare(args)
        return
    with running_hub("bench_fanout") as port:
        print(f"one message through the hub to K receivers at {args.rate:g} Hz "
              f"(ms, receive time minus send time; {args.window:g} s per row)")
        print(f"{'K':>4} {'sent':>5} {'recvd':>6} {'median':>7} {'p99':>6} "
              f"{'first':>6} {'middle':>6} {'last':>6} {'steal%':>6}")
        rows = {}
        for k in args.k:
            r = run(port, k, args.rate, args.window, args.probe_every)
            rows[k] = r
            m = r["receiver_medians"] or [float("nan")]
            print(f"{k:>4} {r['sent']:>5} {r['received']:>6} {r['median']:>7.2f} "
                  f"{r['p99']:>6.2f} {m[0]:>6.2f} {m[len(m) // 2]:>6.2f} {m[-1]:>6.2f} "
                  f"{100 * r['steal']:>6.1f}", flush=True)
        print("first / middle / last: the receivers' own medians, sorted")
        if 1 in rows:
            for k in (k for k in args.k if k > 1):
                print(f"floor of robot -> observer -> robot at N = {k}: "
                      f"{rows[1]['median'] + rows[k]['median']:.2f} ms "
                      f"(K = 1 median + K = {k} median)")


def compare(args) -> None:
    """Plain and secure rows in turns, for each K: the medians and their difference."""
    import tempfile

    from swarm.net.security import create_key_dir

    keys_dir = str(create_key_dir(Path(tempfile.mkdtemp(prefix="fanout-keys-")) / "k",
                                  robots=max(args.k)).path)
    print(f"one message through the hub to K receivers at {args.rate:g} Hz, plain vs secure "
          f"(mutual TLS + access control), in turns (ms; {args.window:g} s per row)")
    print(f"{'K':>4} {'pair':>4} {'plain':>7} {'secure':>7} {'diff':>6} {'steal%':>6}")
    for k in args.k:
        diffs = []
        for rep in range(args.repeat):
            med = {}
            for mode in ("plain", "secure"):
                sec = keys_dir if mode == "secure" else None
                with running_hub("bench_fanout", secure=sec, prefix=PREFIX) as port:
                    r = run(port, k, args.rate, args.window, args.probe_every, sec)
                med[mode] = r["median"]
            diffs.append(med["secure"] - med["plain"])
            print(f"{k:>4} {rep + 1:>4} {med['plain']:>7.3f} {med['secure']:>7.3f} "
                  f"{diffs[-1]:>+6.3f} {100 * r['steal']:>6.1f}", flush=True)
        print(f"K = {k}: secure - plain, median {statistics.median(diffs):+.3f} ms "
              f"(min {min(diffs):+.3f}, max {max(diffs):+.3f})", flush=True)


if __name__ == "__main__":
    main()
