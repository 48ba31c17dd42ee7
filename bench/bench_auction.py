"""Benchmark of the split auction over Zenoh (docs/architecture.md, "Splits and merges").

The supervisor's market auction (:class:`swarm.mission.auction.AuctionRounds`, as the
supervisor node runs it) sends its rounds as one Zenoh ``get`` to every robot's bid
queryable.  Here a hub subprocess (``swarm hub`` on a free loopback port) and, in this
process, N bidder sessions (one Zenoh client session per robot, each with a queryable
answered by a robot node's own bid handler, :meth:`swarm.nodes.robot.RobotNode.bid`, from
a fixed position) and one supervisor session.

Two layouts of N robots packed about epsilon = 0.6 m apart in a 2:1 rectangle, split
in two along the major axis (:func:`swarm.mission.auction.split_goals` of the group's abstract
state, so the subgroup centres are mu -+ sqrt(s1) e):

* ``centred``: the group is where the split is computed for (the usual case);
* ``shifted``: the group stands 1 m off along the major axis (it has not reached the
  goal when the split is triggered), so most robots prefer the same subgroup and the
  identical slots of that subgroup are fought over in eps steps (a long price war).

For each N and layout: rounds, messages (queries + replies), median wall time per
auction over a few repetitions, time per round, whether every robot was assigned
(the supervisor gives up after ``MAX_ROUNDS``), and the in-process
:func:`swarm.mission.auction.auction` on the same benefits for comparison.
Run: ``python bench/bench_auction.py [--n 20 50] [--reps 5] [--eps 0.01]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
try:
    import swarm  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without installing the package
    sys.path.insert(0, str(ROOT))

from _hub import running_hub  # noqa: E402 (bench/, beside this script)

from swarm.core.abstraction import abstract_state  # noqa: E402
from swarm.mission.auction import (  # noqa: E402
    MAX_ROUNDS,
    AuctionRounds,
    AuctionState,
    auction,
    half_capacities,
    run_rounds,
    split_benefit,
    split_goals,
)
from swarm.net.zenoh_bus import Bus  # noqa: E402
from swarm.nodes.robot import RobotConfig, RobotNode  # noqa: E402
from swarm.wire import bid_request, keys  # noqa: E402

PREFIX = "swarm"
SPACING_M = 0.6


def layout(n: int, shift_m: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) robot positions and (2, 2) subgroup centres.

    Robots on a jittered grid SPACING_M apart, twice as long (x) as wide; the centres
    are those of the split of the group's abstract state, then the robots are moved by
    ``shift_m`` along x.
    """
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(2 * n)))
    rows = int(np.ceil(n / cols))
    gx, gy = np.meshgrid(np.arange(cols), np.arange(rows))
    grid = np.column_stack((gx.ravel(), gy.ravel()))[:n].astype(float) * SPACING_M
    q = grid - grid.mean(axis=0) + rng.uniform(-0.1, 0.1, (n, 2))
    centres = split_goals(abstract_state(q), n)[:, :2]
    return q + np.array([shift_m, 0.0]), centres


def make_handler(rid: int, position: np.ndarray):
    """The robot's side of a round: a robot node's own bid handler, at ``position``."""
    node = RobotNode(RobotConfig(rid=rid, pose=(float(position[0]) - 0.1, float(position[1]),
                                                0.0), period_s=0.1, phase=0.0, prefix=PREFIX))
    return lambda _key, req: node.bid(req)


def _probe(n: int) -> dict:
    return bid_request(0, 0, 0, list(range(n)), [], [(0.0, 0.0)], [0], [0.0], 1.0)


def wait_visible(sup: Bus, n: int, deadline_s: float = 30.0) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if len(sup.query(keys.robot_bids(PREFIX), _probe(n), "bid_reply", 1.0)) == n:
            return True
    return False


