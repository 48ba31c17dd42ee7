"""Safe whatever the load: the emulator on more than the machine holds, and with the
overload injected (issue "Safe whatever the load"; docs/math.md section 6, "Under any
load").

    python bench/bench_overload.py                     # every case, seeds 1-3
    python bench/bench_overload.py --cases n100 stall --seeds 1
    python bench/bench_overload.py --python /path/to/other/venv/bin/python   # another tree

Cases (each one real ``swarm launch --headless --no-record``, one at a time):

- ``n100``: paper-20-robots with 100 robots at 10 Hz (goal scaled to N), 60 s;
- ``n150``: 150 robots at 20 Hz, about three times what 2 cores hold, 60 s;
- ``cpu2``: paper-20-robots beside two busy processes (``--cpu-load 2``);
- ``stall``: paper-20-robots with robot 3's process stopped from 5 to 8 s
  (``--stall 3@5:3``).

Each row: converged and when, the ticks on time and the median rate the robots held, the
median age of the neighbour states, the closest approach of two reference points and the
collisions (pairs closer than 2 rho), whether a live robot was ever counted gone (the
group's states counted fewer than all its robots after they had counted all:
``groups.*.n_low`` < ``n_max``, with no robot dropped; a robot stalled past its lease is
not running, and may be left out while it is stopped), whether the summary names the
overload (``load.overloaded`` and its verdict), whether the summary is whole (it has the
run's states), and the wall time.  Targets: 0 collisions, no live robot counted gone,
the overload said where there is one, a whole summary.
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

CASES: dict[str, list[str]] = {
    "n100": ["paper-20-robots", "-n", "100", "--rate", "10:10", "--goal=3,3,0.5,7.5,5",
             "--duration", "60"],
    "n150": ["paper-20-robots", "-n", "150", "--rate", "20:20", "--goal=3,3,0.5,11.25,7.5",
             "--duration", "60"],
    "cpu2": ["paper-20-robots", "--cpu-load", "2", "--duration", "60"],
    "stall": ["paper-20-robots", "--stall", "3@5:3", "--duration", "60"],
}


def run_case(python: str, args: list[str], seed: int, cwd: Path) -> dict:
    """One launch; its summary (or why there is none)."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "s.json"
        cmd = [python, "-m", "swarm", "launch", *args, "--headless", "--no-record",
               "--seed", str(seed), "--json", str(out)]
        t0 = time.monotonic()
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, timeout=900, cwd=cwd)
        wall = time.monotonic() - t0
        if not out.exists():
            return {"failed": f"rc {proc.returncode}: {proc.stderr.strip()[-160:]}",
                    "_wall": wall}
        s = json.loads(out.read_text())
        s["_wall"] = wall
        s["_rc"] = proc.returncode
        return s


def figures(s: dict) -> dict:
    """The row's figures from one summary."""
    if "failed" in s:
        return {"failed": s["failed"]}
    groups = s.get("groups") or {}
    dropped = bool(s.get("dropped") or s.get("frozen"))
    # a robot stalled past its 2 s lease loses its token while its process is stopped:
    # that one may leave its group for the while (it is not running)
    stalled = sum(str(f).startswith("stall robot") for f in s.get("faults") or [])
    gone = any(g.get("n_max", g.get("n", 0)) - g.get("n_low", g.get("n", 0)) > stalled
               for g in groups.values()) and not dropped
    load = s.get("load") or {}
    return {
        "converged": bool(s.get("converged")),
        "t": s.get("time_to_converge_s"),
        "on_time": s.get("ticks_on_time"),
        "rate": load.get("achieved_rate_hz"),
        "age_ms": (load.get("state_age_ms") or {}).get("median"),
        "min_sep": s.get("min_separation_m"),
        "collisions": s.get("collisions"),
        "counted_gone": gone,
        "groups": {k: (g.get("n"), g.get("n_low"), g.get("n_max")) for k, g in groups.items()},
        "overloaded": load.get("overloaded"),
        "verdict": load.get("verdict"),
        "whole": bool(s.get("robots")) and (s.get("duration_s") or 0) > 0,
        "stopped": s.get("stopped_because"),
        "wall": round(s.get("_wall", 0.0), 1),
    }


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--seeds", nargs="*", type=int, default=[1, 2, 3])
    ap.add_argument("--python", default=sys.executable,
                    help="the interpreter of the tree to run (another venv: another tree)")
    ap.add_argument("--json", help="write every row to this file")
    a = ap.parse_args()
    rows = []
    head = (f"{'case':6} {'seed':>4} {'conv':>5} {'t s':>6} {'on time':>7} {'age ms':>7} "
            f"{'min sep':>7} {'coll':>4} {'gone':>5} {'overload':>8} {'whole':>5} "
            f"{'wall s':>6}  verdict")
    print(head)
    print("-" * len(head))
    for case in a.cases:
        seeds = [a.seeds[0]] if case == "stall" else a.seeds
        for seed in seeds:
            f = figures(run_case(a.python, CASES[case], seed, ROOT))
            f.update(case=case, seed=seed)
            rows.append(f)
            if "failed" in f:
                print(f"{case:6} {seed:>4} FAILED {f['failed']}")
                continue
            print(f"{case:6} {seed:>4} {str(f['converged'])[:5]:>5} {_f(f['t'], '6.2f')} "
                  f"{_f(f['on_time'], '7.3f')} {_f(f['age_ms'], '7.0f')} "
                  f"{_f(f['min_sep'], '7.3f')} {_f(f['collisions'], '4d')} "
                  f"{str(f['counted_gone'])[:5]:>5} {str(f['overloaded'])[:5]:>8} "
                  f"{str(f['whole'])[:5]:>5} {f['wall']:6.1f}  {f['verdict'] or ''}",
                  flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    coll = sum(r.get("collisions") or 0 for r in rows)
    gone = sum(bool(r.get("counted_gone")) for r in rows)
    print(f"\n{len(rows)} runs: {coll} collisions, {gone} with a live robot counted gone, "
          f"{sum(1 for r in rows if 'failed' in r or not r.get('whole'))} without a whole "
          "summary")


if __name__ == "__main__":
    main()
