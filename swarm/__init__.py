"""Ensemble shape control of Michael & Kumar (RSS 2008): a swarm emulator and its core.

The layers (docs/architecture.md), bottom up: :mod:`swarm.core` (the math),
:mod:`swarm.wire` (the wire contract), :mod:`swarm.mission` (scenarios, goals, plans,
splits), :mod:`swarm.nodes` (robot, observer, supervisor), :mod:`swarm.net` (Zenoh and the
in-memory bus), :mod:`swarm.log` (MCAP, summary, analysis), :mod:`swarm.sim` (the lockstep
twin), and the process shells :mod:`swarm.agents`, :mod:`swarm.observer` and the command
line :mod:`swarm.launch`.

Public API:
    abstract_state(q) -> (5,) array (mu1, mu2, theta, s1, s2) for q of shape (N, 2)
    jacobian(q, frame="inertial" | "body") -> (5, 2N) array
    min_energy_velocities(q, x_des, K) -> (N, 2) inertial velocities u*
    auction(benefit, capacities, eps) -> (N,) subgroup index per robot
"""

from importlib import metadata as _metadata

from swarm.core.abstraction import abstract_state, jacobian, normalize_goal, wrap_angle
from swarm.core.control import min_energy_velocities
from swarm.mission.auction import auction

__all__ = [
    "abstract_state",
    "jacobian",
    "min_energy_velocities",
    "normalize_goal",
    "wrap_angle",
    "auction",
    "__version__",
]

try:
    __version__ = _metadata.version("swarm-shapes")
except _metadata.PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0.0.0+unknown"
