"""One clock for the swarm (docs/security.md, "One clock").

Each process keeps the swarm's time as its own wall clock plus an offset
(:class:`WallClock`).  The offset is estimated NTP-style against the process's hub: the
hub answers a query on its clock key (``@swarm/hub/{zid}/time``) with its clock; a process
sends a few queries, keeps the one with the shortest round trip, and takes
``offset = T_hub - (t_send + t_receive) / 2``, whose error is at most half that round trip.
It estimates at start, before its node exists, and again every :data:`RESYNC_S` seconds
on a thread of its own (never on a robot's tick).  Like NTP's clock filter it keeps the
best samples of the last few rounds, each charged for its age at :data:`DRIFT` (the
clocks may drift apart meanwhile), and applies the one whose error bound is smallest: a
round taken while the machine was busy (long round trips) does not displace a better one.

Several hubs: the swarm's clock is the clock of the root hub, the one started without
``--connect``.  A hub started with ``--connect`` estimates its own offset the same way,
against the closest hub that is synced (the root, or one synced to it), and answers with
its clock plus that offset; until it is synced it says so, and its clients wait for it.

No Zenoh here: the queries go through a ``sample`` callable (:meth:`Bus.hub_time_sample`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["WallClock", "ClockSample", "best_offset", "ClockSync", "RESYNC_S", "SAMPLES",
           "MAX_RTT_S", "DRIFT"]

_log = logging.getLogger("swarm.clock")

#: How often a process estimates its offset again.
RESYNC_S = 5.0
#: Queries per estimate (the one with the shortest round trip is kept).
SAMPLES = 8
#: A round whose best round trip is longer than this (a busy machine: the reply's
#: thread woke up late) takes up to :data:`MORE_BATCHES` more batches of queries.
GOOD_RTT_S = 0.001
MORE_BATCHES = 2
#: Rounds whose best samples are kept (the filter's memory: about 20 s).
KEEP_ROUNDS = 4
#: How fast two clocks may drift apart (NTP's figure, 15 ppm): an old sample's error
#: bound grows by this much per second of its age.
DRIFT = 15e-6
#: The first rounds after the start come this often (a machine busy starting twenty
#: processes answers slowly: better rounds soon replace a first poor one, without making
#: the start wait).
FIRST_ROUNDS, FIRST_EVERY_S = 5, 1.0
#: A sample with a longer round trip is never applied (its error bound is too loose).
MAX_RTT_S = 0.05


class WallClock:
    """The swarm's clock in a process: the wall clock when it was made, advanced by the
    monotonic clock (so that a state's stamp and its body's integration never disagree),
    plus ``offset_ns`` (to the swarm's common time base, :class:`ClockSync`).

    ``skew_ns`` makes this process's own wall clock wrong on purpose (``--clock-skew``):
    the estimate of the offset must undo it.
    """

    def __init__(self, offset_ns: int = 0, skew_ns: int = 0) -> None:
        self._wall0 = time.time_ns() + skew_ns
        self._mono0 = time.monotonic_ns()
        self.skew_ns = skew_ns
        self.offset_ns = offset_ns
        #: Round trip (ns) of the estimate the offset rests on (None: never estimated).
        self.rtt_ns: int | None = None

    def local(self) -> int:
        """This process's own wall clock (with its skew), ns."""
        return self._wall0 + (time.monotonic_ns() - self._mono0)

    def __call__(self) -> int:
        return self._wall0 + (time.monotonic_ns() - self._mono0) + self.offset_ns

    def seconds_until(self, t_ns: int) -> float:
        return (t_ns - self()) * 1e-9


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One query: sent at ``t1`` and answered at ``t4`` (the process's own clock), the hub
    at ``hub_ns`` in between."""

    t1: int
    hub_ns: int
    t4: int

    @property
    def rtt(self) -> int:
        return self.t4 - self.t1

    @property
    def offset(self) -> int:
        return self.hub_ns - (self.t1 + self.t4) // 2


def best_offset(samples: list[ClockSample]) -> ClockSample | None:
    """The sample with the shortest round trip (its offset's error is at most half of it:
    the hub read its clock somewhere between t1 and t4)."""
    good = [s for s in samples if s.rtt >= 0]
    return min(good, key=lambda s: s.rtt) if good else None


#: ``sample(clock, timeout_s)``: one query to the hub; a ClockSample, or None (no answer,
#: or the hub is not synced yet).
Sampler = Callable[[WallClock, float], "ClockSample | None"]


class ClockSync:
    """Keeps a :class:`WallClock`'s offset on the swarm's time.

    :meth:`estimate` runs one round of :data:`SAMPLES` queries and applies the best;
    :meth:`start` runs a round every :data:`RESYNC_S` seconds on a daemon thread.
    """

    def __init__(self, clock: WallClock, sample: Sampler, samples: int = SAMPLES,
                 every_s: float = RESYNC_S) -> None:
        self.clock = clock
        self.sample = sample
        self.samples = samples
        self.every_s = every_s
        self.rounds = 0
        self.synced = False
        self._kept: list[tuple[int, ClockSample]] = []  # (local time, best of a round)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def estimate(self, timeout_s: float = 0.5) -> ClockSample | None:
        """One round; applies the filter's best sample and returns it (None: no usable
        answer yet)."""
        got: list[ClockSample] = []
        for _batch in range(1 + MORE_BATCHES):
            for _ in range(self.samples):
                s = self.sample(self.clock, timeout_s)
                if s is not None:
                    got.append(s)
            best = best_offset(got)
            if best is None or best.rtt <= GOOD_RTT_S * 1e9:
                break
        if best is not None and best.rtt <= MAX_RTT_S * 1e9:
            self._kept.append((self.clock.local(), best))
            del self._kept[:-KEEP_ROUNDS]
        if not self._kept:
            return None
        now = self.clock.local()
        chosen = min(self._kept, key=lambda ks: ks[1].rtt / 2 + DRIFT * (now - ks[0]))[1]
        self.clock.offset_ns = chosen.offset
        self.clock.rtt_ns = chosen.rtt
        self.synced = True
        self.rounds += 1
        return chosen

    def wait_synced(self, deadline_s: float) -> bool:
        """Estimate until a round succeeds or ``deadline_s`` passes (at start: the hub may
        not be synced itself yet)."""
        end = time.monotonic() + deadline_s
        while True:
            if self.estimate() is not None:
                return True
            if time.monotonic() >= end or self._stop.wait(0.1):
                return False

    def start(self) -> ClockSync:
        self._thread = threading.Thread(target=self._run, name="clock-sync", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        def pause() -> float:
            if not self.synced:
                return 0.2
            return FIRST_EVERY_S if self.rounds < FIRST_ROUNDS else self.every_s

        while not self._stop.wait(pause()):
            try:
                self.estimate()
            except Exception as exc:  # a closing session: the next round, or the end
                _log.debug("clock estimate: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
