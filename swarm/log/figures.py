"""The figures of a recorded run (``swarm analyze --plots``), after Michael & Kumar (RSS 2008).

Error components against time (paper Fig. 3b, 6), u against u* for one robot (Fig.
4a-b, 5c), v and omega (Fig. 4c-d), the reference points with their safety discs and
the groups' 1-sigma ellipses among the obstacles (Fig. 3c-d, 5a-b), plus the closest
approach, the QP's active and relaxed rows, loop periods and latencies.

What a figure draws is computed by a function that returns it (:func:`trajectory_frames`,
:func:`error_series`, :func:`fault_marks`, :func:`latency_series`), so that it can be
tested without looking at pixels; the ``_fig_*`` functions only draw that data.
Figures are drawn on bare matplotlib Figures with the Agg canvas (no pyplot, no global
backend switch), at 150 dpi as PNG, or as SVG or PDF (vector) by ``fmt``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarm.log.analysis import Traces

__all__ = ["draw_figures", "trajectory_frames", "error_series", "fault_marks",
           "latency_series", "estimate_error_series", "tracking_series", "Frame", "FIGURES",
           "FORMATS", "DPI", "CONSENSUS_FIGURES", "TRAJECTORY_FIGURES"]

#: The stems of the files draw_figures writes (when the log has the data for them).
FIGURES = ("error", "u_vs_ustar", "v_omega", "trajectories", "closest_approach",
           "qp_relaxations", "loop_period", "latency")
#: ... and those of a run in consensus mode (the robots' own estimates).
CONSENSUS_FIGURES = ("estimate_error",)
#: ... and of a run whose groups followed trajectories (x(t) against x_d(t)).
TRAJECTORY_FIGURES = ("tracking",)
FORMATS = ("png", "svg", "pdf")
DPI = 150

_ERR_LABELS = (r"$\mu_1$ (m)", r"$\mu_2$ (m)", r"$\theta$ (rad)", r"$s_1$ (m$^2$)",
               r"$s_2$ (m$^2$)")
#: How each robot status is drawn on the trajectory figure: (face, edge, legend).
_STATUS_STYLE = {
    "dropped": ("0.35", "k", "dropped robot (a body where it stopped)"),
    "frozen": ("lightsteelblue", "k", "frozen robot (a body where it stopped)"),
    "silent": ("0.8", "0.3", "silent robot (no message for 1 s)"),
    "watchdog": ("none", "C3", "stopped by its watchdog"),
}


# --- the data the figures draw ---------------------------------------------------------

@dataclass
class Frame:
    """One instant of the trajectory figure.

    Attributes:
        t: the instant, s since the run's start.
        robots: robot id -> (x, y, status, group): where its reference point was
            (held after its last message), :meth:`Traces.status_at`, and its group.
        ellipses: group -> (5,) abstract state, for the groups alive at ``t``.
    """

    t: float
    robots: dict[int, tuple[float, float, str, int]] = field(default_factory=dict)
    ellipses: dict[int, np.ndarray] = field(default_factory=dict)


def trajectory_frames(traces: Traces, instants: int = 4) -> list[Frame]:
    """The instants the trajectory figure draws, evenly spaced from the moment every
    robot had reported to the log's last message (both included).

    Every robot that had reported by an instant appears in it, the last instant
    included: a robot is drawn where its last message put it, and marked dropped,
    frozen, silent or stopped by its watchdog (:meth:`Traces.status_at`).  A group's
    ellipse is drawn from its first abstract state until it retires (split or merged
    away).
    """
    ids = [r for r in sorted(traces.robots) if traces.robots[r].t.size]
    if not ids:
        return []
    lo = max(float(traces.robots[r].t[0]) for r in ids)
    hi = traces.t_end
    frames = []
    for at in np.linspace(lo, max(lo, hi), max(1, instants)):
        f = Frame(float(at))
        for r in ids:
            p = traces.position_at(r, at)
            if p is None:
                continue
            tr = traces.robots[r]
            k = max(0, int(np.searchsorted(tr.t, at + 1e-9)) - 1)
            f.robots[r] = (float(p[0]), float(p[1]), traces.status_at(r, at), int(tr.group[k]))
        for g, a in traces.abstract.items():
            if traces.group_alive(g, at):
                k = max(0, int(np.searchsorted(a["t"], at + 1e-9)) - 1)
                f.ellipses[g] = a["x"][k]
        frames.append(f)
    return frames


def error_series(traces: Traces) -> dict[int, dict[str, np.ndarray]]:
    """Per group: t (s) and e (n, 5) = x_des - x, with theta's error unwrapped.

    The angle error is defined mod pi (docs/math.md section 0) and the summary wraps it
    into [-pi/2, pi/2); drawn as is, an error that passes pi/2 jumps by pi.  Here it is
    unwrapped (period pi), so a continuous error is a continuous curve.
    """
    out = {}
    for g, e in traces.error.items():
        ee = np.array(e["e"], dtype=float)
        if ee.shape[0] > 1:
            ee[:, 2] = np.unwrap(ee[:, 2], period=math.pi)
        out[g] = {"t": e["t"], "e": ee}
    return out


def tracking_series(traces: Traces) -> dict[int, dict[str, np.ndarray]]:
    """Per group that followed a trajectory: t (s), x (n, 5) its abstract state and x_d
    (n, 5) its reference at the same times, theta of both unwrapped (period pi) and x's
    brought within pi/2 of x_d's, so that the two curves lie on each other."""
    out = {}
    for g, ref in traces.references.items():
        ab = traces.abstract.get(g)
        if ab is None:
            continue
        keep = np.isin(ab["t"], ref["t"])
        x = ab["x"][keep].copy()
        xd = ref["x_d"].copy()
        if x.shape != xd.shape or not len(x):
            continue
        xd[:, 2] = np.unwrap(xd[:, 2], period=math.pi)
        x[:, 2] = xd[:, 2] + (x[:, 2] - xd[:, 2] + math.pi / 2) % math.pi - math.pi / 2
        out[g] = {"t": ref["t"], "x": x, "x_d": xd}
    return out


