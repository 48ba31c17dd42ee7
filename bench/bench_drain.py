"""Benchmark of an agent's drain of neighbour states: prints figures, asserts nothing.

    python bench/bench_drain.py [--neighbours 30] [--rounds 300]

One Zenoh session (peer mode, no network: Zenoh delivers locally) publishes
``--neighbours`` robot states with their 49-byte briefs on a cell key, then a ring
subscription on that key is drained, as an agent does once per tick, alternately by:

* drain:         ``Drained.drain``, a validated message dict per sample;
* drain_briefs:  ``Drained.drain_briefs``, the agents' path: plain brief fields.

Both store into a ``NeighbourTable``.  Figures are medians over the rounds of the time
per message, in microseconds, in a hot loop; a robot process that wakes with cold
caches pays about three times as much (README, "Scale").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.net.zenoh_bus import Bus  # noqa: E402
from swarm.nodes.table import NeighbourTable  # noqa: E402
from swarm.wire import encode, encode_brief, keys  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--neighbours", type=int, default=30, help="states per drain")
    ap.add_argument("--rounds", type=int, default=300, help="drains per reader")
    args = ap.parse_args()
    k = args.neighbours
    payload = encode({"pad": list(range(60))})  # about a state's size
    table = NeighbourTable(own_id=10 ** 6)
    times: dict[str, list[float]] = {"drain": [], "drain_briefs": []}
    with Bus("bench", mode="peer") as bus:
        sub = bus.subscribe_drained("bench/robot/*/state/cell/0/0", "robot_state_brief")
        readers = {
            "drain": lambda: sub.drain(
                lambda _k, m, _t: table.update(m["id"], m["p"], m["u"], m["t_ns"])),
            "drain_briefs": lambda: sub.drain_briefs(table.update_fields),
        }
        for i in range(2 * args.rounds):
            for rid in range(k):
                bus.put_bytes(keys.robot_state("bench", rid, (0, 0)), payload,
                              encode_brief(rid, 0, time.time_ns(), (1.0, 2.0), (0.1, 0.2)))
            name = "drain" if i % 2 == 0 else "drain_briefs"
            t0 = time.perf_counter_ns()
            n = readers[name]()
            dt = time.perf_counter_ns() - t0
            if n:
                times[name].append(dt / n / 1e3)
    print(f"{k} neighbour states per drain, {args.rounds} drains each (hot loop)")
    for name, v in times.items():
        print(f"  {name:13} median {np.median(v):6.2f} us per message   "
              f"p90 {np.percentile(v, 90):6.2f}")
    ratio = np.median(times["drain_briefs"]) / np.median(times["drain"])
    print(f"  drain_briefs / drain  {ratio:.2f}")


if __name__ == "__main__":
    main()
