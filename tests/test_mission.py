"""The mission features in process: goal sequencing, split and merge logic, the scenario
tables that describe them, and twin runs through walls, gaps and merges
(docs/architecture.md, "Splits and merges"; swarm/mission, swarm/sim, ``swarm plan``)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import subprocess
import tomllib

import numpy as np
import pytest
from helpers_proc import ROOT, swarm_cmd
from scipy.optimize import linear_sum_assignment

from swarm.core.abstraction import abstract_error, abstract_state
from swarm.core.drive import reference_point
from swarm.launch.cli import main
from swarm.mission.auction import half_capacities, slot_groups, split_benefit, stochastic_choice
from swarm.mission.groups import (
    GoalSequencer,
    Mission,
    SplitRequest,
    planned_goals,
    split_potential,
)
from swarm.mission.planning import ellipse_clear
from swarm.mission.scenario import (
    EXAMPLES_DIR,
    Goal,
    ScenarioError,
    initial_poses,
    load_scenario,
    parse_scenario,
)
from swarm.sim.twin import run_twin
from swarm.wire import kind_of_key

CORRIDOR = EXAMPLES_DIR / "paper-corridor-7.toml"
MERGE = EXAMPLES_DIR / "paper-merge-7.toml"
SPLIT = EXAMPLES_DIR / "split-auction.toml"
PLAN_OBSTACLES = EXAMPLES_DIR / "plan-obstacles.toml"
PLAN_CORRIDOR = EXAMPLES_DIR / "plan-corridor-7.toml"
PAPER4 = EXAMPLES_DIR / "paper-4-robots.toml"

TOL = (0.05, 0.05, 0.05)


def _doc(path) -> dict:
    return tomllib.loads(path.read_text())


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert msg and "\n" not in msg, msg
    return msg


def _goals_of(groups_goals) -> list[tuple[float, ...]]:
    return [g.x for g in groups_goals]


def _start_state(sc) -> np.ndarray:
    """The first group's abstract state at the start, as the twin and supervisor see it."""
    poses = initial_poses(sc, np.random.default_rng(sc.seed))
    return abstract_state(reference_point(poses, sc.robot.offset_m))


# --------------------------------------------------------------------------- sequencer


G0 = (0.0, 0.0, 0.3, 1.0, 0.4)
G1 = (2.0, 1.0, 0.3, 1.0, 0.4)


def _off(x, d: float) -> np.ndarray:
    """x moved by d in mu1 (a position error of d)."""
    y = np.array(x, dtype=float)
    y[0] += d
    return y


def test_sequencer_advances_within_the_waypoint_tolerance_and_stops_on_the_final_goal():
    seq = GoalSequencer((Goal(G0), Goal(G1)), TOL, waypoint_scale=3.0)
    assert seq.index == 0 and not seq.final
    np.testing.assert_array_equal(seq.current, G0)
    assert not seq.update(0.0, None)  # no abstract state yet
    assert not seq.update(0.1, _off(G0, 0.2))  # outside 3 x 0.05
    assert seq.index == 0
    # 0.1 m off: within the waypoint tolerance (0.15) of an intermediate goal
    assert seq.update(0.2, _off(G0, 0.1))
    assert seq.index == 1 and seq.final
    np.testing.assert_array_equal(seq.current, G1)
    # the last goal uses the final tolerance
    assert not seq.reached(_off(G1, 0.1))
    assert seq.reached(_off(G1, 0.04))
    assert not seq.update(0.3, _off(G1, 0.04))  # nothing after the last goal
    assert seq.index == 1


def test_sequencer_with_waypoint_scale_one_needs_the_final_tolerance_everywhere():
    seq = GoalSequencer((Goal(G0), Goal(G1)), TOL, waypoint_scale=1.0)
    assert not seq.update(0.0, _off(G0, 0.1))
    assert seq.update(0.0, _off(G0, 0.04))


