"""Run one node in a process, on the Zenoh bus and the swarm's clock (docs/architecture.md,
"Transports").  What ``swarm agent``, ``swarm observer`` and ``swarm supervisor`` are made
of: a bus, a clock, one node, and this loop.

The loop sleeps until the node's next step (it never polls).  What arrived meanwhile
waits in Zenoh's rings and is handed to the node, stamped, just before the step (a
subscription stamped on arrival is handed over from a queue its callback fills); then
the node steps and its messages are sent.  Liveliness, the hub's connection and query
replies reach the node the same way, so that every call into the node comes from this
loop, except the queries it answers, which Zenoh calls on its own threads: a lock keeps
those apart from the step.

Injected network faults (latency, jitter, loss) delay or drop the node's outgoing robot
states (:class:`swarm.net.faults.LinkFaults`); delayed messages wait in a heap for a
sender thread, so the loop never blocks on them.
"""

from __future__ import annotations

import heapq
import logging
import os
import threading
import time
from collections import deque
from typing import Any

from swarm.net.clock import ClockSync, WallClock
from swarm.net.faults import FAULTED_KINDS, LinkFaults
from swarm.net.security import Identity
from swarm.net.zenoh_bus import Bus, Drained
from swarm.nodes.base import NEVER, Node, Put, Query, Subscription
from swarm.wire import brief_of, encode, encode_brief

__all__ = ["WallClock", "Outbox", "run_node", "open_clocked", "LINK_EVERY_S",
           "RENICE_EVERY_S", "SYNC_DEADLINE_S"]

_log = logging.getLogger("swarm.host")

#: How often the node is told whether the hub is connected.
LINK_EVERY_S = 0.5
#: How often Zenoh's threads are put below the loop again (threads come and go).
RENICE_EVERY_S = 2.0
_IDLE_WAIT_S = 1.0
_SLEEP_MAX_S = 0.25  # a plain sleep is not cut short by a stop: at most this long


#: How long a process waits at start for its hub's clock (a hub linked to another may
#: need a moment to be synced itself).
SYNC_DEADLINE_S = 5.0


def open_clocked(prefix: str, connect: list[str], identity: Identity | None = None,
                 overrides: dict | None = None, skew_ns: int = 0,
                 sync_deadline_s: float = SYNC_DEADLINE_S) -> tuple[Bus, WallClock, ClockSync]:
    """Open a client bus and put a clock on the swarm's time (:mod:`swarm.net.clock`).

    The first estimate is made here, before the caller makes its node; a thread estimates
    again every few seconds (``sync.stop()`` ends it).  A hub that never answers leaves
    the process on its own wall clock, with a warning.  ``skew_ns`` is an injected error
    of this process's wall clock (``--clock-skew``): the estimate undoes it.

    Raises:
        HubRefused: one line, if the hub cannot be reached or refuses this process.
    """
    bus = Bus(prefix, connect=connect, identity=identity, overrides=overrides).open()
    clock = WallClock(skew_ns=skew_ns)
    bus.clock = clock
    sync = ClockSync(clock, bus.hub_time_sample)
    try:
        if not sync.wait_synced(sync_deadline_s):
            _log.warning("no hub answered with its clock within %.0f s: this process runs "
                         "on its own wall clock until one does", sync_deadline_s)
        sync.start()
    except BaseException:
        bus.close()
        raise
    return bus, clock, sync


