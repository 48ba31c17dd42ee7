"""Time-parameterised trajectories (docs/math.md section 12): how fast, how closely.

    python bench/bench_trajectory.py                    # every table, twin, seeds 0-4
    python bench/bench_trajectory.py --seeds 0-9
    python bench/bench_trajectory.py --emulator --seeds 0-1   # the circle as processes too

Two tables:

1. **Plans against their limit.** ``plan-obstacles`` and ``plan-corridor-7`` (a [plan]
   timed min-time, the default) and, for comparison, the same plans passed as set points
   (``plan.timing = "waypoints"``).  For each seed: the time to converge over the limit of
   its own planned centroid path at v_max (what ``swarm plan`` prints as ``limit_s``).
   Target: at most 1.10.  Beside it, ``chords s``: the plan's knots' chords each at the
   robots' own pace (the speed bound of docs/math.md section 12 with the group's reach),
   shape changes and turns included: the least an abstract motion through those
   shapes needs, and the run's time over it (``/chords``).
2. **Tracking.** ``trajectory-circle`` in observer mode, in consensus mode and with
   ``--latency 50:20 --loss 0.05``: the p95 of each component's tracking error (the
   summary's ``tracking_error``), the worst seed's.  Targets: at most 0.10 m, 0.10 rad,
   0.10 m^2; consensus at most 1.5 times the observer's; faults at most twice no-fault.

Every row also says how many runs converged and the collisions (target: 0).  Runs go in
parallel over the machine's cores; each is a pure function of its scenario and seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_converge import _fault_plan, parse_seeds, scenario_for  # noqa: E402

from swarm.log.summary import _X_NAMES  # noqa: E402

PLANS = ("plan-obstacles", "plan-corridor-7")
CIRCLE = "trajectory-circle"
FAULTS = "--latency 50:20 --loss 0.05"


def plan_limits(sc) -> tuple[float, float]:
    """The planned centroid path's length at v_max, and its knots' chords each at the
    robots' pace (shape changes and turns included), from the run's own start: what
    ``swarm plan`` prints as ``limit_s`` and ``chords_s``."""
    from swarm.core.abstraction import abstract_state, body_coordinates
    from swarm.core.drive import reference_point
    from swarm.core.trajectory import reach_sigmas
    from swarm.mission.groups import planned_goals
    from swarm.mission.scenario import initial_poses
    from swarm.mission.timing import plan_timing

    poses = initial_poses(sc, np.random.default_rng(sc.seed))
    pts = reference_point(poses, sc.robot.offset_m)
    x0 = abstract_state(pts)
    goals, _ = planned_goals(sc, x0)
    timed = dataclasses.replace(sc, plan_timing="min-time")
    t = plan_timing(timed, x0, goals, reach_sigmas(body_coordinates(pts, x0), x0))
    return t["limit_s"], t["chords_s"]


def run_job(job: tuple) -> dict:
    """One twin run: convergence, its time over the plan's limit, the tracking error."""
    from swarm.sim.twin import run_twin

    name, seed, mode, sets, faults = job
    sc = scenario_for(name, seed, mode, None, list(sets))
    s = run_twin(sc, faults=_fault_plan(sc, faults)).summary
    out = {"seed": seed, "converged": bool(s["converged"]), "t": s["time_to_converge_s"],
           "collisions": s["collisions_true"], "tracking": s["tracking_error"]}
    if sc.plan is not None:
        out["limit_s"], out["chords_s"] = plan_limits(sc)
    return out


def run_emulated(seed: int, mode: str) -> dict:
    from bench_converge import run_emulated as emulate

    r = emulate(CIRCLE, seed, mode, None, "")
    return {"seed": seed, "converged": r["converged"], "t": r["t"],
            "collisions": r["collisions"], "tracking": r.get("tracking_error"),
            "ticks_on_time": r.get("ticks_on_time")}


