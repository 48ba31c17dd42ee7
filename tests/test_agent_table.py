"""The robot node's neighbour table and its cell scoping (swarm/nodes/table.py, robot.py)."""

from __future__ import annotations

import numpy as np

from swarm.nodes.robot import block_of, cell_of
from swarm.nodes.table import NeighbourTable

S = 1_000_000_000  # one second in ns


def _snap(t: NeighbourTable, now_ns: int):
    """The table's snapshot with numpy arrays for its fields (the tick reads lists)."""
    nb = t.snapshot(now_ns)
    return type(nb)(*(np.asarray(f) for f in (nb.ids, nb.positions, nb.velocities,
                                                 nb.ages, nb.static)))


def test_snapshot_holds_the_newest_state_of_each_other_robot():
    t = NeighbourTable(own_id=0)
    t.update(0, [9.0, 9.0], [0.0, 0.0], 5 * S)  # its own state: ignored
    t.update(1, [1.0, 2.0], [0.1, 0.0], 1 * S)
    t.update(2, [3.0, 4.0], [0.0, 0.2], 1 * S)
    t.update(1, [1.5, 2.5], [0.2, 0.0], 2 * S)  # newer: replaces
    t.update(1, [7.0, 7.0], [0.0, 0.0], 1 * S + 1)  # older than what it holds: dropped
    nb = _snap(t, 3 * S)
    order = np.argsort(nb.ids)
    assert nb.ids[order].tolist() == [1, 2]
    assert np.allclose(nb.positions[order], [[1.5, 2.5], [3.0, 4.0]])
    assert np.allclose(nb.velocities[order], [[0.2, 0.0], [0.0, 0.2]])
    assert np.allclose(nb.ages[order], [1.0, 2.0])
    assert not nb.static.any()


