"""Which robots are silent bodies: robots whose liveliness token has been gone long
enough, with the hub up long enough, to be sure (pure, no Zenoh).

A robot that is killed, or frozen past its lease, loses its token; its body stays
where it stopped, an obstacle for the others.  But when the hub dies, every process
sees every token disappear at once, and the tokens come back 0.2 to 1 s after the
hub listens again (docs/architecture.md, "Zenoh, as measured").  So a robot counts as a
body only once its token has been gone for ``grace_s`` while the hub has been connected for
``grace_s``.  The observer and the agents both use this (observer/observer.py,
agents/agent.py).
"""

from __future__ import annotations

import threading

__all__ = ["BODY_GRACE_S", "GoneTracker"]

#: Longer than the clients take to declare their tokens again after a hub restart.
BODY_GRACE_S = 2.0


class GoneTracker:
    """Tokens lost and the hub's connection, in one process's view.

    Times are monotonic seconds, given by the caller (so that tests need no clock).
    Safe to call from several threads (Zenoh's liveliness callbacks and a main loop).
    """

    def __init__(self, grace_s: float = BODY_GRACE_S) -> None:
        self.grace_s = grace_s
        self._gone: dict[int, float] = {}  # robot id -> when its token went
        self._told: set[int] = set()  # robots others are sure are bodies (and whose token
        # this process does not see either)
        self._hub_up_since: float | None = None
        self._lock = threading.Lock()

    def token(self, rid: int, up: bool, now: float) -> None:
        """A robot's token appeared (``up``) or disappeared at ``now``."""
        with self._lock:
            if up:
                self._gone.pop(rid, None)
                self._told.discard(rid)
            else:
                self._gone.setdefault(rid, now)

    def told(self, rid: int, now: float) -> None:
        """Another process says the robot is a body, and its token is gone here too: a
        body at once, without this process's grace (an observer that starts after a death,
        asking the robots once the hub has been up for a second: every live robot's token
        is back by then)."""
        with self._lock:
            self._gone.setdefault(rid, now)
            self._told.add(rid)

    def hub(self, connected: bool, now: float) -> None:
        """Whether this process has the hub at ``now``."""
        if not connected:
            self._hub_up_since = None
        elif self._hub_up_since is None:
            self._hub_up_since = now

    def hub_up_for(self, now: float) -> float:
        """Seconds the hub has been connected (0 if it is not)."""
        return 0.0 if self._hub_up_since is None else now - self._hub_up_since

    def gone(self, rid: int) -> bool:
        """True while the robot has no token (a body or not yet sure)."""
        return rid in self._gone

    def bodies(self, now: float) -> list[int]:
        """Ids, sorted, of the robots sure to be bodies at ``now``."""
        with self._lock:
            if self.hub_up_for(now) < self.grace_s:
                return sorted(r for r in self._told if r in self._gone)
            return sorted(r for r, t in self._gone.items()
                          if now - t >= self.grace_s or r in self._told)