def _p95(runs: list[dict]) -> dict[str, float] | None:
    got = [r["tracking"] for r in runs if r.get("tracking")]
    if not got:
        return None
    return {k: max(t[k]["p95"] for t in got) for k in _X_NAMES}


def print_plans(rows: list[tuple[str, str, list[dict]]]) -> None:
    print(f"{'plan':18} {'timing':10} {'conv':>5} {'median s':>9} {'limit s':>8} "
          f"{'ratio med':>9} {'ratio max':>9} {'chords s':>9} {'/chords':>8} {'coll':>5}")
    for name, timing, runs in rows:
        ok = [r for r in runs if r["converged"]]
        ratios = [r["t"] / r["limit_s"] for r in ok]
        med = np.median([r["t"] for r in ok]) if ok else float("nan")
        lim = np.median([r["limit_s"] for r in runs])
        chords = np.median([r["chords_s"] for r in runs])
        print(f"{name:18} {timing:10} {len(ok):>2}/{len(runs):<2} {med:9.2f} {lim:8.2f} "
              f"{np.median(ratios) if ratios else float('nan'):9.3f} "
              f"{max(ratios) if ratios else float('nan'):9.3f} {chords:9.2f} "
              f"{med / chords:8.3f} {sum(r['collisions'] for r in runs):5d}")


def print_tracking(rows: list[tuple[str, list[dict]]]) -> None:
    print(f"{'trajectory-circle':28} {'conv':>5} " +
          " ".join(f"{'p95 ' + k:>9}" for k in _X_NAMES) + f" {'coll':>5}")
    for label, runs in rows:
        p = _p95(runs)
        cells = " ".join(f"{p[k]:9.4f}" if p else f"{'-':>9}" for k in _X_NAMES)
        conv = sum(r["converged"] for r in runs)
        print(f"{label:28} {conv:>2}/{len(runs):<2} {cells} "
              f"{sum(r['collisions'] for r in runs):5d}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 1,3 (default 0-4)")
    ap.add_argument("--emulator", action="store_true",
                    help="run the circle as processes as well (swarm launch, one at a time)")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--json", help="write every run to this file")
    a = ap.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    plan_cases = [(p, t) for p in PLANS for t in ("min-time", "waypoints")]
    track_cases = [("observer", "observer", ""), ("consensus", "consensus", ""),
                   (f"observer {FAULTS}", "observer", FAULTS),
                   (f"consensus {FAULTS}", "consensus", FAULTS)]
    jobs = [(p, s, "observer", (f'plan.timing="{t}"',), "") for p, t in plan_cases
            for s in seeds]
    jobs += [(CIRCLE, s, mode, (), faults) for _, mode, faults in track_cases for s in seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        results = list(ex.map(run_job, jobs))
    k = len(seeds)
    plan_rows = [(p, t, results[i * k:(i + 1) * k]) for i, (p, t) in enumerate(plan_cases)]
    off = len(plan_cases) * k
    track_rows = [(label, results[off + i * k: off + (i + 1) * k])
                  for i, (label, _, _) in enumerate(track_cases)]
    if a.emulator:
        for mode in ("observer", "consensus"):
            track_rows.append((f"emulator {mode}", [run_emulated(s, mode) for s in seeds]))
    print_plans(plan_rows)
    print()
    print_tracking(track_rows)
    p = {label: _p95(runs) for label, runs in track_rows}
    if p.get("observer") and p.get("consensus"):
        ratio = max(p["consensus"][c] / max(p["observer"][c], 1e-9) for c in _X_NAMES)
        print(f"\nconsensus / observer p95, worst component: {ratio:.2f}")
    if p.get("observer") and p.get(f"observer {FAULTS}"):
        ratio = max(p[f"observer {FAULTS}"][c] / max(p["observer"][c], 1e-9) for c in _X_NAMES)
        print(f"faults / no fault p95 (observer), worst component: {ratio:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"plans": plan_rows, "tracking": track_rows},
                                           indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