def test_sequencer_switches_on_after_s_without_reaching():
    seq = GoalSequencer((Goal(G0), Goal(G1, after_s=5.0)), TOL)
    far = _off(G0, 3.0)
    assert not seq.update(4.99, far)
    assert seq.index == 0
    assert seq.update(5.0, far)
    assert seq.index == 1


def test_sequencer_needs_a_goal():
    with pytest.raises(ValueError):
        GoalSequencer((), TOL)


# --------------------------------------------------------------------------- split and merge


def _split_sc(count: int = 8, v_max: float | None = 4.0, merge: bool = True, **split):
    doc = _doc(SPLIT)
    doc["robots"]["count"] = count
    if v_max is None:
        doc["split"].pop("v_max")
    else:
        doc["split"]["v_max"] = v_max
    doc["split"].update(split)
    if not merge:
        doc.pop("merge")
    return parse_scenario(doc, str(SPLIT))


def _thin_potential(sc) -> float:
    return split_potential(np.array(sc.goals[-1].x), sc.robots, sc.robot.epsilon)


@pytest.mark.parametrize("count", [7, 8])
@pytest.mark.parametrize("above", [True, False])
def test_split_request_appears_exactly_when_v_of_the_active_goal_exceeds_v_max(count, above):
    sc0 = _split_sc(count)
    wide, thin = (np.array(g.x) for g in sc0.goals)
    v_thin = _thin_potential(sc0)
    v_max = v_thin - 0.01 if above else v_thin + 0.01
    sc = _split_sc(count, v_max)
    assert split_potential(wide, count, sc.robot.epsilon) < v_max  # the wide goal is cheap
    mission = Mission(sc)
    changed, members, request = mission.update(0.0, {})
    assert (changed, members, request) == ([], [], None)
    # the group reaches the wide goal; the thin line becomes the active goal
    changed, members, request = mission.update(0.5, {0: wide})
    assert changed == [0] and members == []
    np.testing.assert_array_equal(mission.groups[0].seq.current, thin)
    if not above:
        assert request is None
        for t in (1.0, 2.0):
            assert mission.update(t, {0: thin})[2] is None
        assert not mission.split_done and len(mission.active) == 1
        return
    assert isinstance(request, SplitRequest)
    assert request.gid == 0 and request.members == tuple(range(count))
    assert int(request.capacities.sum()) == count
    assert request.capacities.max() - request.capacities.min() <= 1
    np.testing.assert_array_equal(request.centres,
                                  [gl[0].x[:2] for gl in sc.split.goals])
    assert request.rule == "auction" and request.eps == sc.split.eps
    # one request per split: none while the shell runs the auction
    assert mission.split_pending
    assert mission.update(1.0, {0: thin})[2] is None


def test_split_at_s_without_v_max():
    sc = _split_sc(v_max=None, at_s=3.0)
    mission = Mission(sc)
    wide, thin = (np.array(g.x) for g in sc.goals)
    assert mission.update(2.9, {0: wide})[2] is None
    request = mission.update(3.0, {0: thin})[2]
    assert request is not None and request.gid == 0


def _split_now(mission: Mission) -> SplitRequest:
    wide, thin = (np.array(g.x) for g in mission.sc.goals)
    request = mission.update(0.0, {0: wide})[2]
    assert request is not None
    return request


def test_apply_split_retires_the_group_and_creates_two_with_their_goals():
    sc = _split_sc()
    mission = Mission(sc)
    request = _split_now(mission)
    assert not mission.is_final(0)
    changes = mission.apply_split(request, [[6, 4, 2, 0], [7, 5, 3, 1]])
    assert changes == [(0, ()), (1, (0, 2, 4, 6)), (2, (1, 3, 5, 7))]
    assert mission.groups[0].retired
    assert [g.gid for g in mission.active] == [1, 2]
    for k, gid in enumerate((1, 2)):
        assert mission.groups[gid].seq.goals == sc.split.goals[k]
        assert mission.groups[gid].seq.index == 0
    assert mission.group_of() == {r: 1 + r % 2 for r in range(8)}
    assert (mission.splits, mission.split_done, mission.split_pending) == (1, True, False)
    # no second split, even though V of the subgroups' goals is checked no more
    assert mission.update(1.0, {})[2] is None


