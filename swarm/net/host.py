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

import gc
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
from swarm.nodes.base import NEVER, AliveQuery, Node, Put, Query, Subscription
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
        stop: set it (SIGINT/SIGTERM do, :func:`swarm.net.signals.stop_on_signals`) to end.
        faults: injected faults of the node's outgoing robot states.
        io_nice: run Zenoh's threads this many nice levels below the loop (Linux).
        duration_s: end after this long.

    Returns:
        counters: ``steps``, ``invalid`` (messages dropped as malformed), ``lost``.
    """
    host = _Host(node, bus, clock, faults)
    host.start(stop, io_nice)
    try:
        host.loop(stop, io_nice, duration_s)
    finally:
        host.outbox.close()
    return {"steps": host.steps, "invalid": bus.invalid.total, "lost": host.outbox.lost}


class _Host:
    """One node on a Zenoh bus: its subscriptions (rings drained at its step, or
    arrivals handed over by Zenoh's threads), its queryables and liveliness, and the
    loop that sleeps until the node's next step, hands it what came, steps it and sends
    what it says (:func:`run_node`)."""

    def __init__(self, node: Node, bus: Bus, clock: WallClock,
                 faults: LinkFaults | None) -> None:
        bus.clock = clock
        self.node, self.bus, self.clock = node, bus, clock
        self.lock = threading.Lock()
        self.inp = _Inputs()
        self.outbox = Outbox(bus, faults)
        self.rings: dict[Subscription, Drained] = {}
        self.arrival_subs: dict[Subscription, Any] = {}
        self.steps = 0
        self.pending = 0  # queries out, whose replies have not come back
        node.link.pid = os.getpid()

    # -- start ----------------------------------------------------------------------
    def start(self, stop: threading.Event, io_nice: int) -> None:
        """Subscriptions, queryables, liveliness watches and the node's own token."""
        node, bus, inp = self.node, self.bus, self.inp
        for sub in node.subscriptions():
            self.declare(sub)
        self.seen_version = node.subs_version
        for key, kind in node.queryables().items():
            bus.queryable(key, kind, self.answer)
        for role in node.watches:
            bus.watch_alive(role, lambda ident, up, r=role: (inp.alive.append((r, ident, up)),))
        bus.declare_alive(node.role, node.ident)
        bus.lower_io_priority(io_nice)
        threading.Thread(target=lambda: (stop.wait(), inp.wake.set()), name="stop-watch",
                         daemon=True).start()
        # what start-up made (modules, the node, Zenoh's objects) lives as long as the
        # process: out of the collector's way, so that a collection walks only what the
        # ticks make (docs/architecture.md, "Cost of a robot")
        gc.collect()
        gc.freeze()

    def declare(self, sub: Subscription) -> None:
        inp, bus = self.inp, self.bus
        if not sub.on_arrival:
            self.rings[sub] = bus.subscribe_drained(sub.key_expr, sub.kind, sub.capacity)
        elif sub.kind == "robot_state_brief":
            self.arrival_subs[sub] = bus.subscribe_briefs(
                sub.key_expr, lambda f, t, s=sub: (inp.arrivals.append((s, None, f, t))))
        else:  # few messages (an abstract state): handled on Zenoh's own thread
            self.arrival_subs[sub] = bus.subscribe(
                sub.key_expr, lambda k, m, t, s=sub: inp.arrivals.append((s, k, m, t)),
                sub.kind, direct=sub.capacity <= 64)

    def answer(self, key: str, req: dict) -> dict | None:
        with self.lock:
            return self.node.on_query(key, req, self.clock())

    # -- run ------------------------------------------------------------------------
    def loop(self, stop: threading.Event, io_nice: int, duration_s: float | None) -> None:
        start_mono = time.monotonic()
        end_mono = None if duration_s is None else start_mono + duration_s
        link_at = renice_at = start_mono
        while not stop.is_set():
            if not self._wait(end_mono):
                continue
            if stop.is_set():
                break
            mono = time.monotonic()
            if end_mono is not None and mono >= end_mono:
                break
            now = self.clock()
            with self.lock:
                link = mono >= link_at
                if link:
                    link_at = mono + LINK_EVERY_S
                self._deliver(now, link)
                outs = self._step(now)
            self._send(outs)
            if mono >= renice_at:  # after sending: off the latency path
                self.bus.lower_io_priority(io_nice)
                renice_at = mono + RENICE_EVERY_S

    def _wait(self, end_mono: float | None) -> bool:
        """Wait toward the node's next step; False when the loop should wait again (a
        plain sleep, cut at _SLEEP_MAX_S so that a stop is seen)."""
        due = self.node.next_step_ns()
        wait = _IDLE_WAIT_S if due == NEVER else min(_IDLE_WAIT_S, self.clock.seconds_until(due))
        if end_mono is not None:
            wait = min(wait, end_mono - time.monotonic())
        if wait <= 0:
            return True
        if self.pending:  # a query's replies wake the loop at once
            if self.inp.wake.wait(wait):
                self.inp.wake.clear()
            return True
        time.sleep(min(wait, _SLEEP_MAX_S))  # cheaper than an Event's wait (every tick)
        return False

    def _deliver(self, now: int, link: bool) -> None:
        """Hand the node what came: liveliness, the hub link (every LINK_EVERY_S), query
        replies, the rings, arrivals."""
        node, inp = self.node, self.inp
        while inp.alive:
            role, ident, up = inp.alive.popleft()
            node.on_alive(role, ident, up, now)
        if link:
            node.on_link(self.bus.hub_connected(), now)
        while inp.replies:
            qid, reps = inp.replies.popleft()
            self.pending -= 1
            node.on_replies(qid, reps, now)
        for sub, ring in list(self.rings.items()):
            self.hand_over(sub, ring, now)
        while inp.arrivals:
            sub, key, m, t = inp.arrivals.popleft()
            if key is None:
                node.on_brief(m, t)
            else:
                node.on_message(sub.kind or _kind(key), key, m, t)

    def hand_over(self, sub: Subscription, ring: Drained, now_ns: int) -> None:
        node = self.node
        if sub.kind == "robot_state_brief":
            ring.drain_briefs(node.on_brief, now_ns)
        else:
            on_message = node.on_message
            ring.drain(lambda k, m, _t: on_message(sub.kind or _kind(k), k, m, now_ns))

    def _step(self, now: int) -> list[Put | Query]:
        """The node's step, if it is due; then its new subscriptions, if any."""
        node, outs = self.node, []
        if now >= node.next_step_ns():
            node.link.invalid = self.bus.invalid.total
            node.link.lost = self.outbox.lost
            if self.clock.rtt_ns is not None:
                node.link.clock_offset_ns = self.clock.offset_ns
                node.link.clock_rtt_ns = self.clock.rtt_ns
            outs = node.step(now, self.clock)
            self.steps += 1
        if node.subs_version != self.seen_version:
            self.seen_version = node.subs_version
            self._reconcile(now)
        return outs

    def _send(self, outs: list[Put | Query | AliveQuery]) -> None:
        inp = self.inp
        for o in outs:
            if isinstance(o, Put):
                self.outbox.send(o)
            elif isinstance(o, AliveQuery):  # answered as liveliness, at the next step
                self.bus.alive_query_async(o.role, o.idents, lambda role, ident, up: (
                    inp.alive.append((role, ident, up))))
            else:
                self.pending += 1
                self.bus.query_async(o.selector, o.request, o.reply_kind, o.timeout_s,
                                     lambda reps, qid=o.qid: (inp.replies.append((qid, reps)),
                                                              inp.wake.set()))

    def _reconcile(self, now: int) -> None:
        """Declare the node's new subscriptions first, then hand over what the dropped
        ones still hold (news too) and let them go, so that nothing in between is
        missed."""
        want = set(self.node.subscriptions())
        for sub in self.node.subscriptions():
            if sub not in self.rings and sub not in self.arrival_subs:
                self.declare(sub)
        for sub in [s for s in self.rings if s not in want]:
            ring = self.rings.pop(sub)
            self.hand_over(sub, ring, now)
            self.bus.unsubscribe(ring.sub)
        for sub in [s for s in self.arrival_subs if s not in want]:
            self.bus.unsubscribe(self.arrival_subs.pop(sub))


def _kind(key: str) -> str:
    from swarm.wire import kind_of_key

    return kind_of_key(key) or "unknown"