def test_dead_robots_are_static_bodies_until_they_speak_again_silent_ones_are_not():
    t = NeighbourTable(own_id=7)
    t.update(1, [0.0, 0.0], [0.3, 0.0], 10 * S)
    t.update(2, [1.0, 0.0], [0.0, 0.3], 10 * S)
    t.mark_dead(1)
    t.mark_dead(99)  # unknown: nothing happens
    nb = _snap(t, 10 * S + S // 2)
    static = dict(zip(nb.ids.tolist(), nb.static.tolist(), strict=True))
    assert static == {1: True, 2: False}
    # 2 s of silence: robot 2 still holds its token, so it is a moving body whose margin
    # grows with its age (docs/math.md section 6, "Under any load"), not a static one
    nb = _snap(t, 12 * S)
    static = dict(zip(nb.ids.tolist(), nb.static.tolist(), strict=True))
    assert static == {1: True, 2: False}
    assert np.allclose(nb.ages[nb.ids.tolist().index(2)], 2.0)
    assert t.newest_live_ns() == 10 * S  # robot 1's row is not live: only 2's counts
    t.update(1, [0.1, 0.0], [0.3, 0.0], 12 * S)  # it is back
    nb = _snap(t, 12 * S)
    static = dict(zip(nb.ids.tolist(), nb.static.tolist(), strict=True))
    assert static == {1: False, 2: False}
    assert t.newest_live_ns() == 12 * S


def test_a_body_the_observer_reports_is_static_unless_a_newer_state_is_held():
    t = NeighbourTable(own_id=0)
    t.set_body(0, 5.0, 5.0, S)  # its own id: ignored
    t.set_body(1, 0.5, 0.5, 3 * S)  # never heard of: a static body at its last position
    t.update(2, [1.0, 0.0], [0.3, 0.0], 5 * S)
    t.set_body(2, 0.8, 0.0, 4 * S)  # older than the state held: that one stands
    t.update(3, [2.0, 0.0], [0.0, 0.3], 4 * S)
    t.set_body(3, 2.0, 0.0, 4 * S)  # its last state: now a body, with no velocity
    nb = _snap(t, 5 * S)
    rows = {int(i): (p.tolist(), v.tolist(), bool(s))
            for i, p, v, s in zip(nb.ids, nb.positions, nb.velocities, nb.static, strict=True)}
    assert rows == {1: ([0.5, 0.5], [0.0, 0.0], True), 2: ([1.0, 0.0], [0.3, 0.0], False),
                    3: ([2.0, 0.0], [0.0, 0.0], True)}
    t.update(1, [0.6, 0.5], [0.1, 0.0], 6 * S)  # it speaks again: a robot, not a body
    nb = _snap(t, 6 * S)
    assert dict(zip(nb.ids.tolist(), nb.static.tolist(), strict=True)) == \
        {1: False, 2: False, 3: True}


def test_bodies_and_robots_whose_token_went_outlive_a_move_to_other_cells():
    t = NeighbourTable(own_id=0)
    for rid in (1, 2, 3, 4):
        t.update(rid, [5.0 + rid, 0.0], [0.1, 0.0], S)
    t.mark_dead(1)  # its token went: maybe dead, maybe a hub restart
    t.mark_dead(2)
    t.confirm_bodies([2, 42])  # 2 for sure (42: unknown, nothing happens)
    t.mark_dead(3)
    t.mark_alive(3)  # its token is back: a live robot again
    t.mark_alive(2)  # a body stays one until it speaks
    assert t.bodies() == [(2, 7.0, 0.0, S)]
    t.prune_outside(lambda p: p[0] < 1.0, S, S)  # moved far away: only live robots go
    nb = _snap(t, S)
    rows = dict(zip(nb.ids.tolist(), nb.static.tolist(), strict=True))
    assert rows == {1: True, 2: True}
    assert nb.velocities[nb.ids.tolist().index(2)].tolist() == [0.0, 0.0]
    t.update(2, [7.5, 0.0], [0.1, 0.0], 2 * S)  # it speaks after all
    assert t.bodies() == []


def test_remove_and_prune_forget_robots_outside_the_cells():
    t = NeighbourTable(own_id=0)
    for rid, x in ((1, 0.5), (2, 1.5), (3, 4.5)):
        t.update(rid, [x, 0.5], [0.0, 0.0], S)
    block = block_of(cell_of((0.2, 0.2), 1.0))
    t.prune_outside(lambda p: cell_of(p, 1.0) in block, S, S)
    assert sorted(_snap(t, S).ids.tolist()) == [1, 2]
    t.remove(2)
    t.remove(42)
    assert _snap(t, S).ids.tolist() == [1]
    assert t.n == 1


def test_empty_table_gives_no_neighbours():
    nb = NeighbourTable(own_id=0).snapshot(S)
    assert nb.ids.shape == (0,) and nb.positions.shape == (0, 2)


def test_a_block_of_cells_sees_one_cell_size_in_every_direction():
    rng = np.random.default_rng(0)
    for _ in range(500):
        p = rng.uniform(-5, 5, 2)
        q = p + rng.uniform(-1.0, 1.0, 2) * 0.999  # within one cell size on each axis
        assert cell_of(q, 1.0) in block_of(cell_of(p, 1.0))


def test_a_silent_robot_is_kept_out_of_the_cells_until_it_lives_elsewhere():
    """A robot that stopped speaking may be frozen where it stands (it will never say so
    again): moving away does not forget it, until it has been silent a long while with
    its token up (alive, then, in cells this robot does not hear)."""
    t = NeighbourTable(own_id=0)
    t.update(1, [5.0, 0.0], [0.2, 0.0], 1 * S)  # silent since 1 s
    t.update(2, [6.0, 0.0], [0.2, 0.0], 3 * S)  # spoke just now
    up = {1: True, 2: True}
    far = lambda p: p[0] < 1.0  # noqa: E731 - both are out of the new cells
    t.prune_outside(far, 3 * S, S // 2, up.get, 4 * S)
    assert 1 in t and 2 not in t  # the fresh one left, the silent one stays
    t.prune_outside(far, 4 * S, S // 2, up.get, 4 * S)
    assert 1 in t  # 3 s of silence: could still be frozen
    up[1] = False  # its token went: a body in the making, kept whatever its silence
    t.prune_outside(far, 9 * S, S // 2, up.get, 4 * S)
    assert 1 in t
    up[1] = True
    t.prune_outside(far, 9 * S, S // 2, up.get, 4 * S)
    assert 1 not in t  # 8 s of silence with a token: alive, elsewhere