def _walk(mission: Mission, gid: int, t: float) -> None:
    """Feed a group its own goals until it holds its last one."""
    seq = mission.groups[gid].seq
    while not seq.final:
        mission.update(t, {gid: seq.current})


def test_merge_after_goals_creates_one_group_with_the_union():
    sc = _split_sc()  # [split] and [merge] timing: waypoints, the default
    assert (sc.split_timing, sc.merge_timing) == ("waypoints", "waypoints")
    mission = Mission(sc)
    mission.apply_split(_split_now(mission), [[0, 1, 2, 3], [4, 5, 6, 7]])
    # subgroup 1 at its last goal, subgroup 2 not yet: no merge
    seq1, seq2 = mission.groups[1].seq, mission.groups[2].seq
    for _ in range(len(seq1.goals)):
        _, members, _ = mission.update(1.0, {1: seq1.current, 2: _off(seq2.current, 2.0)})
        assert members == []
    assert seq1.final and not seq2.final
    assert not mission.is_final(1)  # a merge is still to come
    _walk(mission, 2, 3.0)
    assert mission.merges == 0
    changed, members, request = mission.update(4.0, {1: seq1.current, 2: seq2.current})
    assert request is None
    assert members == [(1, ()), (2, ()), (3, tuple(range(8)))]
    assert 3 in changed
    assert [g.gid for g in mission.active] == [3]
    assert mission.groups[3].seq.goals == sc.merge.goals
    assert (mission.merges, mission.merge_done) == (1, True)
    assert mission.is_final(3)
    # merged once
    assert mission.update(5.0, {3: mission.groups[3].seq.current})[1] == []


def test_timed_split_gives_each_subgroup_its_own_trajectory_and_merges_at_their_ends():
    sc = dataclasses.replace(_split_sc(), split_timing="min-time", merge_timing="min-time")
    mission = Mission(sc)
    mission.apply_split(_split_now(mission), [[0, 1, 2, 3], [4, 5, 6, 7]])
    refs = {gid: mission.groups[gid].timed for gid in (1, 2)}
    assert all(r is not None and not r.ready for r in refs.values())
    starts = {1: np.array([-1.0, 0.5, 0.0, 1.0, 0.5]), 2: np.array([1.0, -0.5, 0.0, 1.0, 0.5])}
    changed, _, _ = mission.update(1.0, starts)
    assert sorted(changed) == [1, 2]  # made from each subgroup's own state
    for gid, ref in refs.items():
        np.testing.assert_allclose(ref.at(1.0)[0], starts[gid], atol=1e-9)
        np.testing.assert_allclose(ref.traj.x[-1], sc.split.goals[gid - 1][-1].x, atol=1e-9)
        assert ref.t0_s == 1.0 and not ref.final
    # an end that is not reached merges nothing; both ends reached merge once
    ends = {gid: 1.0 + r.traj.end for gid, r in refs.items()}
    t_end = max(ends.values()) + 0.1
    xs = {gid: r.at(t_end)[0] for gid, r in refs.items()}
    assert mission.update(t_end, {1: xs[1], 2: _off(xs[2], 2.0)})[1] == []
    members = mission.update(t_end + 0.1, xs)[1]
    assert members == [(1, ()), (2, ()), (3, tuple(range(8)))]
    assert mission.groups[3].timed is not None


