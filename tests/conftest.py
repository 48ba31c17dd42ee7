"""Shared helpers for the tests of the pure core: reference computations that do not
use the code under test (docs/math.md's advice: compare closed forms with generic numerics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarm.core.abstraction import abstract_state, wrap_angle


def fd_jacobian_of(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central finite-difference Jacobian of abstract_state, (5, 2N), theta wrapped mod pi."""
    q = np.asarray(q, dtype=float)
    flat = q.ravel()
    jac = np.zeros((5, flat.size))
    for k in range(flat.size):
        qp, qm = flat.copy(), flat.copy()
        qp[k] += h
        qm[k] -= h
        d = abstract_state(qp.reshape(-1, 2)) - abstract_state(qm.reshape(-1, 2))
        d[2] = wrap_angle(float(d[2]))
        jac[:, k] = d / (2 * h)
    return jac


def spread_configuration_of(rng: np.random.Generator, n: int, half: float = 2.0) -> np.ndarray:
    """(n, 2) uniform points, redrawn until the shape is well away from the singular sets
    (s1 = s2 makes theta ill-conditioned, s2 = 0 makes phi lose rank; docs/math.md section 1)."""
    while True:
        q = rng.uniform(-half, half, (n, 2))
        x = abstract_state(q)
        if x[3] - x[4] > 0.1 * (x[3] + x[4]) and x[4] > 0.05 * x[3]:
            return q


@pytest.fixture(scope="session")
def fd_jacobian():
    return fd_jacobian_of


@pytest.fixture(scope="session")
def spread_configuration():
    return spread_configuration_of


def rotation(a: float) -> np.ndarray:
    """R(a), written out here so the tests do not depend on swarm.core.abstraction.rot."""
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@pytest.fixture(scope="session")
def rot():
    return rotation
