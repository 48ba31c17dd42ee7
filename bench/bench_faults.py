"""Fault table: scenario x fault x seed through the emulator (``swarm launch``).

Prints converged, time to converge, closest approach, collisions, messages lost and
the time to detect a dead robot, for each fault of the reliability targets:

    python bench/bench_faults.py [--seeds 1 2] [--scenarios paper-20-robots ...]

Each cell is one real launch (about 30-60 s), so the full table takes a while.

The drop table (issue "no stall behind bodies"): 20 robots, K of them killed at T s,
for K in 2, 4, 6 and T in 3, 6, 9, over seeds, in the emulator or the twin:

    python bench/bench_faults.py --drops --seeds 0 1 2 3 4 [--twin]
    python bench/bench_faults.py --drops --k 4 --t 5 --seeds $(seq 0 19)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

FAULTS = {
    "none": [],
    "latency 50+-20 ms, loss 5%": ["--latency", "50:20", "--loss", "0.05"],
    "25% dropped at 6 s": ["--drop", "random:{q}@6"],
    "one frozen at 5 s": ["--freeze", "1@5"],
    "observer killed 2 s": ["--kill-observer", "6:2"],
    "hub killed 2 s": ["--kill-hub", "6:2"],
}


def run(scenario: str, fault: list[str], seed: int, robots: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        args = [a.replace("{q}", str(max(1, robots // 4))) for a in fault]
        cmd = [sys.executable, "-m", "swarm", "launch", scenario, "--headless", "--seed",
               str(seed), "--json", str(out), "--duration", "120", *args]
        t0 = time.monotonic()
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              timeout=400, cwd=ROOT, text=True)
        if not out.exists():  # the launch itself failed: say so, keep the table going
            return {"failed": f"rc {proc.returncode}: {proc.stderr.strip()[-120:]}"}
        s = json.loads(out.read_text())
        s["_wall"] = time.monotonic() - t0
        return s


def run_twin_cell(spec: str, seed: int) -> dict:
    from swarm.mission.faults import parse_fault_args
    from swarm.mission.scenario import load_scenario
    from swarm.sim.twin import run_twin

    sc = load_scenario("paper-20-robots").with_overrides(seed=seed, duration_s=120.0)
    return run_twin(sc, faults=parse_fault_args(sc.robots, sc.seed, drops=[spec])).summary


def drop_table(ks: list[int], ts: list[float], seeds: list[int], twin: bool) -> None:
    head = (f"{'drop':>14} {'seed':>4} {'conv':>5} {'t_conv':>7} {'coll':>4} {'stuck':>5} "
            f"{'detours':>7} {'stopped':>10}")
    print(f"drop table, paper-20-robots, {'twin' if twin else 'emulator'}")
    print(head)
    print("-" * len(head))
    cells = conv = coll = 0
    for k in ks:
        for t in ts:
            spec = f"random:{k}@{t:g}"
            for seed in seeds:
                s = run_twin_cell(spec, seed) if twin else run(
                    "paper-20-robots", ["--drop", spec], seed, 20)
                if "failed" in s:
                    print(f"{spec:>14} {seed:>4} launch failed: {s['failed']}")
                    cells += 1
                    continue
                c = s["collisions"] + s.get("collisions_true", 0)
                cells, conv, coll = cells + 1, conv + bool(s["converged"]), coll + c
                tc = s["time_to_converge_s"]
                print(f"{spec:>14} {seed:>4} {'yes' if s['converged'] else 'NO':>5} "
                      f"{'-' if tc is None else f'{tc:.1f}':>7} {c:>4} "
                      f"{len(s.get('stalls', {}).get('robots', [])):>5} "
                      f"{s.get('detours', {}).get('count', 0):>7} "
                      f"{s.get('stopped_because', '-'):>10}", flush=True)
    print(f"\nconverged {conv} of {cells} ({100 * conv / max(1, cells):.0f} %), "
          f"collisions {coll}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drops", action="store_true", help="the drop table instead")
    ap.add_argument("--k", type=int, nargs="+", default=[2, 4, 6], help="robots killed")
    ap.add_argument("--t", type=float, nargs="+", default=[3.0, 6.0, 9.0], help="when (s)")
    ap.add_argument("--twin", action="store_true", help="the drop table in the twin")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--scenarios", nargs="+", default=["paper-4-robots", "paper-20-robots"])
    ap.add_argument("--faults", nargs="+", default=list(FAULTS), choices=list(FAULTS))
    args = ap.parse_args()
    if args.drops:
        drop_table(args.k, args.t, args.seeds, args.twin)
        return
    head = (f"{'scenario':16} {'fault':28} {'seed':>4} {'conv':>5} {'t_conv':>7} "
            f"{'min sep':>8} {'coll':>4} {'lost':>5} {'invalid':>7} {'detect':>7}")
    print(head)
    print("-" * len(head))
    bad = 0
    for sc in args.scenarios:
        robots = 4 if "4-robots" in sc else 20
        for name in args.faults:
            if name.startswith("25%") and robots < 8:
                continue  # dropping a quarter of 4 robots leaves too few for the abstraction
            for seed in args.seeds:
                s = run(sc, FAULTS[name], seed, robots)
                if "failed" in s:
                    print(f"{sc:16} {name:28} {seed:>4} launch failed: {s['failed']}")
                    bad += 1
                    continue
                det = max(s["drop_detected_s"].values()) if s.get("drop_detected_s") else None
                t = s["time_to_converge_s"]
                print(f"{sc:16} {name:28} {seed:>4} {'yes' if s['converged'] else 'NO':>5} "
                      f"{'-' if t is None else f'{t:.1f}':>7} {s['min_separation_m']:>8.3f} "
                      f"{s['collisions']:>4} {s.get('messages_lost', 0):>5} "
                      f"{s.get('messages_invalid', 0):>7} "
                      f"{'-' if det is None else f'{det:.3f}':>7}", flush=True)
                bad += (not s["converged"]) or s["collisions"] > 0 or bool(s.get("crashed"))
    print(f"\n{bad} failing cells (not converged, collision or crash)")


if __name__ == "__main__":
    main()
