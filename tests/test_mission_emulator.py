"""The mission over Zenoh: the split auction as rounds of queries answered by real robot
nodes' bid handlers, a bidder that vanishes mid-auction, and whole launches that split,
pass walls and merge (docs/architecture.md, "Splits"; swarm/mission/auction.py
AuctionRounds, swarm/nodes/robot.py RobotNode.bid, swarm launch).

Loopback only: a hub subprocess on a free port, every session a client of it.  Every
process started here is ended by PID in ``finally``, every thread joined.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import threading
import time

import numpy as np
import pytest
from helpers_proc import EXAMPLES, ROOT, end_process, swarm_cmd, wait_until
from scipy.optimize import linear_sum_assignment

from swarm.mission.auction import (
    AuctionRounds,
    AuctionState,
    eps_start_for,
    half_capacities,
    run_rounds,
    shrink_capacities,
    slot_groups,
    split_benefit,
)
from swarm.mission.groups import SplitRequest
from swarm.net.host import WallClock, run_node
from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus
from swarm.nodes.robot import RobotConfig, RobotNode
from swarm.wire import bid_request, keys

pytestmark = pytest.mark.slow

PREFIX = "swarm"
ROUND_TIMEOUT_S = 0.3
AUCTION_ID = 1
CENTRES = np.array([[-2.0, 0.0], [2.0, 0.0]])  # the two subgroups' desired centres


class Bidder(RobotNode):
    """A robot node at a fixed position (it has no goal, so it holds still) whose own
    bid handler answers; it notes the rounds it answered.

    ``silent_from``: from this round of auction ``AUCTION_ID`` on it answers no more, as
    a robot whose process hangs.
    """

    def __init__(self, rid: int, position: np.ndarray, silent_from: int | None) -> None:
        x, y = (float(v) for v in position)
        super().__init__(RobotConfig(rid=rid, pose=(x - 0.1, y, 0.0), period_s=0.1, phase=0.0,
                                     prefix=PREFIX))
        self.silent_from = silent_from
        self.rounds: list[int] = []

    def bid(self, req: dict) -> dict | None:
        if req["auction"] == AUCTION_ID and self.cfg.rid in req["members"]:
            if self.silent_from is not None and req["round"] >= self.silent_from:
                return None
            self.rounds.append(req["round"])
        return super().bid(req)


class Hosted:
    """A node run by the process host (swarm/net/host.py) on its own session, in a thread."""

    def __init__(self, node, connect: list[str]) -> None:
        self.node, self.stop = node, threading.Event()
        self.bus = Bus(PREFIX, connect=connect).open()
        clock = WallClock()
        node.next_ns = clock()
        self.thread = threading.Thread(target=run_node, args=(node, self.bus, clock, self.stop),
                                       daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.close()


def run_auction(sup: Bus, req: SplitRequest, before_round=None) -> tuple[list, dict]:
    """The supervisor's rounds (AuctionRounds, as SupervisorNode runs them) over queries."""
    a = AuctionRounds(AUCTION_ID, req.gid, req.members, req.capacities, req.centres, req.eps)
    while not a.finished:
        if before_round is not None:
            before_round(a.state.rounds)
        a.replies(sup.query(keys.robot_bids(PREFIX), a.request(bid_request), "bid_reply",
                            ROUND_TIMEOUT_S))
    return a.result()


def _probe(ids: list[int]) -> dict:
    """A round of no auction of the tests: every listed bidder answers with a hold."""
    return bid_request(0, 0, 0, ids, [], [(0.0, 0.0)], [0], [0.0], 1.0)


