"""Benchmark of the abstract-space planner (swarm.mission.planning; docs/math.md section 9).

Two scenarios, each on a lattice of about 260k nodes (about 30 x 30 centroids,
8 angles, 6 x 6 shapes):

(a) an obstacle field like the paper's Fig. 2: a block pierced by a narrow corridor
    between the start and the goal, smaller obstacles around; planned with r0 = 1 and
    r0 = 5 (reference potential), which give different optimal plans;
(b) a corridor: N = 7 robots (eps = 0.6 m, rho = 0.25 m) at rest with
    s1 = s2 = 0.5 m^2 are wider (1.91 m with rho) than a 1.6 m, 4 m long corridor
    between two rectangular walls that reach the workspace bounds, so the plan must
    elongate the group (s1 large along the corridor, s2 small) to pass.

Prints one row per plan: setup time (vectorised admissibility and edge costs), A*
time, nodes expanded, cost, waypoints, and the largest s1 and smallest s2 on the way.
Run: ``python bench/bench_plan.py [--png DIR]`` (``--png`` also draws each plan).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

try:
    from swarm.mission.planning import Lattice, PlanResult, plan, plot_plan
except ModuleNotFoundError:  # run from a checkout without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from swarm.mission.planning import Lattice, PlanResult, plan, plot_plan

RHO = 0.25
EPS = 0.6
N = 7


def rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """(4, 2) axis-aligned rectangle."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def ngon(cx: float, cy: float, r: float, k: int, phase: float = 0.0) -> np.ndarray:
    """(k, 2) regular polygon."""
    a = phase + 2 * np.pi * np.arange(k) / k
    return np.c_[cx + r * np.cos(a), cy + r * np.sin(a)]


def fig2_field():
    obstacles = [
        rect(9, 20, 9, 13.9),
        rect(9, 20, 16.1, 21),
        ngon(3, 27, 1.5, 3, 0.3),
        ngon(26, 3, 1.6, 5),
        ngon(14.5, 27.5, 1.2, 6),
        ngon(14.5, 3, 1.2, 4, 0.4),
    ]
    bounds = (-0.5, 29.5, -0.5, 29.5)
    lattice = Lattice.regular((0, 29), (0, 29), 1.0, 8, [0.25, 0.5, 1.0, 2.0, 4.0, 8.0])
    start = np.array([2.0, 15.0, 0.0, 1.0, 1.0])
    goal = np.array([27.0, 15.0, 0.0, 1.0, 1.0])
    return obstacles, bounds, lattice, start, goal


def corridor():
    obstacles = [rect(-2, 2, 0.8, 3.2), rect(-2, 2, -3.2, -0.8)]
    bounds = (-8.0, 8.0, -3.2, 3.2)
    lattice = Lattice.regular(
        (-7.5, 7.5), (-2.8, 2.8), 0.5, 8, [0.1, 0.2, 0.5, 1.0, 1.5, 2.0], step2=0.2
    )
    start = np.array([-5.0, 0.0, 0.0, 0.5, 0.5])
    goal = np.array([5.0, 0.0, 0.0, 0.5, 0.5])
    return obstacles, bounds, lattice, start, goal


def row(name: str, lattice: Lattice, res: PlanResult) -> str:
    w = res.waypoints
    s1max = f"{w[:, 3].max():.2f}" if res.found else "-"
    s2min = f"{w[:, 4].min():.2f}" if res.found else "-"
    return (
        f"{name:<22} {lattice.size:>8} {res.nodes_admissible:>8} {res.setup_time_s:>8.3f} "
        f"{res.search_time_s:>8.3f} {res.nodes_expanded:>9} {res.cost:>9.2f} {len(w):>5} "
        f"{s1max:>6} {s2min:>6}"
    )


def main(png_dir: Path | None = None) -> None:
    header = (
        f"{'scenario':<22} {'nodes':>8} {'admiss.':>8} {'setup_s':>8} {'astar_s':>8} "
        f"{'expanded':>9} {'cost':>9} {'wps':>5} {'s1max':>6} {'s2min':>6}"
    )
    print(header)
    print("-" * len(header))
    obstacles, bounds, lattice, start, goal = fig2_field()
    for r0 in (1.0, 5.0):
        res = plan(
            start, goal, obstacles, lattice, N, EPS, 1.0, 1.0, 3.0, r0=r0, rho=RHO, bounds=bounds
        )
        w = res.waypoints
        route = "corridor" if res.found and np.all(np.abs(w[:, 1] - 15) < 1.5) else "around"
        print(row(f"fig2 r0={r0:g} ({route})", lattice, res))
        if png_dir is not None:
            plot_plan(res, obstacles, png_dir / f"plan_fig2_r0_{r0:g}.png", rho=RHO, bounds=bounds)
    obstacles, bounds, lattice, start, goal = corridor()
    res = plan(start, goal, obstacles, lattice, N, EPS, 1.0, 1.0, 2.0, rho=RHO, bounds=bounds)
    print(row("corridor N=7 1.6 m", lattice, res))
    if png_dir is not None:
        plot_plan(res, obstacles, png_dir / "plan_corridor.png", rho=RHO, bounds=bounds)
    if res.found:
        inside = np.abs(res.waypoints[:, 0]) <= 2.0
        shapes = sorted({(float(a), float(b)) for a, b in res.waypoints[inside, 3:]})
        print(f"corridor: shapes (s1, s2) inside the corridor: {shapes}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", type=Path, default=None, help="directory for plan plots")
    args = parser.parse_args()
    if args.png is not None:
        args.png.mkdir(parents=True, exist_ok=True)
    main(args.png)
