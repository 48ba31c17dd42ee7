"""Analysis of a recorded run: the run summary and the traces of the figures, from the
log alone.

The summary is :class:`swarm.log.summary.SummaryBuilder` fed with the log's robot
state, abstract state, goal, members and event messages in log-time order, exactly as
the launcher and the twin feed it (so ``swarm analyze`` agrees with them by
construction).  :class:`Traces` holds what the figures need (swarm.log.figures draws
them): each robot's states as arrays, the groups' abstract states, goals and errors,
the obstacles, the robots that faults stopped and the groups that retired.
"""

from __future__ import annotations

import gc
import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from swarm.core.params import RobotParams
from swarm.log.mcaplog import LogError, LogMessages, Progress, RawLog, read_raw
from swarm.log.summary import SummaryBuilder, truth_of

__all__ = ["analyze", "Traces", "RobotTrace", "run_parameters", "FEED_KINDS",
           "DEFAULT_TOLERANCE"]

FEED_KINDS = ("robot_state", "abstract", "goal", "trajectory", "event", "members")
DEFAULT_TOLERANCE = (0.05, 0.05, 0.05)
DEFAULT_HOLD_S = 1.0
_GRID_S = 0.1  # resampling step of the closest-approach curve


@dataclass
class RobotTrace:
    """One robot's state messages as arrays (times in s since the run's t0)."""

    rid: int
    t: np.ndarray  # (n,)
    p: np.ndarray  # (n, 2) reference point P
    pose: np.ndarray  # (n, 3) axle x, y, heading
    u: np.ndarray  # (n, 2) inertial velocity of P after the QP
    u_star: np.ndarray  # (n, 2) unconstrained minimum-energy velocity
    nu: np.ndarray  # (n, 2) moving-frame velocity after the QP
    nu_star: np.ndarray  # (n, 2)
    v: np.ndarray  # (n,) m/s
    omega: np.ndarray  # (n,) rad/s
    dt: np.ndarray  # (n,) s since the previous tick (0 on the first)
    age_abstract: np.ndarray  # (n,) s, -1 if none
    age_neighbour: np.ndarray  # (n,) s, -1 if none
    neighbours: np.ndarray  # (n,) int
    mode: np.ndarray  # (n,) str
    status: np.ndarray  # (n,) str: solved / relaxed / fallback
    conv_active: np.ndarray  # (n,) bool
    conv_relaxed: np.ndarray
    safety_active: np.ndarray  # (n,) int rows
    safety_relaxed: np.ndarray
    seq: np.ndarray  # (n,) int
    group: np.ndarray  # (n,) int: the robot's group at each tick (-1 before the first)
    lat_abstract_ms: np.ndarray  # (k,) present values only
    lat_neighbour_ms: np.ndarray


