"""Two linked hubs against one: the README's two-machine recipe in two network namespaces
joined by a veth pair (root needed), secure, paper-20-robots.

    python bench/bench_hubs.py [--repeat K] [--plain]

Each repeat runs, in turn, one hub with every process on machine A, and two hubs (A's the
root, B's linked to it) with robots 10-19 on B, each process on its own machine's hub.
Printed: time to converge of each run (the watcher's summary, on the swarm's clock), their
ratio, the largest clock error of the robots (|offset|: both namespaces share the kernel's
clock, so the truth is 0), and the wall time.  Target: two hubs within 1.1 times one hub.

The machine is shared: compare the runs of one pair, then the pairs' median.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from helpers_hubs import netns_unavailable, run_two_hubs, two_machines  # noqa: E402

from swarm.net.security import create_key_dir  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, metavar="K")
    ap.add_argument("--plain", action="store_true", help="without --secure")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    why = netns_unavailable()
    if why:
        sys.exit(f"bench_hubs needs network namespaces: {why}")
    tmp = Path(tempfile.mkdtemp(prefix="bench-hubs-"))
    print(f"paper-20-robots, seed {args.seed}, {'plain' if args.plain else 'secure'}; time to "
          f"converge (s), one hub (20 robots on A) vs two linked hubs (10 on A, 10 on B)")
    print(f"{'pair':>4} {'1 hub':>7} {'2 hubs':>7} {'ratio':>6} {'clk err 1':>9} "
          f"{'clk err 2':>9}")
    ratios = []
    for k in range(args.repeat):
        out = {}
        for label, on_b in (("one", []), ("two", list(range(10, 20)))):
            with two_machines(tag=str(k) + label[0]) as m:
                keys = None
                if not args.plain:
                    keys = str(create_key_dir(tmp / f"keys-{k}-{label}", robots=20, hubs=2,
                                              addresses=[m.addr_a, m.addr_b]).path)
                log_dir = tmp / f"{k}-{label}"
                log_dir.mkdir()
                out[label] = run_two_hubs(log_dir, keys, "paper-20-robots", 20, on_b=on_b,
                                          machines=m, timeout_s=120,
                                          extra=["--seed", str(args.seed)])
        t1 = out["one"].get("time_to_converge_s") or float("nan")
        t2 = out["two"].get("time_to_converge_s") or float("nan")
        ratios.append(t2 / t1)
        e1 = (out["one"].get("clock") or {}).get("error_ms_max", float("nan"))
        e2 = (out["two"].get("clock") or {}).get("error_ms_max", float("nan"))
        print(f"{k + 1:>4} {t1:>7.2f} {t2:>7.2f} {t2 / t1:>6.2f} {e1:>9.3f} {e2:>9.3f}",
              flush=True)
    r = np.asarray(ratios)
    print(f"ratio two hubs / one hub: median {np.nanmedian(r):.2f}, min {np.nanmin(r):.2f}, "
          f"max {np.nanmax(r):.2f} over {len(r)} pairs (target <= 1.1)")


if __name__ == "__main__":
    main()
