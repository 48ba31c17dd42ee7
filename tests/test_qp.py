"""The per-robot safety QP (paper eq. (15), docs/math.md sections 5, 6, 8; docs/math.md section 6).

The reference is the exact optimum of the 2-variable QP found by brute force: a convex
QP in the plane has its optimum at u* itself, at the projection of u* onto one
constraint line, or at a vertex where two constraint lines cross; enumerate them all,
keep the feasible ones, take the best.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import pytest
from scipy.optimize import nnls

from swarm.core.qp import SafetyQP

_FEAS_TOL = 1e-10


def _hard_rows(a, normals, bounds, box_rows, box_half):
    """All hard constraints as g . u >= h."""
    g, h = [], []
    if a is not None and np.hypot(*a) > 1e-12:
        g.append(np.asarray(a) / np.hypot(*a))
        h.append(0.0)
    for n_j, b_j in zip(normals, bounds, strict=True):
        g.append(n_j)
        h.append(b_j)
    for r, w in zip(box_rows, box_half, strict=True):
        g.append(r)
        h.append(-w)
        g.append(-r)
        h.append(-w)
    return np.array(g), np.array(h)


def exact_qp(u_star, a, normals, bounds, box_rows, box_half):
    """argmin |u - u*|^2 subject to the hard rows, or None if they are infeasible."""
    g, h = _hard_rows(a, normals, bounds, box_rows, box_half)
    cands = [np.asarray(u_star, dtype=float)]
    for k in range(len(g)):
        cands.append(u_star - (g[k] @ u_star - h[k]) / (g[k] @ g[k]) * g[k])
    for k, m in itertools.combinations(range(len(g)), 2):
        mat = np.array([g[k], g[m]])
        if abs(np.linalg.det(mat)) > 1e-12:
            cands.append(np.linalg.solve(mat, np.array([h[k], h[m]])))
    best, best_f = None, math.inf
    for u in cands:
        if np.all(g @ u - h >= -_FEAS_TOL):
            f = float((u - u_star) @ (u - u_star))
            if f < best_f:
                best, best_f = u, f
    return best


def _box(psi, v_max, w_half):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, s], [-s, c]]), np.array([v_max, w_half])


def random_instance(rng, max_m=8):
    """A random QP whose hard problem admits u = 0 (safety bounds <= 0)."""
    scale = rng.choice([0.05, 0.3, 1.0, 5.0])
    u_star = rng.normal(0.0, scale, 2)
    a = rng.normal(0.0, 1.0, 2) * rng.choice([1e-3, 1.0, 10.0]) if rng.random() < 0.9 else None
    m = int(rng.integers(0, max_m + 1))
    ang = rng.uniform(-np.pi, np.pi, m)
    normals = np.column_stack((np.cos(ang), np.sin(ang)))
    bounds = -rng.uniform(0.0, 0.2, m) * (rng.random(m) < 0.6)
    box_rows, box_half = _box(rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.5),
                              rng.uniform(0.02, 0.2))
    return u_star, a, normals, bounds, box_rows, box_half


W_CONV, W_SAFE = 100.0, 10000.0

#: Until the accuracy bug below is fixed, comparisons between two PIQP answers use this.
LOOSE_TOL = 1e-6


def _multipliers(inst, u):
    """KKT multipliers at the exact optimum u of the problem scaled as SafetyQP scales it
    (objective / max(1, |u*|)): (convergence row, sum over the safety rows)."""
    u_star, a, normals = inst[0], inst[1], inst[2]
    g, h = _hard_rows(*inst[1:])
    act = np.flatnonzero(np.abs(g @ u - h) < 1e-9)
    if act.size == 0:
        return 0.0, 0.0
    lam, _ = nnls(g[act].T, 2 * (u - u_star))
    sigma = max(1.0, math.hypot(*u_star))
    first = 1 if a is not None and np.hypot(*a) > 1e-12 else 0
    lam_c = sum(v for k, v in zip(act, lam, strict=True) if first and k == 0)
    lam_s = sum(v for k, v in zip(act, lam, strict=True) if first <= k < first + len(normals))
    return lam_c / sigma, lam_s / sigma


@functools.lru_cache(maxsize=4)
def penalty_exact_instances(seed, count, max_m=8):
    """Random feasible instances with their exact optimum, keeping those where the
    linear slack weights exceed the row multipliers (with a factor 2 margin): qp.py's
    stated condition for a slack to stay zero.  The others are the subject of
    test_feasible_narrow_wedge_is_not_relaxed."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        inst = random_instance(rng, max_m)
        ref = exact_qp(*inst)
        assert ref is not None  # u = 0 is feasible by construction
        lam_c, lam_s = _multipliers(inst, ref)
        if lam_c < W_CONV / 2 and lam_s < W_SAFE / 2:
            out.append((inst, ref))
    return out