#: The marks' words for the faults of one robot.
_ROBOT_VERBS = {"drop": "dropped", "freeze": "frozen", "stall-robot": "stalled",
                "resume-robot": "resumed"}


def fault_marks(traces: Traces) -> list[tuple[float, str]]:
    """(time s, label) of what the error figure marks: faults (drops, freezes, stalls
    and their ends, the observer or hub killed or restarted), splits and merges, in time
    order; robots that one fault stopped at once share one mark ("dropped r0 r1 r17")."""
    robots: dict[tuple[float, str], list[int]] = {}
    marks = []
    for m in traces.events:
        kind = m.get("kind")
        t = round((m["t_ns"] - traces.t0_ns) * 1e-9, 2)
        if kind in _ROBOT_VERBS:
            verb = _ROBOT_VERBS[kind]
            ids = robots.setdefault((t, verb), [])
            if isinstance(m.get("robot"), int):
                ids.append(m["robot"])
        elif kind in ("kill-observer", "restart-observer", "kill-hub", "restart-hub"):
            marks.append((t, kind.replace("-", " ")))
        elif kind in ("split", "merge"):
            marks.append((t, kind))
    for (t, verb), ids in robots.items():
        marks.append((t, " ".join([verb, *(f"r{r}" for r in sorted(ids))])))
    return sorted(marks)


def latency_series(traces: Traces) -> dict[str, np.ndarray]:
    """Latencies and ages in ms, keyed by what they measure in words (those with data)."""
    trs = list(traces.robots.values())

    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0)

    series = {
        "age of the abstract state a tick used": cat(
            [tr.age_abstract[tr.age_abstract >= 0] for tr in trs]) * 1e3,
        "age of the neighbours' states a tick used": cat(
            [tr.age_neighbour[(tr.age_neighbour >= 0) & (tr.neighbours > 0)]
             for tr in trs]) * 1e3,
        "abstract state, observer to robot (one way)": cat(
            [tr.lat_abstract_ms for tr in trs]),
        "robot state, robot to robot (one way)": cat([tr.lat_neighbour_ms for tr in trs]),
        "robot state, robot to observer (one way)": traces.lat_in_ms,
        "robot state, robot to recorder (log time - publish time)": traces.recv_lat_ms,
    }
    return {k: v for k, v in series.items() if v.size}