@pytest.fixture
def hub():
    """A hub subprocess on a free loopback port; yields its client endpoints."""
    port = free_port()
    proc = subprocess.Popen(swarm_cmd("hub", "--port", str(port)), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for_port("127.0.0.1", port, 30.0), "the hub did not listen"
        yield [f"tcp/127.0.0.1:{port}"]
    finally:
        end_process(proc)


def _answering(sup: Bus, ids: list[int]) -> int:
    return len(sup.query(keys.robot_bids(PREFIX), _probe(ids), "bid_reply", 1.0))


@contextlib.contextmanager
def bidders(connect: list[str], positions: np.ndarray, silent_from: dict[int, int] | None = None):
    """K hosted bidder nodes and a supervisor session that sees every bid queryable."""
    hosted: list[Hosted] = []
    sup = Bus(PREFIX, connect=connect)
    silent_from = silent_from or {}
    try:
        for rid, p in enumerate(positions):
            hosted.append(Hosted(Bidder(rid, p, silent_from.get(rid)), connect))
        sup.open()
        k = len(hosted)
        assert wait_until(lambda: _answering(sup, list(range(k))) == k, 30.0), \
            "not every bid queryable is visible to the supervisor"
        yield sup, hosted
    finally:
        sup.close()
        for h in hosted:
            h.close()


def _close_before(hosted: list[Hosted], sup: Bus, rid: int, rnd: int):
    """Close bidder ``rid``'s session just before round ``rnd`` and wait until its
    queryable is gone from the network: the robot vanished between rounds."""

    def before(r: int) -> None:
        if r == rnd:
            hosted[rid].close()
            assert wait_until(lambda: _answering(sup, [rid]) == 0, 10.0)

    return before


def _optimum(benefit: np.ndarray, capacities: np.ndarray) -> float:
    """Best total benefit (Hungarian method on the slot-expanded problem)."""
    slots = slot_groups(capacities)
    rows, cols = linear_sum_assignment(benefit[:, slots], maximize=True)
    return float(benefit[rows, slots[cols]].sum())


def _total(benefit: np.ndarray, parts: list[list[int]], row: dict[int, int]) -> float:
    return float(sum(benefit[row[r], k] for k, part in enumerate(parts) for r in part))


def _positions(k: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-3.0, 3.0, (k, 2))


def _request(k: int, capacities, eps: float) -> SplitRequest:
    return SplitRequest(0, tuple(range(k)), np.asarray(capacities, dtype=np.int64), CENTRES,
                        "auction", eps)


# (robots, capacities, eps, seed of the positions); each is contested (several rounds) but
# ends well within the supervisor's round limit.
CASES = [
    (8, (4, 4), 0.1, 3),
    (9, (6, 3), 0.05, 2),
    (12, (6, 6), 0.05, 1),
    (20, (10, 10), 0.01, 1),
]


@pytest.mark.parametrize(("k", "caps", "eps", "seed"), CASES,
                         ids=[f"{c[0]}-robots-{c[1][0]}-{c[1][1]}" for c in CASES])
def test_auction_over_zenoh_is_within_n_eps_of_the_optimum(hub, k, caps, eps, seed):
    pos = _positions(k, seed)
    benefit = split_benefit(pos, CENTRES)
    caps = np.array(caps)
    with bidders(hub, pos) as (sup, hosted):
        parts, stats = run_auction(sup, _request(k, caps, eps))
    assert stats["out"] == []
    assert [len(p) for p in parts] == caps.tolist()
    assert sorted(r for p in parts for r in p) == list(range(k))
    got = _total(benefit, parts, {r: r for r in range(k)})
    best = _optimum(benefit, caps)
    assert best - k * eps - 1e-9 <= got <= best + 1e-9
    # the same Jacobi rounds (and epsilon-scaling phases) as the in-process auction of
    # the twin, bid for bid
    state = AuctionState.initial(caps, k)
    run_rounds(state, benefit, eps, eps_start=eps_start_for(CENTRES, eps))
    ref = state.groups()
    assert parts == [[r for r in range(k) if ref[r] == g] for g in range(len(caps))]
    assert stats["rounds"] == state.rounds >= 2
    # one query and one reply per robot in every round
    assert stats["messages"] == stats["rounds"] * (1 + k)
    # every robot was asked every round (holders answer with a hold)
    assert all(h.node.rounds == list(range(stats["rounds"])) for h in hosted)


def _holders_after_first_round(benefit: np.ndarray, caps: np.ndarray, eps: float) -> set[int]:
    state = AuctionState.initial(caps, benefit.shape[0])
    run_rounds(state, benefit, eps, max_rounds=1)
    return {int(i) for i in np.flatnonzero(state.assignment >= 0)}


VANISH_K, VANISH_EPS, VANISH_SEED = 8, 0.1, 3


@pytest.mark.parametrize("close", [False, True], ids=["silent", "session-closed"])
@pytest.mark.parametrize("holder", [True, False], ids=["slot-holder", "unassigned"])
def test_a_bidder_that_vanishes_after_the_first_round_is_out(hub, close, holder):
    k, eps = VANISH_K, VANISH_EPS
    pos = _positions(k, VANISH_SEED)
    benefit = split_benefit(pos, CENTRES)
    caps = half_capacities(k)
    held = _holders_after_first_round(benefit, caps, eps)
    gone = min(held) if holder else min(set(range(k)) - held)
    with bidders(hub, pos, None if close else {gone: 1}) as (sup, hosted):
        before = _close_before(hosted, sup, gone, 1) if close else None
        parts, stats = run_auction(sup, _request(k, caps, eps), before)
        assert hosted[gone].node.rounds == [0]
        assert stats["rounds"] >= 2
    assert stats["out"] == [gone]
    rest = [r for r in range(k) if r != gone]
    assert sorted(r for p in parts for r in p) == rest
    left = shrink_capacities(caps, k - 1)
    assert [len(p) for p in parts] == left.tolist()
    assert sum(len(p) for p in parts) == k - 1
    # the eps-complementary slackness survives the removal (AuctionState.resize)
    sub = benefit[rest]
    got = _total(sub, parts, {r: j for j, r in enumerate(rest)})
    assert got >= _optimum(sub, left) - (k - 1) * eps - 1e-9


def test_a_bidder_that_vanishes_later_in_the_auction_is_out(hub):
    k, eps = 6, 0.1
    pos = _positions(k, 0)
    benefit = split_benefit(pos, CENTRES)
    caps = half_capacities(k)
    with bidders(hub, pos, {0: 2}) as (sup, _):
        parts, stats = run_auction(sup, _request(k, caps, eps))
    assert stats["out"] == [0]
    rest = list(range(1, k))
    assert sorted(r for p in parts for r in p) == rest
    sub = benefit[rest]
    left = shrink_capacities(caps, k - 1)
    assert _total(sub, parts, {r: j for j, r in enumerate(rest)}) >= \
        _optimum(sub, left) - (k - 1) * eps - 1e-9


def test_a_long_auction_still_assigns_every_robot(hub):
    k, eps = 8, 0.01
    pos = _positions(k, 0)
    caps = half_capacities(k)
    state = AuctionState.initial(caps, k)
    run_rounds(state, split_benefit(pos, CENTRES), eps)
    assert state.rounds > 500  # the case this test is about
    with bidders(hub, pos) as (sup, _):
        parts, stats = run_auction(sup, _request(k, caps, eps))
    assert stats["out"] == []
    assert sorted(r for p in parts for r in p) == list(range(k)), (parts, stats)


# --------------------------------------------------------------------------- launches


def _launch(tmp_path, name: str, *extra: str, timeout: float = 300.0) -> tuple[int, dict]:
    out = tmp_path / f"{name}.json"
    proc = subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / f"{name}.toml"), "--headless", "--json", str(out),
                  "--no-record", "--port", str(free_port()), *extra),
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        rc = proc.wait(timeout)
    finally:
        end_process(proc)
    assert out.exists(), f"no summary after {time.monotonic() - t0:.0f} s (rc {proc.returncode})"
    return rc, json.loads(out.read_text())


def test_launch_split_by_auction_over_zenoh_passes_the_gaps_and_merges(tmp_path):
    rc, s = _launch(tmp_path, "split-auction")
    assert s["converged"], s
    assert rc == 0
    assert s["splits"] == 1 and s["merges"] == 1
    assert s["auction"]["rule"] == "auction"
    assert s["auction"]["rounds"] >= 1
    assert s["auction"]["messages"] >= s["robots"] == 8
    assert s["collisions"] == 0
    assert s["wall_contacts"] == 0 and s["min_wall_clearance_m"] >= 0.0
    assert s["processes"] == 8 and s["crashed"] == []
    assert [{k: g[k] for k in ("n", "final", "converged")} for g in s["groups"].values()] \
        == [{"n": 8, "final": True, "converged": True}]


def test_launch_merge_converges_with_one_group(tmp_path):
    rc, s = _launch(tmp_path, "paper-merge-7")
    assert s["converged"], s
    assert rc == 0
    assert s["merges"] == 1 and s["splits"] == 0
    assert s["collisions"] == 0
    assert s["processes"] == 7 and s["crashed"] == []
    assert [{k: g[k] for k in ("n", "final", "converged")} for g in s["groups"].values()] \
        == [{"n": 7, "final": True, "converged": True}]
