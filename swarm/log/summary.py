"""The run summary, computed from the messages of a run (docs/architecture.md, "Summary").

One implementation, fed through one function (:meth:`SummaryBuilder.feed`), serves the
lockstep twin (every message as it arrives on the in-memory bus), the launcher (what it
receives over Zenoh) and ``swarm analyze`` (the messages of an MCAP log, in log order),
so the three agree by construction.  Everything the summary says is read off the
messages: convergence from the abstract states and goals, safety from the robots'
states, faults from the fault events, latencies and counters from the fields the
processes put in their messages.

With ``truth="positions"`` (the consensus estimator, docs/consensus.md) the groups' true
abstract states are computed here from the robots' published positions, every
TRUTH_PERIOD_S of the senders' clock, instead of read off the observer's messages: a run
whose observer died still gets a verdict, and the robots' own estimates are measured
against it (``estimate_error``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarm.core.abstraction import abstract_error, abstract_state, error_within
from swarm.core.params import ControlParams
from swarm.core.tick import segment_distances
from swarm.core.trajectory import Trajectory

__all__ = ["SummaryBuilder", "RecentSeqs", "error_within", "SUMMARY_KEYS", "FAULT_KINDS",
           "truth_of"]

SUMMARY_KEYS = (
    "robots", "converged", "time_to_converge_s", "final_error", "min_separation_m",
    "collisions", "qp", "duration_s", "tracking_error",
)

#: Event kinds that announce an injected fault (their text says which).
#: A stalled robot ("stall-robot", then "resume-robot") comes back: it is neither dropped
#: nor frozen.
FAULT_KINDS = ("net-fault", "cpu-load", "drop", "freeze", "stall-robot", "resume-robot",
               "kill-observer", "restart-observer", "kill-hub", "restart-hub", "clock-skew")

_EXTRAPOLATE_CAP_S = 0.5
#: A body drives a command this many of its periods at most (the drive watchdog,
#: swarm.core.params.ControlParams.drive_watchdog_periods).
_DRIVE_PERIODS = ControlParams().drive_watchdog_periods
_X_NAMES = ("mu1", "mu2", "theta", "s1", "s2")


def stopped_because(reason: str, summary: dict) -> str:
    """Why a run stopped, as the summary says it: "stalled" when the duration ran out
    while a group was stalled, else the runner's own reason (the twin's, the launcher's)."""
    return "stalled" if reason == "duration" and summary.get("stalled") else reason


def truth_of(estimator: str) -> str:
    """Where a run's true group states come from: the observer's abstract states, or,
    with the consensus estimator (the observer only a monitor), the robots' positions."""
    return "positions" if estimator == "consensus" else "observer"
#: How often the true abstract states are computed from the positions (truth="positions").
TRUTH_PERIOD_S = 0.05
#: A robot silent this long no longer counts in its group's true state (as the observer).
TRUTH_STALE_S = 1.0


class RecentSeqs:
    """Tells the first copy of a robot state from later ones, by (id, seq), in any order.

    A robot that moves to another cell (``--scope cells``) sends that tick's state to
    its old cell too, so that the robots there let it go: whoever hears every cell gets
    it twice, perhaps with other messages between them (injected jitter).  The newest
    ``keep`` seqs of each robot are remembered; a copy comes a tick or two later.
    """

    def __init__(self, keep: int = 64) -> None:
        self.keep = keep
        self._seen: dict[int, set[int]] = {}

    def first(self, rid: int, seq: int) -> bool:
        """True the first time (rid, seq) is seen, False for a copy."""
        seen = self._seen.get(rid)
        if seen is None:
            seen = self._seen[rid] = set()
        if seq in seen:
            return False
        seen.add(seq)
        if len(seen) > 2 * self.keep:  # keep the newest
            self._seen[rid] = set(sorted(seen)[-self.keep:])
        return True


