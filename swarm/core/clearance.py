"""Clearance in the null space of the abstraction map (docs/math.md section 6, "Clearance").

Robots of one group closer than the clearance distance d_c push each other apart, and the
group's abstract velocity is corrected for what those pushes would do to it, so that the
pushes reshape the group without moving its abstract state:

    u_i = r_i + J_i^+ (zeta - zeta_r),     r_i = sum_j k (d_c - d_ij)_+ n_ij,   zeta_r = J r

with n_ij the unit vector from robot j to robot i.  Since J J^+ = I, J u = zeta exactly:
the abstract state follows the law of docs/math.md section 5 as if nothing pushed, while
the push's part in the null space of J descends the clearance potential
Phi = sum_pairs k/2 (d_c - d_ij)_+^2 at fixed abstract state.

The pushes are antisymmetric, so they move no centroid, and their abstract velocity is
that of a symmetric 2 x 2 "stress" T = sum_pairs f_ij Delta_ij Delta_ij^T / d_ij
(Delta_ij = q_i - q_j, f = k (d_c - d)_+): sigma_1 = 2 kappa e^T T e, sigma_2 =
2 kappa n^T T n, thetadot = 2 kappa e^T T n / (s1 - s2), with e, n the group's principal
axes.  T is a sum over the group's pairs, so the observer computes it from the positions
(:func:`stress_tensor`), and in consensus mode the robots estimate it as the group's mean
of each robot's half of its own pairs (:func:`clearance_push`) times N, by the same
consensus that estimates the moments (docs/consensus.md).

Pure functions on floats and small numpy arrays.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["clearance_push", "stress_tensor", "stress_zeta", "pushes", "clearance_potential"]


def clearance_push(qx: float, qy: float, positions, groups, static, group: int,
                   gain: float, reach: float) -> tuple[float, float, tuple[float, float, float]]:
    """One robot's push r_i and its half of its pairs' stress (docs/math.md section 6).

    Only the moving robots of its own group push (a body, or a robot of another group, is
    kept off by the safety rows alone: it is no part of the group's abstract state).

    Args:
        qx, qy: the robot's reference point P, m.
        positions: (M, 2) the neighbours' P (as the tick sees them: extrapolated).
        groups: (M,) their groups; static: (M,) True for bodies.
        group: the robot's own group.
        gain: k, 1/s (0: no push).
        reach: d_c, m: pairs closer than this push apart.

    Returns:
        (rx, ry, (txx, txy, tyy)): the push (m/s, inertial) and 1/2 sum_j f_ij
        Delta Delta^T / d_ij (m^2/s), whose sum over the group is T.
    """
    rx = ry = txx = txy = tyy = 0.0
    if gain <= 0.0:
        return rx, ry, (txx, txy, tyy)
    for (px, py), g, still in zip(positions, groups, static, strict=True):
        if still or g != group:
            continue
        ex, ey = qx - px, qy - py
        d = math.hypot(ex, ey)
        if d >= reach or d < 1e-9:
            continue
        f = gain * (reach - d) / d
        rx += f * ex
        ry += f * ey
        h = 0.5 * f
        txx += h * ex * ex
        txy += h * ex * ey
        tyy += h * ey * ey
    return rx, ry, (txx, txy, tyy)


#: Groups at least this large look for their close pairs on a grid (:func:`close_pairs`);
#: smaller ones take every pair, as cheap there and the same to the last bit as before.
GRID_PAIRS_FROM = 64

#: The cells a cell's pairs are looked for in: itself and four of its eight neighbours
#: (each pair of neighbouring cells once).
_HALF_NEIGHBOURHOOD = ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1))


def close_pairs(q: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i < j, of the points of ``q`` (N, 2) that may be closer than
    ``reach``: every such pair, and others in neighbouring cells of a grid of cells of
    side ``reach`` (O(N) for a group of bounded density, where all pairs are O(N^2)).

    Pairs farther apart than ``reach`` add nothing to the pushes, the stress or the
    potential (their force is 0), so the sums over these pairs are those over all pairs.
    """
    n = q.shape[0]
    if n < GRID_PAIRS_FROM or not reach > 0.0:
        return np.triu_indices(n, 1)
    cell = np.floor(q / reach).astype(np.int64)
    cy0 = cell[:, 1].min()
    width = int(cell[:, 1].max() - cy0) + 3  # a column's keys never reach the next's
    key = cell[:, 0] * width + (cell[:, 1] - cy0)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    ii, jj = [], []
    for dx, dy in _HALF_NEIGHBOURHOOD:
        target = key + dx * width + dy
        lo = np.searchsorted(sorted_key, target, "left")
        counts = np.searchsorted(sorted_key, target, "right") - lo
        total = int(counts.sum())
        if total == 0:
            continue
        first = np.repeat(lo - np.cumsum(counts) + counts, counts)
        j = order[first + np.arange(total)]
        i = np.repeat(np.arange(n), counts)
        keep = i < j if (dx, dy) == (0, 0) else np.ones(total, dtype=bool)
        ii.append(i[keep])
        jj.append(j[keep])
    if not ii:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    i, j = np.concatenate(ii), np.concatenate(jj)
    swap = i > j
    i[swap], j[swap] = j[swap], i[swap]
    return i, j


def _pair_terms(points: np.ndarray, gain: float, reach: float):
    q = np.asarray(points, dtype=float)
    i, j = close_pairs(q, reach)
    delta = q[i] - q[j]
    d = np.hypot(delta[:, 0], delta[:, 1])
    f = np.where(d < reach, gain * (reach - d), 0.0) / np.maximum(d, 1e-9)
    return i, j, delta, d, f


def stress_tensor(points: np.ndarray, gain: float, reach: float) -> tuple[float, float, float]:
    """T = sum over pairs of f_ij Delta Delta^T / d_ij of a group (docs/math.md section 6).

    Args:
        points: (N, 2) the group's reference points.
        gain, reach: k (1/s) and d_c (m).

    Returns:
        (Txx, Txy, Tyy), inertial, m^2/s.
    """
    if gain <= 0.0 or len(points) < 2:
        return 0.0, 0.0, 0.0
    _, _, delta, _, f = _pair_terms(points, gain, reach)
    return (float(np.sum(f * delta[:, 0] ** 2)), float(np.sum(f * delta[:, 0] * delta[:, 1])),
            float(np.sum(f * delta[:, 1] ** 2)))


def pushes(points: np.ndarray, gain: float, reach: float) -> np.ndarray:
    """Every robot's push r_i (N, 2) from every other (what :func:`clearance_push` gives
    each robot that hears all of its group)."""
    q = np.asarray(points, dtype=float)
    out = np.zeros_like(q)
    if gain <= 0.0 or q.shape[0] < 2:
        return out
    i, j, delta, _, f = _pair_terms(q, gain, reach)
    np.add.at(out, i, f[:, None] * delta)
    np.add.at(out, j, -f[:, None] * delta)
    return out


def clearance_potential(points: np.ndarray, gain: float, reach: float) -> float:
    """Phi = sum over pairs of k/2 (d_c - d)_+^2 (m^2/s): the pushes are -grad Phi."""
    if len(points) < 2:
        return 0.0
    _, _, _, d, _ = _pair_terms(points, gain, reach)
    return float(0.5 * gain * np.sum(np.maximum(reach - d, 0.0) ** 2))


def stress_zeta(stress, x, n: int, guard: bool) -> tuple[float, float, float]:
    """The body-frame abstract velocity of the pushes, (xi3, sigma1, sigma2) (their
    centroid velocity is 0): docs/math.md section 6, "Clearance".

    Args:
        stress: (Txx, Txy, Tyy), inertial (:func:`stress_tensor`).
        x: (5,) the group's abstract state.
        n: its number of robots (>= 3).
        guard: x is in the guard band near s1 = s2 (theta unobservable: xi3 = 0, as in
            :func:`swarm.core.control.commanded_zeta`).
    """
    txx, txy, tyy = (float(v) for v in stress)
    c, s = math.cos(float(x[2])), math.sin(float(x[2]))
    bxx = c * c * txx + 2.0 * c * s * txy + s * s * tyy  # e^T T e
    byy = s * s * txx - 2.0 * c * s * txy + c * c * tyy  # n^T T n
    bxy = (c * c - s * s) * txy + c * s * (tyy - txx)  # e^T T n
    kappa = 1.0 / (n - 1)
    gap = float(x[3]) - float(x[4])
    xi3 = 0.0 if guard or gap <= 0.0 else 2.0 * kappa * bxy / gap
    return xi3, 2.0 * kappa * bxx, 2.0 * kappa * byy
