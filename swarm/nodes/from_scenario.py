"""The nodes of a run, made from its scenario: one place for what the twin and the
processes build (each robot's start pose, rate and phase drawn from the seed, its group,
the walls; the observer's rate and noise; the supervisor's planned goals)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from swarm.core.abstraction import abstract_state
from swarm.core.drive import reference_point
from swarm.core.params import ControlParams, clearance_reach
from swarm.core.tick import obstacle_edges
from swarm.mission.groups import planned_goals
from swarm.mission.scenario import Goal, Scenario, initial_poses, robot_rates
from swarm.nodes.observer import ObserverNode
from swarm.nodes.robot import MIN_GAP_PERIODS, RobotConfig
from swarm.nodes.supervisor import START_TIMEOUT_S, SupervisorNode

__all__ = ["robot_configs", "robot_config", "dead_reckoning_control", "first_goals",
           "observer_node", "supervisor_node", "observer_clearance"]


def robot_configs(sc: Scenario, scope: str = "cells", cell_m: float = 1.0,
                  prefix: str = "swarm", probe_every: int = 0,
                  dt_s: float | None = None) -> list[RobotConfig]:
    """Every robot's configuration.

    Start poses, rates and phases are drawn from the scenario's seed, in robot order, so
    that the twin and each ``swarm agent --id I`` compute the same robot.

    Args:
        sc: the scenario.
        scope: "cells" or "all" (what each robot hears).
        cell_m: cell size for "cells".
        prefix: key prefix.
        probe_every: robots 0, K, 2K, ... time the arrival of the abstract state
            (0: none).
        dt_s: the twin's clock step: periods and phases are rounded to it.
    """
    rng = np.random.default_rng(sc.seed)
    poses = initial_poses(sc, rng)
    rates, phases = robot_rates(sc, rng)
    walls = obstacle_edges(sc.obstacles)
    group_of = {r: g for g, spec in enumerate(sc.group_specs()) for r in spec.robots}
    control = dead_reckoning_control(sc, rates)
    out = []
    for i in range(sc.robots):
        period, phase = 1.0 / float(rates[i]), float(phases[i])
        if dt_s is not None:
            steps = max(1, round(period / dt_s))
            period, phase = steps * dt_s, math.floor(phase * steps) / steps
        out.append(RobotConfig(
            rid=i, pose=tuple(float(v) for v in poses[i]), period_s=period, phase=phase,
            robot=sc.robot, control=control, group=group_of[i], prefix=prefix,
            walls=walls, scope=scope, cell_m=cell_m,
            latency_probe=probe_every > 0 and i % probe_every == 0, seed=sc.seed,
            estimator=sc.estimator, estimator_params=sc.estimator_params))
    return out


def dead_reckoning_control(sc: Scenario, rates: np.ndarray) -> ControlParams:
    """The scenario's control parameters with the dead-reckoning horizon at most twice the
    shortest time a robot drives the velocity it reported (:data:`MIN_GAP_PERIODS` of a
    period of the fastest robot, the fastest the range allows or of the rates drawn):
    dead reckoned that long, a neighbour stays within v_top * age of the point reckoned
    (docs/math.md section 6, "Under any load")."""
    fastest = max(float(sc.rate_hz[1]), float(np.max(rates)) if len(rates) else 0.0)
    horizon = min(sc.control.max_extrapolation_s, 2.0 * MIN_GAP_PERIODS / fastest)
    return replace(sc.control, max_extrapolation_s=horizon)


def robot_config(sc: Scenario, rid: int, **kw) -> RobotConfig:
    """One robot's configuration (see :func:`robot_configs`)."""
    return robot_configs(sc, **kw)[rid]


def first_goals(sc: Scenario) -> tuple[Goal, ...] | None:
    """The first group's goals when the scenario plans them (None: its own goals).

    Raises ValueError with a one-line reason when no plan exists."""
    if sc.plan is None:
        return None
    q0 = reference_point(initial_poses(sc, np.random.default_rng(sc.seed)), sc.robot.offset_m)
    goals, _ = planned_goals(sc, abstract_state(q0))
    return goals


def observer_node(sc: Scenario, prefix: str = "swarm", start_ns: int = 0,
                  rate_hz: float | None = None) -> ObserverNode:
    return ObserverNode(prefix, rate_hz or sc.observer_rate_hz, sc.observer_noise_m, sc.seed,
                        start_ns=start_ns, clearance=observer_clearance(sc))


def observer_clearance(sc: Scenario) -> tuple[float, float]:
    """(gain, reach) of the robots' clearance pushes, for the observer's stress."""
    return sc.control.clearance_gain, clearance_reach(sc.robot, sc.control)


def supervisor_node(sc: Scenario, prefix: str = "swarm", start_ns: int = 0,
                    expected: int | None = None, start_timeout_s: float = START_TIMEOUT_S,
                    goals0: tuple[Goal, ...] | None = None) -> SupervisorNode:
    return SupervisorNode(sc, goals0 if goals0 is not None else first_goals(sc), expected,
                          start_timeout_s, prefix, start_ns)
