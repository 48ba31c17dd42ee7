"""One robot as its own OS process (DESIGN.md section 2, "agent").

The process owns the robot's emulated body (a unicycle integrated exactly
between ticks), its clock (own rate and phase) and its state: the latest
abstract state and goal of its group and the latest state of every other
robot.  Each tick it drains what arrived since the last one (neighbour states as
their 49-byte briefs, the abstract state, goals, membership, events), calls
:func:`swarm.core.tick.control_tick`, the same function as the twin, and publishes its
state.  A latency probe receives the abstract state through a callback instead, to
time its arrival; the loop sleeps until the next tick (never polls).
"""

from __future__ import annotations

import heapq
import math
import os
import statistics
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from swarm.core.drive import body_state_after, reference_point_of, unicycle_step
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import NO_NEIGHBOURS, Neighbours, control_tick, stop_tick
from swarm.mission.auction import bid, slot_values, split_benefit, stochastic_choice
from swarm.net.zenoh_bus import Bus, stop_on_signals
from swarm.nodes.bodies import GoneTracker
from swarm.wire import SCHEMA_VERSION, encode_brief, keys, robot_state_msg

__all__ = ["AgentConfig", "run_agent", "NeighbourTable"]


@dataclass
class AgentConfig:
    rid: int
    pose: tuple[float, float, float]
    rate_hz: float
    phase: float  # fraction of a period in [0, 1)
    robot: RobotParams = field(default_factory=RobotParams)
    control: ControlParams = field(default_factory=ControlParams)
    prefix: str = "swarm"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    group: int = 0
    stale_s: float = 1.0  # a neighbour silent for this long is treated as a static body
    latency_s: float = 0.0  # injected delay of outgoing state messages
    jitter_s: float = 0.0  # +- uniform jitter on that delay
    loss: float = 0.0  # probability that an outgoing state message is dropped
    seed: int = 0
    walls: np.ndarray | None = None  # (E, 4) obstacle edges: safety rows of their own
    scope: str = "cells"  # "cells": only the 3 x 3 cells around; "all": every robot's state
    cell_m: float = 1.0  # cell size for "cells" (>= the activation reach, about 0.85 m)
    # a latency probe receives the abstract state through a callback, to time its arrival
    # (the one-way observer -> robot latency); the others read it at the tick
    latency_probe: bool = False
    # Zenoh's threads run this many nice levels below the control loop (swarm.net.sched)
    io_nice: int = 5


def cell_of(p: np.ndarray, cell_m: float) -> tuple[int, int]:
    """Integer cell of a point for spatially scoped subscriptions."""
    return int(math.floor(p[0] / cell_m)), int(math.floor(p[1] / cell_m))


def block_of(cell: tuple[int, int]) -> set[tuple[int, int]]:
    """The 3 x 3 cells around a cell: a robot anywhere in the centre cell sees at least
    one cell size in every direction."""
    return {(cell[0] + i, cell[1] + j) for i in (-1, 0, 1) for j in (-1, 0, 1)}


