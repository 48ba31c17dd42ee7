"""Ensemble shape control of Michael & Kumar (RSS 2008): the pure core.

Nothing in this package imports Zenoh except :mod:`swarm.bus`.

Public API:
    abstract_state(q) -> (5,) array (mu1, mu2, theta, s1, s2) for q of shape (N, 2)
    jacobian(q, frame="inertial" | "body") -> (5, 2N) array
    min_energy_velocities(q, x_des, K) -> (N, 2) inertial velocities u*
    auction(benefit, capacities, eps) -> (N,) subgroup index per robot
"""

from swarm.abstraction import abstract_state, jacobian, normalize_goal, wrap_angle
from swarm.control import min_energy_velocities

__all__ = [
    "abstract_state",
    "jacobian",
    "min_energy_velocities",
    "normalize_goal",
    "wrap_angle",
    "auction",
]

__version__ = "0.1.0"


def __getattr__(name: str):
    # The auction lives in its own module; import it lazily so that the core stays light.
    if name == "auction":
        from swarm.auction import auction

        return auction
    raise AttributeError(name)