class Outbox:
    """Publishes a node's messages; robot states under injected latency, jitter and loss.

    A delayed message keeps its ``t_ns``, so receivers see its true age.  With no fault,
    :meth:`send` publishes at once.
    """

    def __init__(self, bus: Bus, faults: LinkFaults | None) -> None:
        self.bus = bus
        self.faults = faults if faults is not None and faults.active else None
        self._heap: list[tuple[float, int, str, bytes, bytes | None]] = []
        self._n = 0
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if self.faults is not None and self.faults.delays:
            self._thread = threading.Thread(target=self._run, name="outbox", daemon=True)
            self._thread.start()

    @property
    def lost(self) -> int:
        return 0 if self.faults is None else self.faults.lost

    def send(self, put: Put) -> None:
        att = None
        if put.brief:
            m = put.msg
            f = brief_of(m)
            att = encode_brief(f[0], f[1], f[2], f[3:5], f[5:7], f[7] if len(f) > 7 else None)
        data = encode(put.msg)
        if self.faults is None or put.kind not in FAULTED_KINDS:
            self.bus.put_bytes(put.key, data, att)
            return
        delay = self.faults.delay()
        if delay is None:
            return  # lost (counted)
        if self._thread is None:
            self.bus.put_bytes(put.key, data, att)
            return
        with self._cond:
            self._n += 1
            heapq.heappush(self._heap, (time.monotonic() + delay, self._n, put.key, data, att))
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
                _, _, key, data, att = heapq.heappop(self._heap)
            self.bus.put_bytes(key, data, att)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(1.0)


class _Inputs:
    """What Zenoh's threads hand to the loop: arrivals, liveliness, query replies."""

    def __init__(self) -> None:
        self.arrivals: deque[tuple[Subscription, Any, Any, int]] = deque()
        self.alive: deque[tuple[str, str, bool]] = deque()
        self.replies: deque[tuple[int, list[dict]]] = deque()
        self.wake = threading.Event()


