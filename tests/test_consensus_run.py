"""Consensus mode in the lockstep twin (docs/consensus.md): robots that steer by their own
estimates reach the goal with no collision, with the observer dead, with robots dropped,
with latency and loss, through a split and a merge; the supervisor reads the robots'
estimates; the brief carries the estimator tail."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm.core.abstraction import abstract_error, abstract_state
from swarm.mission.faults import parse_fault_args
from swarm.mission.scenario import ScenarioError, load_scenario, parse_scenario
from swarm.nodes.base import Put
from swarm.nodes.from_scenario import robot_configs
from swarm.nodes.robot import RobotNode
from swarm.nodes.supervisor import group_of_estimates
from swarm.sim.twin import run_twin
from swarm.wire import WireError, brief_of, encode_brief, keys, kind_of_key, unpack_brief


def _consensus(name: str, **over):
    return load_scenario(name).with_overrides(estimator="consensus", **over)


def _run(sc, **faults):
    plan = parse_fault_args(sc.robots, sc.seed, **faults) if faults else None
    states: list[dict] = []

    def sink(key, msg, _recv):
        if kind_of_key(key) == "robot_state":
            states.append(msg)

    res = run_twin(sc, sink=sink, faults=plan)
    return res.summary, states


def _ok(s: dict) -> None:
    assert s["converged"], s["final_error"]
    assert s["collisions"] == 0 and s.get("collisions_true", 0) == 0


def test_robots_steer_by_their_own_estimates():
    sc = _consensus("paper-4-robots")
    robot = RobotNode(robot_configs(sc)[0])
    subs = [s.key_expr for s in robot.subscriptions()]
    assert keys.abstracts("swarm") not in subs
    assert not any("abstract" in k or k.endswith("group/**") for k in subs)
    s, states = _run(sc)
    _ok(s)
    e = s["estimate_error"]
    assert e is not None and e["samples"] > 100
    assert all(v <= 0.05 for v in e["at_5s"].values()), e["at_5s"]
    # every robot's state carries its estimate, and no robot stopped on the watchdog
    assert all("est" in m for m in states)
    assert s["qp"]["watchdog_stops"] == 0
    assert {m["mode"] for m in states} <= {"run", "detour", "warmup", "fallback", "no-group"}


def test_the_observer_dead_for_good_changes_nothing():
    obs = load_scenario("paper-4-robots")
    s_obs, _ = _run(obs, kill_observer=["3"])
    assert not s_obs["converged"] and s_obs["qp"]["watchdog_stops"] > 0  # the old way
    s, _ = _run(_consensus("paper-4-robots"), kill_observer=["3"])
    _ok(s)
    assert s["qp"]["watchdog_stops"] == 0


def test_dropped_robots_leave_the_count_and_the_average():
    sc = _consensus("paper-20-robots")
    s, states = _run(sc, drops=["random:5@6"])
    _ok(s)
    dead = set(s["dropped"])
    assert len(dead) == 5
    end = max(m["t_ns"] for m in states)
    late = [m for m in states if m["t_ns"] > end - 1e9 and m["id"] not in dead]
    assert late and all(m["est"]["n"] == 15 for m in late)
    assert all(not set(m["est"]["heard"]) & dead for m in late)


def test_latency_and_loss_slow_the_estimate_but_break_nothing():
    s, _ = _run(_consensus("paper-20-robots"), latency="50:20", loss="0.05")
    _ok(s)
    assert s["messages_lost"] > 0


@pytest.mark.parametrize("name", ["split-auction", "paper-merge-7"])
def test_splits_and_merges(name):
    s, states = _run(_consensus(name))
    _ok(s)
    assert s["merges"] == 1 and s["splits"] == (1 if name == "split-auction" else 0)
    # the estimates match the true moments of each robot's group: at the end, and for
    # the subgroups of a split, in the second before the merge
    end = max(m["t_ns"] for m in states)
    _check_groups(states, end)
    if name == "split-auction":
        merged = max(m["group"] for m in states)
        t_merge = min(m["t_ns"] for m in states if m["group"] == merged)
        before = [m for m in states if m["t_ns"] < t_merge]
        _check_groups(before, t_merge, expect_groups=2)


def _check_groups(states: list[dict], end: int, expect_groups: int = 1) -> None:
    last: dict[int, dict] = {}
    for m in states:
        last[m["id"]] = m
    by_group: dict[int, list[dict]] = {}
    for m in last.values():
        by_group.setdefault(m["group"], []).append(m)
    assert len(by_group) == expect_groups
    for members in by_group.values():
        q = np.array([m["p"] for m in members])
        true = abstract_state(q)
        assert all(m["t_ns"] > end - 1e9 for m in members)
        err = np.array([np.abs(abstract_error(true, np.asarray(m["est"]["x"])))
                        for m in members])
        assert np.median(err[:, :2]) < 0.03 and err[:, :2].max() < 0.1, err
        assert np.median(err[:, 3:]) < 0.05 and err[:, 3:].max() < 0.15, err


def test_the_supervisor_reads_the_median_estimate_mod_pi():
    xs = [np.array([1.0, 2.0, math.pi / 2 - 0.01, 1.0, 0.5]),
          np.array([1.2, 2.0, -math.pi / 2 + 0.02, 1.1, 0.4]),
          np.array([0.9, 2.1, math.pi / 2 - 0.03, 0.9, 0.6])]
    x = group_of_estimates(xs)
    assert x[0] == pytest.approx(1.0) and x[3] == pytest.approx(1.0)
    # the angles straddle +-pi/2: their median is near pi/2, not near 0
    assert abs(abs(x[2]) - math.pi / 2) < 0.02


def test_the_estimator_tail_round_trips_and_hostile_tails_are_refused():
    est = {"z": [1.0, 2.0, 3.0, 4.0, 5.0, 0.3, -0.1, 0.2], "eta": [0.1] * 8, "degree": 3,
           "n": 4,
           "heard": [0, 2, 7], "beats": [10, 11, 12], "x": [1.0, 2.0, 0.0, 1.0, 0.5]}
    msg = {"id": 2, "group": 0, "t_ns": 123, "p": [1.0, 2.0], "u": [0.1, 0.0], "est": est}
    f = brief_of(msg)
    data = encode_brief(*f[:3], f[3:5], f[5:7], f[7])
    got = unpack_brief(data, "swarm/robot/2/state")
    assert got[:7] == f[:7]
    z, eta, degree, ids, beats = got[7]
    assert list(z) == est["z"] and list(eta) == est["eta"]
    assert degree == 3 and list(ids) == [0, 2, 7]
    assert list(beats) == [10, 11, 12]
    with pytest.raises(WireError):
        unpack_brief(data[:-3])  # a tail cut short
    bad = bytearray(data)
    bad[49:57] = np.array([math.nan]).tobytes()
    with pytest.raises(WireError):
        unpack_brief(bytes(bad))


def test_estimator_options():
    base = {"goals": [{"x": [1.0, 1.0, 0.0, 1.0, 0.5]}]}
    sc = parse_scenario({**base, "estimator": {"mode": "consensus", "rate_hz": 0}})
    assert sc.estimator == "consensus" and sc.estimator_params.k_p == 11.0
    with pytest.raises(ScenarioError, match="unstable"):
        parse_scenario({**base, "estimator": {"k_i": 40}})
    with pytest.raises(ScenarioError, match="estimator.mode"):
        parse_scenario({**base, "estimator": {"mode": "oracle"}})
    with pytest.raises(ScenarioError, match="estimator"):
        parse_scenario({**base, "estimator": {"modes": "consensus"}})


def test_estimates_in_cells_of_their_own():
    """``[estimator] cell_m`` (docs/consensus.md section 8): a robot publishes its
    estimates in the estimator's own cells and hears them from the 3 x 3 of those around
    it, while its states stay in the 1 m cells; a robot heard there but outside its 1 m
    cells counts in the estimate and not in the safety rows."""
    sc = _consensus("trajectory-circle")
    assert sc.estimator_params.cell_m == 3.0 and sc.estimator_params.moving_frame
    cfg = robot_configs(sc)[0]
    r = RobotNode(cfg, start_ns=0)
    subs = {s.key_expr for s in r.subscriptions()}
    q = r.own_p
    a0 = (math.floor(q[0] / 3.0), math.floor(q[1] / 3.0))
    assert {keys.area_estimates("swarm", (a0[0] + i, a0[1] + j)) for i in (-1, 0, 1)
            for j in (-1, 0, 1)} <= subs
    assert not any(k.startswith("swarm/robot/*/*/cell/") for k in subs)  # states only
    assert any(k.startswith("swarm/robot/*/state/cell/") for k in subs)
    puts = []
    t = 0
    while not any(p.kind == "estimate" for p in puts):
        t = r.next_step_ns()
        puts = [o for o in r.step(t, lambda t=t: t) if isinstance(o, Put)]
        assert t < 10**9
    [est] = [p for p in puts if p.kind == "estimate"]
    assert "/estimate/area/" in est.key and kind_of_key(est.key) == "estimate"
    # a robot 2.2 m away: outside the 1 m cells, inside the estimator's
    tail = (tuple(r.est.z), tuple(r.est.eta), 1, (7,), (3,))
    far = (q[0] + 2.2, q[1])
    r.on_brief((7, 0, t, far[0], far[1], 0.0, 0.0, tail), t)
    assert 7 in r.est.inbox and 7 not in r.table
    # and without cells of its own the same message is forgotten
    plain = RobotNode(robot_configs(_consensus("paper-20-robots"))[0], start_ns=0)
    plain.on_brief((7, 0, t, plain.own_p[0] + 2.2, plain.own_p[1], 0.0, 0.0, tail), t)
    assert 7 not in plain.est.inbox