def estimate_error_series(traces: Traces, bin_s: float = 0.5) -> dict[str, np.ndarray]:
    """The robots' estimates against the true state (consensus mode), in bins of
    ``bin_s``: ``t`` (bin centres, s), and ``median`` and ``max`` over the robots'
    estimates in each bin, (bins, 5) per component of |x_est - x_true|.  Empty arrays
    for a run without estimates."""
    t, e = traces.estimate_errors
    if t.size == 0:
        return {"t": np.zeros(0), "median": np.zeros((0, 5)), "max": np.zeros((0, 5))}
    k = np.floor((t - t.min()) / bin_s).astype(np.int64)
    bins = np.unique(k)
    med = np.array([np.median(e[k == b], axis=0) for b in bins])
    mx = np.array([e[k == b].max(axis=0) for b in bins])
    return {"t": t.min() + (bins + 0.5) * bin_s, "median": med, "max": mx}


# --- drawing ---------------------------------------------------------------------------

def _new_figure(w: float = 8.0, h: float = 5.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # the Agg canvas on a bare Figure: no pyplot, no global backend switch (SVG and
    # PDF are written by their own backends, chosen by savefig from the suffix)
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out: Path) -> Path:
    fig.savefig(out, dpi=DPI)
    return out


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


def _fig_error(traces: Traces, out: Path) -> Path | None:
    series = error_series(traces)
    if not series:
        return None
    fig = _new_figure(8, 7.5)
    axes = fig.subplots(5, 1, sharex=True)
    tol = traces.tolerance
    bands = (tol[0], tol[0], tol[1], tol[2], tol[2])
    for g, e in sorted(series.items()):  # each group over its own life, in its colour
        for k, ax in enumerate(axes):
            ax.plot(e["t"], e["e"][:, k], lw=1.2, color=f"C{g % 10}", label=f"group {g}")
    for k, ax in enumerate(axes):
        ax.axhspan(-bands[k], bands[k], color="0.9", zorder=0)
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_ylabel(_ERR_LABELS[k])
    axes[2].set_ylabel(r"$\theta$ (rad, unwrapped)")
    marks = fault_marks(traces)
    for t, label in marks:
        for ax in axes:
            ax.axvline(t, color="C3" if "split" not in label and "merge" not in label
                       else "C2", lw=0.8, ls=":")
        axes[0].annotate(label, (t, 1.0), xycoords=("data", "axes fraction"),
                         rotation=90, va="top", ha="right", fontsize="x-small", color="0.3")
    if len(series) > 1:
        axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlim(left=0.0)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(r"error $x_{des} - x$ against time, tolerance shaded "
                      "(paper Fig. 3b, 6)")
    return _save(fig, out)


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
        ax.plot(tr.t, tr.nu_star[:, k], lw=1.0, ls="--", label=r"$\nu^*$ (unconstrained)")
        ax.plot(tr.t, tr.nu[:, k], lw=1.2, label=r"$\nu$ (after the QP)")
        ax.set_ylabel(rf"$\nu_{k + 1}$ (m/s)")
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize="small")
    axes[1, 0].legend(fontsize="small")
    fig.suptitle(f"robot {rid}: u against u* (inertial) and nu against nu* "
                 "(group frame; paper Fig. 4a-b, 5c)")
    return _save(fig, out)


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
    return _save(fig, out)


def _ellipse_patch(x: np.ndarray, **kw):
    from matplotlib.patches import Ellipse

    return Ellipse((x[0], x[1]), 2 * math.sqrt(max(x[3], 0.0)), 2 * math.sqrt(max(x[4], 0.0)),
                   angle=math.degrees(x[2]), fill=False, **kw)


