"""Benchmark of one control tick (README, "Benchmarks"): prints figures, asserts nothing.

    python bench/bench_tick.py [--ticks 5000] [--seed 0] [--rounds 3]

For 0, 5 and 10 neighbours within range, a fixed-seed set of problems (a 20-robot group
heading for the paper's goal, one robot with k neighbours between 2 rho and the
activation radius, fresh and slightly stale states) is ticked in a loop, reusing one
SafetyQP as an agent does.  Three things are timed, in separate passes over the same
problems so that no pass pays for another's instrumentation:

* tick:      swarm.core.tick.control_tick (law + rows + QP + drive mapping), end to end;
* qp.solve:  SafetyQP.solve as called from inside those ticks (Python set-up + PIQP);
* piqp:      only the PIQP calls inside SafetyQP.solve, ``_solver.update(...)`` followed
             by ``_solver.solve()``, timed around exactly those two calls.

Figures are medians and 99th percentiles in microseconds; "tick/piqp" is the ratio of
the medians.  Each measurement is repeated ``--rounds`` times and the round with the
lowest median is shown (best of N: other processes on a shared machine only add time).
Targets (README, "Benchmarks"): tick with 10 neighbours, median <= 60 us
and p99 <= 150 us.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np
import piqp

from swarm.core.abstraction import abstract_state
from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import Neighbours, control_tick

TARGET_MEDIAN_US = 60.0
TARGET_P99_US = 150.0
ROBOT = RobotParams()
CONTROL = ControlParams()
GAINS = CONTROL.gain_matrix()
GOAL = np.array([3.0, 3.0, 0.5, 1.5, 1.0])
DT = 0.1
N_GROUP = 20


def make_problems(rng: np.random.Generator, k: int, count: int) -> list[tuple]:
    """`count` (pose, abstract, neighbours) problems with k neighbours within range."""
    reach = ROBOT.epsilon + 2 * ROBOT.top_speed_mps * DT
    out = []
    for _ in range(count):
        q = rng.uniform(-2, 2, (N_GROUP, 2))
        x = abstract_state(q)
        psi = rng.uniform(-math.pi, math.pi)
        p_own = q[0]
        pose = np.array([p_own[0] - ROBOT.offset_m * math.cos(psi),
                         p_own[1] - ROBOT.offset_m * math.sin(psi), psi])
        ang = rng.uniform(-math.pi, math.pi, k)
        dist = rng.uniform(2 * ROBOT.rho + 0.02, reach - 0.01, k)
        pos = p_own + dist[:, None] * np.column_stack((np.cos(ang), np.sin(ang)))
        vel = rng.normal(0.0, 0.1, (k, 2))
        ages = rng.uniform(0.0, 0.02, k)
        # as a robot's table hands them: lists
        nb = Neighbours(list(range(1, k + 1)), [tuple(r) for r in pos.tolist()],
                        [tuple(r) for r in vel.tolist()], ages.tolist(), [False] * k)
        out.append((pose, x, nb))
    return out


class _TimedPiqp:
    """Stands in for a SafetyQP solver's PIQP object and times update() + solve() only
    (into ``samples``, shared by the solvers of every row count)."""

    def __init__(self, inner: piqp.DenseSolver, samples: list[int]) -> None:
        self.inner = inner
        self.samples = samples
        self._t = 0

    @property
    def settings(self):
        return self.inner.settings

    @property
    def result(self):
        return self.inner.result

    def update(self, **kw) -> None:
        t0 = time.perf_counter_ns()
        self.inner.update(**kw)
        self._t = time.perf_counter_ns() - t0

    def solve(self):
        t0 = time.perf_counter_ns()
        status = self.inner.solve()
        self.samples.append(self._t + time.perf_counter_ns() - t0)
        return status


def _tick(qp: SafetyQP, prob: tuple):
    pose, x, nb = prob
    return control_tick(pose, x, N_GROUP, GOAL, GAINS, nb, ROBOT, CONTROL, qp, DT)


def time_ticks(problems: list[tuple], ticks: int, warmup: int = 300) -> np.ndarray:
    qp = SafetyQP(CONTROL.max_neighbours)
    m = len(problems)
    for i in range(warmup):
        _tick(qp, problems[i % m])
    out = np.empty(ticks)
    clock = time.perf_counter_ns
    for i in range(ticks):
        prob = problems[i % m]
        t0 = clock()
        _tick(qp, prob)
        out[i] = clock() - t0
    return out / 1e3


def time_qp_solve(problems: list[tuple], ticks: int, warmup: int = 300) -> np.ndarray:
    qp = SafetyQP(CONTROL.max_neighbours)
    inner = qp.solve
    samples: list[int] = []

    def timed(*args):
        t0 = time.perf_counter_ns()
        res = inner(*args)
        samples.append(time.perf_counter_ns() - t0)
        return res

    qp.solve = timed  # instance attribute: only this solver is instrumented
    m = len(problems)
    for i in range(warmup + ticks):
        _tick(qp, problems[i % m])
    return np.array(samples[warmup:]) / 1e3


def time_piqp(problems: list[tuple], ticks: int, warmup: int = 300) -> tuple[np.ndarray, int]:
    qp = SafetyQP(CONTROL.max_neighbours)
    samples: list[int] = []
    pick = qp._for

    def timed_for(m: int):  # every solver the QP picks is timed
        d = pick(m)
        if not isinstance(d.solver, _TimedPiqp):
            d.solver = _TimedPiqp(d.solver, samples)
        return d

    qp._for = timed_for
    m = len(problems)
    not_solved = 0
    for i in range(warmup + ticks):
        res = _tick(qp, problems[i % m])
        not_solved += i >= warmup and res.report.status != "solved"
    return np.array(samples[warmup:]) / 1e3, not_solved


def breakdown(problems: list[tuple], reps: int = 2000) -> list[tuple[str, float]]:
    """Median cost of the pieces control_tick calls, each called alone (us)."""
    from swarm.core.control import commanded_zeta, convergence_rows, min_energy_velocity_body
    from swarm.core.drive import (
        drive_to_velocity,
        reference_point,
        saturate,
        speed_set,
        velocity_to_drive,
    )
    from swarm.core.tick import safety_rows

    m = len(problems)
    pose, x, _ = problems[0]
    q = reference_point(pose, ROBOT.offset_m)
    zeta = commanded_zeta(x, GOAL, GAINS)
    p = np.array([[0.1, -0.2]])
    u = np.array([0.05, 0.02])

    def mapping(_):
        v, w = velocity_to_drive(u, 0.3, ROBOT.offset_m)
        v, w = saturate(v, w, ROBOT.v_max_mps, ROBOT.omega_max_radps)
        return drive_to_velocity(v, w, 0.3, ROBOT.offset_m)

    pieces = [
        ("commanded_zeta", lambda i: commanded_zeta(problems[i % m][1], GOAL, GAINS)),
        ("min_energy_velocity_body", lambda i: min_energy_velocity_body(p, x, zeta)),
        ("convergence_rows", lambda i: convergence_rows(p, x, zeta, N_GROUP)),
        ("safety_rows", lambda i: safety_rows(q, problems[i % m][2], ROBOT, CONTROL, DT)),
        ("speed_set", lambda i: speed_set(0.3, ROBOT.v_max_mps, ROBOT.omega_max_radps,
                                          ROBOT.offset_m)),
        ("drive mapping + saturate", mapping),
    ]
    out = []
    clock = time.perf_counter_ns
    for name, f in pieces:
        for i in range(200):
            f(i)
        ts = np.empty(reps)
        for i in range(reps):
            t0 = clock()
            f(i)
            ts[i] = clock() - t0
        out.append((name, float(np.median(ts)) / 1e3))
    return out


def _best(measure, problems: list[tuple], ticks: int, rounds: int) -> np.ndarray:
    """The round with the lowest median."""
    return min((measure(problems, ticks) for _ in range(max(1, rounds))), key=np.median)


def _fmt(a: np.ndarray) -> str:
    return f"median {np.median(a):7.1f} us   p99 {np.percentile(a, 99):7.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"bench_tick: python {platform.python_version()}, numpy {np.__version__}, "
          f"piqp {piqp.__version__}, {args.ticks} ticks per case, seed {args.seed}, "
          f"best of {args.rounds} rounds")
    rng = np.random.default_rng(args.seed)
    for k in (0, 5, 10):
        problems = make_problems(rng, k, 500)
        tick = _best(time_ticks, problems, args.ticks, args.rounds)
        solve = _best(time_qp_solve, problems, args.ticks, args.rounds)
        piqp_t = _best(lambda *a: time_piqp(*a)[0], problems, args.ticks, args.rounds)
        relaxed = time_piqp(problems, args.ticks, warmup=0)[1]
        print(f"\n{k:2d} neighbours in range")
        print(f"  tick      {_fmt(tick)}")
        print(f"  qp.solve  {_fmt(solve)}")
        print(f"  piqp      {_fmt(piqp_t)}   (update + solve; {relaxed} of {args.ticks} "
              f"ticks not 'solved')")
        print(f"  tick/piqp {np.median(tick) / np.median(piqp_t):5.2f}   "
              f"tick - piqp {np.median(tick) - np.median(piqp_t):6.1f} us (medians)")
        if k == 10:
            med, p99 = float(np.median(tick)), float(np.percentile(tick, 99))
            print(f"  target tick median <= {TARGET_MEDIAN_US:.0f} us: {med:6.1f} us  "
                  f"{'PASS' if med <= TARGET_MEDIAN_US else 'MISS'}")
            print(f"  target tick p99    <= {TARGET_P99_US:.0f} us: {p99:6.1f} us  "
                  f"{'PASS' if p99 <= TARGET_P99_US else 'MISS'}")
            print("  where a tick's time goes (medians of the pieces alone):")
            for name, us in breakdown(problems):
                print(f"    {name:26s} {us:6.1f} us")
            print(f"    {'qp.solve - piqp':26s} "
                  f"{np.median(solve) - np.median(piqp_t):6.1f} us")


if __name__ == "__main__":
    main()
