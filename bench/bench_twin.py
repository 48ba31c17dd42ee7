"""Throughput of the lockstep twin (README, "Benchmarks"): prints figures, asserts nothing.

    python bench/bench_twin.py

Runs the paper's 20-robot scenario with ``-n`` overrides (Scenario.with_overrides) at
N = 20, 100 and 1000 for a fixed simulated time, without stopping at convergence, and
prints robot-ticks per second of wall time (summary ``robot_ticks / wall_time_s``; the
wall time covers the whole run: set-up, ticks, observer, separation checks, summary).
Target: >= 20,000 robot-ticks/s at N = 20.
"""

from __future__ import annotations

import argparse
import platform

import numpy as np

from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.sim.twin import run_twin

TARGET_N20 = 20_000.0
CASES = ((20, 10.0), (100, 10.0), (1000, 2.5))  # (robots, simulated seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    base = load_scenario(EXAMPLES_DIR / "paper-20-robots.toml")
    print(f"bench_twin: python {platform.python_version()}, numpy {np.__version__}, "
          f"scenario {base.name}, seed {args.seed}, dt {base.dt_s} s")
    print(f"{'N':>6} {'sim s':>6} {'robot-ticks':>12} {'wall s':>8} {'robot-ticks/s':>14} "
          f"{'x real time':>11} {'collisions':>10}")
    for n, duration in CASES:
        sc = base.with_overrides(robots=n, duration_s=duration, seed=args.seed)
        s = run_twin(sc, stop_when_converged=False).summary
        rate = s["robot_ticks"] / s["wall_time_s"]
        line = (f"{n:6d} {duration:6.1f} {s['robot_ticks']:12d} {s['wall_time_s']:8.2f} "
                f"{rate:14.0f} {duration / s['wall_time_s']:11.2f} "
                f"{s['collisions_true']:10d}")
        if n == 20:
            line += f"   target >= {TARGET_N20:,.0f}: {'PASS' if rate >= TARGET_N20 else 'MISS'}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