def _fig_trajectories(traces: Traces, out: Path, instants: int = 4) -> Path | None:
    from matplotlib.patches import Circle, Polygon

    frames = trajectory_frames(traces, instants)
    if not frames:
        return None
    fig = _new_figure(8, 8)
    ax = fig.subplots()
    for k, poly in enumerate(traces.obstacles):
        ax.add_patch(Polygon(poly, closed=True, facecolor="0.85", edgecolor="0.2", lw=1.0,
                             zorder=0, label="obstacle" if k == 0 else None))
    for tr in traces.robots.values():
        if tr.t.size:
            ax.plot(tr.p[:, 0], tr.p[:, 1], lw=0.8, color="0.6", zorder=1)
    shades = np.linspace(0.3, 1.0, len(frames))
    seen: set[str] = set()
    for f, alpha in zip(frames, shades, strict=True):
        for _r, (x, y, status, g) in sorted(f.robots.items()):
            colour = f"C{max(g, 0) % 10}" if g >= 0 else "0.4"
            if status == "live":
                ax.add_patch(Circle((x, y), traces.rho, fill=False, lw=0.8, color=colour,
                                    alpha=alpha, zorder=2))
                ax.plot(x, y, ".", color=colour, alpha=alpha, ms=3, zorder=2)
                continue
            face, edge, label = _STATUS_STYLE[status]
            ax.add_patch(Circle((x, y), traces.rho, facecolor=face, edgecolor=edge, lw=1.0,
                                alpha=max(alpha, 0.6), zorder=3,
                                label=None if status in seen else label))
            seen.add(status)
        for g, x in sorted(f.ellipses.items()):
            colour = f"C{g % 10}"
            ax.add_patch(_ellipse_patch(x, lw=1.3, color=colour, alpha=alpha, zorder=4))
            ax.annotate(f"{f.t:.0f} s", (x[0], x[1]), fontsize="x-small", color=colour,
                        alpha=alpha)
    last = frames[-1]
    for r, (x, y, status, _g) in last.robots.items():
        if status in ("dropped", "frozen"):
            _kind, t = traces.robot_faults[r]
            ax.annotate(f"r{r} {status} at {t:.1f} s", (x, y), xytext=(4, 4),
                        textcoords="offset points", fontsize="x-small")
    drawn_goal = False
    for g, gl in sorted(traces.goals.items()):
        if gl["x"].size and (g in last.ellipses or not traces.retired.get(g)):
            ax.add_patch(_ellipse_patch(gl["x"][-1], lw=1.3, ls="--", color="k", zorder=4,
                                        label=None if drawn_goal else "goal (1-sigma)"))
            drawn_goal = True
    ax.plot([], [], color="C0", label="group 1-sigma ellipse (colour: group)")
    ax.plot([], [], "o", mfc="none", color="C0",
            label=rf"robot, disc of radius $\rho$ = {traces.rho:g} m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"reference points, safety discs and ellipses at "
                 f"{', '.join(f'{f.t:.0f}' for f in frames)} s (paper Fig. 3c-d, 5a-b)")
    return _save(fig, out)


