"""The run summary, computed from the messages of a run.

One implementation serves the lockstep twin (fed with the messages it would
publish), the launcher (fed with what it receives over Zenoh) and
``swarm analyze`` (fed from an MCAP log), so the three agree by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarm.core.abstraction import abstract_error

__all__ = ["SummaryBuilder", "RecentSeqs", "error_within", "SUMMARY_KEYS"]

SUMMARY_KEYS = (
    "robots", "converged", "time_to_converge_s", "final_error", "min_separation_m",
    "collisions", "qp", "duration_s",
)

_EXTRAPOLATE_CAP_S = 0.5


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
        seen = self._seen.setdefault(rid, set())
        if seq in seen:
            return False
        seen.add(seq)
        if len(seen) > 2 * self.keep:  # keep the newest
            self._seen[rid] = set(sorted(seen)[-self.keep:])
        return True


def error_within(err: np.ndarray, tol: tuple[float, float, float]) -> bool:
    """True when every component of x_des - x is within (position, angle, shape) tolerances."""
    return (abs(err[0]) <= tol[0] and abs(err[1]) <= tol[0] and abs(err[2]) <= tol[1]
            and abs(err[3]) <= tol[2] and abs(err[4]) <= tol[2])


@dataclass
class _Group:
    goal: np.ndarray | None = None
    final: bool = False
    x: np.ndarray | None = None
    t_ns: int = 0
    n: int = 0
    streak_start_ns: int | None = None
    converged_at_ns: int | None = None
    error_trace: list = field(default_factory=list)


class SummaryBuilder:
    """Accumulates a run's statistics from its messages (wire dicts).

    Args:
        rho: robot footprint radius about P; a collision is two reference points
            closer than 2 rho.
        tolerance: (position m, angle rad, shape m^2) for convergence.
        hold_s: how long the error must stay within tolerance.
        t0_ns: start of the run (sender clock).
    """

    def __init__(self, rho: float, tolerance: tuple[float, float, float], hold_s: float,
                 t0_ns: int, walls: np.ndarray | None = None) -> None:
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
        cap = 64
        self._p = np.zeros((cap, 2))
        self._u = np.zeros((cap, 2))
        self._t = np.zeros(cap)
        self._alive = np.zeros(cap, dtype=bool)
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
        self.groups: dict[int, _Group] = {}
        self.events: list[dict] = []
        self.dropped: set[int] = set()
        self._retired: set[int] = set()

    # -- feeding --------------------------------------------------------------------
    def _slot_of(self, rid: int) -> int:
        s = self._slot.get(rid)
        if s is None:
            s = len(self._slot)
            if s >= self._p.shape[0]:
                grow = self._p.shape[0]
                self._p = np.vstack((self._p, np.zeros((grow, 2))))
                self._u = np.vstack((self._u, np.zeros((grow, 2))))
                self._t = np.concatenate((self._t, np.zeros(grow)))
                self._alive = np.concatenate((self._alive, np.zeros(grow, dtype=bool)))
            self._slot[rid] = s
        return s

    def robot_state(self, m: dict) -> bool:
        """Feed one robot state message; False (and nothing done) for a copy of one fed
        (:class:`RecentSeqs`)."""
        rid = m["id"]
        if not self._copies.first(rid, m["seq"]):
            return False
        t_ns = m["t_ns"]
        self.t_last_ns = max(self.t_last_ns, t_ns)
        s = self._slot_of(rid)
        p = m["p"]
        n = len(self._slot)
        if n > 1:
            alive = self._alive[:n].copy()
            alive[s] = False
            if alive.any():
                t = t_ns * 1e-9
                age = np.clip(t - self._t[:n], 0.0, _EXTRAPOLATE_CAP_S)
                q = self._p[:n] + self._u[:n] * age[:, None]
                d = np.hypot(q[:, 0] - p[0], q[:, 1] - p[1])
                d[~alive] = np.inf
                k = int(np.argmin(d))
                if d[k] < self.min_sep:
                    self.min_sep = float(d[k])
                    self.min_sep_pair = (rid, self._ids()[k])
                close = np.flatnonzero(d < 2 * self.rho)
                if close.size:
                    ids = self._ids()
                    for j in close:
                        a, b = sorted((rid, ids[j]))
                        self.collision_pairs.add((a, b))
        if self.walls is not None:
            from swarm.core.tick import segment_distances

            dw = float(segment_distances(np.asarray(p, dtype=float), self.walls)[0].min())
            self.min_wall = min(self.min_wall, dw)
            if dw < self.rho:
                self.wall_contacts.add(rid)
        self._p[s] = p
        self._u[s] = m["u"]
        self._t[s] = t_ns * 1e-9
        self._alive[s] = True  # has a position: compared with every later state
        self.ticks[rid] = self.ticks.get(rid, 0) + 1
        self.first_t.setdefault(rid, t_ns)
        self.last_t[rid] = t_ns
        if m["dt_s"] > 0:
            self.timed_ticks += 1
            self.on_time += abs(m["dt_s"] - m["period_s"]) <= 0.1 * m["period_s"]
        mode = m["mode"]
        if mode == "watchdog":
            self.qp["watchdog_stops"] += 1
            return True
        if mode != "run" and mode != "fallback":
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

    def _ids(self) -> list[int]:
        ids = [0] * len(self._slot)
        for rid, s in self._slot.items():
            ids[s] = rid
        return ids

    def goal(self, m: dict) -> None:
        if m["group"] in self._retired:
            return
        g = self.groups.setdefault(m["group"], _Group())
        new = np.asarray(m["x"], dtype=float)
        if g.goal is None or not np.array_equal(g.goal, new) or g.final != m["final"]:
            g.streak_start_ns = None
            g.converged_at_ns = None
        g.goal = new
        g.final = bool(m["final"])

    def abstract(self, m: dict) -> None:
        if m["group"] in self._retired:
            return
        g = self.groups.setdefault(m["group"], _Group())
        t_ns = m["t_ns"]
        self.t_last_ns = max(self.t_last_ns, t_ns)
        g.x = np.asarray(m["x"], dtype=float)
        g.t_ns = t_ns
        g.n = m["n"]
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

    def members(self, m: dict) -> None:
        """An empty membership retires a group (split or merged away)."""
        if not m["members"]:
            self.groups.pop(m["group"], None)
            self._retired.add(m["group"])

    def event(self, m: dict) -> None:
        self.events.append(m)
        if m["kind"] == "split":
            self.splits.append({k: m[k] for k in ("rule", "rounds", "messages", "time_s")
                                if k in m})
        elif m["kind"] == "merge":
            self.merges += 1
        if m["kind"] in ("drop", "freeze") and isinstance(m.get("robot"), int):
            self.dropped.add(m["robot"])
            s = self._slot.get(m["robot"])
            if s is not None:
                # a dead body stays where it stopped: keep it as an obstacle, not moving
                self._u[s] = 0.0

    def feed(self, kind: str, m: dict) -> None:
        """Dispatch a decoded message by kind (as :func:`swarm.wire.kind_of_key` names it)."""
        if kind == "robot_state":
            self.robot_state(m)
        elif kind == "abstract":
            self.abstract(m)
        elif kind == "goal":
            self.goal(m)
        elif kind == "event":
            self.event(m)
        elif kind == "members":
            self.members(m)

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

        def stats(v: list[float], scale: float = 1.0) -> dict | None:
            if not v:
                return None
            a = np.asarray(v) * scale
            return {"median": round(float(np.median(a)), 3),
                    "p99": round(float(np.percentile(a, 99)), 3),
                    "max": round(float(a.max()), 3)}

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
            "latency_ms": {"abstract": stats(self.age_abstract, 1e3),
                           "neighbour": stats(self.age_neighbour, 1e3)},
            "splits": len(self.splits),
            "merges": self.merges,
            "auction": self.splits[-1] if self.splits else None,
            "min_wall_clearance_m": None if math.isinf(self.min_wall) else round(
                self.min_wall - self.rho, 4),
            "wall_contacts": len(self.wall_contacts),
            "groups": {str(k): {"n": gr.n, "final": gr.final,
                                "converged": gr.converged_at_ns is not None}
                       for k, gr in sorted(self.groups.items())},
        }
