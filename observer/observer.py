"""The observer process: the paper's tracking system (DESIGN.md section 2).

Keeps the newest state of each live robot (liveliness tokens), computes each
group's abstract state at its own rate from its live, fresh members (never from
fewer than 3) and publishes it.  It is the only source of the abstract state.

It also tells where the silent bodies are: a robot that lost its token (killed, or
frozen past its lease) stays where it stopped, an obstacle.  A robot that heard it
keeps it as one; a robot that hears only the cells around it (``--scope cells``) and
comes near it later never heard it.  So every ``BODIES_PERIOD_S`` the observer
publishes the last position of each body (:class:`swarm.nodes.bodies.GoneTracker`) on
``{prefix}/bodies``.  An observer that starts (or restarts) after a robot died never
heard of it: it asks the robots what bodies they hold (``{prefix}/robot/*/bodies``),
and again whenever it misses the last state of a body.
"""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np

from swarm.core.abstraction import abstract_state
from swarm.net.zenoh_bus import Bus, stop_on_signals
from swarm.nodes.bodies import BODY_GRACE_S, GoneTracker
from swarm.wire import SCHEMA_VERSION, WireError, keys, validate

__all__ = ["run_observer", "BODY_GRACE_S", "BODIES_PERIOD_S", "ASK_EVERY_S"]

#: How often the list of bodies is published while there is one.
BODIES_PERIOD_S = 0.5
#: At most this often the robots are asked what bodies they hold.
ASK_EVERY_S = 5.0


def run_observer(
    prefix: str,
    connect: list[str],
    rate_hz: float = 20.0,
    noise_m: float = 0.0,
    seed: int = 0,
    stale_s: float = 1.0,
    stop: threading.Event | None = None,
) -> dict:
    """Run until ``stop`` is set (or SIGINT/SIGTERM); returns counters."""
    stop = stop_on_signals(stop)
    rng = np.random.default_rng([seed, 2])
    lock = threading.Lock()
    states: dict[int, tuple[list[float], int, int]] = {}  # id -> (p, group, t_ns)
    alive: set[int] = set()  # robots holding a liveliness token
    tracker = GoneTracker()  # robots that lost their token, and the hub (monotonic s)
    lat_in: list[float] = []
    seqs: dict[int, int] = {}
    published = 0

    def on_state(key: str, m: dict, recv_ns: int) -> None:
        rid = m["id"]
        with lock:
            old = states.get(rid)
            if old is None or m["t_ns"] > old[2]:
                states[rid] = (m["p"], m["group"], m["t_ns"])
            if len(lat_in) < 100000:
                lat_in.append(max(0.0, (recv_ns - m["t_ns"]) * 1e-6))

    def on_alive(ident: str, up: bool) -> None:
        if not ident.isdigit():
            return
        rid = int(ident)
        with lock:
            (alive.add if up else alive.discard)(rid)
            tracker.token(rid, up, time.monotonic())

    period = 1.0 / rate_hz
    bodies_seq = 0
    next_bodies = 0.0
    asked_at: float | None = None
    asking = threading.Lock()  # one question to the robots at a time

    def ask_robots(bus: Bus) -> None:
        """Merge the bodies the robots hold (a thread: the question takes up to 1 s)."""
        try:
            replies = bus.query(f"{prefix}/robot/*/bodies", {}, 1.0)
            now = time.monotonic()
            with lock:
                for _key, m in replies:
                    try:
                        validate(m, "bodies")
                    except WireError as err:
                        bus.invalid.drop("bodies", err)
                        continue
                    for rid, x, y, t_ns in m["bodies"]:
                        old = states.get(rid)
                        if old is None or old[2] < t_ns:
                            states[rid] = ([float(x), float(y)], -1, t_ns)  # no group
                        if rid not in alive:
                            # the robots are sure already: a body now, as far as we can tell
                            tracker.token(rid, False, now - BODY_GRACE_S)
        finally:
            asking.release()

    def publish_bodies(bus: Bus, now: float) -> None:
        """The bodies, if any, every BODIES_PERIOD_S; ask the robots once the hub has been
        up for a second, and again when a body's last state is missing."""
        nonlocal bodies_seq, next_bodies, asked_at
        tracker.hub(bus.hub_connected(), now)
        if now < next_bodies:
            return
        next_bodies = now + BODIES_PERIOD_S
        with lock:
            ids = tracker.bodies(now)
            bodies = [[rid, float(states[rid][0][0]), float(states[rid][0][1]), states[rid][2]]
                      for rid in ids if rid in states]
            missing = len(bodies) < len(ids)
        ask = tracker.hub_up_for(now) >= 1.0 and (
            asked_at is None or (missing and now - asked_at >= ASK_EVERY_S))
        if ask and asking.acquire(blocking=False):
            asked_at = now
            threading.Thread(target=ask_robots, args=(bus,), daemon=True).start()
        if bodies:
            bodies_seq += 1
            bus.put(keys.bodies(prefix), {"schema": SCHEMA_VERSION, "seq": bodies_seq,
                                          "t_ns": time.time_ns(), "bodies": bodies})

    with Bus(prefix, connect=connect) as bus:
        bus.subscribe(keys.robot_states(prefix), on_state, "robot_state_brief")
        bus.watch_alive("agent", on_alive)
        bus.declare_alive("observer", 0)
        next_t = time.monotonic()
        while not stop.is_set():
            next_t += period
            wait = next_t - time.monotonic()
            if wait < -period:
                next_t = time.monotonic()  # fell behind: do not burst
            elif wait > 0 and stop.wait(wait):
                break
            now_ns = time.time_ns()
            with lock:
                groups: dict[int, list[tuple[int, list[float]]]] = {}
                for rid, (p, g, t_ns) in states.items():
                    # only live robots (a token, DESIGN.md section 2) with a fresh state: a
                    # spoofed id without a token, a dead or a frozen robot is left out
                    if rid not in alive or g < 0 or (now_ns - t_ns) * 1e-9 > stale_s:
                        continue
                    groups.setdefault(g, []).append((rid, p))
                lat = float(statistics.median(lat_in)) if lat_in else -1.0
                lat_in.clear()
            for g, members in sorted(groups.items()):
                if len(members) < 3:
                    continue
                members.sort()
                pts = np.array([p for _, p in members])
                if noise_m > 0:
                    pts = pts + rng.normal(0.0, noise_m, pts.shape)
                x = abstract_state(pts)
                seqs[g] = seqs.get(g, 0) + 1
                bus.put(keys.abstract(prefix, g), {
                    "schema": SCHEMA_VERSION, "group": g, "seq": seqs[g], "t_ns": time.time_ns(),
                    "x": [float(v) for v in x], "n": len(members),
                    "members": [rid for rid, _ in members], "lat_in_ms": lat,
                    "invalid": bus.invalid.total})
                published += 1
            publish_bodies(bus, time.monotonic())
        return {"published": published, "bodies_published": bodies_seq,
                "invalid": bus.invalid.total}