@dataclass
class _Group:
    goal: np.ndarray | None = None
    final: bool = False
    x: np.ndarray | None = None
    t_ns: int = 0
    n: int = 0
    members: tuple[int, ...] = ()
    streak_start_ns: int | None = None
    converged_at_ns: int | None = None
    error_trace: list = field(default_factory=list)
    # its trajectory (docs/math.md section 12): (the spline, t0 ns, lead-in s), or None
    traj: tuple[Trajectory, int, float] | None = None
    n_max: int = 0  # the most robots any of its states counted
    n_low: int = 0  # the fewest its states counted since one first counted n_max

    def count(self, n: int) -> None:
        """A state of ``n`` robots: after a state of all its robots, one of fewer says
        that robots were counted gone (dropped, or, a bug under load, live ones)."""
        if n > self.n_max:
            self.n_max = self.n_low = n
        elif n < self.n_low:
            self.n_low = n


def _stats(v: list[float], scale: float = 1.0, maximum: bool = True) -> dict | None:
    if not v:
        return None
    a = np.asarray(v) * scale
    out = {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3)}
    if maximum:
        out["max"] = round(float(a.max()), 3)
    return out


class SummaryBuilder:
    """Accumulates a run's statistics from its messages (wire dicts).

    Args:
        rho: robot footprint radius about P; a collision is two reference points
            closer than 2 rho.
        tolerance: (position m, angle rad, shape m^2) for convergence.
        hold_s: how long the error must stay within tolerance.
        t0_ns: start of the run (sender clock).
        walls: (E, 4) obstacle edges, for the clearance of the robots' discs.
        truth: "observer" (the groups' states are the observer's abstract states) or
            "positions" (computed here from the robots' positions; see the module).
    """

    def __init__(self, rho: float, tolerance: tuple[float, float, float], hold_s: float,
                 t0_ns: int, walls: np.ndarray | None = None, truth: str = "observer") -> None:
        if truth not in ("observer", "positions"):
            raise ValueError(f"truth must be 'observer' or 'positions' (got {truth!r})")
        self.truth = truth
        self._next_truth_ns = t0_ns
        self._gid = np.full(64, -1, dtype=np.int64)  # each slot's group
        # the robots' own estimates against the truth: (t since t0 s, |error| (5,))
        self.est_t: list[float] = []
        self.est_err: list[np.ndarray] = []
        self.rho = rho
        self.walls = walls if walls is not None and walls.shape[0] else None
        self.min_wall = math.inf
        self.wall_contacts: set[int] = set()
        self.splits: list[dict] = []
        self.merges = 0
        self.tol = tolerance
        self.hold_ns = int(hold_s * 1e9)
        self.t0_ns = t0_ns
        self.t_last_ns = t0_ns
        self._slot: dict[int, int] = {}
        self._ids_by_slot: list[int] = []
        cap = 64
        self._p = np.zeros((cap, 2))
        self._u = np.zeros((cap, 2))
        self._cap = np.full(cap, _EXTRAPOLATE_CAP_S)  # how long each is dead-reckoned, s
        self._t = np.zeros(cap)
        self.min_sep = math.inf
        self.min_sep_pair: tuple[int, int] | None = None
        self.collision_pairs: set[tuple[int, int]] = set()
        self.qp = dict(ticks=0, solved=0, hard_infeasible=0, fallback=0,
                       convergence_active=0, convergence_relaxed=0, safety_active=0,
                       safety_relaxed=0, nu_star_violates=0, watchdog_stops=0)
        self.ticks: dict[int, int] = {}
        self._copies = RecentSeqs()
        self.first_t: dict[int, int] = {}
        self.last_t: dict[int, int] = {}
        self.timed_ticks = 0  # ticks with a measured period (dt_s > 0)
        self.on_time = 0  # ticks within 10 % of their period
        self.age_abstract: list[float] = []
        self.age_neighbour: list[float] = []
        self.lat_abstract: list[float] = []
        self.lat_neighbour: list[float] = []
        self.lat_in: list[float] = []
        self.tick_ms: list[float] = []
        self.counters: dict[int, tuple[int, int, int]] = {}  # id -> (missed, invalid, lost)
        self.component_invalid: dict[str, int] = {}
        self.pids: set[int] = set()
        self.groups: dict[int, _Group] = {}
        self.events: list[dict] = []
        self.faults: list[str] = []
        self.dropped: set[int] = set()
        self.frozen: set[int] = set()
        self._drop_pending: dict[int, int] = {}  # robot -> t_ns of its drop or freeze
        self.drop_detected_s: dict[int, float] = {}
        self._retired: set[int] = set()
        self.retired_traces: dict[int, list] = {}  # group -> its error trace, once retired
        # deadlock (docs/math.md section 5): robots' stuck spells, groups' stalls
        self._stuck_open: dict[int, int] = {}  # robot -> when its spell began (ns)
        self.stuck_spells: list[tuple[int, int, int | None]] = []  # (robot, start, end)
        self._stall_open: dict[int, int] = {}  # group -> when its stall was told (ns)
        self.group_stalls: list[tuple[int, int, int | None]] = []  # (group, start, end)
        self.detour_ticks = 0
        self.detours: dict[int, int] = {}
        # |x_d(t) - x(t)| (5,) of every group state while its trajectory runs
        self.tracking: list[np.ndarray] = []

    # -- feeding --------------------------------------------------------------------
    def feed(self, kind: str | None, m: dict) -> bool:
        """Take one decoded message of ``kind`` (as :func:`swarm.wire.kind_of_key` names
        it): the one entry point for the twin, the launcher and the analysis.  False for
        a robot state already fed (a copy, :class:`RecentSeqs`)."""
        if kind == "robot_state":
            return self.robot_state(m)
        if kind == "abstract":
            self.abstract(m)
        elif kind == "goal":
            self.goal(m)
        elif kind == "trajectory":
            self.trajectory(m)
        elif kind == "event":
            self.event(m)
        elif kind == "members":
            self.members(m)
        return True

    def _slot_of(self, rid: int) -> int:
        s = self._slot.get(rid)
        if s is None:
            s = len(self._slot)
            if s >= self._p.shape[0]:
                grow = self._p.shape[0]
                self._p = np.vstack((self._p, np.zeros((grow, 2))))
                self._u = np.vstack((self._u, np.zeros((grow, 2))))
                self._cap = np.concatenate((self._cap, np.full(grow, _EXTRAPOLATE_CAP_S)))
                self._t = np.concatenate((self._t, np.zeros(grow)))
                self._gid = np.concatenate((self._gid, np.full(grow, -1, dtype=np.int64)))
            self._slot[rid] = s
            self._ids_by_slot.append(rid)
        return s

    def robot_state(self, m: dict) -> bool:
        """Feed one robot state message; False (and nothing done) for a copy of one fed
        (:class:`RecentSeqs`).  A tuned hot path (every state of every robot, in the
        launcher and the analysis): kept in one piece."""
        rid = m["id"]
        if not self._copies.first(rid, m["seq"]):
            return False
        t_ns = m["t_ns"]
        if t_ns > self.t_last_ns:
            self.t_last_ns = t_ns
        s = self._slot_of(rid)
        p = m["p"]
        n = len(self._slot)
        if n > 1:
            self._closest(rid, s, n, p, t_ns * 1e-9)
        if self.walls is not None:
            dw = float(segment_distances(np.asarray(p, dtype=float), self.walls)[0].min())
            self.min_wall = min(self.min_wall, dw)
            if dw < self.rho:
                self.wall_contacts.add(rid)
        self._p[s] = p
        self._u[s] = (0.0, 0.0) if rid in self.dropped or rid in self.frozen else m["u"]
        self._t[s] = t_ns * 1e-9
        self._cap[s] = min(_EXTRAPOLATE_CAP_S, _DRIVE_PERIODS * m["period_s"])
        self._gid[s] = m["group"]
        est = m.get("est")
        if est is not None and "x" in est and t_ns >= self.t0_ns:
            xt = self._true_state(m["group"], t_ns * 1e-9)
            if xt is not None:
                self.est_t.append((t_ns - self.t0_ns) * 1e-9)
                self.est_err.append(np.abs(abstract_error(xt, np.asarray(est["x"]))))
        if self.truth == "positions" and t_ns >= self._next_truth_ns:
            self._sample_truth(t_ns)
        self.ticks[rid] = self.ticks.get(rid, 0) + 1
        if rid not in self.first_t:
            self.first_t[rid] = t_ns
        self.last_t[rid] = t_ns
        dt_s = m["dt_s"]
        if dt_s > 0:
            self.timed_ticks += 1
            self.on_time += abs(dt_s - m["period_s"]) <= 0.1 * m["period_s"]
        self.counters[rid] = (m.get("missed", 0), m.get("invalid", 0), m.get("lost", 0))
        d = m.get("detours")
        if d:
            self.detours[rid] = d
        pid = m.get("pid")
        if pid:
            self.pids.add(pid)
        for k, dest in (("lat_abstract_ms", self.lat_abstract),
                        ("lat_neighbour_ms", self.lat_neighbour)):
            v = m.get(k, -1.0)
            if v >= 0:
                dest.append(v)
        v = m.get("tick_ms", 0.0)
        if v > 0:
            self.tick_ms.append(v)
        mode = m["mode"]
        if mode == "watchdog":
            self.qp["watchdog_stops"] += 1
            return True
        if mode == "detour":
            self.detour_ticks += 1
        elif mode != "run" and mode != "fallback":
            return True
        qp = m["qp"]
        c = self.qp
        c["ticks"] += 1
        st = qp["status"]
        if st == "solved":
            c["solved"] += 1
        elif st == "relaxed":
            c["solved"] += 1
            c["hard_infeasible"] += 1
        else:
            c["fallback"] += 1
        c["convergence_active"] += qp["conv_active"]
        c["convergence_relaxed"] += qp["conv_relaxed"]
        c["safety_active"] += qp["safety_active"] > 0
        c["safety_relaxed"] += qp["safety_relaxed"]
        c["nu_star_violates"] += m["nu_star_violates"]
        if m["age_abstract_s"] >= 0:
            self.age_abstract.append(m["age_abstract_s"])
        if m["age_neighbour_s"] >= 0 and m["neighbours"] > 0:
            self.age_neighbour.append(m["age_neighbour_s"])
        return True

    def _closest(self, rid: int, s: int, n: int, p, t: float) -> None:
        """This state against every other robot's newest, extrapolated by its velocity
        to this state's time (capped, and for no longer than its drive watchdog let its
        body drive): the closest approach and the collisions."""
        age = np.clip(t - self._t[:n], 0.0, self._cap[:n])
        q = self._p[:n] + self._u[:n] * age[:, None]
        d = np.hypot(q[:, 0] - p[0], q[:, 1] - p[1])
        d[s] = np.inf
        k = int(np.argmin(d))
        dk = float(d[k])
        if dk < self.min_sep:
            self.min_sep = dk
            self.min_sep_pair = (rid, self._ids_by_slot[k])
        if dk < 2 * self.rho:
            ids = self._ids_by_slot
            for j in np.flatnonzero(d < 2 * self.rho):
                a, b = sorted((rid, ids[j]))
                self.collision_pairs.add((a, b))

    def _true_state(self, group: int, t: float) -> np.ndarray | None:
        """The true abstract state of ``group`` at ``t`` (s, senders' clock): its robots'
        newest positions, each moved on by its velocity to ``t`` (capped), those silent
        for TRUTH_STALE_S left out; None for fewer than 3."""
        n = len(self._slot)
        t_s = self._t[:n]
        sel = (self._gid[:n] == group) & (t - t_s <= TRUTH_STALE_S)
        if int(sel.sum()) < 3:
            return None
        age = np.clip(t - t_s[sel], 0.0, _EXTRAPOLATE_CAP_S)
        return abstract_state(self._p[:n][sel] + self._u[:n][sel] * age[:, None])

    def _sample_truth(self, t_ns: int) -> None:
        """Every group's true state from the positions (truth="positions")."""
        self._next_truth_ns = t_ns + round(TRUTH_PERIOD_S * 1e9)
        n = len(self._slot)
        t = t_ns * 1e-9
        for gid, g in list(self.groups.items()):
            x = self._true_state(gid, t)
            if x is None:
                continue
            sel = (self._gid[:n] == gid) & (t - self._t[:n] <= TRUTH_STALE_S)
            members = tuple(sorted(self._ids_by_slot[k] for k in np.flatnonzero(sel)))
            self._group_state(g, x, len(members), members, t_ns)

    def goal(self, m: dict) -> None:
        if m["group"] in self._retired:
            return
        g = self.groups.get(m["group"])
        if g is None:
            g = self.groups[m["group"]] = _Group()
        new = m["x"]
        if g.goal is None or g.final != m["final"] or list(g.goal) != new:
            g.streak_start_ns = None
            g.converged_at_ns = None
            g.goal = np.asarray(new, dtype=float)
        g.final = bool(m["final"])
        inv = m.get("invalid")
        if inv is not None:
            self.component_invalid["supervisor"] = inv

    def trajectory(self, m: dict) -> None:
        """A group's timed reference: from now on its states count in tracking_error,
        from the end of its lead-in to the end of the trajectory."""
        if m["group"] in self._retired:
            return
        g = self.groups.get(m["group"])
        if g is None:
            g = self.groups[m["group"]] = _Group()
        if g.traj is None or g.traj[1] != m["t0_ns"]:
            g.traj = (Trajectory.of_message(m), int(m["t0_ns"]), float(m["lead_s"]))

    def abstract(self, m: dict) -> None:
        t_ns = m["t_ns"]
        for rid, t_drop in list(self._drop_pending.items()):
            if t_ns > t_drop and rid not in m["members"]:
                self.drop_detected_s[rid] = round((t_ns - t_drop) * 1e-9, 3)
                del self._drop_pending[rid]
        lat = m.get("lat_in_ms", -1.0)
        if lat >= 0:
            self.lat_in.append(lat)
        inv = m.get("invalid")
        if inv is not None:
            self.component_invalid["observer"] = inv
        if m["group"] in self._retired or self.truth != "observer":
            return
        g = self.groups.get(m["group"])
        if g is None:
            g = self.groups[m["group"]] = _Group()
        if t_ns > self.t_last_ns:
            self.t_last_ns = t_ns
        self._group_state(g, np.asarray(m["x"], dtype=float), m["n"], tuple(m["members"]),
                          t_ns)

    def _group_state(self, g: _Group, x: np.ndarray, n: int, members: tuple[int, ...],
                     t_ns: int) -> None:
        """A group's state at ``t_ns`` (the observer's, or the truth from positions): its
        error against its goal and the convergence streak."""
        g.x = x
        g.t_ns = t_ns
        g.n = n
        g.count(n)
        g.members = members
        if g.traj is not None:
            self._track(g, x, t_ns)
        if g.goal is None:
            return
        err = abstract_error(g.goal, g.x)
        g.error_trace.append((t_ns, err))
        if error_within(err, self.tol):
            if g.streak_start_ns is None:
                g.streak_start_ns = t_ns
            if g.converged_at_ns is None and t_ns - g.streak_start_ns >= self.hold_ns:
                g.converged_at_ns = g.streak_start_ns
        else:
            g.streak_start_ns = None
            g.converged_at_ns = None

    def _track(self, g: _Group, x: np.ndarray, t_ns: int) -> None:
        traj, t0_ns, lead_s = g.traj
        t = (t_ns - t0_ns) * 1e-9
        if traj.start + lead_s <= t <= traj.end:
            x_d = traj.at(t)[0]
            self.tracking.append(np.abs(abstract_error(x_d, x)))

    def members(self, m: dict) -> None:
        """An empty membership retires a group (split or merged away); its error trace
        is kept (``retired_traces``), for the figures of every group's life."""
        if not m["members"]:
            g = self.groups.pop(m["group"], None)
            if g is not None and g.error_trace:
                self.retired_traces[m["group"]] = g.error_trace
            self._retired.add(m["group"])

    def event(self, m: dict) -> None:
        self.events.append(m)
        kind = m["kind"]
        if kind == "split":
            self.splits.append({k: m[k] for k in ("rule", "rounds", "messages", "time_s")
                                if k in m})
        elif kind == "merge":
            self.merges += 1
        elif kind == "stuck" and m.get("robot") is not None:
            self._stuck_open.setdefault(m["robot"], m["t_ns"] - round(m.get("stuck_s", 0) * 1e9))
        elif kind == "free" and m.get("robot") in self._stuck_open:
            self.stuck_spells.append((m["robot"], self._stuck_open.pop(m["robot"]), m["t_ns"]))
        elif kind == "stall" and m.get("group") is not None:
            self._stall_open.setdefault(m["group"], m["t_ns"])
        elif kind == "stall-end" and m.get("group") in self._stall_open:
            self.group_stalls.append((m["group"], self._stall_open.pop(m["group"]), m["t_ns"]))
        elif kind in FAULT_KINDS:
            self.faults.append(m["text"])
            rid = m.get("robot")
            if kind in ("drop", "freeze") and rid is not None:
                (self.dropped if kind == "drop" else self.frozen).add(rid)
                self._drop_pending.setdefault(rid, m["t_ns"])
                s = self._slot.get(rid)
                if s is not None:
                    # a dead body stays where it stopped: an obstacle, not moving
                    self._u[s] = 0.0

    # -- results --------------------------------------------------------------------
    def converged(self) -> bool:
        """Every group with a goal is at its final goal and has held it."""
        gs = [g for g in self.groups.values() if g.goal is not None]
        return bool(gs) and all(g.final and g.converged_at_ns is not None for g in gs)

    def main_group(self) -> _Group | None:
        gs = [self.groups[k] for k in sorted(self.groups) if self.groups[k].goal is not None]
        return gs[-1] if gs else None  # the newest group (after a merge: the union)

    def summary(self) -> dict:
        conv = self.converged()
        t_conv = None
        if conv:
            t_conv = max(g.converged_at_ns for g in self.groups.values()
                         if g.goal is not None) - self.t0_ns
            t_conv = round(t_conv * 1e-9, 3)
        g = self.main_group()
        final_error = None
        if g is not None and g.x is not None:
            final_error = [round(float(e), 6) for e in abstract_error(g.goal, g.x)]
        rates = []
        for rid, n in self.ticks.items():
            span = (self.last_t[rid] - self.first_t[rid]) * 1e-9
            if n > 1 and span > 0:
                rates.append((n - 1) / span)
        agents_invalid = sum(c[1] for c in self.counters.values())
        invalid_by = {"agents": int(agents_invalid),
                      **{k: int(v) for k, v in sorted(self.component_invalid.items())}}
        return {
            "robots": len(self._slot),
            "converged": conv,
            "time_to_converge_s": t_conv,
            "final_error": final_error,
            "min_separation_m": None if math.isinf(self.min_sep) else round(self.min_sep, 4),
            "collisions": len(self.collision_pairs),
            "collision_pairs": sorted(list(p) for p in self.collision_pairs),
            "qp": dict(self.qp),
            "duration_s": round((self.t_last_ns - self.t0_ns) * 1e-9, 3),
            "achieved_rate_hz": None if not rates else {
                "min": round(min(rates), 2), "median": round(float(np.median(rates)), 2),
                "max": round(max(rates), 2)},
            "ticks_on_time": None if not self.timed_ticks else round(
                self.on_time / self.timed_ticks, 4),
            "latency_ms": {"abstract": _stats(self.age_abstract, 1e3),
                           "neighbour": _stats(self.age_neighbour, 1e3)},
            "net_latency_ms": {"robot_to_observer": _stats(self.lat_in, maximum=False),
                               "observer_to_robot": _stats(self.lat_abstract, maximum=False),
                               "robot_to_robot": _stats(self.lat_neighbour, maximum=False)},
            "tick_ms": _stats(self.tick_ms, maximum=False),
            "missed_ticks": int(sum(c[0] for c in self.counters.values())),
            "messages_lost": int(sum(c[2] for c in self.counters.values())),
            "messages_invalid": int(sum(invalid_by.values())),
            "messages_invalid_by": invalid_by,
            "processes": len(self.pids),
            "splits": len(self.splits),
            "merges": self.merges,
            "auction": self.splits[-1] if self.splits else None,
            "min_wall_clearance_m": None if math.isinf(self.min_wall) else round(
                self.min_wall - self.rho, 4),
            "wall_contacts": len(self.wall_contacts),
            "groups": {str(k): {"n": gr.n, "n_max": gr.n_max, "n_low": gr.n_low,
                                "final": gr.final,
                                "converged": gr.converged_at_ns is not None}
                       for k, gr in sorted(self.groups.items())},
            "faults": list(self.faults),
            "dropped": sorted(self.dropped),
            "frozen": sorted(self.frozen),
            "drop_detected_s": {str(k): v for k, v in sorted(self.drop_detected_s.items())},
            **self._stall_summary(),
            "estimate_error": self._estimate_summary(),
            "tracking_error": self._tracking_summary(),
        }

    def _tracking_summary(self) -> dict | None:
        """How closely the groups followed their trajectories (docs/math.md section 12):
        per component, the median, p95 and max of |x_d(t) - x(t)| over every group state
        from the end of a trajectory's lead-in to its end; None without a trajectory."""
        if not self.tracking:
            return None
        e = np.asarray(self.tracking)
        stats = {"median": np.median(e, axis=0), "p95": np.percentile(e, 95, axis=0),
                 "max": e.max(axis=0)}
        return {name: {k: round(float(v[i]), 4) for k, v in stats.items()}
                for i, name in enumerate(_X_NAMES)}

    def _estimate_summary(self) -> dict | None:
        """The robots' own estimates against the true state (consensus mode, None
        otherwise): per component, the median and p99 over robots and time, and the
        median over robots at 1 s and at 5 s after the start (within 0.25 s of it)."""
        if not self.est_err:
            return None
        t = np.asarray(self.est_t)
        e = np.asarray(self.est_err)

        def named(v) -> dict | None:
            if v is None:
                return None
            return {k: round(float(x), 4) for k, x in zip(_X_NAMES, v, strict=True)}

        def at(ts: float):
            sel = np.abs(t - ts) <= 0.25
            return np.median(e[sel], axis=0) if sel.any() else None

        return {"median": named(np.median(e, axis=0)),
                "p99": named(np.percentile(e, 99, axis=0)),
                "at_1s": named(at(1.0)), "at_5s": named(at(5.0)), "samples": int(t.size)}

    def _stall_summary(self) -> dict:
        """Stuck robots and stalled groups (docs/math.md section 5, "Deadlock"): ``stalls``
        (groups whose L stopped falling short of the goal, and whether each ended; the
        robots that were stuck and their robot-seconds stuck), ``stalled`` (a stall still
        on at the end), ``detours`` (how many, and the ticks they ran without the
        convergence row: the guarantee of a falling L given up)."""
        t0, end = self.t0_ns, self.t_last_ns
        spells = self.stuck_spells + [(r, a, None) for r, a in self._stuck_open.items()]
        stalls = self.group_stalls + [(g, a, None) for g, a in self._stall_open.items()]
        stuck_s = sum(((b if b is not None else end) - a) for _, a, b in spells) * 1e-9

        def s(t: int | None) -> float | None:
            return None if t is None else round((t - t0) * 1e-9, 3)

        return {
            "stalls": {
                "count": len(stalls),
                "groups": [{"group": g, "start_s": s(a), "end_s": s(b), "ended": b is not None}
                           for g, a, b in sorted(stalls, key=lambda x: x[1])],
                "robots": sorted({r for r, _, _ in spells}),
                "robot_spells": len(spells),
                "stuck_s": round(max(0.0, stuck_s), 3),
                "ended": all(b is not None for _, _, b in stalls),
            },
            "stalled": bool(self._stall_open),
            "detours": {"count": int(sum(self.detours.values())), "ticks": self.detour_ticks},
        }
