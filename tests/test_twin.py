"""The lockstep twin on the paper's scenarios: convergence, safety, determinism, the
Lyapunov function and heterogeneous rates (swarm/sim/twin.py)."""

from __future__ import annotations

import hashlib
import tomllib

import numpy as np
import pytest

from swarm.mission.scenario import EXAMPLES_DIR, load_scenario, parse_scenario
from swarm.sim.twin import run_twin
from swarm.wire import kind_of_key

PAPER4 = EXAMPLES_DIR / "paper-4-robots.toml"
PAPER20 = EXAMPLES_DIR / "paper-20-robots.toml"


def _poses_hash(result) -> str:
    return hashlib.sha256(np.ascontiguousarray(result.final_poses).tobytes()).hexdigest()


def _comparable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "wall_time_s"}


def _check_safe_and_converged(sc, s: dict) -> None:
    assert s["converged"], s
    assert s["collisions"] == 0 and s["collisions_true"] == 0, s["collision_pairs"]
    assert s["min_separation_true_m"] >= 2 * sc.robot.rho
    assert s["min_separation_m"] >= 2 * sc.robot.rho
    assert s["qp"]["fallback"] == 0
    assert s["robots"] == sc.robots
    err = np.array(s["final_error"])
    tol = sc.tolerance
    assert np.all(np.abs(err[:2]) <= tol[0]) and abs(err[2]) <= tol[1]
    assert np.all(np.abs(err[3:]) <= tol[2])
    assert s["time_to_converge_s"] < sc.duration_s


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_four_robots_converge_without_collision(seed):
    sc = load_scenario(PAPER4).with_overrides(seed=seed)
    _check_safe_and_converged(sc, run_twin(sc).summary)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_twenty_robots_converge_without_collision(seed):
    sc = load_scenario(PAPER20).with_overrides(seed=seed)
    _check_safe_and_converged(sc, run_twin(sc).summary)


@pytest.mark.parametrize("path", [PAPER4, PAPER20])
def test_same_seed_same_run_bit_for_bit(path):
    sc = load_scenario(path).with_overrides(duration_s=8.0)
    a = run_twin(sc, trace=True, stop_when_converged=False)
    b = run_twin(sc, trace=True, stop_when_converged=False)
    assert _comparable(a.summary) == _comparable(b.summary)
    assert _poses_hash(a) == _poses_hash(b)
    assert np.array_equal(a.trace["x"], b.trace["x"])
    c = run_twin(sc.with_overrides(seed=sc.seed + 1), stop_when_converged=False)
    assert _poses_hash(c) != _poses_hash(a)
    assert _comparable(c.summary) != _comparable(a.summary)


def _one_rate(path, seed: int):
    data = tomllib.loads(path.read_text())
    data["seed"] = seed
    data["robots"]["rate_hz"] = [10, 10]
    data["robots"]["phase"] = "aligned"
    data["observer"]["mode"] = "ideal"
    return parse_scenario(data, str(path))


@pytest.mark.slow
@pytest.mark.parametrize("path,seed", [(PAPER4, 1), (PAPER4, 2), (PAPER20, 1), (PAPER20, 2)])
def test_lyapunov_does_not_increase_between_ticks(path, seed):
    # With one rate, aligned phases and the true abstract state, every robot ticks at once
    # and, on ticks whose convergence rows all held, dL/dt = -sum_i a_i . u_i <= 0 right
    # after the tick (docs/math.md section 5).  Over the tick period h each robot drives a
    # constant (v, omega), so L can only rise through second-order terms: with L quadratic,
    # L(k+1) - L(k) = -x~^T K dx + 1/2 dx^T K dx, whose second part is at most
    # 1/2 lambda_max(K) |dx|^2 with |dx| about top_speed * h (the centroid moves at most
    # that fast, and the shape rates are of the same order at these sizes), and whose first
    # part only moves off its non-positive start as the headings turn.  So we allow
    # C h^2 with C = lambda_max(K) top_speed^2 (twice the quadratic term).  A convergence
    # row of the wrong sign or scale would raise L by O(h |K x~| top_speed), tens of times
    # more as long as the group is not already at its goal.
    sc = _one_rate(path, seed)
    res = run_twin(sc, trace=True)
    tr = res.trace
    t, big_l, relaxed = tr["t"], tr["L"], tr["convergence_relaxed"]
    h = np.diff(t)
    assert np.allclose(h, 0.1)  # all robots at 10 Hz, one tick per 0.1 s
    k = sc.control.gain_matrix()
    c = float(np.linalg.eigvalsh(k).max()) * sc.robot.top_speed_mps ** 2
    rise = np.diff(big_l)
    held = ~relaxed[:-1]
    assert held.mean() > 0.9
    # a detour (docs/math.md section 5, "Deadlock") drops the convergence row on purpose:
    # the bound holds on the ticks where no robot detoured and no row was relaxed
    kept = held & ~tr["detour"][:-1]
    assert np.all(rise[kept] <= c * h[kept] ** 2), rise[kept].max()
    assert kept.mean() > 0.3
    assert big_l[-1] < 1e-2 * big_l[0]
    assert res.summary["collisions_true"] == 0