class Outbox:
    """Publishes this robot's state messages, with injected latency, jitter and loss.

    Delayed messages wait in a heap for a sender thread (the control loop never
    blocks on them); a message keeps its tick's ``t_ns``, so receivers see its true
    age.  With no fault configured, ``send`` publishes at once.
    """

    def __init__(self, bus: Bus, latency_s: float, jitter_s: float, loss: float,
                 rng: np.random.Generator) -> None:
        self.bus = bus
        self.latency_s, self.jitter_s, self.loss = latency_s, jitter_s, loss
        self.rng = rng
        self.lost = 0
        self._heap: list[tuple[float, int, str, dict, bytes | None]] = []
        self._n = 0
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if latency_s > 0 or jitter_s > 0:
            self._thread = threading.Thread(target=self._run, name="outbox", daemon=True)
            self._thread.start()

    def send(self, key: str, msg: dict, attachment: bytes | None = None) -> None:
        if self.loss > 0 and self.rng.random() < self.loss:
            self.lost += 1
            return
        if self._thread is None:
            self.bus.put(key, msg, attachment)
            return
        delay = self.latency_s + (self.rng.uniform(-self.jitter_s, self.jitter_s)
                                  if self.jitter_s > 0 else 0.0)
        with self._cond:
            self._n += 1
            heapq.heappush(self._heap, (time.monotonic() + max(0.0, delay), self._n, key, msg,
                                        attachment))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (
                        not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = None if not self._heap else self._heap[0][0] - time.monotonic()
                    self._cond.wait(timeout)
                if self._closed:
                    return
                _, _, key, msg, attachment = heapq.heappop(self._heap)
            self.bus.put(key, msg, attachment)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(1.0)


class NeighbourTable:
    """Latest state of every other robot, keyed by id.

    Written by the drain of the state subscriptions, read by the control loop once per
    tick; a lock keeps a row consistent.  Rows are plain tuples (an update is one dict
    store); :meth:`snapshot` builds the arrays the tick needs.

    A row is live, ``GONE`` (its token went: a static obstacle, and kept when the robot
    moves to other cells, since nobody may tell it again) or ``BODY`` (sure,
    :class:`swarm.nodes.bodies.GoneTracker`, or from the observer's list).  A newer state
    makes any row live again.
    """

    LIVE, GONE, BODY = 0, 1, 2

    def __init__(self, own_id: int) -> None:
        self.own_id = own_id
        # id -> (px, py, ux, uy, t_ns, LIVE | GONE | BODY)
        self._rows: dict[int, tuple[float, float, float, float, int, int]] = {}
        self.lock = threading.Lock()

    @property
    def n(self) -> int:
        return len(self._rows)

    def update(self, rid: int, p: list[float], u: list[float], t_ns: int) -> None:
        self.update_fields((rid, 0, t_ns, p[0], p[1], u[0], u[1]))

    def update_fields(self, f: tuple) -> None:
        """Store a brief's fields ``(id, group, t_ns, px, py, ux, uy)``
        (:func:`swarm.wire.unpack_brief`); an older state than the stored one is
        ignored."""
        rid, t_ns = f[0], f[2]
        if rid == self.own_id:
            return
        with self.lock:
            old = self._rows.get(rid)
            if old is not None and t_ns <= old[4]:
                return  # out of order
            self._rows[rid] = (f[3], f[4], f[5], f[6], t_ns, 0)

    def remove(self, rid: int) -> None:
        """Forget a robot (it left the cells this robot listens to)."""
        with self.lock:
            self._rows.pop(rid, None)

    def prune_outside(self, inside) -> None:
        """Forget every live robot whose last position fails ``inside(p)``; bodies and
        robots whose token went are kept."""
        with self.lock:
            for rid in [r for r, row in self._rows.items()
                        if row[5] == self.LIVE and not inside(row[:2])]:
                del self._rows[rid]

    def set_body(self, rid: int, px: float, py: float, t_ns: int) -> None:
        """A body the observer reports (``{prefix}/bodies``): a static obstacle at its
        last position, unless this robot holds a newer state of it."""
        if rid == self.own_id:
            return
        with self.lock:
            old = self._rows.get(rid)
            if old is None or old[4] <= t_ns:
                self._rows[rid] = (float(px), float(py), 0.0, 0.0, t_ns, self.BODY)

    def mark_dead(self, rid: int) -> None:
        """Liveliness lost: the body stays where it stopped, as a static obstacle."""
        with self.lock:
            row = self._rows.get(rid)
            if row is not None and row[5] == self.LIVE:
                self._rows[rid] = (*row[:5], self.GONE)

    def mark_alive(self, rid: int) -> None:
        """Its token is back (after a hub restart every token goes and comes back): a
        robot whose token went is live again; a body stays one until it speaks."""
        with self.lock:
            row = self._rows.get(rid)
            if row is not None and row[5] == self.GONE:
                self._rows[rid] = (*row[:5], self.LIVE)

    def confirm_bodies(self, ids) -> None:
        """Rows of these robots (sure to be bodies) become bodies."""
        with self.lock:
            for rid in ids:
                row = self._rows.get(rid)
                if row is not None and row[5] != self.BODY:
                    self._rows[rid] = (row[0], row[1], 0.0, 0.0, row[4], self.BODY)

    def bodies(self) -> list[list]:
        """``[id, x, y, t_ns]`` of the rows that are bodies (what the observer asks)."""
        with self.lock:
            return [[rid, row[0], row[1], row[4]] for rid, row in sorted(self._rows.items())
                    if row[5] == self.BODY]

    def snapshot(self, now_ns: int, stale_s: float) -> Neighbours:
        """The neighbours as arrays; a dead robot or one silent for ``stale_s`` is static."""
        with self.lock:
            items = list(self._rows.items())
        if not items:
            return NO_NEIGHBOURS
        ids = np.array([rid for rid, _ in items], dtype=np.int64)
        pu = np.array([row[:4] for _, row in items])
        ages = np.array([(now_ns - row[4]) * 1e-9 for _, row in items])
        static = np.array([row[5] != 0 for _, row in items]) | (ages > stale_s)
        return Neighbours(ids, pu[:, :2], pu[:, 2:], ages, static)


class _Latest:
    """The newest abstract state and goal of each group (from callbacks)."""

    def __init__(self) -> None:
        self.abstract: dict[int, tuple[np.ndarray, int, int]] = {}  # x, n, t_ns
        self.goal: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}  # x, gains, t_ns
        self.lat_abstract_ms: list[float] = []
        self.lat_neighbour_ms: list[float] = []