def run_auction(sup: Bus, n: int, caps, centres, eps: float, timeout_s: float,
                auction_id: int):
    """The rounds of one auction, as the supervisor node sends them."""
    a = AuctionRounds(auction_id, 0, range(n), caps, centres, eps)
    while not a.finished:
        a.replies(sup.query(keys.robot_bids(PREFIX), a.request(bid_request), "bid_reply",
                            timeout_s))
    return a.result()


def bench_one(connect: list[str], n: int, shift_m: float, eps: float, reps: int,
              timeout_s: float) -> dict:
    q, centres = layout(n, shift_m)
    caps = half_capacities(n)
    benefit = split_benefit(q, centres)
    # in process: the same Jacobi rounds
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        auction(benefit, caps, eps)
        times.append(time.perf_counter() - t0)
    state = AuctionState.initial(caps, n)
    run_rounds(state, benefit, eps)
    row = {"n": n, "shift_m": shift_m, "rounds_inproc": state.rounds,
           "inproc_s": statistics.median(times)}

    buses: list[Bus] = []
    sup = Bus(PREFIX, connect=connect)
    try:
        t0 = time.perf_counter()
        for rid in range(n):
            b = Bus(PREFIX, connect=connect).open()
            b.queryable(keys.robot_bid(PREFIX, rid), "bid_request", make_handler(rid, q[rid]))
            buses.append(b)
        sup.open()
        if not wait_visible(sup, n):
            raise RuntimeError(f"not all {n} bid queryables became visible")
        row["sessions_s"] = time.perf_counter() - t0
        walls, stats = [], {}
        for k in range(reps):
            t0 = time.perf_counter()
            parts, stats = run_auction(sup, n, caps, centres, eps, timeout_s, k + 1)
            walls.append(time.perf_counter() - t0)
            row["complete"] = sorted(r for p in parts for r in p) == list(range(n))
            row["out"] = len(stats["out"])
        row.update(rounds=stats["rounds"], messages=stats["messages"],
                   wall_s=statistics.median(walls), wall_min_s=min(walls),
                   wall_max_s=max(walls))
    finally:
        sup.close()
        for b in buses:
            b.close()
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[20, 50], help="robots (default 20 50)")
    ap.add_argument("--reps", type=int, default=5, help="auctions per case (default 5)")
    ap.add_argument("--eps", type=float, default=0.01, help="bid increment (default 0.01)")
    ap.add_argument("--round-timeout", type=float, default=0.25,
                    help="round deadline in s (default 0.25, as split-auction.toml)")
    args = ap.parse_args()

    rows = []
    with running_hub("bench_auction") as port:
        connect = [f"tcp/127.0.0.1:{port}"]
        for n in args.n:
            for shift in (0.0, 1.0):
                rows.append(bench_one(connect, n, shift, args.eps, args.reps,
                                      args.round_timeout))

    print(f"split auction over Zenoh (hub on loopback, one client session per robot), "
          f"eps = {args.eps}, round deadline {args.round_timeout} s, median of {args.reps}; "
          f"the supervisor stops at MAX_ROUNDS = {MAX_ROUNDS}")
    head = (f"{'N':>4} {'layout':>8} {'rounds':>7} {'messages':>9} {'wall ms':>9} "
            f"{'min-max ms':>13} {'ms/round':>9} {'complete':>9} {'in-proc rounds':>15} "
            f"{'in-proc ms':>11}")
    print(head)
    print("-" * len(head))
    for r in rows:
        name = "centred" if r["shift_m"] == 0 else "shifted"
        span = f"{r['wall_min_s'] * 1e3:.0f}-{r['wall_max_s'] * 1e3:.0f}"
        print(f"{r['n']:>4} {name:>8} {r['rounds']:>7} {r['messages']:>9} "
              f"{r['wall_s'] * 1e3:>9.1f} {span:>13} "
              f"{r['wall_s'] * 1e3 / max(r['rounds'], 1):>9.2f} "
              f"{'yes' if r['complete'] else 'NO':>9} {r['rounds_inproc']:>15} "
              f"{r['inproc_s'] * 1e3:>11.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