def test_merge_at_s_of_the_paper_merge_example():
    sc = load_scenario(MERGE)
    mission = Mission(sc)
    assert [g.members for g in mission.active] == [(0, 1, 2, 3), (4, 5, 6)]
    xs = {g.gid: g.seq.current for g in mission.active}
    # each group holds its own (single, hence last) goal, but the merge is to come
    assert all(g.seq.final and g.seq.reached(xs[g.gid]) for g in mission.active)
    assert not mission.is_final(0) and not mission.is_final(1)
    assert mission.update(7.9, xs)[1] == []
    changed, members, request = mission.update(8.0, xs)
    assert members == [(0, ()), (1, ()), (2, tuple(range(7)))]
    assert changed == [2] and request is None
    assert mission.groups[2].seq.goals == sc.merge.goals
    assert mission.is_final(2)


def test_is_final_without_merge_once_split():
    sc = _split_sc(merge=False)
    mission = Mission(sc)
    assert not mission.is_final(0)  # the split is to come
    mission.apply_split(_split_now(mission), [[0, 1, 2, 3], [4, 5, 6, 7]])
    assert not mission.is_final(1)  # first of its goals
    _walk(mission, 1, 1.0)
    assert mission.is_final(1)


def test_planned_goals_replace_the_first_group_goals():
    sc = load_scenario(PLAN_CORRIDOR)
    goals, res = planned_goals(sc, _start_state(sc))
    assert res.found and len(goals) == len(res.waypoints) - 1
    mission = Mission(sc, goals)
    assert mission.groups[0].seq.goals == goals
    assert goals[-1].x == pytest.approx(sc.plan.goal)


# --------------------------------------------------------------------------- scenarios


def test_groups_obstacles_split_and_merge_parse():
    sc = load_scenario(MERGE)
    assert sc.robots == 7
    assert [g.robots for g in sc.groups] == [(0, 1, 2, 3), (4, 5, 6)]
    assert sc.groups[0].start_region == (-4.5, -1.0, -2.5, 1.0)
    assert _goals_of(sc.groups[1].goals) == [pytest.approx((3.5, 0.0, 0.5, 0.3, 0.15))]
    assert sc.merge.at_s == 8.0 and not sc.merge.after_goals
    assert _goals_of(sc.merge.goals) == [pytest.approx((0.0, 0.5, 0.0, 1.0, 0.5))]
    np.testing.assert_allclose(sc.final_goal, (0.0, 0.5, 0.0, 1.0, 0.5))

    sc = load_scenario(SPLIT)
    assert sc.robots == 8 and not sc.groups and len(sc.goals) == 2
    assert len(sc.obstacles) == 3 and all(o.shape == (4, 2) for o in sc.obstacles)
    sp = sc.split
    assert (sp.rule, sp.v_max, sp.at_s, sp.eps, sp.round_timeout_s) == (
        "auction", 4.0, None, 0.01, 0.25)
    assert [len(g) for g in sp.goals] == [3, 3]
    assert sp.goals[0][0].x[:2] == (-2.0, -2.0) and sp.goals[1][0].x[:2] == (2.0, -2.0)
    assert sc.merge.after_goals and sc.merge.at_s is None


def test_plan_tables_parse():
    sc = load_scenario(PLAN_OBSTACLES)
    assert [len(o) for o in sc.obstacles] == [4, 4, 3, 5, 6, 4]
    p = sc.plan
    assert p.start == (2.0, 15.0, 0.0, 1.0, 1.0) and p.goal == (27.0, 15.0, 0.0, 1.0, 1.0)
    assert (p.mu1, p.mu2, p.step, p.n_theta) == ((0.0, 29.0), (0.0, 29.0), 1.0, 8)
    assert p.s1 == (0.25, 0.5, 1.0, 2.0, 4.0, 8.0) and p.s2 == p.s1  # s2 defaults to s1
    assert (p.alpha, p.beta, p.gamma, p.r0, p.k_sigma) == (1.0, 1.0, 2.0, 1.0, 1.0)
    assert p.potential == "reference" and p.bounds == (-0.5, -0.5, 29.5, 29.5)
    assert [g.x for g in sc.goals] == [p.goal]

    sc = load_scenario(PLAN_CORRIDOR)
    assert sc.plan.start is None and sc.plan.r0 is None
    assert sc.waypoint_scale == 3.0


