"""Does every run get there?  The twin over many seeds, every example, both estimator modes.

    python bench/bench_converge.py                          # every example, both modes
    python bench/bench_converge.py paper-4-robots --seeds 0-39
    python bench/bench_converge.py paper-20-robots --seeds 0-39 --duration 60 \\
        --faults="--drop random:4@5"                        # the drop table
    python bench/bench_converge.py paper-4-robots --reference central   # side by side
    python bench/bench_converge.py paper-4-robots --emulator --seeds 0-9  # as processes
    python bench/bench_converge.py paper-4-robots --set control.safety=paper  # compare rules

One row per scenario and mode: the seeds run, how many converged, the time to converge
of those that did (median, p90, max), the smallest true separation of any pair over all
runs, the collisions (pairs closer than 2 rho), the groups' stall spells and the robots'
detours, summed over the runs.  Runs go in parallel over the machine's cores (``--jobs``);
each is a pure function of its scenario and seed, so a row is the same on any machine.

- Default seeds: 0-39 for paper-4-robots, 0-19 for paper-20-robots, 0-9 for the others.
- ``--reference central`` adds, for each scenario, the row of the central barrier-QP
  reference (``bench/central_reference.py``: one QP over all robots per step) on the
  same seeds and start poses.
- ``--emulator`` runs the seeds as processes (``swarm launch --headless``), two at a time
  at most: the machine is shared, so keep the seed list short.
- ``--set SECTION.KEY=VALUE`` (repeatable) changes a scenario key for every run, e.g.
  ``control.safety=paper`` for the paper's constraint (10).

Targets (docs/math.md section 5; issue "every run gets there"): paper-4-robots 40 of 40
in both modes, median no slower than the central reference, p90 at most 1.5 x the median;
paper-20-robots 20 of 20; every other example 10 of 10; no collision anywhere.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from swarm.mission.scenario import EXAMPLES_DIR, Scenario, load_scenario, parse_scenario  # noqa: E402

DEFAULT_SEEDS = {"paper-4-robots": range(40), "paper-20-robots": range(20)}
OTHER_SEEDS = range(10)
MODES = ("observer", "consensus")


def parse_seeds(text: str) -> list[int]:
    """``0-39`` or ``1,4,7`` or ``0-9,20``."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def _set_key(raw: dict, assignment: str) -> dict:
    """A copy of a scenario's TOML data with SECTION.KEY=VALUE applied (VALUE as TOML)."""
    import tomllib

    path, _, value = assignment.partition("=")
    if not value or "." not in path:
        raise SystemExit(f"error: --set wants SECTION.KEY=VALUE (got {assignment!r})")
    section, key = path.split(".", 1)
    out = copy.deepcopy(raw)
    out.setdefault(section, {})[key] = tomllib.loads(f"v = {value}")["v"]
    return out


def scenario_for(name: str, seed: int, mode: str, duration: float | None,
                 sets: list[str]) -> Scenario:
    sc = load_scenario(name)
    if sets:
        raw = sc.raw
        for s in sets:
            raw = _set_key(raw, s)
        sc = parse_scenario(raw, sc.source)
    return sc.with_overrides(seed=seed, estimator=mode, duration_s=duration)


def _fault_plan(sc: Scenario, faults: str):
    from swarm.launch.cli import build_parser
    from swarm.mission.faults import parse_fault_args

    if not faults:
        return None
    a = build_parser().parse_args(["sim", *shlex.split(faults)])
    return parse_fault_args(sc.robots, sc.seed, a.latency, a.loss, a.fault, a.drop, a.freeze,
                            a.kill_observer)


def run_one(job: tuple) -> dict:
    """One twin run; the figures the table needs."""
    from swarm.sim.twin import run_twin

    name, seed, mode, duration, sets, faults = job
    sc = scenario_for(name, seed, mode, duration, sets)
    s = run_twin(sc, faults=_fault_plan(sc, faults)).summary
    return {"seed": seed, "converged": bool(s["converged"]), "t": s["time_to_converge_s"],
            "min_sep": s["min_separation_true_m"], "collisions": s["collisions_true"],
            "stalls": s["stalls"]["count"], "detours": s["detours"]["count"],
            "final_error": s["final_error"]}


def run_reference(job: tuple) -> dict:
    from central_reference import run_central

    name, seed, mode, duration, sets, faults = job
    sc = scenario_for(name, seed, "observer", duration, sets)
    plan = _fault_plan(sc, faults)
    drops = [] if plan is None else [(f.t_s, f.target) for f in plan.timed
                                     if f.action in ("drop", "freeze")]
    return run_central(sc, drops)