def run_node(node: Node, bus: Bus, clock: WallClock, stop: threading.Event,
             faults: LinkFaults | None = None, io_nice: int = 0,
             duration_s: float | None = None) -> dict:
    """Run ``node`` on an open ``bus`` until ``stop`` is set or ``duration_s`` has passed.

    Args:
        node: the node (its first step is at its ``next_step_ns``).
        bus: an open Zenoh bus (the caller closes it).
        clock: the swarm's clock; it also stamps what the bus receives.
        stop: set it (SIGINT/SIGTERM do, :func:`swarm.net.zenoh_bus.stop_on_signals`) to end.
        faults: injected faults of the node's outgoing robot states.
        io_nice: run Zenoh's threads this many nice levels below the loop (Linux).
        duration_s: end after this long.

    Returns:
        counters: ``steps``, ``invalid`` (messages dropped as malformed), ``lost``.
    """
    bus.clock = clock
    lock = threading.Lock()
    inp = _Inputs()
    outbox = Outbox(bus, faults)
    rings: dict[Subscription, Drained] = {}
    arrival_subs: dict[Subscription, Any] = {}
    node.link.pid = os.getpid()

    def declare(sub: Subscription) -> None:
        if not sub.on_arrival:
            rings[sub] = bus.subscribe_drained(sub.key_expr, sub.kind, sub.capacity)
        elif sub.kind == "robot_state_brief":
            arrival_subs[sub] = bus.subscribe_briefs(
                sub.key_expr, lambda f, t, s=sub: (inp.arrivals.append((s, None, f, t))))
        else:  # few messages (an abstract state): handled on Zenoh's own thread
            arrival_subs[sub] = bus.subscribe(
                sub.key_expr, lambda k, m, t, s=sub: inp.arrivals.append((s, k, m, t)),
                sub.kind, direct=sub.capacity <= 64)

    def hand_over(sub: Subscription, ring: Drained, now_ns: int) -> None:
        if sub.kind == "robot_state_brief":
            on_brief = node.on_brief
            ring.drain_briefs(lambda f: on_brief(f, now_ns))
        else:
            on_message = node.on_message
            ring.drain(lambda k, m, _t: on_message(sub.kind or _kind(k), k, m, now_ns))

    def answer(key: str, req: dict) -> dict | None:
        with lock:
            return node.on_query(key, req, clock())

    for sub in node.subscriptions():
        declare(sub)
    seen_version = node.subs_version
    for key, kind in node.queryables().items():
        bus.queryable(key, kind, answer)
    for role in node.watches:
        bus.watch_alive(role, lambda ident, up, r=role: (inp.alive.append((r, ident, up)),))
    bus.declare_alive(node.role, node.ident)
    bus.lower_io_priority(io_nice)
    threading.Thread(target=lambda: (stop.wait(), inp.wake.set()), name="stop-watch",
                     daemon=True).start()

    start_mono = time.monotonic()
    end_mono = None if duration_s is None else start_mono + duration_s
    link_at = renice_at = start_mono
    steps = 0
    pending = 0  # queries out, whose replies have not come back
    try:
        while not stop.is_set():
            due = node.next_step_ns()
            wait = _IDLE_WAIT_S if due == NEVER else min(_IDLE_WAIT_S, clock.seconds_until(due))
            if end_mono is not None:
                wait = min(wait, end_mono - time.monotonic())
            if wait > 0:
                if pending:  # a query's replies wake the loop at once
                    if inp.wake.wait(wait):
                        inp.wake.clear()
                else:  # a plain sleep costs less than an Event's wait (a robot's every tick)
                    time.sleep(min(wait, _SLEEP_MAX_S))
                    continue
            if stop.is_set():
                break
            mono = time.monotonic()
            if end_mono is not None and mono >= end_mono:
                break
            now = clock()
            with lock:
                while inp.alive:
                    role, ident, up = inp.alive.popleft()
                    node.on_alive(role, ident, up, now)
                if mono >= link_at:
                    node.on_link(bus.hub_connected(), now)
                    link_at = mono + LINK_EVERY_S
                while inp.replies:
                    qid, reps = inp.replies.popleft()
                    pending -= 1
                    node.on_replies(qid, reps, now)
                for sub, ring in list(rings.items()):
                    hand_over(sub, ring, now)
                while inp.arrivals:
                    sub, key, m, t = inp.arrivals.popleft()
                    if key is None:
                        node.on_brief(m, t)
                    else:
                        node.on_message(sub.kind or _kind(key), key, m, t)
                outs: list[Put | Query] = []
                if now >= node.next_step_ns():
                    node.link.invalid = bus.invalid.total
                    node.link.lost = outbox.lost
                    if clock.rtt_ns is not None:
                        node.link.clock_offset_ns = clock.offset_ns
                        node.link.clock_rtt_ns = clock.rtt_ns
                    outs = node.step(now, clock)
                    steps += 1
                if node.subs_version != seen_version:
                    seen_version = node.subs_version
                    _reconcile(node, rings, arrival_subs, declare, hand_over, bus, now)
            for o in outs:
                if isinstance(o, Put):
                    outbox.send(o)
                else:
                    pending += 1
                    bus.query_async(o.selector, o.request, o.reply_kind, o.timeout_s,
                                    lambda reps, qid=o.qid: (inp.replies.append((qid, reps)),
                                                             inp.wake.set()))
            if mono >= renice_at:  # after sending: off the latency path
                bus.lower_io_priority(io_nice)
                renice_at = mono + RENICE_EVERY_S
    finally:
        outbox.close()
    return {"steps": steps, "invalid": bus.invalid.total, "lost": outbox.lost}


def _kind(key: str) -> str:
    from swarm.wire import kind_of_key

    return kind_of_key(key) or "unknown"


def _reconcile(node: Node, rings: dict, arrival_subs: dict, declare, hand_over, bus: Bus,
               now: int) -> None:
    """Declare the node's new subscriptions first, then hand over what the dropped ones
    still hold (news too) and let them go, so that nothing in between is missed."""
    want = set(node.subscriptions())
    for sub in node.subscriptions():
        if sub not in rings and sub not in arrival_subs:
            declare(sub)
    for sub in [s for s in rings if s not in want]:
        ring = rings.pop(sub)
        hand_over(sub, ring, now)
        bus.unsubscribe(ring.sub)
    for sub in [s for s in arrival_subs if s not in want]:
        bus.unsubscribe(arrival_subs.pop(sub))
