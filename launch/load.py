"""What the machine holds while a launch runs: the robots' rate against the rate asked,
late ticks, the age of the states they use, and the CPU of every process (Linux /proc).

Two halves:

- **pure computations** on fixed numbers (:func:`robots_held`, :func:`is_overloaded`,
  :func:`verdict`, :func:`window_stats`), which the tests check without timing;
- a **meter** (:class:`LoadMeter`) that the launcher's monitor feeds with each robot
  state (a few counters) and samples a couple of times a second (:func:`proc_cpu_s` of
  every child, :func:`machine_jiffies`); the stats of a window are the difference of two
  samples.

Definitions (docs/summary.md, ``load``):

- a robot's **achieved rate** over a window is the ticks it counted (the ``seq`` of its
  states, so a state lost on the way costs nothing) over the time between its first and
  last state of the window, by its own clock; the **rate ratio** is that rate times its
  period (1 = the rate asked);
- **overloaded**: over the window, fewer than :data:`ON_TIME_MIN` of the ticks came within
  10 % of their period, or the median rate ratio is below :data:`RATE_MIN`;
- **robots held**: ``floor(cores * CPU_SHARE / (c * f))``, where ``c`` is the CPU that
  every process of the launch (robots, hub, observer, supervisor, recorder, launcher)
  spent per robot tick over the window and ``f`` the rate asked: the number of robots
  whose ticks, at the cost measured, fill :data:`CPU_SHARE` of the machine's cores.
  Measured on an overloaded machine ``c`` is higher than on a quiet one (every process
  wakes with cold caches), so the estimate is then on the low side.
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ON_TIME_MIN", "RATE_MIN", "CPU_SHARE", "WINDOW_S", "SAMPLE_S", "LoadMeter",
           "LoadSample", "LoadStats", "cores", "empty_summary", "is_overloaded", "robots_held",
           "verdict", "window_stats", "proc_cpu_s", "machine_jiffies", "loadavg_1m"]

#: Overloaded below this share of ticks on time (within 10 % of their period).
ON_TIME_MIN = 0.95
#: Overloaded when the median robot ticks at less than this share of the rate asked.
RATE_MIN = 0.90
#: The share of the machine's cores the robots and the shared processes may fill, in the
#: estimate of how many robots it holds (the rest: bursts, start-up, the system).
CPU_SHARE = 0.8
#: The window of the live verdict (the dashboard, the progress line), s.
WINDOW_S = 5.0
#: How often the monitor samples the processes' CPU (at most), s.
SAMPLE_S = 0.5
#: Too little to judge below this many robot ticks or this long a window.
MIN_TICKS = 40
MIN_WINDOW_S = 2.0

#: Bins of the state-age histogram of the whole run: geometric, 2 % wide, 0.1 ms to 100 s.
_AGE_EDGES = np.geomspace(1e-4, 100.0, 700)


# -- pure computations -------------------------------------------------------------------
def robots_held(n_cores: int, cpu_per_robot_tick_s: float | None, rate_hz: float | None,
                share: float = CPU_SHARE) -> int | None:
    """How many robots at ``rate_hz`` fill ``share`` of ``n_cores`` when every robot tick
    costs ``cpu_per_robot_tick_s`` of CPU (all processes' CPU over the robots' ticks):
    ``floor(n_cores * share / (cpu_per_robot_tick_s * rate_hz))``; None without a cost."""
    if not cpu_per_robot_tick_s or not rate_hz or cpu_per_robot_tick_s <= 0 or rate_hz <= 0:
        return None
    return int(math.floor(n_cores * share / (cpu_per_robot_tick_s * rate_hz) + 1e-9))


def is_overloaded(ticks_on_time: float | None, rate_ratio: float | None) -> bool | None:
    """Fewer than :data:`ON_TIME_MIN` of the ticks on time, or the median robot below
    :data:`RATE_MIN` of its rate; None if neither is known."""
    if ticks_on_time is None and rate_ratio is None:
        return None
    return bool((ticks_on_time is not None and ticks_on_time < ON_TIME_MIN)
                or (rate_ratio is not None and rate_ratio < RATE_MIN))


def verdict(overloaded: bool | None, requested_hz: float | None, achieved_hz: float | None,
            ticks_on_time: float | None, state_age_ms: float | None,
            held: int | None, states: str = "states") -> str:
    """The one line a person reads: ``OVERLOAD: robots tick at 6.1 Hz of 20 Hz asked
    (31 % late), states 640 ms old; this machine holds about 45 robots at 20 Hz``."""
    if overloaded is None or requested_hz is None or achieved_hz is None:
        return "load: too little measured to judge"
    on = 1.0 if ticks_on_time is None else ticks_on_time
    head = "OVERLOAD" if overloaded else "rate held"
    late = (f"{100 * (1 - on):.0f} % late" if overloaded
            else f"{100 * on:.1f} % on time")
    asked = f"{requested_hz:.3g} Hz"
    txt = f"{head}: robots tick at {achieved_hz:.1f} Hz of {asked} asked ({late})"
    if state_age_ms is not None:
        txt += f", {states} {state_age_ms:.0f} ms old"
    if held is not None:
        txt += f"; this machine holds about {held} robots at {asked}"
    return txt


@dataclass
class LoadSample:
    """What the meter had counted at one moment (``t_s``: the launcher's monotonic clock).

    ``robots``: each robot's newest (seq, t_ns, period_s); ``timed``/``on_time``: ticks
    with a measured interval, and those within 10 % of their period, since the meter
    began; ``ages``: the neighbour-state ages (s) counted since the previous sample;
    ``cpu``: CPU seconds by role since each process began (``agent``, ``hub``, ...,
    ``launcher``); ``machine``: (idle, steal, total) jiffies of the whole machine;
    ``abs_ages``: the same for the ages of the group states the robots used;
    ``first``: each robot's first (seq, t_ns) seen, the start of the window of a robot
    that was not yet heard of at the earlier sample."""

    t_s: float
    robots: dict[int, tuple[int, int, float]] = field(default_factory=dict)
    timed: int = 0
    on_time: int = 0
    ages: list[float] = field(default_factory=list)
    cpu: dict[str, float] = field(default_factory=dict)
    machine: tuple[int, int, int] | None = None
    loadavg: float | None = None
    first: dict[int, tuple[int, int]] = field(default_factory=dict)
    abs_ages: list[float] = field(default_factory=list)


@dataclass
class LoadStats:
    """The load over a window (:func:`window_stats`)."""

    window_s: float
    robots: int  # robots that ticked in the window
    robot_ticks: int
    requested_rate_hz: float | None
    achieved_rate_hz: float | None  # median over robots
    rate_ratio: float | None  # median over robots of achieved / asked
    ticks_on_time: float | None
    state_age_ms: dict | None  # of the neighbours' states: median, p99
    cpu_cores: dict[str, float]  # each role's CPU, in cores (1 = one core all the time)
    cpu_per_robot_tick_ms: dict | None  # robots, all
    cores: int
    machine_busy: float | None
    steal: float | None
    loadavg_1m: float | None
    robots_held: int | None
    overloaded: bool | None
    abstract_age_ms: dict | None = None  # of the group (abstract) states: median, p99
    other_cores: float | None = None  # what the rest of the machine ran meanwhile, cores

    @property
    def verdict(self) -> str:
        # the neighbours' states, or (none in reach, or the robots stopped) the groups'
        age, what = None, "states"
        if self.state_age_ms is not None:
            age = self.state_age_ms["median"]
        elif self.abstract_age_ms is not None:
            age, what = self.abstract_age_ms["median"], "group states"
        return verdict(self.overloaded, self.requested_rate_hz, self.achieved_rate_hz,
                       self.ticks_on_time, age, self.robots_held, what)

    def line(self) -> str:
        """The verdict and where the CPU goes: the dashboard's load line."""
        parts = []
        if "hub" in self.cpu_cores:
            parts.append(f"hub {100 * self.cpu_cores['hub']:.0f} % of a core")
        if "agent" in self.cpu_cores:
            parts.append(f"robots {self.cpu_cores['agent']:.2f} cores")
        if self.machine_busy is not None:
            parts.append(f"machine {100 * self.machine_busy:.0f} % busy of {self.cores} cores")
        return self.verdict + (f" ({', '.join(parts)})" if parts else "")

    def summary(self) -> dict:
        """The summary's ``load`` (docs/summary.md)."""
        return {"requested_rate_hz": self.requested_rate_hz,
                "achieved_rate_hz": self.achieved_rate_hz,
                "rate_ratio": self.rate_ratio,
                "ticks_on_time": self.ticks_on_time,
                "state_age_ms": self.state_age_ms,
                "abstract_age_ms": self.abstract_age_ms,
                "hub_cpu": self.cpu_cores.get("hub"),
                "cpu_cores": dict(self.cpu_cores),
                "cpu_per_robot_tick_ms": self.cpu_per_robot_tick_ms,
                "cores": self.cores,
                "machine_busy": self.machine_busy,
                "other_cores": self.other_cores,
                "steal": self.steal,
                "loadavg_1m": self.loadavg_1m,
                "robots": self.robots,
                "robot_ticks": self.robot_ticks,
                "window_s": self.window_s,
                "robots_held": self.robots_held,
                "overloaded": self.overloaded,
                "verdict": self.verdict}


def _r(v: float | None, nd: int) -> float | None:
    return None if v is None else round(float(v), nd)


def _age_stats(ages) -> dict | None:
    if ages is None or not len(ages):
        return None
    arr = np.asarray(ages, dtype=float) * 1e3
    return {"median": round(float(np.median(arr)), 1),
            "p99": round(float(np.percentile(arr, 99)), 1)}


def window_stats(a: LoadSample, b: LoadSample, ages: np.ndarray | list[float] | None,
                 n_cores: int, age_ms: dict | None = None, abs_ages=None,
                 abs_age_ms: dict | None = None) -> LoadStats:
    """The load between samples ``a`` and ``b`` (``b`` later): pure, on their numbers.

    ``ages``, ``abs_ages``: the ages (s) of the neighbour states and of the group states
    of the window (or ``age_ms``, ``abs_age_ms``: their median and p99 in ms, already
    computed).

    The CPU of a robot tick is the CPU rate (cores, over the time between the samples)
    over the robots' tick rate (the sum of their rates, each over its own states'
    times): so a monitor that reads the states late, on a machine too busy for it, does
    not skew it."""
    span = max(0.0, b.t_s - a.t_s)
    rates, ratios, asked = [], [], []
    ticks = 0
    for rid, (seq, t_ns, period) in b.robots.items():
        if period > 0:
            asked.append(1.0 / period)
        prev = a.robots.get(rid) or b.first.get(rid)
        if prev is None or seq <= prev[0] or t_ns <= prev[1]:
            continue
        n = seq - prev[0]
        ticks += n
        rate = n / ((t_ns - prev[1]) * 1e-9)
        rates.append(rate)
        if period > 0:
            ratios.append(rate * period)
    timed = b.timed - a.timed
    on_time = (b.on_time - a.on_time) / timed if timed > 0 else None
    if age_ms is None:
        age_ms = _age_stats(ages)
    if abs_age_ms is None:
        abs_age_ms = _age_stats(abs_ages)
    cpu_cores: dict[str, float] = {}
    d_cpu: dict[str, float] = {}
    for role, v in b.cpu.items():
        d = max(0.0, v - a.cpu.get(role, 0.0))
        d_cpu[role] = d
        if span > 0:
            cpu_cores[role] = round(d / span, 3)
    per_tick = None
    tick_rate = sum(rates)  # robot ticks a second
    if tick_rate > 0 and d_cpu and span > 0:
        per_tick = {"robots": round(d_cpu.get("agent", 0.0) / span / tick_rate * 1e3, 3),
                    "all": round(sum(d_cpu.values()) / span / tick_rate * 1e3, 3)}
    busy = steal = None
    if a.machine is not None and b.machine is not None and b.machine[2] > a.machine[2]:
        total = b.machine[2] - a.machine[2]
        busy = round(1.0 - (b.machine[0] - a.machine[0]) / total, 3)
        steal = round((b.machine[1] - a.machine[1]) / total, 3)
    other = None
    if busy is not None and span > 0:
        other = round(max(0.0, busy * n_cores - sum(d_cpu.values()) / span), 3)
    requested = float(np.median(asked)) if asked else None
    achieved = float(np.median(rates)) if rates else None
    ratio = float(np.median(ratios)) if ratios else None
    enough = ticks >= MIN_TICKS and span >= MIN_WINDOW_S
    over = is_overloaded(on_time, ratio) if enough else None
    held = robots_held(n_cores, None if per_tick is None else per_tick["all"] * 1e-3,
                       requested)
    return LoadStats(window_s=round(span, 2), robots=len(rates), robot_ticks=ticks,
                     requested_rate_hz=_r(requested, 2), achieved_rate_hz=_r(achieved, 2),
                     rate_ratio=_r(ratio, 3), ticks_on_time=_r(on_time, 4),
                     state_age_ms=age_ms, cpu_cores=cpu_cores,
                     cpu_per_robot_tick_ms=per_tick, cores=n_cores, machine_busy=busy,
                     steal=steal, loadavg_1m=b.loadavg, robots_held=held, overloaded=over,
                     abstract_age_ms=abs_age_ms, other_cores=other)


def empty_summary(n_cores: int) -> dict:
    """The summary's ``load`` when nothing was measured: every key, unknown."""
    return window_stats(LoadSample(0.0), LoadSample(0.0), None, n_cores).summary()


def _hist_stats(counts: np.ndarray) -> dict | None:
    """Median and p99 (ms) of the ages binned in ``counts`` (bins :data:`_AGE_EDGES`, with
    an underflow and an overflow bin), each read as its bin's geometric middle."""
    total = int(counts.sum())
    if total == 0:
        return None
    mids = np.concatenate(([_AGE_EDGES[0]], np.sqrt(_AGE_EDGES[:-1] * _AGE_EDGES[1:]),
                           [_AGE_EDGES[-1]]))
    cum = np.cumsum(counts)

    def q(p: float) -> float:
        return round(float(mids[int(np.searchsorted(cum, p * total))]) * 1e3, 1)

    return {"median": q(0.5), "p99": q(0.99)}


# -- measuring (Linux /proc) -------------------------------------------------------------
def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def proc_cpu_s(pid: int | str = "self") -> float | None:
    """User + system CPU seconds of a process, all its threads (``/proc/PID/stat``
    utime + stime); None off Linux or if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def machine_jiffies() -> tuple[int, int, int] | None:
    """(idle + iowait, steal, total) jiffies of all cores since boot (``/proc/stat``)."""
    try:
        with open("/proc/stat", "rb") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    if len(v) < 5:
        return None
    steal = v[7] if len(v) > 7 else 0
    return v[3] + v[4], steal, sum(v[:8])


def loadavg_1m() -> float | None:
    try:
        with open("/proc/loadavg") as f:
            return float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class LoadMeter:
    """Counts what the robots' states say and samples the processes' CPU.

    :meth:`on_state` is called with every robot state (under the monitor's lock: a few
    counters), :meth:`sample` a couple of times a second with the processes to measure.
    :meth:`recent` gives the stats of the last :data:`WINDOW_S`, :meth:`whole` those of
    the whole run, from the sample after :meth:`mark_start` (or the first sample, if the
    run never started) to the last.
    """

    def __init__(self, n_cores: int | None = None) -> None:
        self.cores = n_cores or cores()
        self.robots: dict[int, tuple[int, int, float]] = {}
        self.first_seen: dict[int, tuple[int, int]] = {}  # (only grows: samples share it)
        self.timed = 0
        self.on_time = 0
        self.ages: list[float] = []
        self.abs_ages: list[float] = []
        self.samples: list[LoadSample] = []  # the last few seconds'
        self.first: LoadSample | None = None  # the anchor of :meth:`whole`
        # the whole run's ages, binned: the neighbours' states [0], the groups' [1]
        self._hist = np.zeros((2, len(_AGE_EDGES) + 1), dtype=np.int64)
        self._hist_at_first = self._hist.copy()
        self._start_pending = False
        self._started = False
        self._last_cpu: dict[tuple[str, int], tuple[str, float]] = {}  # its last CPU s
        self._cpu_lock = threading.Lock()  # (read by the monitor thread and at the stop)
        self._cpu_base: dict[int, float] = {}  # a robot's CPU when it was first heard of
        self.latest: LoadStats | None = None  # of the last WINDOW_S, after each sample

    def on_state(self, m: dict) -> None:
        if m.get("idle"):
            return  # waiting for its first goal, at a rate of its own: not the load's
        rid = m["id"]
        self.robots[rid] = (m["seq"], m["t_ns"], m["period_s"])
        if rid not in self.first_seen:
            self.first_seen[rid] = (m["seq"], m["t_ns"])
        dt = m["dt_s"]
        if dt > 0:
            period = m["period_s"]
            self.timed += 1
            self.on_time += abs(dt - period) <= 0.1 * period
        if m["age_neighbour_s"] >= 0:
            self.ages.append(m["age_neighbour_s"])
        if m["age_abstract_s"] >= 0:
            self.abs_ages.append(m["age_abstract_s"])

    def mark_start(self) -> None:
        """The run began: the whole run's stats start at the next sample."""
        self._start_pending = True

    def cpu_by_role(self, processes: list[tuple[str, str, int]]) -> dict[str, float]:
        """CPU seconds by role of ``processes`` ((role, id, pid)), with the launcher's own;
        a process that ended keeps the CPU it was last seen with.  A robot counts from
        its first state on: its start-up (about 0.6 s of CPU) is no tick's cost."""
        out: dict[str, float] = {}
        with self._cpu_lock:
            for role, ident, pid in processes:
                robot = role == "agent"
                if robot and not (ident.isdigit() and int(ident) in self.first_seen):
                    continue  # (still starting)
                v = proc_cpu_s(pid)
                if v is None:
                    continue
                if robot:
                    v -= self._cpu_base.setdefault(pid, v)
                self._last_cpu[(role, pid)] = (role, v)
            for role, v in self._last_cpu.values():
                out[role] = out.get(role, 0.0) + v
        me = proc_cpu_s()
        if me is not None:
            out["launcher"] = me
        return out

    def sample(self, t_s: float, cpu: dict[str, float]) -> LoadSample:
        """Take a sample now (``t_s``: monotonic), with ``cpu`` (:meth:`cpu_by_role`)."""
        ages, self.ages = self.ages, []
        abs_ages, self.abs_ages = self.abs_ages, []
        nb = self._hist.shape[1]
        for row, v in ((0, ages), (1, abs_ages)):
            if v:
                self._hist[row] += np.bincount(np.searchsorted(_AGE_EDGES, v),
                                               minlength=nb)[:nb]
        s = LoadSample(t_s, dict(self.robots), self.timed, self.on_time, ages, cpu,
                       machine_jiffies(), loadavg_1m(), self.first_seen, abs_ages)
        self.samples.append(s)
        while len(self.samples) > 2 and self.samples[1].t_s <= t_s - WINDOW_S:
            self.samples.pop(0)
        if self.first is None or (self._start_pending and not self._started):
            self.first = s
            self._hist_at_first = self._hist.copy()
            if self._start_pending:
                self._started = True
        self.latest = self.recent()
        return s

    def final(self, t_s: float, cpu: dict[str, float]) -> LoadSample:
        """The last sample: the CPU read at the stop (``t_s``), the states counted up to
        the stop (fed since); a sample the monitor took after ``t_s`` is left out."""
        carried: list[float] = []  # (their ages are in the run's histogram already)
        carried_abs: list[float] = []
        while self.samples and self.samples[-1].t_s > t_s and self.samples[-1] is not self.first:
            late = self.samples.pop()
            carried, carried_abs = late.ages + carried, late.abs_ages + carried_abs
        s = self.sample(t_s, cpu)
        s.ages, s.abs_ages = carried + s.ages, carried_abs + s.abs_ages
        self.latest = self.recent()
        return s

    def recent(self) -> LoadStats | None:
        """The stats of the last :data:`WINDOW_S` (or less, early on)."""
        if len(self.samples) < 2:
            return None
        a, b = self.samples[0], self.samples[-1]
        ages = [v for s in self.samples[1:] for v in s.ages]
        abs_ages = [v for s in self.samples[1:] for v in s.abs_ages]
        return window_stats(a, b, ages, self.cores, abs_ages=abs_ages)

    def whole(self) -> LoadStats | None:
        """The stats of the whole run (see the class)."""
        if self.first is None or not self.samples or self.samples[-1] is self.first:
            return None
        d = self._hist - self._hist_at_first
        return window_stats(self.first, self.samples[-1], None, self.cores,
                            age_ms=_hist_stats(d[0]), abs_age_ms=_hist_stats(d[1]))