def run_emulated(name: str, seed: int, mode: str, duration: float | None, faults: str) -> dict:
    """One ``swarm launch --headless`` to convergence; the same figures."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        cmd = [sys.executable, "-m", "swarm", "launch", name, "--headless", "--no-record",
               "--seed", str(seed), "--estimator", mode, "--json", str(out),
               *shlex.split(faults)]
        if duration:
            cmd += ["--duration", str(duration)]
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=600, cwd=d)
        if not out.exists():
            return {"seed": seed, "converged": False, "t": None, "min_sep": None,
                    "collisions": 0, "stalls": 0, "detours": 0, "final_error": None}
        s = json.loads(out.read_text())
    st = s.get("stalls") or {}
    return {"seed": seed, "converged": bool(s["converged"]), "t": s["time_to_converge_s"],
            "min_sep": s["min_separation_m"], "collisions": s["collisions"],
            "stalls": st.get("count", 0), "detours": (s.get("detours") or {}).get("count", 0),
            "final_error": s["final_error"], "tracking_error": s.get("tracking_error"),
            "ticks_on_time": s.get("ticks_on_time")}


def row(label: str, mode: str, runs: list[dict]) -> dict:
    ts = [r["t"] for r in runs if r["converged"]]
    seps = [r["min_sep"] for r in runs if r["min_sep"] is not None]
    return {
        "scenario": label, "mode": mode, "seeds": len(runs), "converged": len(ts),
        "median_s": float(np.median(ts)) if ts else None,
        "p90_s": float(np.percentile(ts, 90)) if ts else None,
        "max_s": max(ts) if ts else None,
        "min_sep_m": min(seps) if seps else None,
        "collisions": sum(r["collisions"] for r in runs),
        "stalls": sum(r.get("stalls", 0) for r in runs),
        "detours": sum(r.get("detours", 0) for r in runs),
        "failed": [r["seed"] for r in runs if not r["converged"]],
    }


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def print_table(rows: list[dict]) -> None:
    head = (f"{'scenario':<18} {'mode':<10} {'seeds':>5} {'conv':>5} {'median s':>9} "
            f"{'p90 s':>7} {'max s':>7} {'min sep m':>9} {'coll':>4} {'stalls':>6} "
            f"{'detours':>7}  not converged")
    print(head)
    print("-" * len(head))
    for r in rows:
        failed = ",".join(map(str, r["failed"][:12])) + ("..." if len(r["failed"]) > 12 else "")
        print(f"{r['scenario']:<18} {r['mode']:<10} {r['seeds']:>5} {r['converged']:>5} "
              f"{_f(r['median_s'], '9.2f')} {_f(r['p90_s'], '7.2f')} {_f(r['max_s'], '7.2f')} "
              f"{_f(r['min_sep_m'], '9.3f')} {r['collisions']:>4} {r['stalls']:>6} "
              f"{r['detours']:>7}  {failed}", flush=True)


def examples() -> list[str]:
    return sorted(p.stem for p in EXAMPLES_DIR.glob("*.toml"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", help="example names or files (default: every "
                    "example)")
    ap.add_argument("--seeds", help="e.g. 0-39 or 1,4,7 (default: per scenario, see above)")
    ap.add_argument("--modes", default=",".join(MODES), help="observer,consensus")
    ap.add_argument("--duration", type=float, help="seconds per run (default: the scenario's)")
    ap.add_argument("--faults", default="", help='fault options of swarm sim, quoted, e.g. '
                    '--faults="--drop random:4@5"')
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--reference", choices=("central",), help="add the central barrier-QP "
                    "reference's rows")
    ap.add_argument("--emulator", action="store_true", help="run the seeds as processes")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", help="write the rows (and each run) to this file")
    args = ap.parse_args(argv)
    if args.emulator and args.set:
        ap.error("--set changes the scenario of the twin's runs only")
    names = args.scenarios or examples()
    modes = [m for m in args.modes.split(",") if m]
    rows: list[dict] = []
    t0 = time.perf_counter()
    print(f"bench_converge: {'emulator' if args.emulator else 'twin'}, jobs {args.jobs}, "
          f"faults {args.faults or 'none'}, set {args.set or 'nothing'}", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for name in names:
            seeds = parse_seeds(args.seeds) if args.seeds else list(
                DEFAULT_SEEDS.get(Path(name).stem, OTHER_SEEDS))
            label = Path(name).stem
            if args.reference:
                jobs = [(name, s, "observer", args.duration, args.set, args.faults)
                        for s in seeds]
                rows.append(row(label, "central", list(pool.map(run_reference, jobs))))
                print_table(rows[-1:])
            for mode in modes:
                if args.emulator:
                    with ProcessPoolExecutor(max_workers=min(2, args.jobs)) as emu:
                        futs = [emu.submit(run_emulated, name, s, mode, args.duration,
                                           args.faults) for s in seeds]
                        runs = [f.result() for f in futs]
                else:
                    jobs = [(name, s, mode, args.duration, args.set, args.faults)
                            for s in seeds]
                    runs = list(pool.map(run_one, jobs))
                rows.append(row(label, mode, runs))
                rows[-1]["runs"] = runs
                print_table(rows[-1:])
    print()
    print_table(rows)
    print(f"\n{time.perf_counter() - t0:.0f} s wall time")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
