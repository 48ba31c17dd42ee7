"""Neighbour search on a uniform cell grid, vectorised (no O(N^2) Python loop).

Used by the twin for its Verlet list of candidate neighbours and for the
closest-approach check, so that N = 1000 stays usable.
"""

from __future__ import annotations

import numpy as np

__all__ = ["candidate_pairs", "adjacency"]

_OFFSETS = ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1))


def candidate_pairs(points: np.ndarray, radius: float) -> np.ndarray:
    """All pairs (i, j), i < j, with |points_i - points_j| <= radius.

    Points are binned in square cells of side ``radius``; a pair can only be in
    the same or an adjacent cell, so each point is compared with five forward
    cells, with numpy (sort, searchsorted, repeat) instead of a Python loop.

    Args:
        points: (N, 2).
        radius: > 0.

    Returns:
        (P, 2) int64 array of index pairs, i < j.
    """
    n = points.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # cells a hair larger than the radius: a pair at exactly the radius whose
    # coordinates round across two cell borders must still land in adjacent cells
    cells = np.floor(points / (radius * (1.0 + 1e-9) + 1e-300)).astype(np.int64)
    cells -= cells.min(axis=0)
    width = int(cells[:, 1].max()) + 3
    key = cells[:, 0] * width + cells[:, 1] + 1
    order = np.argsort(key, kind="stable")
    skey = key[order]
    out = []
    for dx, dy in _OFFSETS:
        target = key + dx * width + dy
        lo = np.searchsorted(skey, target, side="left")
        hi = np.searchsorted(skey, target, side="right")
        cnt = hi - lo
        if not cnt.any():
            continue
        i = np.repeat(np.arange(n), cnt)
        starts = np.repeat(lo - np.concatenate(([0], np.cumsum(cnt)[:-1])), cnt)
        j = order[np.arange(cnt.sum()) + starts]
        if dx == 0 and dy == 0:
            keep = i < j
            i, j = i[keep], j[keep]
        out.append(np.column_stack((i, j)))
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.concatenate(out)
    d = points[pairs[:, 0]] - points[pairs[:, 1]]
    pairs = pairs[np.einsum("ij,ij->i", d, d) <= radius * radius]
    return np.sort(pairs, axis=1)


def adjacency(pairs: np.ndarray, n: int) -> list[np.ndarray]:
    """Per-point neighbour index arrays from a pair list (both directions)."""
    if pairs.shape[0] == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(n)]
    a = np.concatenate((pairs[:, 0], pairs[:, 1]))
    b = np.concatenate((pairs[:, 1], pairs[:, 0]))
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    bounds = np.searchsorted(a, np.arange(n + 1))
    return [b[bounds[k]:bounds[k + 1]] for k in range(n)]