def _fig_closest(traces: Traces, out: Path) -> Path | None:
    t, d = traces.closest_approach()
    if t.size == 0:
        return None
    fig = _new_figure(8, 4)
    ax = fig.subplots()
    ax.plot(t, d, lw=1.2, label="closest pair of reference points (bodies included)")
    ax.axhline(2 * traces.rho, color="C3", ls="--", lw=1.0,
               label=rf"collision: 2$\rho$ = {2 * traces.rho:g} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize="small")
    ax.set_title("closest approach against time")
    return _save(fig, out)


def _fig_qp(traces: Traces, out: Path) -> Path | None:
    trs = [tr for tr in traces.robots.values() if tr.t.size]
    if not trs:
        return None
    t = np.concatenate([tr.t for tr in trs])
    run = np.concatenate([np.isin(tr.mode, ("run", "fallback", "detour")) for tr in trs])
    series = {
        "convergence row active": np.concatenate([tr.conv_active for tr in trs]),
        "convergence row relaxed": np.concatenate([tr.conv_relaxed for tr in trs]),
        "safety rows active": np.concatenate([tr.safety_active > 0 for tr in trs]),
        "safety rows relaxed": np.concatenate([tr.safety_relaxed for tr in trs]),
        "fallback (no solution)": np.concatenate([tr.status == "fallback" for tr in trs]),
        "detour (deadlock)": np.concatenate([tr.mode == "detour" for tr in trs]),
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
    return _save(fig, out)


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
    return _save(fig, out)


def _fig_latency(traces: Traces, out: Path) -> Path | None:
    series = latency_series(traces)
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
    ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=1)
    ax.set_title("latencies and ages of data (cumulative distributions)")
    return _save(fig, out)


def _fig_estimate_error(traces: Traces, out: Path) -> Path | None:
    s = estimate_error_series(traces)
    if s["t"].size == 0:
        return None
    fig = _new_figure(8, 7.5)
    axes = fig.subplots(5, 1, sharex=True)
    tol = traces.tolerance
    bands = (tol[0], tol[0], tol[1], tol[2], tol[2])
    labels = (r"$\mu_1$ (m)", r"$\mu_2$ (m)", r"$\theta$ (rad)", r"$s_1$ (m$^2$)",
              r"$s_2$ (m$^2$)")
    floor = 1e-4  # (a log scale: an error of exactly 0 is drawn at the floor)
    for k, ax in enumerate(axes):
        ax.plot(s["t"], np.maximum(s["median"][:, k], floor), lw=1.2,
                label="median over robots")
        ax.plot(s["t"], np.maximum(s["max"][:, k], floor), lw=0.8, color="C3",
                label="worst robot")
        ax.axhline(bands[k], color="0.5", lw=0.6, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(labels[k])
    for t, label in fault_marks(traces):
        for ax in axes:
            ax.axvline(t, color="0.4", lw=0.8, ls=":")
        axes[0].annotate(label, (t, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                         va="top", ha="right", fontsize="x-small", color="0.3")
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title("the robots' own estimates: |x_est - x_true| (consensus mode; dashed: "
                      "the tolerance)")
    return _save(fig, out)


def _fig_tracking(traces: Traces, out: Path) -> Path | None:
    series = tracking_series(traces)
    if not series:
        return None
    fig = _new_figure(8, 7.5)
    axes = fig.subplots(5, 1, sharex=True)
    for n, (g, s) in enumerate(sorted(series.items())):
        for k, ax in enumerate(axes):
            ax.plot(s["t"], s["x_d"][:, k], color=f"C{n}", lw=1.0, ls="--",
                    label=rf"group {g} $x_d$")
            ax.plot(s["t"], s["x"][:, k], color=f"C{n}", lw=1.4, alpha=0.7,
                    label=f"group {g} $x$")
    for k, ax in enumerate(axes):
        ax.set_ylabel(_ERR_LABELS[k])
    axes[2].set_ylabel(r"$\theta$ (rad, unwrapped)")
    axes[0].legend(loc="upper right", fontsize="small", ncol=2)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(r"abstract state $x(t)$ against its trajectory $x_d(t)$ (dashed)")
    return _save(fig, out)


def draw_figures(traces: Traces, outdir: str | os.PathLike, robot: int | None = None,
                 fmt: str = "png") -> list[Path]:
    """Draw the figures into ``outdir`` (created); returns the files written.

    Args:
        traces: from :func:`swarm.log.analysis.analyze`.
        robot: the robot of the u/u* and v/omega figures (default: the one whose QP
            departed most from u*).
        fmt: "png" (150 dpi), "svg" or "pdf" (vector).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)

    def f(stem: str) -> Path:
        return out / f"{stem}.{fmt}"

    rid = robot if robot is not None and robot in traces.robots else _busiest_robot(traces)
    files = [
        _fig_error(traces, f("error")),
        None if rid is None else _fig_u(traces, rid, f("u_vs_ustar")),
        None if rid is None else _fig_v_omega(traces, rid, f("v_omega")),
        _fig_trajectories(traces, f("trajectories")),
        _fig_closest(traces, f("closest_approach")),
        _fig_qp(traces, f("qp_relaxations")),
        _fig_periods(traces, f("loop_period")),
        _fig_latency(traces, f("latency")),
        _fig_estimate_error(traces, f("estimate_error")),
        _fig_tracking(traces, f("tracking")),
    ]
    return [p for p in files if p is not None]