def run_agent(cfg: AgentConfig, stop: threading.Event | None = None,
              duration_s: float | None = None) -> dict:
    """Run one robot until ``stop`` is set (SIGINT/SIGTERM set it too).

    Returns counters (ticks, missed ticks, invalid messages) when it ends.
    """
    stop = stop_on_signals(stop)
    robot, control = cfg.robot, cfg.control
    period = 1.0 / cfg.rate_hz
    table = NeighbourTable(cfg.rid)
    latest = _Latest()
    group = cfg.group
    qp = SafetyQP(control.max_neighbours)
    pose = tuple(float(v) for v in cfg.pose)  # (x, y, psi) of the axle
    cmd = (0.0, 0.0)
    seq = 0
    missed = 0
    prefix = cfg.prefix

    block: set[tuple[int, int]] = set()

    def inside_block(p) -> bool:
        return not block or cell_of(p, cfg.cell_m) in block

    drain_ns = [0]  # when the current drain began: a drained state's time of use
    bodies: list[list] = []  # the observer's newest list of silent bodies [id, x, y, t_ns]

    def apply_bodies() -> None:
        """Keep the silent bodies in our cells as obstacles (on each list, and after each
        move to other cells: a robot that never heard a body learns of it here)."""
        for rid, x, y, t_ns in bodies:
            if inside_block((x, y)):
                table.set_body(rid, x, y, t_ns)

    def on_bodies(key: str, m: dict, recv_ns: int) -> None:
        bodies[:] = m["bodies"]
        apply_bodies()

    def on_state(f: tuple) -> None:
        rid, t_ns = f[0], f[2]  # (id, group, t_ns, px, py, ux, uy): a neighbour brief
        if block and cell_of(f[3:5], cfg.cell_m) not in block:
            table.remove(rid)  # it left our cells (its last message says where to)
            return
        table.update_fields(f)
        if rid != cfg.rid and len(latest.lat_neighbour_ms) < 10000:
            latest.lat_neighbour_ms.append(max(0.0, (drain_ns[0] - t_ns) * 1e-6))

    def on_abstract(key: str, m: dict, recv_ns: int) -> None:
        g = m["group"]
        old = latest.abstract.get(g)
        if old is None or m["t_ns"] > old[2]:
            latest.abstract[g] = (np.asarray(m["x"], dtype=float), m["n"], m["t_ns"])
        if cfg.latency_probe and len(latest.lat_abstract_ms) < 10000:
            latest.lat_abstract_ms.append(max(0.0, (recv_ns - m["t_ns"]) * 1e-6))

    def on_goal(key: str, m: dict, recv_ns: int) -> None:
        old = latest.goal.get(m["group"])
        if old is None or m["t_ns"] >= old[2]:
            latest.goal[m["group"]] = (np.asarray(m["x"], dtype=float),
                                       np.diag(np.asarray(m["gains"], dtype=float)), m["t_ns"])

    member_t = [0]

    def on_members(key: str, m: dict, recv_ns: int) -> None:
        nonlocal group
        if cfg.rid in m["members"] and m["t_ns"] >= member_t[0]:
            group = m["group"]
            member_t[0] = m["t_ns"]

    def on_event(key: str, m: dict, recv_ns: int) -> None:
        # the stochastic split rule: the robot draws its own subgroup, no reply
        nonlocal group
        mem = m.get("members")
        if m["kind"] == "split-rule" and isinstance(mem, list) and cfg.rid in mem and \
                m.get("group") == group:
            probs, new = m.get("probs"), m.get("new_groups")
            if isinstance(probs, list) and isinstance(new, list) and len(probs) == len(new) \
                    and all(isinstance(g, int) for g in new):
                group = new[stochastic_choice(np.asarray(probs, dtype=float), cfg.seed,
                                              cfg.rid)]
                member_t[0] = m["t_ns"]

    own_p = [(0.0, 0.0)]

    def on_bid(req: dict) -> dict | None:
        """One auction round (DESIGN.md section 7): bid for the best slot, or hold."""
        members = req.get("members")
        if not isinstance(members, list) or cfg.rid not in members:
            return None
        rep = {"schema": 1, "id": cfg.rid, "auction": req.get("auction"),
               "round": req.get("round"), "slot": -1, "bid": 0.0}
        unassigned = req.get("unassigned")
        if not isinstance(unassigned, list) or cfg.rid not in unassigned:
            return rep  # holding a slot: answer, so the supervisor knows we are here
        centres = np.asarray(req["centres"], dtype=float)
        slot_group = np.asarray(req["slot_group"], dtype=np.int64)
        prices = np.asarray(req["prices"], dtype=float)
        eps = float(req["eps"])
        if centres.ndim != 2 or centres.shape[1] != 2 or prices.shape != slot_group.shape or \
                not (np.isfinite(centres).all() and np.isfinite(prices).all() and eps > 0) or \
                slot_group.min(initial=0) < 0 or slot_group.max(initial=0) >= len(centres):
            raise ValueError("malformed auction round")
        benefit = split_benefit(np.array([own_p[0]]), centres)[0]
        slot, price = bid(slot_values(benefit, slot_group), prices, eps)
        rep["slot"], rep["bid"] = int(slot), float(price)
        return rep

    gone = GoneTracker()

    def on_alive(ident: str, alive: bool) -> None:
        if not ident.isdigit():
            return
        rid = int(ident)
        gone.token(rid, alive, time.monotonic())
        (table.mark_alive if alive else table.mark_dead)(rid)

    def on_bodies_asked(req: dict) -> dict:
        return {"schema": SCHEMA_VERSION, "seq": 0, "t_ns": time.time_ns(),
                "bodies": table.bodies()}

    with Bus(prefix, connect=list(cfg.connect)) as bus:
        cell_subs: dict[tuple[int, int], object] = {}
        if cfg.scope == "cells":
            def rescope(q: np.ndarray) -> tuple[int, int]:
                """Listen to the 3 x 3 cells around the robot (subscribe first, then drop
                the cells left behind, so that no neighbour is missed)."""
                nonlocal block
                c = cell_of(q, cfg.cell_m)
                new = block_of(c)
                for cc in new - set(cell_subs):
                    cell_subs[cc] = bus.subscribe_drained(
                        f"{prefix}/robot/*/state/cell/{cc[0]}/{cc[1]}", "robot_state_brief")
                for cc in set(cell_subs) - new:
                    old = cell_subs.pop(cc)
                    old.drain_briefs(on_state)  # what it still holds is news too
                    bus.unsubscribe(old.sub)
                block = new
                table.prune_outside(inside_block)
                apply_bodies()
                return c

            my_cell = rescope(reference_point_of(pose, robot.offset_m))
        else:
            cell_subs[(0, 0)] = bus.subscribe_drained(keys.robot_states(prefix),
                                                      "robot_state_brief")
        # goals, membership, events and (except on a latency probe) the abstract state are
        # read at the tick: a Python callback per message costs a thread hand-over and a
        # decode each time, where draining does them all at once, hot
        mission_subs = [(bus.subscribe_drained(f"{prefix}/group/*/goal", "goal", 64), on_goal),
                        (bus.subscribe_drained(f"{prefix}/group/*/members", "members", 64),
                         on_members),
                        (bus.subscribe_drained(f"{prefix}/event/*", "event", 256), on_event),
                        (bus.subscribe_drained(keys.bodies(prefix), "bodies", 4), on_bodies)]
        if cfg.latency_probe:
            bus.subscribe(f"{prefix}/group/*/abstract", on_abstract, "abstract_brief",
                          direct=True)
        else:
            mission_subs.append((bus.subscribe_drained(f"{prefix}/group/*/abstract",
                                                       "abstract_brief", 16), on_abstract))
        bus.watch_alive("agent", on_alive)
        bus.queryable(keys.robot_bid(prefix, cfg.rid), on_bid)
        bus.queryable(keys.robot_bodies(prefix, cfg.rid), on_bodies_asked)
        bus.declare_alive("agent", cfg.rid)
        # what Zenoh receives waits in a ring for the tick anyway: on a busy machine the
        # control loop gets the CPU first
        bus.lower_io_priority(cfg.io_nice)
        renice_at = time.monotonic() + 2.0  # and again, for Zenoh threads started since
        bodies_at = time.monotonic()
        state_key = keys.robot_state(prefix, cfg.rid,
                                     my_cell if cfg.scope == "cells" else None)
        pid = os.getpid()
        outbox = Outbox(bus, cfg.latency_s, cfg.jitter_s, cfg.loss,
                        np.random.default_rng([cfg.seed, cfg.rid, 7]))

        t_start = time.monotonic()
        next_tick = t_start + cfg.phase * period
        last_tick_mono: float | None = None
        end = None if duration_s is None else t_start + duration_s
        while not stop.is_set():
            wait = next_tick - time.monotonic()
            if wait > 0 and stop.wait(wait):
                break
            # one reading of each clock per tick, side by side: every later time of the
            # tick is this wall clock plus monotonic time elapsed, so that a state's t_ns
            # and the body's integration can never disagree
            now = time.monotonic()
            now_ns = time.time_ns()
            if end is not None and now >= end:
                break
            # skip ticks we are too late for (a late tick is worse than a missed one)
            late = now - next_tick
            if late > period:
                skipped = int(late // period)
                missed += skipped
                next_tick += skipped * period
            next_tick += period
            if last_tick_mono is not None:
                pose = unicycle_step(*pose, cmd[0], cmd[1], now - last_tick_mono)
            dt_actual = 0.0 if last_tick_mono is None else now - last_tick_mono
            last_tick_mono = now
            drain_ns[0] = now_ns
            for sub in list(cell_subs.values()):  # neighbours' states, queued since last tick
                sub.drain_briefs(on_state)
            for sub, handler in mission_subs:
                sub.drain(handler)
            ab = latest.abstract.get(group)
            gl = latest.goal.get(group)
            age_abs = -1.0 if ab is None else (now_ns - ab[2]) * 1e-9
            if ab is None or gl is None:
                res = stop_tick("no-group")
            elif age_abs > control.watchdog_s or (now_ns - gl[2]) * 1e-9 > max(
                    control.watchdog_s, 2.0):
                res = stop_tick("watchdog")
            else:
                # the rows must cover the time until the next tick: a loop that runs late
                # (an overloaded machine) drives its last command for longer than a period
                nb = table.snapshot(now_ns, cfg.stale_s)
                res = control_tick(pose, ab[0], ab[1], gl[0], gl[1], nb, robot, control,
                                   qp, max(period, dt_actual), cfg.walls)
            cmd = (res.v, res.omega)
            seq += 1
            # the state is sent as of the moment of sending, not of the start of the tick:
            # its t_ns is then the time of the state it carries, and receive minus t_ns is
            # the network latency alone (the tick's computation is not in it)
            busy_s = time.monotonic() - now
            sent_ns = now_ns + round(busy_s * 1e9)
            pose_s, q, u_s = body_state_after(pose, res.v, res.omega, robot.offset_m, busy_s)
            own_p[0] = q
            msg = robot_state_msg(cfg.rid, seq, sent_ns, group, pose_s, q, res, period,
                                  dt_actual, age_abs, res.neighbour_age_s, u_s)
            msg["tick_ms"] = busy_s * 1e3
            la, ln = latest.lat_abstract_ms, latest.lat_neighbour_ms
            msg["lat_abstract_ms"] = float(statistics.median(la)) if la else -1.0
            msg["lat_neighbour_ms"] = float(statistics.median(ln)) if ln else -1.0
            latest.lat_abstract_ms = []
            latest.lat_neighbour_ms = []
            msg["missed"] = missed
            msg["pid"] = pid
            msg["invalid"] = bus.invalid.total
            msg["lost"] = outbox.lost
            brief = encode_brief(cfg.rid, group, sent_ns, q, u_s)  # what neighbours read
            if cfg.scope == "cells":
                c = cell_of(q, cfg.cell_m)
                if c != my_cell:
                    # tell the robots of the old cell where we went (they drop us), then
                    # publish in the new one and listen around it
                    outbox.send(state_key, msg, brief)
                    my_cell = rescope(q)
                    state_key = keys.robot_state(prefix, cfg.rid, my_cell)
            outbox.send(state_key, msg, brief)
            if now >= renice_at:  # after sending: off the latency path
                bus.lower_io_priority(cfg.io_nice)
                renice_at = now + 2.0
            if now >= bodies_at:  # robots whose token went long enough ago: bodies
                gone.hub(bus.hub_connected(), now)
                table.confirm_bodies(gone.bodies(now))
                bodies_at = now + 0.5
        outbox.close()
        return {"ticks": seq, "missed": missed, "invalid": bus.invalid.total,
                "pose": list(pose)}

