"""Analysis of a recorded run: the run summary and the paper's figures, from the log alone.

The summary is :class:`swarm.log.summary.SummaryBuilder` fed with the log's robot
state, abstract state, goal and event messages in log-time order, exactly as
the launcher and the twin feed it (so ``swarm analyze`` agrees with them by
construction).  The figures follow Michael & Kumar (RSS 2008): error components
against time (Fig. 3b, 6), u against u* for one robot (Fig. 4a-b, 5c), v and
omega (Fig. 4c-d), trajectories of the reference points with their safety discs
and the ensemble's 1-sigma ellipse (Fig. 3c-d, 5a-b), plus closest approach,
QP relaxations, loop periods and latencies.
"""

from __future__ import annotations

import gc
import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from swarm.core.params import RobotParams
from swarm.log.mcaplog import LogError, LogMessages, Progress, RawLog, read_raw
from swarm.log.summary import SummaryBuilder

__all__ = ["analyze", "draw_figures", "Traces", "RobotTrace", "run_parameters",
           "FEED_KINDS", "DEFAULT_TOLERANCE", "FIGURES"]

FEED_KINDS = ("robot_state", "abstract", "goal", "event", "members")
DEFAULT_TOLERANCE = (0.05, 0.05, 0.05)
DEFAULT_HOLD_S = 1.0
#: File names draw_figures writes (when the log has the data for them).
FIGURES = ("error.png", "u_vs_ustar.png", "v_omega.png", "trajectories.png",
           "closest_approach.png", "qp_relaxations.png", "loop_period.png", "latency.png")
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
                 error_traces: dict[int, list] | None = None,
                 recv_lat_ms: np.ndarray | None = None) -> None:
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
        self._errors = error_traces or {}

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

    def closest_approach(self, step_s: float = _GRID_S) -> tuple[np.ndarray, np.ndarray]:
        """(t, d): smallest distance between the reference points of two robots, on a
        grid of ``step_s`` (positions interpolated between each robot's messages)."""
        ids = [r for r in sorted(self.robots) if self.robots[r].t.size]
        if len(ids) < 2:
            return np.zeros(0), np.zeros(0)
        lo = min(self.robots[r].t[0] for r in ids)
        hi = max(self.robots[r].t[-1] for r in ids)
        grid = np.arange(lo, hi + step_s / 2, step_s)
        pos = np.full((grid.size, len(ids), 2), np.nan)
        for k, r in enumerate(ids):
            tr = self.robots[r]
            inside = (grid >= tr.t[0]) & (grid <= tr.t[-1])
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
    builder = SummaryBuilder(rho, tol, hold, t0)
    msgs = LogMessages(raw, FEED_KINDS, progress, workers=workers)
    feed = builder.feed
    by_robot: dict[int, list[dict]] = defaultdict(list)
    abstracts: dict[int, list[dict]] = defaultdict(list)
    goals: dict[int, list[dict]] = defaultdict(list)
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
        goals=dict(goals),
        error_traces={g: grp.error_trace for g, grp in builder.groups.items()},
        recv_lat_ms=recv if recv.size and np.any(recv != 0) else np.zeros(0))
    return summary, traces


# --- figures ---------------------------------------------------------------------------

_ERR_LABELS = (r"$\mu_1$ (m)", r"$\mu_2$ (m)", r"$\theta$ (rad)", r"$s_1$ (m$^2$)",
               r"$s_2$ (m$^2$)")


def _busiest_robot(traces: Traces) -> int | None:
    """The robot whose QP departed most from u* (the interesting one to plot)."""
    best, score = None, -1.0
    for rid, tr in sorted(traces.robots.items()):
        if tr.t.size == 0:
            continue
        s = float(np.nansum(np.hypot(*(tr.u - tr.u_star).T)))
        if s > score:
            best, score = rid, s
    return best


def _new_figure(w: float = 8.0, h: float = 5.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # the Agg canvas on a bare Figure: no pyplot, no global backend switch
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _fig_error(traces: Traces, out: Path) -> Path | None:
    if not traces.error:
        return None
    fig = _new_figure(8, 7)
    axes = fig.subplots(5, 1, sharex=True)
    tol = traces.tolerance
    bands = (tol[0], tol[0], tol[1], tol[2], tol[2])
    for g, e in sorted(traces.error.items()):
        for k, ax in enumerate(axes):
            ax.plot(e["t"], e["e"][:, k], lw=1.2, label=f"group {g}")
    for k, ax in enumerate(axes):
        ax.axhspan(-bands[k], bands[k], color="0.9", zorder=0)
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_ylabel(_ERR_LABELS[k])
    if len(traces.error) > 1:
        axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(r"error $x_{des} - x$ against time (paper Fig. 3b, 6)")
    fig.savefig(out, dpi=100)
    return out


def _fig_u(traces: Traces, rid: int, out: Path) -> Path:
    tr = traces.robots[rid]
    fig = _new_figure(8, 6)
    axes = fig.subplots(2, 2, sharex=True)
    for k, name in enumerate(("x", "y")):
        ax = axes[0, k]
        ax.plot(tr.t, tr.u_star[:, k], lw=1.0, ls="--", label=r"$u^*$ (unconstrained)")
        ax.plot(tr.t, tr.u[:, k], lw=1.2, label="u (after the QP)")
        ax.set_ylabel(f"$u_{name}$ (m/s)")
        ax = axes[1, k]
        ax.plot(tr.t, tr.nu_star[:, k], lw=1.0, ls="--", label=r"$\nu^*$")
        ax.plot(tr.t, tr.nu[:, k], lw=1.2, label=r"$\nu$")
        ax.set_ylabel(rf"$\nu_{k + 1}$ (m/s)")
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize="small")
    axes[1, 0].legend(fontsize="small")
    fig.suptitle(f"robot {rid}: u against u* (inertial) and nu against nu* "
                 "(paper Fig. 4a-b, 5c)")
    fig.savefig(out, dpi=100)
    return out


