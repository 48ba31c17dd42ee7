"""The supervisor process: the mission (DESIGN.md sections 2 and 7).

Waits until the expected robots are alive (or a start timeout), announces the
start, then runs :class:`swarm.mission.groups.Mission` (the twin's logic) on the
abstract states it receives: it publishes each group's goal (periodically, so
that late joiners and restarted processes get it, and at once when it
changes), announces memberships, splits a group by a market auction run as
rounds of Zenoh queries to the robots' bid queryables (or by the stochastic
rule) and merges groups.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from swarm.core.abstraction import abstract_state
from swarm.core.drive import reference_point
from swarm.mission.auction import AuctionState, auction_phases, eps_start_for, stochastic_choice
from swarm.mission.groups import Mission, SplitRequest, planned_goals
from swarm.mission.scenario import Scenario, initial_poses
from swarm.net.zenoh_bus import Bus, stop_on_signals
from swarm.wire import SCHEMA_VERSION, keys

__all__ = ["run_supervisor", "run_auction"]

GOAL_PERIOD_S = 0.2
MAX_ROUNDS = 500


def run_auction(bus: Bus, prefix: str, req: SplitRequest, round_timeout_s: float,
                auction_id: int) -> tuple[list[list[int]], dict]:
    """The market auction of DESIGN.md section 7 over Zenoh queries.

    Each round is one ``get`` on every robot's bid queryable carrying the prices; the
    unassigned robots answer with a bid for their best slot, the others with a hold.
    A member that does not answer within the round deadline is out: its slot is
    freed and the capacities shrink (:meth:`AuctionState.remove_bidder`).

    Returns:
        (robot ids of each subgroup, stats {rounds, messages, time_s, out}).
    """
    t0 = time.perf_counter()
    members = list(req.members)
    index = {rid: i for i, rid in enumerate(members)}
    state = AuctionState.initial(req.capacities, len(members))
    messages = 0
    out: list[int] = []
    phases = auction_phases(req.eps, eps_start_for(req.centres, req.eps), len(members))
    for phase, (eps, cap) in enumerate(phases):
        if phase:
            state.restart()
        rounds = 0
        cap = MAX_ROUNDS if cap is None else cap
        while not state.done() and rounds < cap and state.active.any():
            rounds += 1
            active = [members[i] for i in np.flatnonzero(state.active)]
            request = {"schema": SCHEMA_VERSION, "auction": auction_id,
                       "round": state.rounds, "group": req.gid, "members": active,
                       "unassigned": [members[i] for i in state.unassigned()],
                       "centres": req.centres.tolist(),
                       "slot_group": state.slot_group.tolist(),
                       "prices": state.prices.tolist(), "eps": eps}
            replies = bus.query(f"{prefix}/robot/*/bid", request, round_timeout_s)
            messages += 1 + len(replies)
            answered: set[int] = set()
            bids: dict[int, tuple[int, float]] = {}
            for _, rep in replies:
                rid = rep.get("id")
                if rep.get("auction") != auction_id or rep.get("round") != state.rounds or \
                        not isinstance(rid, int) or rid not in index:
                    continue
                answered.add(rid)
                slot, price = rep.get("slot"), rep.get("bid")
                if isinstance(slot, int) and 0 <= slot < state.prices.size and \
                        isinstance(price, (int, float)) and np.isfinite(price):
                    bids[index[rid]] = (slot, float(price))
            # resolve the bids against the slots they were made for, then drop the
            # members silent within the deadline (that renumbers the slots)
            state.resolve({i: b for i, b in bids.items() if members[i] in answered})
            for rid in active:
                if rid not in answered:
                    state.remove_bidder(index[rid])
                    out.append(rid)
        if phase == 0 and state.done():
            break  # the plain auction finished: already within N eps
        if phase > 0 and not state.done():
            break  # out of rounds: reported below, never silently
    groups = state.groups()
    parts = [[members[i] for i in np.flatnonzero(groups == k)]
             for k in range(len(req.capacities))]
    unassigned = [members[i] for i in state.unassigned()]
    if unassigned:  # never strand a robot: the rest join the subgroup with room, in order
        for rid in unassigned:
            k = int(np.argmin([len(p) - c for p, c in zip(parts, req.capacities, strict=True)]))
            parts[k].append(rid)
    return parts, {"rounds": state.rounds, "messages": messages,
                   "time_s": round(time.perf_counter() - t0, 4), "out": out,
                   "unfinished": unassigned}


def run_supervisor(
    sc: Scenario,
    prefix: str,
    connect: list[str],
    expected_robots: int | None = None,
    start_timeout_s: float = 30.0,
    stop: threading.Event | None = None,
) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM); returns counters."""
    stop = stop_on_signals(stop)
    expected = sc.robots if expected_robots is None else expected_robots
    alive: set[str] = set()
    lock = threading.Lock()
    latest_x: dict[int, np.ndarray] = {}
    goals0 = None
    if sc.plan is not None:
        poses = initial_poses(sc, np.random.default_rng(sc.seed))
        goals0, _ = planned_goals(sc, abstract_state(reference_point(poses, sc.robot.offset_m)))
    mission = Mission(sc, goals0)
    seq = 0

    def on_alive(ident: str, up: bool) -> None:
        with lock:
            (alive.add if up else alive.discard)(ident)

    def on_abstract(key: str, m: dict, recv_ns: int) -> None:
        latest_x[m["group"]] = np.asarray(m["x"], dtype=float)

    with Bus(prefix, connect=connect) as bus:
        bus.watch_alive("agent", on_alive)
        # read at the loop (5 Hz), not in a callback per message: the abstract state
        # reaches every robot at once, and a Python wake-up here would compete with them
        abstract_sub = bus.subscribe_drained(f"{prefix}/group/*/abstract", "abstract", 256)
        bus.declare_alive("supervisor", 0)
        t_wait = time.monotonic()
        n_alive = 0
        while not stop.is_set():
            with lock:
                n_alive = len(alive)
            if n_alive >= expected or time.monotonic() - t_wait > start_timeout_s:
                break
            stop.wait(0.05)
        t0 = time.monotonic()

        def event(kind: str, text: str, **extra) -> None:
            bus.put(keys.event(prefix, kind), {"schema": SCHEMA_VERSION, "t_ns": time.time_ns(),
                                               "kind": kind, "text": text, **extra})

        def publish_goals(gids) -> None:
            nonlocal seq
            for gid in gids:
                g = mission.groups[gid]
                if g.retired:
                    continue
                seq += 1
                bus.put(keys.goal(prefix, gid), {
                    "schema": SCHEMA_VERSION, "group": gid, "seq": seq, "t_ns": time.time_ns(),
                    "x": [float(v) for v in g.seq.current], "gains": list(sc.control.gains),
                    "index": g.seq.index, "final": mission.is_final(gid),
                    "invalid": bus.invalid.total})

        def publish_members(changes) -> None:
            nonlocal seq
            for gid, mem in changes:
                seq += 1
                bus.put(keys.members(prefix, gid), {
                    "schema": SCHEMA_VERSION, "group": gid, "seq": seq, "t_ns": time.time_ns(),
                    "members": list(mem)})
                if not mem:
                    latest_x.pop(gid, None)
            publish_goals([gid for gid, mem in changes if mem])

        event("start", f"mission started with {n_alive} of {expected} robots alive",
              robots=n_alive)
        publish_members([(g.gid, g.members) for g in mission.active])
        next_pub = time.monotonic() + GOAL_PERIOD_S
        auctions = 0
        while not stop.wait(max(0.0, next_pub - time.monotonic())):
            next_pub += GOAL_PERIOD_S
            abstract_sub.drain(on_abstract)
            xs = dict(latest_x)
            changed, mchanges, request = mission.update(time.monotonic() - t0, xs)
            if mchanges:
                event("merge", "groups merged", groups=len(mchanges) - 1)
                publish_members(mchanges)
            if request is not None:
                auctions += 1
                if request.rule == "auction":
                    parts, stats = run_auction(bus, prefix, request,
                                               sc.split.round_timeout_s, auctions)
                else:
                    probs = request.capacities / request.capacities.sum()
                    new_ids = [max(mission.groups) + 1 + k for k in range(len(probs))]
                    event("split-rule", "stochastic split: each robot draws its subgroup",
                          group=request.gid, probs=probs.tolist(), new_groups=new_ids,
                          members=list(request.members))
                    choice = {r: stochastic_choice(probs, sc.seed, r) for r in request.members}
                    parts = [[r for r in request.members if choice[r] == k]
                             for k in range(len(probs))]
                    stats = {"rounds": 0, "messages": 1, "time_s": 0.0, "out": []}
                event("split", f"group {request.gid} split by {request.rule} into "
                      f"{[len(p) for p in parts]}", rule=request.rule, **stats)
                publish_members(mission.apply_split(request, parts))
            publish_goals([g.gid for g in mission.active])
        return {"goals_published": seq, "invalid": bus.invalid.total}