def _drop(table: str, key: str):
    def f(doc):
        doc[table].pop(key)
    return f


def _set(table: str, key: str, value):
    def f(doc):
        doc[table][key] = value
    return f


def _obstacle_with_two_vertices(doc):
    doc["obstacles"][0]["vertices"] = [[0.0, 0.0], [1.0, 0.0]]


def _group_without_region(doc):
    doc["groups"][1].pop("start_region")


def _group_without_goals(doc):
    doc["groups"][0].pop("goals")


def _merge_without_trigger(doc):
    doc["merge"].pop("at_s")


BAD = [
    (SPLIT, _drop("split", "v_max"), "v_max"),
    (SPLIT, _set("split", "goals", [[[-2.0, -2.0, 1.5708, 0.6, 0.05]]]), "two goal lists"),
    (SPLIT, _set("split", "goals", [[[0.0, 0.0, 0.0, 1.0, 1.0]]] * 3), "two goal lists"),
    (SPLIT, _set("split", "goals", "left and right"), "'goals' in [split]"),
    # two single goals instead of two lists of goals
    (SPLIT, _set("split", "goals", [[-2.0, -2.0, 1.5708, 0.6, 0.05],
                                    [2.0, -2.0, 1.5708, 0.6, 0.05]]), "split.goals[0]"),
    (SPLIT, _set("split", "rule", "lottery"), "split.rule"),
    (SPLIT, _set("split", "eps", 0.0), "split.eps"),
    (SPLIT, _set("split", "when", 3.0), "unknown key 'when' in [split]"),
    (SPLIT, _obstacle_with_two_vertices, "at least 3"),
    (MERGE, _group_without_region, "groups[1].start_region"),
    (MERGE, _group_without_goals, "groups[0]"),
    (MERGE, _set("robots", "count", 8), "robots.count"),
    (MERGE, _merge_without_trigger, "[merge] needs"),
    (PLAN_CORRIDOR, _set("plan", "radius", 1.0), "unknown key 'radius' in [plan]"),
    (PLAN_CORRIDOR, _set("plan", "potential", "quadratic"), "plan.potential"),
    (PLAN_CORRIDOR, _set("plan", "gamma", 1.0), "plan.gamma"),
]


@pytest.mark.parametrize(("path", "mutate", "needle"), BAD,
                         ids=[f"{p.stem}-{n}" for p, _, n in BAD])
def test_bad_mission_tables_are_refused_in_one_line(path, mutate, needle):
    doc = copy.deepcopy(_doc(path))
    mutate(doc)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(doc, str(path))
    assert needle in _one_line(exc)


@pytest.mark.parametrize("path", [MERGE, SPLIT, PLAN_CORRIDOR])
def test_goal_override_is_refused_when_the_goals_come_from_the_mission(path):
    sc = load_scenario(path)
    with pytest.raises(ScenarioError) as exc:
        sc.with_overrides(goal=(1.0, 1.0, 0.0, 0.5, 0.5))
    assert _one_line(exc).startswith("--goal")


def test_robot_count_override_is_refused_on_a_grouped_scenario():
    sc = load_scenario(MERGE)
    with pytest.raises(ScenarioError) as exc:
        sc.with_overrides(robots=9)
    assert _one_line(exc).startswith("--robots")
    assert sc.with_overrides(robots=7).robots == 7


# --------------------------------------------------------------------------- twin runs