def test_matches_the_exact_optimum_to_1e6():
    qp = SafetyQP(max_rows=8, w_convergence=W_CONV, w_safety=W_SAFE)
    errors = [np.abs(qp.solve(*inst)[0] - ref).max()
              for inst, ref in penalty_exact_instances(12345, 2000)]
    assert max(errors) <= 1e-6


def test_is_feasible_and_near_the_exact_optimum_on_random_instances():
    qp = SafetyQP(max_rows=8, w_convergence=W_CONV, w_safety=W_SAFE)
    errors = []
    for inst, ref in penalty_exact_instances(12345, 2000):
        u, rep = qp.solve(*inst)
        g, h = _hard_rows(*inst[1:])
        assert np.all(g @ u - h >= -1e-8), (inst, u)
        assert rep.status == "solved" and rep.hard_feasible
        assert not rep.safety_relaxed and not rep.convergence_relaxed
        f_u, f_ref = (u - inst[0]) @ (u - inst[0]), (ref - inst[0]) @ (ref - inst[0])
        assert f_u >= f_ref * (1 - 1e-8) - 1e-9  # the reference really is the optimum
        errors.append(np.abs(u - ref).max())
    errors = np.array(errors)
    assert errors.max() <= LOOSE_TOL
    assert np.mean(errors <= 1e-6) >= 0.95  # almost every solve is exact


def _wedge_instance():
    # The convergence row a . u >= 0 and a safety row u_x >= 0 meet in a 0.3 degree wedge
    # whose corner u = 0 is the exact optimum; the convergence row's multiplier there is
    # 200, above the convergence weight 100.  In reciprocal mode u = 0 is always feasible,
    # so a relaxation here is never needed.
    return (np.array([0.1, -0.5]), np.array([-1.0, 0.005]), np.array([[1.0, 0.0]]),
            np.zeros(1), *_box(0.0, 0.3, 0.1))


def test_narrow_wedge_keeps_the_hard_rows():
    inst = _wedge_instance()
    ref = exact_qp(*inst)
    assert np.allclose(ref, 0.0)
    assert _multipliers(inst, ref)[0] > W_CONV
    u, rep = SafetyQP(w_convergence=W_CONV, w_safety=W_SAFE).solve(*inst)
    assert np.all(np.abs(inst[4] @ u) <= inst[5] + 1e-9)  # the box is hard
    assert inst[2][0] @ u >= -1e-9  # the collision row is kept
    assert rep.status != "fallback"


def test_feasible_narrow_wedge_is_not_relaxed():
    inst = _wedge_instance()
    u, rep = SafetyQP(w_convergence=W_CONV, w_safety=W_SAFE).solve(*inst)
    assert rep.hard_feasible and rep.status == "solved"
    assert inst[1] @ u >= -1e-9
    assert np.allclose(u, exact_qp(*inst), atol=1e-6)


def test_unconstrained_optimum_is_returned_when_it_is_admissible():
    qp = SafetyQP()
    box_rows, box_half = _box(0.4, 0.3, 0.1)
    u_star = np.array([0.05, 0.02])
    u, rep = qp.solve(u_star, np.array([1.0, 1.0]), np.zeros((0, 2)), np.zeros(0),
                      box_rows, box_half)
    assert np.allclose(u, u_star, atol=1e-9)
    assert rep.status == "solved" and not rep.convergence_active and rep.safety_active == 0


