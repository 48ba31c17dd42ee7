"""A robot's deadlock state: when it is stuck, and how it gets out (docs/math.md section 5,
"Deadlock").

:class:`Deadlock` is a plain object of the robot node.  Before each tick
:meth:`Deadlock.steer` says how to steer (:class:`swarm.core.tick.Steer`: nothing, a
tangent detour, or an escape round a cluster of bodies); after it :meth:`Deadlock.update`
takes the tick's result and returns the robot's events ("stuck", "free").  Both are pure
functions of what they are given and of the object's state, so a test drives them with
fixed inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from swarm.core.deadlock import detour_side, escape_direction
from swarm.core.params import ControlParams, RobotParams
from swarm.core.tick import FREE, Neighbours, Steer, TickResult
from swarm.wire import event_msg

__all__ = ["Deadlock", "ESCAPE_MARGIN_M", "obstacles_of"]

#: A robot going round bodies keeps this much more than epsilon from them; bodies closer
#: to each other than twice epsilon plus this leave no way between them.
ESCAPE_MARGIN_M = 0.05


def obstacles_of(nb: Neighbours, still_mps: float,
                 keep: frozenset[int] = frozenset()) -> list[tuple[int, float, float]]:
    """(id, x, y) of what will not move out of a robot's way: its bodies, the robots
    slower than ``still_mps`` (stuck themselves), and those of ``keep`` (the still robots
    an escape began with: it goes round them even once they move, or two robots escaping
    round each other would each see the other come and go)."""
    return [(int(i), float(p[0]), float(p[1]))
            for i, p, u, st in zip(nb.ids, nb.positions, nb.velocities, nb.static, strict=True)
            if st or i in keep or math.hypot(float(u[0]), float(u[1])) < still_mps]


class Deadlock:
    """When a robot is stuck, its detours and escapes (see the module's docstring).

    Stuck: the robot wants to move (|u*| >= stuck_min_speed) but moves at less than
    stuck_ratio |u*|, with rows active, for stuck_after_s; unless its group's L fell by
    more than stuck_progress meanwhile (slow, not stuck: robots sorting themselves out
    near the goal), for at most detour_max_s in all.  Then:

    - against a cluster of obstacles (bodies, and robots that stand still:
      :func:`swarm.core.deadlock.escape_direction`): it goes round the cluster on one side
      until its wish is clear of it, for at most escape_max_s;
    - else a tangent detour along the rows that block it, on the side that turns least
      away from u*, until nothing blocks u* or detour_max_s has passed.  The k-th detour
      of one stuck spell goes on for at least k stuck_after_s (at most detour_max_s) along
      the last blocking direction even where nothing blocks any more, so that the robot
      clears what stopped it instead of turning back into it the moment a row lets go.
      A detour that took the robot somewhere is followed, if it is stuck again, by one
      on the same side (it goes on round, as a wall follower does); one that did not, by
      one on the other side.

    Args:
        rid: the robot's id (for its events).
        control, robot: parameters.
    """

    def __init__(self, rid: int, control: ControlParams, robot: RobotParams) -> None:
        self.rid, self.control, self.robot = rid, control, robot
        self.stuck_ns = 0  # how long the robot has been stuck
        self.detour = 0  # the side of its detour (0: none)
        self.detours = 0  # detours and escapes so far
        self.until_ns = 0  # the detour ends then at the latest
        self.sides: list[int] = []  # the sides of the detours of this stuck spell
        self.hold_ns = 0  # until then a detour goes on even where nothing blocks
        self.hint: tuple[float, float] | None = None  # the last blocking direction
        self.start: tuple[float, float] = (0.0, 0.0)  # where the detour began
        self.moved = False  # the last detour took the robot somewhere
        self.told = False  # its stuck spell was told (an event)
        self.since_ns = 0  # when the told spell began
        self.stuck_l = 0.0  # the group's L when this robot's slow spell began
        self.slow_ns = 0  # how long its detour was put off while its group progressed
        self.escape_side = 0  # the side of an escape round bodies (0: none)
        self.escape_seeds: tuple[int, ...] = ()
        self.escape_ids: frozenset[int] = frozenset()  # what the escape goes round

    @property
    def escaping(self) -> bool:
        return self.escape_side != 0

    def stuck_for_s(self, now_ns: int) -> float:
        """How long the told stuck spell has lasted (0: none)."""
        return (now_ns - self.since_ns) * 1e-9 if self.told else 0.0

    def _obstacles(self, nb: Neighbours) -> list[tuple[int, float, float]]:
        keep = self.escape_ids if self.escaping else frozenset()
        return obstacles_of(nb, self.control.stuck_min_speed, keep)

    def _escape(self, q, wish, obstacles, side: int, seeds):
        return escape_direction(q, wish, obstacles, self.robot.epsilon + ESCAPE_MARGIN_M,
                                side, seeds or None)

    # -- before the tick ---------------------------------------------------------------
    def steer(self, now_ns: int, q, wish, nb: Neighbours) -> Steer:
        """How to steer this tick.

        Args:
            now_ns: the tick's time.
            q: (2,) the robot's P.
            wish: (2,) where it wants to go: its nominal at its last tick.
            nb: its neighbours: the bodies, and the robots that stand still, are what an
                escape goes round (:func:`obstacles_of`).
        """
        if not self.detour:
            return FREE
        if self.escaping:
            esc = self._escape(q, wish, self._obstacles(nb), self.escape_side,
                               self.escape_seeds)
            if esc is not None and now_ns < self.until_ns:
                return Steer(self.detour, None, esc.direction)
            self.escape_side = 0  # clear of the cluster (or given up): end it this tick
            self.until_ns = now_ns
            return Steer(self.detour)
        return Steer(self.detour, self.hint if now_ns < self.hold_ns else None)

    # -- after the tick ----------------------------------------------------------------
    def update(self, res: TickResult, now_ns: int, dt_s: float, q, wish, nb: Neighbours,
               group_l: Callable[[], float | None]) -> list[dict]:
        """Take the tick's result; returns the robot's events.

        Args:
            res: the tick's result.
            now_ns, dt_s: its time and the time since the previous tick.
            q: (2,) the robot's P now; wish: (2,) the tick's nominal u*.
            nb: as for :meth:`steer`.
            group_l: the group's L (None: next to a body or a wall, detour at once),
                asked only of a robot that is slow.
        """
        if self.detour:
            self._go_on(res, now_ns, q)
            return []
        control = self.control
        us = math.hypot(float(res.u_star[0]), float(res.u_star[1]))
        rep = res.report
        stuck = (res.mode in ("run", "rejoin") and us >= control.stuck_min_speed and
                 math.hypot(float(res.u[0]), float(res.u[1])) < control.stuck_ratio * us and
                 (rep.convergence_active or rep.safety_active > 0))
        if not stuck:
            return self._free(now_ns)
        big_l = group_l()
        if self.stuck_ns == 0 or self.stuck_l == math.inf:  # inf: not known yet
            self.stuck_l = math.inf if big_l is None else big_l
        self.stuck_ns += round(dt_s * 1e9)
        if self.stuck_ns < control.stuck_after_s * 1e9:
            return []
        if big_l is not None and big_l < (1.0 - control.stuck_progress) * self.stuck_l \
                and self.slow_ns < control.detour_max_s * 1e9:
            # slow, not stuck: in open space, its group still gets nearer its goal; watch
            # the next stretch, for at most detour_max_s in all
            self.slow_ns += self.stuck_ns
            self.stuck_ns = 0
            return []
        return self._start(res, now_ns, q, wish, nb)

    def _go_on(self, res: TickResult, now_ns: int, q) -> None:
        """A detour (or escape) under way: keep the blocking direction, end it when free
        of what blocked it or given up."""
        if res.blocked_from is not None:
            self.hint = res.blocked_from
        if self.escaping and res.mode == "detour" and now_ns < self.until_ns:
            return
        if res.mode != "detour" or now_ns >= self.until_ns:
            fx, fy = self.start
            self.moved = q is not None and math.hypot(
                float(q[0]) - fx, float(q[1]) - fy) >= 2.0 * self.robot.rho
            self.detour = 0
            self.escape_side = 0
            self.hold_ns = 0
            self.stuck_ns = 0 if res.mode != "detour" else self.stuck_ns

    def _free(self, now_ns: int) -> list[dict]:
        out = []
        if self.told:  # the end of a stuck spell
            out.append(event_msg(now_ns, "free", f"robot {self.rid} free again after "
                                 f"{len(self.sides)} detour(s)", robot=self.rid))
        self.stuck_ns = 0
        self.slow_ns = 0
        self.sides = []
        self.told = False
        return out

    def _start(self, res: TickResult, now_ns: int, q, wish, nb: Neighbours) -> list[dict]:
        control = self.control
        obstacles = self._obstacles(nb)
        esc = self._escape(q, wish, obstacles, 0, None) if control.detour else None
        side = 0
        if esc is not None:
            side = esc.side
        elif control.detour and res.blocked_from is not None:
            side = detour_side(res.u_star, res.blocked_from)
            if self.sides:
                last = self.sides[-1]
                # went somewhere and stuck again: on round that way; else the other side
                side = last if self.moved else -last
        out = []
        if not self.told:
            self.told = True
            self.since_ns = now_ns - self.stuck_ns
            how = "no detour" if not side else (
                f"{'escape round bodies' if esc else 'detour'} to the "
                f"{'left' if side > 0 else 'right'}")
            out.append(event_msg(now_ns, "stuck", f"robot {self.rid} stuck for "
                                 f"{self.stuck_ns * 1e-9:.1f} s: {how}", robot=self.rid,
                                 side=side, stuck_s=round(self.stuck_ns * 1e-9, 3)))
        if not side:
            return out
        self.sides.append(side)
        self.detour = side
        self.detours += 1
        self.hint = res.blocked_from
        self.start = (0.0, 0.0) if q is None else (float(q[0]), float(q[1]))
        if esc is not None:
            self.escape_side, self.escape_seeds = esc.side, esc.seeds
            self.escape_ids = frozenset(i for i, _, _ in obstacles)
            self.until_ns = now_ns + round(control.escape_max_s * 1e9)
            self.hold_ns = 0
        else:
            self.until_ns = now_ns + round(control.detour_max_s * 1e9)
            hold = min(control.detour_max_s, control.stuck_after_s * len(self.sides))
            self.hold_ns = now_ns + round(hold * 1e9)
        return out
