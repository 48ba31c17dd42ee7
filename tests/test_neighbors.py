"""Cell-grid neighbour search (swarm/core/neighbors.py) against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarm.core.neighbors import adjacency, candidate_pairs


def brute_pairs(points: np.ndarray, radius: float, shrink: float = 1.0) -> set[tuple[int, int]]:
    """Every pair i < j with |p_i - p_j| <= radius * shrink, from all N^2 distances."""
    diff = points[:, None, :] - points[None, :, :]
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
    i, j = np.nonzero(np.triu(d2 <= (radius * shrink) ** 2, 1))
    return set(zip(i.tolist(), j.tolist(), strict=True))


def _as_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in pairs}


def check(points: np.ndarray, radius: float) -> None:
    pairs = candidate_pairs(points, radius)
    assert pairs.dtype == np.int64 and pairs.ndim == 2 and pairs.shape[1] == 2
    assert np.all(pairs[:, 0] < pairs[:, 1])
    got = _as_set(pairs)
    assert len(got) == pairs.shape[0]  # no duplicates
    # Every pair within the radius is found (boundary included) and none beyond it.
    assert brute_pairs(points, radius) <= got
    assert got <= brute_pairs(points, radius)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 10, 200])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_uniform_points(n, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-7.3, 4.1, (n, 2))
    for radius in (0.3, 1.0, 5.0, 100.0):
        check(pts, radius)


def test_small_inputs_exactly():
    assert candidate_pairs(np.zeros((0, 2)), 1.0).shape == (0, 2)
    assert candidate_pairs(np.zeros((1, 2)), 1.0).shape == (0, 2)
    assert _as_set(candidate_pairs(np.array([[0.0, 0.0], [0.5, 0.5]]), 1.0)) == {(0, 1)}
    assert candidate_pairs(np.array([[0.0, 0.0], [1.5, 0.5]]), 1.0).shape == (0, 2)
    # a pair exactly at the radius (3-4-5, exact in floating point) is included
    assert _as_set(candidate_pairs(np.array([[0.0, 0.0], [3.0, 4.0]]), 5.0)) == {(0, 1)}


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_clustered_and_coincident_points(seed):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-50, -40, (4, 2))
    pts = np.concatenate([c + rng.normal(0, 0.2, (30, 2)) for c in centres])
    pts = np.concatenate((pts, np.repeat(pts[:3], 3, axis=0)))  # exact duplicates
    for radius in (0.05, 0.25, 2.0):
        check(pts, radius)


def test_points_on_a_line_and_far_apart():
    pts = np.column_stack((np.linspace(-1e4, 1e4, 300), np.zeros(300)))
    check(pts, 67.0)
    pts = np.column_stack((np.zeros(300), np.linspace(-3.0, 3.0, 300)))
    check(pts, 0.05)


_pts = st.integers(0, 40).flatmap(
    lambda n: arrays(np.float64, (n, 2), elements=st.floats(-20, 20, allow_subnormal=False)))


@settings(max_examples=300, deadline=None)
@given(_pts, st.floats(0.01, 30))
def test_matches_brute_force(points, radius):
    check(points, radius)


def test_pair_at_the_radius_across_a_cell_boundary():
    pts = np.array([[-1e-17, 0.0], [1.0, 0.0]])  # distance 1.0 in floating point
    assert brute_pairs(pts, 1.0) == {(0, 1)}
    assert _as_set(candidate_pairs(pts, 1.0)) == {(0, 1)}


@pytest.mark.parametrize("seed", [0, 1])
def test_adjacency_is_symmetric_and_complete(seed):
    rng = np.random.default_rng(seed)
    n = 120
    pts = rng.uniform(-5, 5, (n, 2))
    pairs = candidate_pairs(pts, 1.2)
    adj = adjacency(pairs, n)
    assert len(adj) == n
    for i in range(n):
        for j in adj[i]:
            assert i in adj[int(j)]
            assert i != j
        assert len(set(adj[i].tolist())) == len(adj[i])
    assert sum(len(a) for a in adj) == 2 * pairs.shape[0]
    expect = [set() for _ in range(n)]
    for a, b in brute_pairs(pts, 1.2):
        expect[a].add(b)
        expect[b].add(a)
    assert [set(a.tolist()) for a in adj] == expect


def test_adjacency_without_pairs():
    adj = adjacency(np.zeros((0, 2), dtype=np.int64), 4)
    assert len(adj) == 4 and all(a.size == 0 for a in adj)