def test_infeasible_safety_is_relaxed_inside_the_box():
    # The neighbour demands n . u >= 0.5 but the box allows |e . u| <= 0.3 along n = e.
    qp = SafetyQP()
    box_rows, box_half = _box(0.0, 0.3, 0.1)
    normals = np.array([[1.0, 0.0]])
    u, rep = qp.solve(np.array([-0.2, 0.05]), None, normals, np.array([0.5]),
                      box_rows, box_half)
    assert rep.status == "relaxed" and rep.safety_relaxed and not rep.hard_feasible
    assert np.all(np.abs(box_rows @ u) <= box_half + 1e-9)
    # the slack is as small as the box lets it be: u_x at its bound, u_y free to match u*
    assert u[0] == pytest.approx(0.3, abs=1e-6)
    assert u[1] == pytest.approx(0.05, abs=1e-6)
    assert rep.slack_safety == pytest.approx(0.2, abs=1e-6)


def test_safety_outranks_convergence_when_both_cannot_hold():
    # Safety needs u_x >= 0.1, convergence needs u_x <= -0.0 (a = (-1, 0)): only one can
    # hold; the collision row is kept and the convergence row relaxed.
    qp = SafetyQP()
    box_rows, box_half = _box(0.0, 0.3, 0.1)
    u, rep = qp.solve(np.array([-0.2, 0.0]), np.array([-1.0, 0.0]), np.array([[1.0, 0.0]]),
                      np.array([0.1]), box_rows, box_half)
    assert rep.status == "relaxed" and rep.convergence_relaxed and not rep.safety_relaxed
    assert u[0] >= 0.1 - 1e-8
    assert np.all(np.abs(box_rows @ u) <= box_half + 1e-9)


def test_active_row_counts():
    qp = SafetyQP()
    box_rows, box_half = _box(0.0, 1.0, 1.0)
    far = [[0.0, 1.0], -0.5]  # u_y >= -0.5: never reached here
    # u* = (0.2, -0.1): the row u_x <= 0 (n = (-1, 0)) and the convergence row u_y >= 0
    # are both active at the optimum u = (0, 0); the far row is not.
    normals = np.array([[-1.0, 0.0], far[0]])
    bounds = np.array([0.0, far[1]])
    u, rep = qp.solve(np.array([0.2, -0.1]), np.array([0.0, 3.0]), normals, bounds,
                      box_rows, box_half)
    assert np.allclose(u, 0.0, atol=1e-8)
    assert rep.safety_active == 1 and rep.convergence_active
    # two safety rows meeting at a vertex: both active, convergence not
    normals = np.array([[-1.0, 0.0], [0.0, -1.0], far[0]])
    bounds = np.array([-0.1, -0.1, far[1]])
    u, rep = qp.solve(np.array([0.5, 0.5]), np.array([1.0, 1.0]), normals, bounds,
                      box_rows, box_half)
    assert np.allclose(u, [0.1, 0.1], atol=1e-8)
    assert rep.safety_active == 2 and not rep.convergence_active
    # nothing near: nothing active
    u, rep = qp.solve(np.array([0.0, 0.1]), np.array([0.0, 1.0]), np.array([far[0]]),
                      np.array([far[1]]), box_rows, box_half)
    assert np.allclose(u, [0.0, 0.1], atol=1e-8)
    assert rep.safety_active == 0 and not rep.convergence_active


