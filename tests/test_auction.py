"""Tests of swarm.mission.auction: the split auction (paper Sec. VI-A) and the stochastic rule.

The auction is checked against the optimum of the slot-expanded assignment problem
computed by the Hungarian method (scipy.optimize.linear_sum_assignment).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from swarm.mission.auction import (
    AuctionState,
    auction,
    bid,
    half_capacities,
    run_rounds,
    shrink_capacities,
    slot_groups,
    slot_values,
    split_benefit,
    split_goals,
    stochastic_split,
)


def optimum(benefit: np.ndarray, capacities) -> float:
    """Optimal total benefit of the capacity-constrained assignment (Hungarian)."""
    expanded = benefit[:, slot_groups(capacities)]
    rows, cols = linear_sum_assignment(expanded, maximize=True)
    return float(expanded[rows, cols].sum())


def total(benefit: np.ndarray, groups: np.ndarray) -> float:
    return float(benefit[np.arange(benefit.shape[0]), groups].sum())


def random_capacities(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """Uneven capacities summing to n, often with a zero."""
    caps = np.bincount(rng.integers(0, k, n), minlength=k)
    if k > 1 and rng.random() < 0.3:
        # Force a zero-capacity subgroup.
        z = int(rng.integers(0, k))
        other = (z + 1) % k
        caps[other] += caps[z]
        caps[z] = 0
    return caps


def check_state(state: AuctionState) -> None:
    """Owner and assignment agree; slots match the active robots in number."""
    assert state.slot_group.size == int(state.active.sum())
    assert state.prices.shape == state.owner.shape == state.slot_group.shape
    for slot, robot in enumerate(state.owner):
        if robot >= 0:
            assert state.active[robot]
            assert state.assignment[robot] == slot
    for robot, slot in enumerate(state.assignment):
        if slot >= 0:
            assert state.owner[slot] == robot
    assert np.all(state.assignment[~state.active] == -1)
    assert np.all(np.diff(state.slot_group) >= 0), "slots stay grouped by subgroup"


# --------------------------------------------------------------------------- optimality


@pytest.mark.parametrize("seed", range(80))
def test_real_benefits_within_n_eps_of_optimum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 14))
    k = int(rng.integers(1, 5))
    caps = random_capacities(rng, n, k)
    benefit = rng.normal(scale=3.0, size=(n, k))
    eps = float(rng.choice([0.5, 0.05, 0.005]))
    groups = auction(benefit, caps, eps)
    assert groups.shape == (n,)
    assert np.array_equal(np.bincount(groups, minlength=k), caps)
    assert total(benefit, groups) >= optimum(benefit, caps) - n * eps - 1e-9


@pytest.mark.parametrize("seed", range(60))
def test_integer_benefits_exact_when_eps_below_one_over_n(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(1, 13))
    k = int(rng.integers(1, 5))
    caps = random_capacities(rng, n, k)
    benefit = rng.integers(-10, 11, size=(n, k)).astype(float)
    eps = 0.99 / n
    groups = auction(benefit, caps, eps)
    assert np.array_equal(np.bincount(groups, minlength=k), caps)
    # Integer totals within n*eps < 1 of the optimum are the optimum.
    assert total(benefit, groups) == pytest.approx(optimum(benefit, caps), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    n=st.integers(min_value=1, max_value=9),
    k=st.integers(min_value=1, max_value=4),
)
def test_property_bound_and_capacities(data: st.DataObject, n: int, k: int) -> None:
    split = sorted(data.draw(st.lists(st.integers(0, n), min_size=k - 1, max_size=k - 1)))
    caps = np.diff([0, *split, n])
    values = data.draw(
        st.lists(
            st.floats(min_value=-50, max_value=50, allow_nan=False, allow_infinity=False),
            min_size=n * k,
            max_size=n * k,
        )
    )
    benefit = np.array(values).reshape(n, k)
    eps = 0.1
    groups = auction(benefit, caps, eps)
    assert np.array_equal(np.bincount(groups, minlength=k), caps)
    assert total(benefit, groups) >= optimum(benefit, caps) - n * eps - 1e-7


def test_capacity_binds_against_preference() -> None:
    # Everybody prefers subgroup 0, but only two fit: the two who gain most go there.
    benefit = np.array([[10.0, 0.0], [9.0, 0.0], [3.0, 2.9], [10.0, 9.5]])
    groups = auction(benefit, [2, 2], 0.01)
    assert groups.tolist() == [0, 0, 1, 1]


def test_empty_problem() -> None:
    assert auction(np.zeros((0, 2)), [0, 0], 0.1).shape == (0,)


# --------------------------------------------------------------------------- building blocks


def test_bid_known_numbers() -> None:
    values = np.array([5.0, 5.0, 2.0])
    prices = np.array([1.0, 3.0, 0.0])
    # Net values 4, 2, 2: best slot 0, second best 2 -> bid 1 + (4 - 2) + 0.5.
    assert bid(values, prices, 0.5) == (0, pytest.approx(3.5))


def test_bid_identical_slots_raise_by_eps_and_single_slot() -> None:
    # Two identical slots at one price: the increment is just eps.
    assert bid(np.array([4.0, 4.0]), np.array([1.0, 1.0]), 0.25) == (0, pytest.approx(1.25))
    assert bid(np.array([4.0]), np.array([2.0]), 0.25) == (0, pytest.approx(2.25))


def test_bid_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        bid(np.array([1.0, 2.0]), np.array([0.0]), 0.1)
    with pytest.raises(ValueError):
        bid(np.array([1.0]), np.array([0.0]), 0.0)


def test_slot_values_repeat_benefit_per_slot() -> None:
    s = slot_groups([2, 0, 3])
    assert s.tolist() == [0, 0, 2, 2, 2]
    assert slot_values(np.array([1.0, 7.0, -2.0]), s).tolist() == [1.0, 1.0, -2.0, -2.0, -2.0]


def test_resolve_highest_bidder_wins_and_evicts() -> None:
    state = AuctionState.initial([2, 1], 3)
    winners = state.resolve({0: (0, 1.0), 1: (0, 2.0), 2: (2, 0.5)})
    assert winners == {0: 1, 2: 2}
    assert state.assignment.tolist() == [-1, 0, 2]
    assert state.prices.tolist() == [2.0, 0.0, 0.5]
    # Robot 0 outbids robot 1, which becomes unassigned.
    state.resolve({0: (0, 2.5)})
    assert state.assignment.tolist() == [0, -1, 2]
    assert state.owner.tolist() == [0, -1, 2]
    assert state.unassigned().tolist() == [1]
    assert state.rounds == 2
    check_state(state)


def test_resolve_ties_go_to_lowest_id_and_stale_bids_are_ignored() -> None:
    state = AuctionState.initial([3], 3)
    state.resolve({2: (0, 1.0), 1: (0, 1.0)})
    assert state.owner.tolist() == [1, -1, -1]
    # A bid not above the price, and a bid from a robot holding a slot, change nothing.
    state.resolve({0: (0, 1.0), 1: (1, 5.0)})
    assert state.owner.tolist() == [1, -1, -1]
    assert state.prices.tolist() == [1.0, 0.0, 0.0]
    with pytest.raises(ValueError):
        state.resolve({7: (0, 3.0)})
    with pytest.raises(ValueError):
        state.resolve({0: (5, 3.0)})
    with pytest.raises(ValueError):
        state.resolve({0: (0, math.nan)})


def test_shrink_capacities_takes_from_largest_first() -> None:
    assert shrink_capacities([3, 5, 2], 10).tolist() == [3, 5, 2]
    assert shrink_capacities([3, 5, 2], 8).tolist() == [3, 3, 2]
    assert shrink_capacities([3, 5, 2], 6).tolist() == [2, 2, 2]
    # Ties: the lowest index loses first.
    assert shrink_capacities([2, 2, 2], 5).tolist() == [1, 2, 2]
    assert shrink_capacities([4, 0], 0).tolist() == [0, 0]
    with pytest.raises(ValueError):
        shrink_capacities([1, 1], 3)
    with pytest.raises(ValueError):
        shrink_capacities([1, 1], -1)


def test_remove_bidder_evicts_from_the_group_that_shrinks() -> None:
    state = AuctionState.initial([2, 2], 4)
    state.resolve({0: (0, 1.0), 1: (1, 3.0), 2: (2, 1.0), 3: (3, 1.0)})
    assert state.done()
    # Robot 3 held a subgroup-1 slot, but the larger-first rule shrinks subgroup 0,
    # whose cheapest holder (robot 0, price 1) must give up its slot.
    state.remove_bidder(3)
    check_state(state)
    assert state.capacities.tolist() == [1, 2]
    assert state.unassigned().tolist() == [0]
    assert state.groups().tolist() == [-1, 0, 1, -1]
    state.remove_bidder(3)  # twice: nothing changes
    assert state.capacities.tolist() == [1, 2]
    with pytest.raises(ValueError):
        state.resize([2, 1])  # capacities only shrink


@pytest.mark.parametrize("seed", range(40))
def test_vanished_bidder_mid_auction_still_valid_and_near_optimal(seed: int) -> None:
    rng = np.random.default_rng(5000 + seed)
    n = int(rng.integers(3, 13))
    k = int(rng.integers(2, 5))
    caps = random_capacities(rng, n, k)
    benefit = rng.normal(scale=2.0, size=(n, k))
    eps = 0.02
    state = AuctionState.initial(caps, n)
    run_rounds(state, benefit, eps, max_rounds=int(rng.integers(1, 6)))
    gone = [int(r) for r in rng.choice(n, size=int(rng.integers(1, 3)), replace=False)]
    expected_caps = caps
    for r in gone:
        expected_caps = shrink_capacities(expected_caps, int(state.active.sum()) - 1)
        state.remove_bidder(r)
        check_state(state)
        run_rounds(state, benefit, eps, max_rounds=int(rng.integers(0, 3)))
        check_state(state)
    run_rounds(state, benefit, eps)
    check_state(state)
    assert state.done()
    groups = state.groups()
    keep = np.setdiff1d(np.arange(n), gone)
    assert np.all(groups[gone] == -1)
    assert np.all(groups[keep] >= 0)
    assert np.array_equal(np.bincount(groups[keep], minlength=k), expected_caps)
    rest = benefit[keep]
    assert total(rest, groups[keep]) >= optimum(rest, expected_caps) - keep.size * eps - 1e-9


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("benefit", "caps", "eps", "match"),
    [
        (np.zeros(3), [3], 0.1, "shape"),
        (np.zeros((3, 2)), [3], 0.1, "columns"),
        (np.zeros((3, 2)), [1, 1], 0.1, "sum"),
        (np.zeros((3, 2)), [4, -1], 0.1, "non-negative"),
        (np.zeros((3, 2)), [1.5, 1.5], 0.1, "integers"),
        (np.zeros((3, 2)), [[1, 2]], 0.1, "1-D"),
        (np.array([[0.0, np.nan], [0.0, 0.0]]), [1, 1], 0.1, "finite"),
        (np.array([[0.0, np.inf], [0.0, 0.0]]), [1, 1], 0.1, "finite"),
        (np.zeros((2, 2)), [1, 1], 0.0, "eps"),
        (np.zeros((2, 2)), [1, 1], -1.0, "eps"),
        (np.zeros((2, 2)), [1, 1], math.nan, "eps"),
    ],
)
def test_auction_rejects_bad_input(benefit, caps, eps, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        auction(benefit, caps, eps)


# --------------------------------------------------------------------------- split helpers


def test_stochastic_split_frequencies() -> None:
    caps = np.array([5, 0, 2, 3])
    n = 40_000
    groups = stochastic_split(n, caps, np.random.default_rng(11))
    assert groups.shape == (n,)
    counts = np.bincount(groups, minlength=caps.size)
    p = caps / caps.sum()
    sigma = np.sqrt(n * p * (1 - p))
    assert counts[1] == 0
    assert np.all(np.abs(counts - n * p) <= 5 * sigma + 1e-12)
    # Same seed, same draw; no capacity guarantee for a small group.
    again = stochastic_split(n, caps, np.random.default_rng(11))
    assert np.array_equal(groups, again)
    sizes = [
        np.bincount(stochastic_split(10, caps, np.random.default_rng(s)), minlength=4)
        for s in range(20)
    ]
    assert any(not np.array_equal(c, caps) for c in sizes)


def test_stochastic_split_rejects_zero_total() -> None:
    with pytest.raises(ValueError):
        stochastic_split(3, [0, 0], np.random.default_rng(0))


def test_split_benefit_is_minus_squared_distance() -> None:
    q = np.array([[0.0, 0.0], [3.0, 4.0]])
    c = np.array([[0.0, 0.0], [1.0, 1.0]])
    assert split_benefit(q, c).tolist() == [[0.0, -2.0], [-25.0, -13.0]]


@pytest.mark.parametrize("theta", [0.0, 0.7, -1.2, math.pi / 2])
def test_split_goals_keep_shape_and_are_symmetric(theta: float) -> None:
    x = np.array([1.0, -2.0, theta, 2.25, 0.5])
    goals = split_goals(x, 8)
    assert goals.shape == (2, 5)
    assert np.allclose(goals[:, 2:], x[2:])
    assert np.allclose(goals[:, :2].mean(axis=0), x[:2])
    e = np.array([math.cos(theta), math.sin(theta)])
    assert np.allclose(goals[1, :2] - x[:2], 1.5 * e)  # sqrt(s1) = 1.5 along +e
    assert np.allclose(goals[0, :2] - x[:2], -1.5 * e)


def test_split_goals_three_subgroups_evenly_spaced() -> None:
    x = np.array([0.0, 0.0, 0.0, 1.0, 0.25])
    goals = split_goals(x, 9, k=3)
    assert np.allclose(goals[:, 0], [-2.0, 0.0, 2.0])
    assert np.allclose(goals[:, 1], 0.0)
    with pytest.raises(ValueError):
        split_goals(x, 2, k=3)


def test_half_capacities() -> None:
    assert half_capacities(7).tolist() == [4, 3]
    assert half_capacities(8).tolist() == [4, 4]
    assert half_capacities(10, 3).tolist() == [4, 3, 3]
    assert int(half_capacities(11, 4).sum()) == 11


def test_split_by_auction_sends_robots_to_the_near_subgroup() -> None:
    # A line of robots along x splits into a left and a right half.
    rng = np.random.default_rng(3)
    q = np.c_[rng.permutation(np.arange(8.0)) - 3.5, rng.normal(scale=0.1, size=8)]
    x = np.array([0.0, 0.0, 0.0, 6.0, 0.01])
    goals = split_goals(x, 8)
    groups = auction(split_benefit(q, goals[:, :2]), half_capacities(8), 0.01)
    assert np.all(groups[q[:, 0] < 0] == 0)
    assert np.all(groups[q[:, 0] > 0] == 1)
