"""Consensus mode against observer mode (docs/consensus.md), in the twin and the emulator.

    python bench/bench_consensus.py                # every part below
    python bench/bench_consensus.py --only twin    # time to converge, paper-20, seeds 1-3
    python bench/bench_consensus.py --only emulator
    python bench/bench_consensus.py --only faults  # latency and loss; a quarter dropped at 6 s
    python bench/bench_consensus.py --only scale   # N = 100 at 10 Hz, one window each

- **twin / emulator**: ``paper-20-robots`` on seeds 1-3 in each mode; the time to
  converge from the start of the run (the truth: the observer's abstract state in
  observer mode, the robots' positions in consensus mode), the ratio of the medians
  (target <= 1.2), collisions, and the robots' estimate error at 5 s (median over the
  robots, per component; target <= 0.05 m, rad, m^2).
- **faults**: consensus mode with ``--latency 50:20 --loss 0.05`` and with 5 of the 20
  robots killed at 6 s, in the twin and the emulator: converged, collisions.
- **scale**: 100 robot processes at 10 Hz for a window, without stopping at convergence:
  observer mode, consensus with estimates at 30 Hz (the default) and consensus with
  estimates sent with the states only ([estimator] rate_hz = 0): ticks on time, CPU per
  robot, and the age of what each robot steers by (observer mode: the abstract state's
  age at the tick; consensus: the neighbours' data the estimate was last built from,
  and the estimate's error against the truth).

The machine is shared: compare the rows of one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_emulator import emulate  # noqa: E402

from swarm.mission.faults import parse_fault_args  # noqa: E402
from swarm.mission.scenario import load_scenario  # noqa: E402
from swarm.sim.twin import run_twin  # noqa: E402

SEEDS = (1, 2, 3)
_COMP = ("mu1", "mu2", "theta", "s1", "s2")


def _launch(sc_name: str, seed: int, estimator: str, extra: list[str]) -> dict:
    """One ``swarm launch`` to convergence (or 120 s), its summary."""
    import json
    import subprocess

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        cmd = [sys.executable, "-m", "swarm", "launch", sc_name, "--headless", "--no-record",
               "--seed", str(seed), "--estimator", estimator, "--duration", "120",
               "--json", str(out), *extra]
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=400,
                       cwd=d)
        return json.loads(out.read_text()) if out.exists() else {"failed": True}


def _twin(seed: int, estimator: str, **faults) -> dict:
    sc = load_scenario("paper-20-robots").with_overrides(seed=seed, estimator=estimator,
                                                         duration_s=120.0)
    plan = parse_fault_args(sc.robots, sc.seed, **faults) if faults else None
    return run_twin(sc, faults=plan).summary


def _at5(s: dict) -> str:
    e = (s.get("estimate_error") or {}).get("at_5s")
    return "-" if not e else " ".join(f"{k} {e[k]:.3f}" for k in _COMP)


def converge_table(where: str) -> None:
    print(f"\ntime to converge, paper-20-robots, {where}")
    print(f"{'seed':>4} {'observer s':>10} {'consensus s':>11} {'ratio':>6} {'coll':>4}  "
          f"estimate error at 5 s (median over robots)")
    t_obs, t_con, at5 = [], [], []
    for seed in SEEDS:
        if where == "twin":
            so, scn = _twin(seed, "observer"), _twin(seed, "consensus")
        else:
            so = _launch("paper-20-robots", seed, "observer", [])
            scn = _launch("paper-20-robots", seed, "consensus", [])
        a, b = so.get("time_to_converge_s"), scn.get("time_to_converge_s")
        coll = so.get("collisions", -1) + scn.get("collisions", -1)
        if a:
            t_obs.append(a)
        if b:
            t_con.append(b)
        e = (scn.get("estimate_error") or {}).get("at_5s")
        if e:
            at5.append(e)
        ratio = f"{b / a:.2f}" if a and b else "-"
        print(f"{seed:>4} {a or '-':>10} {b or '-':>11} {ratio:>6} {coll:>4}  {_at5(scn)}",
              flush=True)
    if t_obs and t_con:
        print(f"median: observer {statistics.median(t_obs):.2f} s, consensus "
              f"{statistics.median(t_con):.2f} s, ratio "
              f"{statistics.median(t_con) / statistics.median(t_obs):.2f} (target <= 1.2)")
    if at5:
        print("estimate error at 5 s, median over the seeds: " + " ".join(
            f"{k} {statistics.median(e[k] for e in at5):.3f}" for k in _COMP)
            + "  (target <= 0.05)")


def faults_table() -> None:
    print("\nconsensus mode with faults, paper-20-robots, seed 1")
    print(f"{'where':>8} {'fault':>28} {'conv':>5} {'t_conv':>7} {'coll':>4} {'watchdog':>8}")
    cases = [("--latency 50:20 --loss 0.05", {"latency": "50:20", "loss": "0.05"},
              ["--latency", "50:20", "--loss", "0.05"]),
             ("--drop random:5@6", {"drops": ["random:5@6"]}, ["--drop", "random:5@6"])]
    for label, kw, argv in cases:
        for where in ("twin", "emulator"):
            s = _twin(1, "consensus", **kw) if where == "twin" else \
                _launch("paper-20-robots", 1, "consensus", argv)
            tc = s.get("time_to_converge_s")
            c = s.get("collisions", -1) + s.get("collisions_true", 0)
            print(f"{where:>8} {label:>28} {'yes' if s.get('converged') else 'NO':>5} "
                  f"{'-' if tc is None else f'{tc:.1f}':>7} {c:>4} "
                  f"{s.get('qp', {}).get('watchdog_stops', '-'):>8}", flush=True)


def _slow_scenario(d: str) -> str:
    """paper-20-robots with estimates sent with the states only."""
    src = load_scenario("paper-20-robots").source
    text = Path(src).read_text()
    path = Path(d) / "paper-20-with-states.toml"
    path.write_text(text + "\n[estimator]\nrate_hz = 0\n")
    return str(path)


def scale_table(n: int, window: float) -> None:
    print(f"\nN = {n} robot processes at 10 Hz, {window:g} s windows (one run each)")
    print(f"{'mode':>22} {'on time':>8} {'cpu/robot':>9} {'ms/tick':>8} {'info age ms':>11} "
          f"{'est err mu/s1':>14} {'busy':>5} {'steal':>5}")
    with tempfile.TemporaryDirectory() as d:
        rows = [("observer", "observer", "paper-20-robots"),
                ("consensus, 30 Hz", "consensus", "paper-20-robots"),
                ("consensus, with states", "consensus", _slow_scenario(d))]
        for label, est, scen in rows:
            t0 = time.monotonic()
            s = emulate(n, 10.0, window, "cells", estimator=est, scenario=scen)
            lat = s.get("latency_ms", {})
            age = (lat.get("abstract") if est == "observer" else lat.get("neighbour")) or {}
            e = (s.get("estimate_error") or {}).get("median") or {}
            err = f"{e['mu1']:.3f}/{e['s1']:.3f}" if e else "-"
            print(f"{label:>22} {s.get('ticks_on_time') or 0:>8.3f} "
                  f"{s['cpu_per_agent']:>9.3f} {s['cpu_ms_per_tick']:>8.2f} "
                  f"{age.get('median', float('nan')):>11.1f} {err:>14} "
                  f"{s['machine_busy']:>5.2f} {s['steal']:>5.3f}  "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=("twin", "emulator", "faults", "scale"))
    ap.add_argument("-n", type=int, default=100, help="robots of the scale part")
    ap.add_argument("--window", type=float, default=20.0, help="seconds of a scale window")
    args = ap.parse_args()
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    if args.only in (None, "twin"):
        converge_table("twin")
    if args.only in (None, "emulator"):
        converge_table("emulator")
    if args.only in (None, "faults"):
        faults_table()
    if args.only in (None, "scale"):
        scale_table(args.n, args.window)


if __name__ == "__main__":
    main()