class _Sink:
    """Collects the twin's messages in publication order."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, dict]] = []

    def __call__(self, key: str, msg: dict, recv_ns: int) -> None:
        self.messages.append((key, msg))

    def of(self, kind: str) -> list[tuple[int, dict]]:
        """(position in the stream, message) of one kind ("state" for robot states)."""
        want = "robot_state" if kind == "state" else kind
        return [(k, m) for k, (key, m) in enumerate(self.messages) if kind_of_key(key) == want]

    def events(self, kind: str) -> list[tuple[int, dict]]:
        return [(k, m) for k, (key, m) in enumerate(self.messages)
                if key.endswith(f"/event/{kind}")]


def _run(sc):
    sink = _Sink()
    return run_twin(sc, sink=sink).summary, sink


def _safe(s: dict) -> None:
    assert s["collisions"] == 0 and s["collisions_true"] == 0, s["collision_pairs"]
    assert s["wall_contacts"] == 0
    assert s["min_wall_clearance_m"] is None or s["min_wall_clearance_m"] >= 0.0


def _subgroups(sc, sink: _Sink) -> list[tuple[int, list[int]]]:
    """(group id, members) of the split's subgroups, in the order of sc.split.goals: each
    is found by its first goal message, whose x is that subgroup's first split goal."""
    goals = [m for _, m in sink.of("goal")]
    members = {m["group"]: m["members"] for _, m in sink.of("members") if m["members"]}
    out = []
    for gl in sc.split.goals:
        gid = next(m["group"] for m in goals if np.allclose(m["x"], gl[0].x))
        out.append((gid, members[gid]))
    return out


@pytest.fixture(scope="module")
def split_run():
    sc = load_scenario(SPLIT)
    s, sink = _run(sc)
    return sc, s, sink


@pytest.mark.slow
def test_twin_corridor_passes_without_touching_the_walls():
    sc = load_scenario(CORRIDOR)
    s, _ = _run(sc)
    assert s["converged"], s
    _safe(s)
    assert s["min_wall_clearance_m"] is not None  # the walls were measured


@pytest.mark.slow
def test_twin_merge_ends_with_one_group_of_all_robots():
    sc = load_scenario(MERGE)
    s, sink = _run(sc)
    assert s["converged"], s
    assert s["merges"] == 1 and s["splits"] == 0
    _safe(s)
    assert [{k: g[k] for k in ("n", "final", "converged")} for g in s["groups"].values()] \
        == [{"n": 7, "final": True, "converged": True}]
    last = [m for _, m in sink.of("members") if m["members"]][-1]
    assert last["members"] == list(range(7))
    assert str(last["group"]) in s["groups"]
    assert len(sink.events("merge")) == 1


@pytest.mark.slow
def test_twin_split_by_auction_then_merge(split_run):
    sc, s, sink = split_run
    assert s["converged"], s
    assert s["splits"] == 1 and s["merges"] == 1
    assert s["auction"]["rule"] == "auction" and s["auction"]["rounds"] >= 1
    assert s["auction"]["messages"] >= sc.robots
    _safe(s)
    (ga, a), (gb, b) = _subgroups(sc, sink)
    assert sorted(a + b) == list(range(sc.robots))
    assert sorted((len(a), len(b)), reverse=True) == list(half_capacities(sc.robots))
    assert [{k: g[k] for k in ("n", "final", "converged")} for g in s["groups"].values()] \
        == [{"n": 8, "final": True, "converged": True}]


@pytest.mark.slow
def test_twin_split_assignment_is_optimal_for_the_positions_at_the_split(split_run):
    sc, s, sink = split_run
    [(at, ev)] = sink.events("split")
    last_p = {}
    for k, m in sink.of("state"):
        if k < at:
            last_p[m["id"]] = m["p"]
    q = np.array([last_p[r] for r in range(sc.robots)])
    centres = np.array([gl[0].x[:2] for gl in sc.split.goals])
    benefit = split_benefit(q, centres)
    (_, a), (_, b) = _subgroups(sc, sink)
    got = benefit[a, 0].sum() + benefit[b, 1].sum()
    slots = slot_groups(half_capacities(sc.robots))
    rows, cols = linear_sum_assignment(benefit[:, slots], maximize=True)
    best = benefit[rows, slots[cols]].sum()
    assert got >= best - sc.robots * sc.split.eps - 1e-9


def _gap_around(sc, x: float) -> tuple[float, float]:
    """The free interval of the wall along y = 0 that contains x."""
    left = max(o[:, 0].max() for o in sc.obstacles if o[:, 0].max() <= x)
    right = min(o[:, 0].min() for o in sc.obstacles if o[:, 0].min() >= x)
    return float(left), float(right)