def _fig_v_omega(traces: Traces, rid: int, out: Path) -> Path:
    tr = traces.robots[rid]
    fig = _new_figure(8, 5)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(tr.t, tr.v, lw=1.2)
    ax1.set_ylabel("v (m/s)")
    ax2.plot(tr.t, tr.omega, lw=1.2, color="C1")
    ax2.set_ylabel(r"$\omega$ (rad/s)")
    ax2.set_xlabel("time (s)")
    ax1.set_title(f"robot {rid}: linear and angular velocity (paper Fig. 4c-d)")
    fig.savefig(out, dpi=100)
    return out


def _nearest(t: np.ndarray, at: float) -> int:
    return int(np.clip(np.searchsorted(t, at), 0, t.size - 1))


def _fig_trajectories(traces: Traces, out: Path, instants: int = 4) -> Path | None:
    from matplotlib.patches import Circle, Ellipse

    ids = [r for r in sorted(traces.robots) if traces.robots[r].t.size]
    if not ids:
        return None
    fig = _new_figure(8, 8)
    ax = fig.subplots()
    lo = max(traces.robots[r].t[0] for r in ids)  # every robot has reported once
    hi = max(traces.robots[r].t[-1] for r in ids)
    times = np.linspace(lo, max(lo, hi), instants)
    shades = np.linspace(0.25, 1.0, instants)
    for r in ids:
        tr = traces.robots[r]
        ax.plot(tr.p[:, 0], tr.p[:, 1], lw=0.8, color="0.55", zorder=1)
    for at, alpha in zip(times, shades, strict=True):
        for r in ids:
            tr = traces.robots[r]
            if not tr.t[0] <= at <= tr.t[-1] + 1e-9:
                continue
            q = (np.interp(at, tr.t, tr.p[:, 0]), np.interp(at, tr.t, tr.p[:, 1]))
            ax.add_patch(Circle(q, traces.rho, fill=False, lw=0.8, color="C0", alpha=alpha))
            ax.plot(*q, ".", color="C0", alpha=alpha, ms=3)
        for a in traces.abstract.values():
            if a["t"].size == 0:
                continue
            x = a["x"][_nearest(a["t"], at)]
            ax.add_patch(Ellipse((x[0], x[1]), 2 * math.sqrt(max(x[3], 0.0)),
                                 2 * math.sqrt(max(x[4], 0.0)), angle=math.degrees(x[2]),
                                 fill=False, lw=1.2, color="C3", alpha=alpha))
            ax.annotate(f"{at:.0f} s", (x[0], x[1]), fontsize="x-small", color="C3",
                        alpha=alpha)
    for g, gl in traces.goals.items():
        if gl["x"].size:
            x = gl["x"][-1]
            ax.add_patch(Ellipse((x[0], x[1]), 2 * math.sqrt(x[3]), 2 * math.sqrt(x[4]),
                                 angle=math.degrees(x[2]), fill=False, lw=1.2, ls="--",
                                 color="C2", label="goal (1-sigma)" if g == min(traces.goals)
                                 else None))
    ax.plot([], [], color="C3", label="ensemble 1-sigma ellipse")
    ax.plot([], [], color="C0", label=rf"robots, discs of radius $\rho$ = {traces.rho:g} m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize="small")
    ax.set_title("reference points, safety discs and ellipses (paper Fig. 3c-d, 5a-b)")
    fig.savefig(out, dpi=100)
    return out


def _fig_closest(traces: Traces, out: Path) -> Path | None:
    t, d = traces.closest_approach()
    if t.size == 0:
        return None
    fig = _new_figure(8, 4)
    ax = fig.subplots()
    ax.plot(t, d, lw=1.2, label="closest pair of reference points")
    ax.axhline(2 * traces.rho, color="C3", ls="--", lw=1.0,
               label=rf"collision: 2$\rho$ = {2 * traces.rho:g} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize="small")
    ax.set_title("closest approach against time")
    fig.savefig(out, dpi=100)
    return out


def _fig_qp(traces: Traces, out: Path) -> Path | None:
    trs = [tr for tr in traces.robots.values() if tr.t.size]
    if not trs:
        return None
    t = np.concatenate([tr.t for tr in trs])
    run = np.concatenate([np.isin(tr.mode, ("run", "fallback")) for tr in trs])
    series = {
        "convergence row active": np.concatenate([tr.conv_active for tr in trs]),
        "convergence row relaxed": np.concatenate([tr.conv_relaxed for tr in trs]),
        "safety rows active": np.concatenate([tr.safety_active > 0 for tr in trs]),
        "safety rows relaxed": np.concatenate([tr.safety_relaxed for tr in trs]),
        "fallback": np.concatenate([tr.status == "fallback" for tr in trs]),
    }
    span = max(float(t.max() - t.min()), 1e-3)
    width = max(0.5, span / 120)
    edges = np.arange(t.min(), t.max() + width, width)
    ticks, _ = np.histogram(t[run], edges)
    fig = _new_figure(8, 4.5)
    ax = fig.subplots()
    mid = 0.5 * (edges[1:] + edges[:-1])
    for name, flag in series.items():
        n, _ = np.histogram(t[run & flag], edges)
        with np.errstate(all="ignore"):
            ax.plot(mid, np.where(ticks > 0, n / ticks, np.nan), lw=1.2, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"fraction of robot ticks (bins of {width:.2g} s)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize="small")
    ax.set_title("QP: active and relaxed rows over time")
    fig.savefig(out, dpi=100)
    return out


def _fig_periods(traces: Traces, out: Path) -> Path | None:
    dt = np.concatenate([tr.dt[tr.dt > 0] for tr in traces.robots.values()] or [np.zeros(0)])
    if dt.size == 0:
        return None
    fig = _new_figure(7, 4)
    ax = fig.subplots()
    ax.hist(dt * 1e3, bins=60, color="C0")
    ax.set_xlabel("loop period dt (ms)")
    ax.set_ylabel("ticks")
    ax.set_title(f"control loop periods ({dt.size} ticks, median {np.median(dt) * 1e3:.1f} ms)")
    fig.savefig(out, dpi=100)
    return out


def _fig_latency(traces: Traces, out: Path) -> Path | None:
    trs = list(traces.robots.values())
    series = {
        "age of abstract state at tick": np.concatenate(
            [tr.age_abstract[tr.age_abstract >= 0] for tr in trs] or [np.zeros(0)]) * 1e3,
        "age of neighbour states at tick": np.concatenate(
            [tr.age_neighbour[(tr.age_neighbour >= 0) & (tr.neighbours > 0)] for tr in trs]
            or [np.zeros(0)]) * 1e3,
        "observer -> robot (lat_abstract_ms)": np.concatenate(
            [tr.lat_abstract_ms for tr in trs] or [np.zeros(0)]),
        "robot -> robot (lat_neighbour_ms)": np.concatenate(
            [tr.lat_neighbour_ms for tr in trs] or [np.zeros(0)]),
        "robot -> observer (lat_in_ms)": traces.lat_in_ms,
        "robot -> recorder (log - publish time)": traces.recv_lat_ms,
    }
    series = {k: v for k, v in series.items() if v.size}
    if not series:
        return None
    fig = _new_figure(8, 5.5)
    ax = fig.subplots()
    for name, v in series.items():
        s = np.sort(v)
        ax.plot(s, np.arange(1, s.size + 1) / s.size, lw=1.2,
                label=f"{name}: median {np.median(v):.3g} ms")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("ms")
    ax.set_ylabel("fraction of samples")
    ax.set_ylim(0, 1.01)
    ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    ax.set_title("latency and data age distributions (CDF)")
    fig.savefig(out, dpi=100)
    return out


def draw_figures(traces: Traces, outdir: str | os.PathLike, robot: int | None = None) -> list[Path]:
    """Draw the figures as PNG files in ``outdir`` (created); returns the files written.

    Args:
        traces: from :func:`analyze`.
        robot: the robot of the u/u* and v/omega figures (default: the one whose QP
            departed most from u*).
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    rid = robot if robot is not None and robot in traces.robots else _busiest_robot(traces)
    files = [
        _fig_error(traces, out / "error.png"),
        None if rid is None else _fig_u(traces, rid, out / "u_vs_ustar.png"),
        None if rid is None else _fig_v_omega(traces, rid, out / "v_omega.png"),
        _fig_trajectories(traces, out / "trajectories.png"),
        _fig_closest(traces, out / "closest_approach.png"),
        _fig_qp(traces, out / "qp_relaxations.png"),
        _fig_periods(traces, out / "loop_period.png"),
        _fig_latency(traces, out / "latency.png"),
    ]
    return [f for f in files if f is not None]