@pytest.mark.slow
def test_heterogeneous_rates_are_achieved():
    sc = load_scenario(PAPER20).with_overrides(duration_s=10.0)
    s = run_twin(sc, stop_when_converged=False).summary
    rate = s["achieved_rate_hz"]
    lo, hi = sc.rate_hz
    assert rate["min"] < rate["max"]
    assert rate["min"] >= lo * 0.99 and rate["max"] <= hi * 1.01
    # one rate for all: every robot achieves it
    s1 = run_twin(_one_rate(PAPER20, 1).with_overrides(duration_s=5.0),
                  stop_when_converged=False).summary
    assert s1["achieved_rate_hz"]["min"] == s1["achieved_rate_hz"]["max"] == 10.0
    assert s1["robot_ticks"] == 20 * 51  # t = 0, 0.1, ..., 5.0


@pytest.mark.slow
def test_robots_that_hear_only_their_cells_run_as_if_they_heard_everyone():
    # With --scope cells a robot hears the 3 x 3 cells of 1 m around it, more than the
    # reach of its safety rows (about 0.85 m): every row it would build with every
    # robot's state it builds with its cells' states, so the run is the same.
    sc = load_scenario(PAPER20).with_overrides(duration_s=8.0)
    cells = run_twin(sc, stop_when_converged=False, scope="cells")
    everyone = run_twin(sc, stop_when_converged=False, scope="all")
    assert _poses_hash(cells) == _poses_hash(everyone)
    keep = ("converged", "final_error", "min_separation_m", "min_separation_true_m", "qp",
            "robot_ticks", "collisions")
    assert {k: cells.summary[k] for k in keep} == {k: everyone.summary[k] for k in keep}


@pytest.mark.slow
def test_a_hundred_robots_stay_apart():
    sc = load_scenario(PAPER20).with_overrides(robots=100, duration_s=6.0)
    s = run_twin(sc, stop_when_converged=False).summary
    assert s["robots"] == 100
    assert s["collisions"] == 0 and s["collisions_true"] == 0
    assert s["min_separation_true_m"] >= 2 * sc.robot.rho
    assert s["qp"]["fallback"] == 0


def test_sink_sees_every_published_message():
    sc = load_scenario(PAPER4).with_overrides(duration_s=3.0)
    seen: dict[str, int] = {}
    states: set[tuple[int, int]] = set()

    def sink(key: str, msg: dict, recv_ns: int) -> None:
        kind = kind_of_key(key)
        seen[kind] = seen.get(kind, 0) + 1
        if kind == "robot_state":
            states.add((msg["id"], msg["seq"]))

    s = run_twin(sc, sink=sink, stop_when_converged=False).summary
    assert len(states) == s["robot_ticks"]
    assert seen["abstract"] >= 3.0 * sc.observer_rate_hz
    assert seen["goal"] >= 1


def test_robots_hear_no_tokens_at_start_with_cells_and_ask_about_silent_ones(monkeypatch):
    """Liveliness scoped as the states are: with cells a robot watches no token (N = 60:
    none of the 3,540 deliveries that watching every robot's token makes at start); it
    asks about the neighbours it holds that fall silent, and only those (a drop)."""
    from swarm.mission.faults import parse_fault_args
    from swarm.nodes.robot import RobotNode

    heard: list[tuple[int, str, bool]] = []
    orig = RobotNode.on_alive

    def counting(self, role, ident, up, now_ns):
        heard.append((self.cfg.rid, ident, up))
        return orig(self, role, ident, up, now_ns)

    monkeypatch.setattr(RobotNode, "on_alive", counting)
    base = load_scenario(EXAMPLES_DIR / "paper-20-robots.toml").with_overrides(
        robots=60, duration_s=3.0, seed=2)
    run_twin(base, stop_when_converged=False)
    assert heard == []
    run_twin(base, stop_when_converged=False, scope="all")
    assert len(heard) == 60 * 59 and all(up for _, _, up in heard)

    heard.clear()
    plan = parse_fault_args(60, 2, drops=["7@1"])
    s = run_twin(base.with_overrides(duration_s=4.0), faults=plan,
                 stop_when_converged=False).summary
    assert s["dropped"] == [7]
    asked = {ident for _, ident, _ in heard}
    assert asked == {"7"}  # only the silent one, by its neighbours
    assert not any(up for _, _, up in heard)  # its token is gone
    assert 1 <= len({rid for rid, _, _ in heard}) < 59  # its neighbours, not everyone