def test_padded_rows_do_not_constrain():
    rng = np.random.default_rng(7)
    padded = SafetyQP(max_rows=16)
    same = []
    for _ in range(300):
        inst = random_instance(rng, max_m=5)
        m = inst[2].shape[0]
        exact = SafetyQP(max_rows=max(m, 1))
        u_pad, rep_pad = padded.solve(*inst)
        u_ex, rep_ex = exact.solve(*inst)
        ref = exact_qp(*inst)
        assert np.abs(u_pad - ref).max() <= LOOSE_TOL
        assert np.abs(u_ex - ref).max() <= LOOSE_TOL
        assert rep_pad.status == rep_ex.status
        same.append(np.abs(u_pad - u_ex).max() <= 1e-6)
    # padding changes PIQP's path, so the accuracy bug above shows on a few instances;
    # a padding row that constrained would show on many, and by far more than LOOSE_TOL
    assert np.mean(same) >= 0.95


def test_reused_solver_equals_fresh_solvers():
    # A solver that saw 8 rows, then 0, then 3 ... must not keep stale rows.
    rng = np.random.default_rng(99)
    reused = SafetyQP(max_rows=8)
    insts = [random_instance(rng) for _ in range(300)]
    for inst in insts:
        u_r, rep_r = reused.solve(*inst)
        u_f, rep_f = SafetyQP(max_rows=8).solve(*inst)
        assert np.allclose(u_r, u_f, atol=1e-7)
        assert (rep_r.status, rep_r.safety_active, rep_r.convergence_active) == \
            (rep_f.status, rep_f.safety_active, rep_f.convergence_active)


def test_returned_velocity_is_a_copy():
    qp = SafetyQP()
    box_rows, box_half = _box(0.0, 0.3, 0.1)
    u1, _ = qp.solve(np.array([0.1, 0.05]), None, np.zeros((0, 2)), np.zeros(0),
                     box_rows, box_half)
    keep = u1.copy()
    qp.solve(np.array([-0.2, -0.05]), None, np.zeros((0, 2)), np.zeros(0), box_rows, box_half)
    assert np.array_equal(u1, keep)


def test_rows_beyond_max_rows_are_dropped_closest_first():
    # Callers sort rows closest first; only the first max_rows are used.
    qp = SafetyQP(max_rows=1)
    box_rows, box_half = _box(0.0, 1.0, 1.0)
    normals = np.array([[-1.0, 0.0], [0.0, -1.0]])
    u, rep = qp.solve(np.array([0.2, 0.2]), None, normals, np.array([0.0, 0.0]),
                      box_rows, box_half)
    assert np.allclose(u, [0.0, 0.2], atol=1e-8)
    assert rep.safety_active == 1


_BOX = _box(0.0, 0.3, 0.1)


@pytest.mark.parametrize("args", [
    (np.zeros(2), None, np.zeros(3), np.zeros(3), *_BOX),  # normals not (M, 2)
    (np.zeros(2), None, np.zeros((2, 3)), np.zeros(2), *_BOX),
    (np.zeros(2), None, np.zeros((3, 2)), np.zeros(2), *_BOX),  # bounds not (M,)
    (np.zeros(2), None, np.zeros((2, 2)), np.zeros((2, 1)), *_BOX),
])
def test_wrong_safety_shapes_raise(args):
    with pytest.raises(ValueError):
        SafetyQP().solve(*args)


def test_max_rows_must_be_positive():
    with pytest.raises(ValueError):
        SafetyQP(max_rows=0)


# docs/math.md section 6: piqp's update() with a wrongly sized array does not raise and
# yields a wrong answer, so SafetyQP must check shapes.  Only the safety rows are checked;
# these are silently broadcast or truncated.
@pytest.mark.parametrize("which", ["box_rows", "box_half", "u_star", "a"])
def test_wrong_other_shapes_raise(which):
    args = dict(u_star=np.array([1.0, 0.5]), a=np.array([1.0, 0.0]),
                safety_normals=np.zeros((0, 2)), safety_bounds=np.zeros(0),
                box_rows=_BOX[0], box_half=_BOX[1])
    args[which] = {"box_rows": np.array([1.0, 0.0]), "box_half": np.array([0.3]),
                   "u_star": np.array([1.0, 0.5, 7.0]), "a": np.array([1.0, 0.0, 2.0])}[which]
    with pytest.raises(ValueError):
        SafetyQP().solve(**args)