class Traces:
    """Everything the figures need, decoded from one log.

    The arrays are built on first use (``robots``, ``abstract``, ``goals``,
    ``error``, ``lat_in_ms``) from the messages :func:`analyze` kept, so that
    computing the summary does not pay for the figures.
    """

    def __init__(self, path: str, t0_ns: int, rho: float,
                 tolerance: tuple[float, float, float], metadata: dict[str, str] | None = None,
                 events: list[dict] | None = None,
                 states: dict[int, list[dict]] | None = None,
                 abstracts: dict[int, list[dict]] | None = None,
                 goals: dict[int, list[dict]] | None = None,
                 trajectories: dict[int, list[dict]] | None = None,
                 error_traces: dict[int, list] | None = None,
                 recv_lat_ms: np.ndarray | None = None,
                 members: dict[int, list[tuple[int, list[int]]]] | None = None,
                 estimate_errors: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.path = path
        self.t0_ns = t0_ns
        self.rho = rho
        self.tolerance = tolerance
        self.metadata = dict(metadata or {})
        self.events = list(events or [])
        self.recv_lat_ms = np.zeros(0) if recv_lat_ms is None else recv_lat_ms
        self._states = states or {}
        self._abstracts = abstracts or {}
        self._goals = goals or {}
        self._trajectories = trajectories or {}
        self._errors = error_traces or {}
        self._members = members or {}
        #: the robots' own estimates against the truth (consensus mode): (t (k,) s,
        #: |x_est - x_true| (k, 5)), from the summary's builder
        self.estimate_errors = estimate_errors if estimate_errors is not None else (
            np.zeros(0), np.zeros((0, 5)))

    def _t(self, ms: list[dict]) -> np.ndarray:
        return (np.fromiter((m["t_ns"] for m in ms), np.int64, len(ms)) - self.t0_ns) * 1e-9

    @cached_property
    def robots(self) -> dict[int, RobotTrace]:
        """Per robot id, its state messages as arrays."""
        gc_was_on = gc.isenabled()
        gc.disable()  # many small lists: see analyze()
        try:
            return {rid: _robot_trace(rid, ms, self.t0_ns) for rid, ms in self._states.items()}
        finally:
            if gc_was_on:
                gc.enable()

    @cached_property
    def abstract(self) -> dict[int, dict[str, np.ndarray]]:
        """Per group: t (s), x (n, 5), n (robots in the estimate)."""
        return {g: {"t": self._t(ms), "x": np.asarray([m["x"] for m in ms], dtype=float),
                    "n": np.fromiter((m["n"] for m in ms), np.int64, len(ms))}
                for g, ms in self._abstracts.items()}

    @cached_property
    def goals(self) -> dict[int, dict[str, np.ndarray]]:
        """Per group: t (s), x (n, 5) of each goal message."""
        return {g: {"t": self._t(ms), "x": np.asarray([m["x"] for m in ms], dtype=float)}
                for g, ms in self._goals.items()}

    @cached_property
    def references(self) -> dict[int, dict[str, np.ndarray]]:
        """Per group that followed a trajectory (docs/math.md section 12): t (s) and
        x_d (n, 5) at the times of its abstract states, from the newest trajectory
        message at each time (theta unwrapped along it)."""
        from swarm.core.trajectory import Trajectory

        out = {}
        for g, ms in self._trajectories.items():
            ab = self._abstracts.get(g, [])
            if not ab:
                continue
            t_ab = np.fromiter((m["t_ns"] for m in ab), np.int64, len(ab))
            sent = np.fromiter((m["t_ns"] for m in ms), np.int64, len(ms))
            which = np.searchsorted(sent, t_ab, side="right") - 1
            keep = which >= 0
            cache: dict[int, Trajectory] = {}
            xd = []
            for t_ns, k in zip(t_ab[keep], which[keep], strict=True):
                tr = cache.get(k) or cache.setdefault(k, Trajectory.of_message(ms[k]))
                xd.append(tr.at((t_ns - ms[k]["t0_ns"]) * 1e-9)[0])
            if xd:
                out[g] = {"t": (t_ab[keep] - self.t0_ns) * 1e-9, "x_d": np.asarray(xd)}
        return out

    @cached_property
    def error(self) -> dict[int, dict[str, np.ndarray]]:
        """Per group: t (s), e (n, 5) = x_des - x as SummaryBuilder computed it."""
        return {g: {"t": (np.asarray([e[0] for e in tr], dtype=np.int64) - self.t0_ns) * 1e-9,
                    "e": np.asarray([e[1] for e in tr], dtype=float)}
                for g, tr in self._errors.items() if tr}

    @cached_property
    def lat_in_ms(self) -> np.ndarray:
        """Robot -> observer latencies the observer reported (lat_in_ms), if any."""
        return np.asarray([m["lat_in_ms"] for ms in self._abstracts.values() for m in ms
                           if m.get("lat_in_ms", -1) >= 0], dtype=float)

    @cached_property
    def obstacles(self) -> list[np.ndarray]:
        """The scenario's obstacles, (k, 2) polygons, from the metadata record (none if
        the log does not say: a stand-alone ``swarm record``)."""
        try:
            polys = json.loads(self.metadata.get("obstacles", "[]"))
            out = [np.asarray(p, dtype=float) for p in polys]
        except (ValueError, TypeError):
            return []
        return [p for p in out if p.ndim == 2 and p.shape[0] >= 3 and p.shape[1] == 2
                and np.all(np.isfinite(p))]

    @cached_property
    def robot_faults(self) -> dict[int, tuple[str, float]]:
        """Robots a fault stopped: id -> ("drop" | "freeze", time in s), from the log's
        fault events (the first fault of each robot)."""
        out: dict[int, tuple[str, float]] = {}
        for m in self.events:
            if m.get("kind") in ("drop", "freeze") and isinstance(m.get("robot"), int):
                out.setdefault(m["robot"], (m["kind"], (m["t_ns"] - self.t0_ns) * 1e-9))
        return out

    @cached_property
    def retired(self) -> dict[int, float]:
        """Groups that retired (split or merged away: an empty membership) -> when, s."""
        out: dict[int, float] = {}
        for g, ms in self._members.items():
            for t_ns, members in ms:
                if not members:
                    out.setdefault(g, (t_ns - self.t0_ns) * 1e-9)
        return out

    @property
    def t_end(self) -> float:
        """The last robot message's time, s (0 for a log without one)."""
        ends = [tr.t[-1] for tr in self.robots.values() if tr.t.size]
        return float(max(ends)) if ends else 0.0

    def position_at(self, rid: int, at: float) -> np.ndarray | None:
        """(2,) where robot ``rid``'s reference point was at ``at`` s: interpolated
        between its messages and held after its last one (a robot does not vanish when
        it falls silent: it stays where it stopped, a body); None before its first."""
        tr = self.robots.get(rid)
        if tr is None or tr.t.size == 0 or at < tr.t[0] - 1e-9:
            return None
        return np.array([np.interp(at, tr.t, tr.p[:, 0]), np.interp(at, tr.t, tr.p[:, 1])])

    def status_at(self, rid: int, at: float, silent_s: float = 1.0) -> str:
        """What robot ``rid`` was at ``at`` s: "dropped" or "frozen" (a fault stopped it
        by then), "silent" (no message for ``silent_s``), "watchdog" (stopped by its
        watchdog at its last tick) or "live"."""
        f = self.robot_faults.get(rid)
        if f is not None and f[1] <= at + 1e-9:
            return "dropped" if f[0] == "drop" else "frozen"
        tr = self.robots[rid]
        k = int(np.searchsorted(tr.t, at + 1e-9)) - 1
        if k < 0:
            return "live"
        if at - tr.t[k] > silent_s:
            return "silent"
        return "watchdog" if tr.mode[k] == "watchdog" else "live"

    def group_alive(self, g: int, at: float) -> bool:
        """True if group ``g`` had an abstract state by ``at`` and had not retired."""
        a = self.abstract.get(g)
        if a is None or a["t"].size == 0 or a["t"][0] > at + 1e-9:
            return False
        r = self.retired.get(g)
        return r is None or at < r

    def closest_approach(self, step_s: float = _GRID_S) -> tuple[np.ndarray, np.ndarray]:
        """(t, d): smallest distance between the reference points of two robots, on a
        grid of ``step_s`` from the first message to the last: positions interpolated
        between each robot's messages and held after its last (see :meth:`position_at`:
        a dropped robot is still there, and the log's end is no jump)."""
        ids = [r for r in sorted(self.robots) if self.robots[r].t.size]
        if len(ids) < 2:
            return np.zeros(0), np.zeros(0)
        lo = min(self.robots[r].t[0] for r in ids)
        hi = max(self.robots[r].t[-1] for r in ids)
        grid = np.arange(lo, hi + step_s / 2, step_s)
        grid[-1] = min(grid[-1], hi)
        pos = np.full((grid.size, len(ids), 2), np.nan)
        for k, r in enumerate(ids):
            tr = self.robots[r]
            inside = grid >= tr.t[0]  # np.interp holds the last value after the end
            pos[inside, k, 0] = np.interp(grid[inside], tr.t, tr.p[:, 0])
            pos[inside, k, 1] = np.interp(grid[inside], tr.t, tr.p[:, 1])
        iu = np.triu_indices(len(ids), 1)
        out = np.full(grid.size, np.nan)
        for a in range(0, grid.size, 512):  # blocks keep the (G, N, N) array small
            blk = pos[a:a + 512]
            d = np.hypot(blk[:, :, None, 0] - blk[:, None, :, 0],
                         blk[:, :, None, 1] - blk[:, None, :, 1])[:, iu[0], iu[1]]
            with np.errstate(all="ignore"):
                ok = ~np.all(np.isnan(d), axis=1)
                out[a:a + 512][ok] = np.nanmin(d[ok], axis=1)
        return grid, out


def run_parameters(info: dict[str, str]) -> tuple[float, tuple[float, float, float], float]:
    """rho, tolerance and hold time of a run from its metadata record (defaults:
    :class:`swarm.core.params.RobotParams`, 0.05 and 1 s)."""
    rho = RobotParams().rho
    tol = DEFAULT_TOLERANCE
    hold = DEFAULT_HOLD_S
    try:
        v = float(info["rho_m"])
        if math.isfinite(v) and v > 0:
            rho = v
    except (KeyError, ValueError):
        pass
    try:
        t = json.loads(info["tolerance"])
        if len(t) == 3 and all(isinstance(e, (int, float)) and e > 0 for e in t):
            tol = (float(t[0]), float(t[1]), float(t[2]))
    except (KeyError, ValueError, TypeError):
        pass
    try:
        v = float(info["hold_s"])
        if math.isfinite(v) and v >= 0:
            hold = v
    except (KeyError, ValueError):
        pass
    return rho, tol, hold


def _walls(info: dict[str, str]) -> np.ndarray | None:
    """The obstacle edges of a run from its metadata record (the summary's wall
    clearance, as the twin and the launcher compute it), None if it has none."""
    from swarm.core.tick import obstacle_edges

    try:
        polys = [np.asarray(p, dtype=float) for p in json.loads(info.get("obstacles", "[]"))]
        return obstacle_edges(tuple(p for p in polys if p.ndim == 2 and p.shape[1] == 2))
    except (ValueError, TypeError):
        return None


def _start_and_stop(raw: RawLog) -> tuple[int, int | None]:
    """t0 (the "start" event, else the first goal, else the first message) and the
    time of a "stop" event if the log has one (sender clock, ns)."""
    events = LogMessages(raw, ("event",))
    t_start = t_stop = None
    for _k, _kind, m, _lt, _pt in events:
        if m["kind"] == "start" and t_start is None:
            t_start = m["t_ns"]
        elif m["kind"] == "stop" and t_stop is None:
            t_stop = m["t_ns"]
    if t_start is None:
        for _k, _kind, m, _lt, _pt in LogMessages(raw, ("goal",)):
            t_start = m["t_ns"]
            break
    if t_start is None and len(raw):
        for _k, _kind, m, _lt, pt in LogMessages(raw):
            t_start = m.get("t_ns", pt) if isinstance(m.get("t_ns"), int) else pt
            break
    if t_start is None:
        t_start = int(raw.log_time.min()) if len(raw) else 0
    return int(t_start), t_stop


def _robot_trace(rid: int, ms: list[dict], t0_ns: int) -> RobotTrace:
    """One pass over a robot's messages into one flat list (numpy converts a flat list
    of floats about 50 times faster than a list of tuples), then columns."""
    n = len(ms)
    flat: list = []
    put = flat.extend
    for m in ms:
        p, pose, u, us, nu, nus, q = (m["p"], m["pose"], m["u"], m["u_star"], m["nu"],
                                      m["nu_star"], m["qp"])
        put((p[0], p[1], pose[0], pose[1], pose[2], u[0], u[1], us[0], us[1], nu[0], nu[1],
             nus[0], nus[1], m["v_mps"], m["omega_radps"], m["dt_s"], m["age_abstract_s"],
             m["age_neighbour_s"], m["neighbours"], q["conv_active"], q["conv_relaxed"],
             q["safety_active"], q["safety_relaxed"]))
    rows = np.array(flat, dtype=float).reshape(n, 23)
    t_ns = np.fromiter((m["t_ns"] for m in ms), np.int64, n)
    return RobotTrace(
        rid=rid, t=(t_ns - t0_ns) * 1e-9, p=rows[:, 0:2], pose=rows[:, 2:5], u=rows[:, 5:7],
        u_star=rows[:, 7:9], nu=rows[:, 9:11], nu_star=rows[:, 11:13], v=rows[:, 13],
        omega=rows[:, 14], dt=rows[:, 15], age_abstract=rows[:, 16], age_neighbour=rows[:, 17],
        neighbours=rows[:, 18].astype(np.int64), mode=np.asarray([m["mode"] for m in ms]),
        status=np.asarray([m["qp"]["status"] for m in ms]),
        conv_active=rows[:, 19] > 0, conv_relaxed=rows[:, 20] > 0,
        safety_active=rows[:, 21].astype(np.int64), safety_relaxed=rows[:, 22] > 0,
        seq=np.fromiter((m["seq"] for m in ms), np.int64, n),
        group=np.fromiter((m["group"] for m in ms), np.int64, n),
        lat_abstract_ms=np.asarray([m["lat_abstract_ms"] for m in ms
                                    if m.get("lat_abstract_ms", -1) >= 0], dtype=float),
        lat_neighbour_ms=np.asarray([m["lat_neighbour_ms"] for m in ms
                                     if m.get("lat_neighbour_ms", -1) >= 0], dtype=float),
    )


def analyze(path: str | os.PathLike, progress: Progress | None = None,
            allow_truncated: bool = False, workers: int | None = None) -> tuple[dict, Traces]:
    """The run summary (keys of ``swarm launch``/``swarm sim``) and the traces of a log.

    Args:
        path: the MCAP log (a complete file; a truncated one raises LogError unless
            ``allow_truncated``).
        progress: ``progress(stage, done, total)`` while reading and decoding.
        workers: helper processes that validate messages ahead of the feed
            (:class:`swarm.log.mcaplog.LogMessages`; None: 1 for large logs, 0: none).

    Returns:
        (summary, traces).  The summary adds "messages", "messages_invalid",
        "record" and "truncated" to SummaryBuilder's keys.
    """
    raw = read_raw(path, progress=progress, allow_truncated=allow_truncated)
    info = raw.info
    if info.get("layout") == "foxglove":  # swarm.log.viewer.LAYOUT_KEY, LAYOUT_NAME
        src = info.get("raw_log")
        raise LogError(f"{path}: is a viewer file (for Foxglove, Lichtblick); swarm analyze "
                       f"reads the raw log{f' ({src})' if src else ''}")
    rho, tol, hold = run_parameters(info)
    t0, t_stop = _start_and_stop(raw)
    t_end = t_stop if t_stop is not None else 2**63 - 1
    builder = SummaryBuilder(rho, tol, hold, t0, _walls(info),
                             truth_of(info.get("estimator", "observer")))
    msgs = LogMessages(raw, FEED_KINDS, progress, workers=workers)
    feed = builder.feed
    by_robot: dict[int, list[dict]] = defaultdict(list)
    abstracts: dict[int, list[dict]] = defaultdict(list)
    goals: dict[int, list[dict]] = defaultdict(list)
    trajectories: dict[int, list[dict]] = defaultdict(list)
    members: dict[int, list[tuple[int, list[int]]]] = defaultdict(list)
    # Decoding keeps every message alive (for the traces): the cyclic collector would
    # walk the growing heap again and again (a quarter of the time); nothing here
    # makes reference cycles, so it is paused for the loop.
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        for _key, kind, m, _lt, _pt in msgs:
            t = m["t_ns"]
            if t < t0 or t > t_end:
                continue
            # the one dispatcher of the twin, the launcher and this; False for a copy of a
            # state sent to the old cell too (see SummaryBuilder.robot_state)
            if not feed(kind, m):
                continue
            if kind == "robot_state":
                by_robot[m["id"]].append(m)
            elif kind == "abstract":
                abstracts[m["group"]].append(m)
            elif kind == "goal":
                goals[m["group"]].append(m)
            elif kind == "trajectory":
                trajectories[m["group"]].append(m)
            elif kind == "members":
                members[m["group"]].append((t, list(m["members"])))
    finally:
        if gc_was_on:
            gc.enable()
    summary = builder.summary()
    summary["messages"] = len(raw)
    summary["log_messages_invalid"] = msgs.invalid_total
    summary["record"] = str(path)
    summary["truncated"] = raw.truncated
    if info.get("scenario"):
        summary["scenario"] = info["scenario"]
    if info.get("seed"):
        summary["seed"] = int(info["seed"]) if info["seed"].lstrip("-").isdigit() \
            else info["seed"]

    sel = raw.kind_mask(("robot_state",))
    recv = (raw.log_time[sel] - raw.publish_time[sel]) * 1e-6
    traces = Traces(
        path=str(path), t0_ns=t0, rho=rho, tolerance=tol, metadata=info,
        events=builder.events, states=dict(by_robot), abstracts=dict(abstracts),
        goals=dict(goals), trajectories=dict(trajectories),
        error_traces={**builder.retired_traces,
                      **{g: grp.error_trace for g, grp in builder.groups.items()}},
        recv_lat_ms=recv if recv.size and np.any(recv != 0) else np.zeros(0),
        members=dict(members),
        estimate_errors=(np.asarray(builder.est_t, dtype=float),
                         np.asarray(builder.est_err, dtype=float).reshape(-1, 5)))
    return summary, traces
