"""A robot's own estimate of its group's abstract state (consensus mode, docs/consensus.md).

:class:`GroupEstimate` is the robot node's part of the estimator: it keeps the newest
estimate each neighbour published (from the neighbour brief's estimator tail), runs one
step of :func:`swarm.core.consensus.pi_ff_update` at each of the robot's ticks with the
neighbours of its own group heard within ``t_stale``, counts the group by the membership
flood, and turns the estimate into the abstract state the control law steers by.  No I/O,
no clock: the robot node hands it the times.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from swarm.core.consensus import (
    CHANNELS,
    MOMENTS,
    EstimatorParams,
    Frame,
    MembershipFlood,
    abstract_of_moments,
    extrapolated,
    into_frame,
    metropolis,
    out_of_frame,
    phi,
    pi_ff_update,
)

__all__ = ["GroupEstimate", "Estimated"]

#: What a neighbour's estimator tail holds: (z, eta, degree, heard ids, their beats).
Estimated = tuple[tuple[float, ...], tuple[float, ...], int, tuple[int, ...], tuple[int, ...]]


class GroupEstimate:
    """One robot's estimator state (see the module's docstring).

    Args:
        rid: the robot's id.
        params: the estimator's constants.
        q: (2,) the robot's reference point at the start (the estimate starts at its own
            moments: docs/consensus.md section 2, "Initialisation").
        t_ns: the time of that start.
    """

    def __init__(self, rid: int, params: EstimatorParams, q, t_ns: int) -> None:
        self.rid = rid
        self.params = params
        self.flood = MembershipFlood(rid)
        # id -> (t_ns, group, px, py, ux, uy, Estimated): the newest of each neighbour
        self.inbox: dict[int, tuple] = {}
        self.beats = 0  # this robot's estimator steps: its heartbeat in the flood
        # its half of its pairs' clearance stress, set by the robot after each control tick
        # (docs/math.md section 6): what it adds to the group's stress estimate
        self.own_stress: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.reset(q, t_ns)

    def reset(self, q, t_ns: int) -> None:
        """Start again from the robot's own moments (a new group: docs/consensus.md
        section 5).  The sum of the members' estimates is then their true sum at once;
        only the disagreement has to decay."""
        self.z = phi(float(q[0]), float(q[1])) + list(self.own_stress)
        self.eta = [0.0] * CHANNELS
        self.phi_prev = list(self.z)
        self.t_prev_ns = t_ns
        self.flood.reset()
        self.degree = 0
        self.n = 1
        self.x: np.ndarray | None = None

    def hear(self, rid: int, group: int, t_ns: int, px: float, py: float, ux: float,
             uy: float, est: Estimated) -> None:
        """A neighbour's state with its estimator tail (older than the one kept: ignored)."""
        if rid == self.rid:
            return
        old = self.inbox.get(rid)
        if old is None or t_ns > old[0]:
            self.inbox[rid] = (t_ns, group, px, py, ux, uy, est)

    def forget(self, rid: int) -> None:
        self.inbox.pop(rid, None)

    def step(self, now_ns: int, q, group: int, cell_m: float | None = None,
             frame: Callable[[int], Frame | None] | None = None) -> np.ndarray | None:
        """One estimator step at the robot's tick: returns its abstract state, or None
        while it is unusable (fewer than 3 robots counted, or s2 below s_min).

        With ``cell_m`` (the robots hear the 3 x 3 cells around them), a neighbour is
        used only while its cell, where its last state says it is now, and this robot's
        are next to each other: a relation both ends see alike, so that each link is
        used from both sides or from neither (a one-sided link moves the mean of the
        estimates: docs/consensus.md section 2).

        With ``frame`` (the frame of the group's reference at a time, or None: the
        plane's own), the step runs in the moving frame of the group's trajectory, where
        a group that follows it stands still (docs/consensus.md section 8): every value
        is moved into the frame of its own time, and the result out of the frame of now.
        """
        p = self.params
        t_s = now_ns * 1e-9
        stale_ns = p.t_stale * 1e9
        used = []
        drop = []
        if cell_m is not None:
            cx, cy = math.floor(float(q[0]) / cell_m), math.floor(float(q[1]) / cell_m)
        for rid, row in self.inbox.items():
            age_ns = now_ns - row[0]
            if age_ns > stale_ns:
                if age_ns > 10 * stale_ns:
                    drop.append(rid)
                continue
            if row[1] != group:
                continue
            if cell_m is not None:
                age = age_ns * 1e-9
                jx = math.floor((row[2] + row[4] * age) / cell_m)
                jy = math.floor((row[3] + row[5] * age) / cell_m)
                if abs(jx - cx) > 1 or abs(jy - cy) > 1:
                    continue
            used.append(row)
        for rid in drop:
            del self.inbox[rid]
        d_i = len(used)
        nb = []
        flood = self.flood
        self.beats += 1
        flood.beat(self.beats, t_s)
        f_now = None if frame is None else frame(now_ns)
        for t_j, _g, px, py, ux, uy, (zj, ej, dj, ids, beats) in used:
            age = max(0.0, (now_ns - t_j) * 1e-9)
            w = metropolis(d_i, dj)
            f_j = None if f_now is None else frame(t_j) or f_now
            if f_j is None:
                nb.append((w, extrapolated(zj, (px, py), (ux, uy), age), ej))
            else:
                nb.append((w, _moved_on(zj, (px, py), (ux, uy), age, f_j, f_now),
                           into_frame(ej, f_j, linear=True)))
            flood.merge(zip(ids, beats, strict=True), t_s)
        ph = phi(float(q[0]), float(q[1])) + list(self.own_stress)
        dt_s = (now_ns - self.t_prev_ns) * 1e-9
        f_prev = None if f_now is None else frame(self.t_prev_ns) or f_now
        if f_now is None or f_prev is None:
            self.z, self.eta = pi_ff_update(self.z, self.eta, ph, self.phi_prev, dt_s, nb, p)
        else:
            z, eta = pi_ff_update(into_frame(self.z, f_prev),
                                  into_frame(self.eta, f_prev, linear=True),
                                  into_frame(ph, f_now), into_frame(self.phi_prev, f_prev),
                                  dt_s, nb, p)
            self.z, self.eta = out_of_frame(z, f_now), out_of_frame(eta, f_now, linear=True)
        self.phi_prev = ph
        self.t_prev_ns = now_ns
        self.degree = d_i
        self.n = flood.count(t_s, p.t_dead)
        self.x = abstract_of_moments(self.z[:MOMENTS], self.n, p.s_min)
        return self.x

    def stress(self) -> list[float]:
        """The group's clearance stress T (docs/math.md section 6) as this robot estimates
        it: N times the mean of the robots' halves."""
        return [self.n * v for v in self.z[MOMENTS:]]

    def tail(self) -> Estimated:
        """What this robot publishes for its neighbours (the brief's estimator tail)."""
        pairs = self.flood.pairs()
        return (tuple(self.z), tuple(self.eta), self.degree, tuple(r for r, _ in pairs),
                tuple(s for _, s in pairs))

    def wire(self) -> dict:
        """The ``est`` field of the robot's state message (swarm.wire.schema)."""
        z, eta, degree, ids, beats = self.tail()
        out = {"z": list(z), "eta": list(eta), "degree": degree, "n": self.n,
               "heard": list(ids), "beats": list(beats)}
        if self.x is not None:
            out["x"] = [float(v) for v in self.x]
        return out


def _moved_on(z, q, u, age_s: float, f_then: Frame, f_now: Frame) -> list[float]:
    """A neighbour's estimate sent ``age_s`` ago, in the frame of now: its value in the
    frame of its send time, moved on by how far the neighbour itself moved in the frame
    since (docs/consensus.md section 8; :func:`extrapolated` in the plane's own frame)."""
    x, y = float(q[0]), float(q[1])
    was = into_frame(phi(x, y), f_then)
    now = into_frame(phi(x + float(u[0]) * age_s, y + float(u[1]) * age_s), f_now)
    zf = into_frame(z, f_then)
    return [zf[k] + now[k] - was[k] for k in range(MOMENTS)] + list(zf[MOMENTS:])