@pytest.mark.slow
def test_twin_subgroups_pass_their_own_gaps(split_run):
    sc, s, sink = split_run
    track: dict[int, list[tuple[float, float]]] = {}
    for _, m in sink.of("state"):
        track.setdefault(m["id"], []).append(tuple(m["p"]))
    for (_, ids), gl in zip(_subgroups(sc, sink), sc.split.goals, strict=True):
        gap_x = gl[0].x[0]  # each subgroup lines up before its own gap, at this mu1
        lo, hi = _gap_around(sc, gap_x)
        assert lo < gap_x < hi
        for r in ids:
            p = np.array(track[r])
            cross = np.flatnonzero((p[:-1, 1] < 0.0) & (p[1:, 1] >= 0.0))
            assert cross.size >= 1, f"robot {r} never crossed y = 0"
            for c in cross:
                w = p[c, 1] / (p[c, 1] - p[c + 1, 1])
                x = p[c, 0] + w * (p[c + 1, 0] - p[c, 0])
                assert math.copysign(1.0, x) == math.copysign(1.0, gap_x), (r, x)
                assert lo + sc.robot.rho <= x <= hi - sc.robot.rho, (r, x, lo, hi)


def _stochastic(sc):
    return dataclasses.replace(sc, split=dataclasses.replace(sc.split, rule="stochastic"))


@pytest.mark.slow
def test_twin_stochastic_split_is_each_robots_own_draw():
    sc = _stochastic(load_scenario(SPLIT))
    s, sink = _run(sc)
    caps = half_capacities(sc.robots)
    probs = caps / caps.sum()
    draw = {r: stochastic_choice(probs, sc.seed, r) for r in range(sc.robots)}
    for k, (_, ids) in enumerate(_subgroups(sc, sink)):
        assert ids == [r for r in range(sc.robots) if draw[r] == k]
    assert s["splits"] == 1
    assert s["auction"]["rule"] == "stochastic"
    # no rounds: one event tells every robot the odds, and each draws its own subgroup
    assert s["auction"]["rounds"] == 0 and s["auction"]["messages"] == 1
    assert s["converged"] and s["merges"] == 1
    _safe(s)


@pytest.mark.slow
def test_twin_stochastic_split_into_a_tiny_subgroup_still_finishes():
    sc = _stochastic(load_scenario(SPLIT).with_overrides(seed=3))
    caps = half_capacities(sc.robots)
    draw = [stochastic_choice(caps / caps.sum(), sc.seed, r) for r in range(sc.robots)]
    assert min(np.bincount(draw, minlength=2)) < 3  # the case this test is about
    s, sink = _run(sc)
    assert s["splits"] == 1
    _safe(s)
    assert s["converged"], s
    assert [{k: g[k] for k in ("n", "final", "converged")} for g in s["groups"].values()] \
        == [{"n": 8, "final": True, "converged": True}]
    last = [m for _, m in sink.of("goal")][-1]
    np.testing.assert_allclose(last["x"], sc.final_goal)


@pytest.mark.slow
def test_twin_follows_the_planned_corridor_waypoints():
    """With plan.timing = "waypoints": one set point after another."""
    sc = dataclasses.replace(load_scenario(PLAN_CORRIDOR), plan_timing="waypoints")
    goals, _ = planned_goals(sc, _start_state(sc))
    s, sink = _run(sc)
    assert s["converged"], s
    _safe(s)
    msgs = [m for _, m in sink.of("goal") if m["group"] == 0]
    index = [m["index"] for m in msgs]
    assert index[0] == 0 and index[-1] == len(goals) - 1
    assert all(b >= a for a, b in zip(index, index[1:], strict=False))
    assert len(set(index)) > len(goals) // 2  # it flows through the plan, step by step
    for m in msgs:
        np.testing.assert_allclose(m["x"], goals[m["index"]].x)
        assert m["final"] == (m["index"] == len(goals) - 1)


@pytest.mark.slow
def test_twin_follows_the_planned_corridor_as_one_trajectory():
    """With the default min-time timing: one trajectory from the start to the plan's goal,
    clear of the walls, and the goal messages carry x_d(t) up to the final goal."""
    sc = load_scenario(PLAN_CORRIDOR)
    assert sc.plan_timing == "min-time"
    goals, _ = planned_goals(sc, _start_state(sc))
    s, sink = _run(sc)
    assert s["converged"], s
    _safe(s)
    trajs = [m for _, m in sink.of("trajectory") if m["group"] == 0]
    assert trajs and len({m["t0_ns"] for m in trajs}) == 1  # made once, sent again
    knots = np.asarray(trajs[0]["x"]).reshape(-1, 5)
    np.testing.assert_allclose(abstract_error(np.array(goals[-1].x), knots[-1]), 0.0,
                               atol=1e-6)
    msgs = [m for _, m in sink.of("goal") if m["group"] == 0]
    assert msgs[-1]["final"] and not msgs[0]["final"]
    np.testing.assert_allclose(msgs[-1]["x"], goals[-1].x, atol=1e-6)
    assert s["tracking_error"] is not None


@pytest.mark.parametrize("path", [PLAN_CORRIDOR, PLAN_OBSTACLES], ids=lambda p: p.stem)
def test_planned_states_avoid_the_walls(path):
    sc = load_scenario(path)
    _, res = planned_goals(sc, _start_state(sc))
    b = sc.plan.bounds
    bounds = None if b is None else (b[0], b[2], b[1], b[3])  # file: xmin, ymin, xmax, ymax
    assert res.found and len(res.waypoints) >= 3
    obstacles = list(sc.obstacles)
    for w in res.waypoints:
        assert ellipse_clear(w, obstacles, sc.plan.k_sigma, sc.robot.rho, bounds), w
    if path == PLAN_CORRIDOR:
        # the 1.6 m corridor is too narrow for the resting shape: the plan must thin the
        # group across it (k sqrt(s2) + rho below the half width 0.8 m)
        inside = np.abs(res.waypoints[:, 0]) < 2.0
        assert inside.any()
        assert np.all(np.sqrt(res.waypoints[inside, 4]) + sc.robot.rho < 0.8)


# --------------------------------------------------------------------------- swarm plan


def test_swarm_plan_r0_changes_the_plan(tmp_path, capsys):
    a, b = tmp_path / "r0-1.json", tmp_path / "r0-5.json"
    assert main(["plan", str(PLAN_OBSTACLES), "--json", str(a)]) == 0
    assert main(["plan", str(PLAN_OBSTACLES), "--json", str(b), "--r0", "5"]) == 0
    capsys.readouterr()
    pa, pb = json.loads(a.read_text()), json.loads(b.read_text())
    assert pa["found"] and pb["found"]
    assert (pa["r0"], pb["r0"]) == (1.0, 5.0)
    wa, wb = np.array(pa["waypoints"]), np.array(pb["waypoints"])
    assert wa.shape[1] == wb.shape[1] == 5
    assert wa.shape != wb.shape or not np.allclose(wa, wb)
    for w in (wa, wb):
        np.testing.assert_allclose(w[0], (2.0, 15.0, 0.0, 1.0, 1.0))
        np.testing.assert_allclose(w[-1], (27.0, 15.0, 0.0, 1.0, 1.0))


def test_swarm_plan_without_a_plan_table_is_a_usage_error(capsys):
    assert main(["plan", str(PAPER4)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "[plan]" in err, err


def test_swarm_plan_usage_error_as_a_module():
    # under `python -m swarm.launch.cli` the CLI module is __main__: the UsageError of
    # launch/commands.py must still be reported in one line with exit status 2
    proc = subprocess.run(swarm_cmd("plan", str(PAPER4)), capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
