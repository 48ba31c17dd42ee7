"""Ways out of a deadlock (docs/math.md section 5, "Deadlock"): which rows block a robot,
the tangent detour along them, and the escape around a cluster of bodies.

Pure functions on floats; the robot node's :class:`swarm.nodes.deadlock.Deadlock` decides
when a robot is stuck and which of these it follows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["blocking_direction", "detour_side", "detour_velocity", "escape_direction",
           "Escape"]


def blocking_direction(u_star, normals, bounds) -> tuple[float, float] | None:
    """Where the safety rows block u* from.

    A row n_j . u >= b_j blocks u* when u* breaks it and heads toward what it keeps off:
    n_j . u* < min(b_j, 0).  For a reciprocal row (b_j >= 0 within reach) that is any
    approach; for a barrier row (b_j < 0 above the safety distance, docs/math.md
    section 6) an approach faster than the barrier allows.  The blocking rows push back
    along their n_j; their sum, normalised, is the direction the blockers are seen from.

    Args:
        u_star: (2,) the robot's nominal velocity.
        normals, bounds: the safety rows (:func:`swarm.core.tick.safety_rows`, walls).

    Returns:
        (2,) unit vector pointing from the blockers toward the robot, or None.
    """
    ux, uy = float(u_star[0]), float(u_star[1])
    sx = sy = 0.0
    for (nx, ny), b in zip(normals, bounds, strict=True):
        if nx * ux + ny * uy < min(b, 0.0):
            sx += nx
            sy += ny
    r = math.hypot(sx, sy)
    if r < 1e-9:
        return None
    return sx / r, sy / r


def detour_velocity(u_star, blocked: tuple[float, float], side: int,
                    v_max: float) -> tuple[float, float]:
    """The nominal velocity of a tangent detour: along the tangent of the blockers on one
    side, at the speed of u* (at most v_max).

    ``side`` +1 turns the blocking direction n by +90 degrees, -1 by -90 degrees; a robot
    keeps its side for the whole detour, so that it goes round, not back and forth.
    """
    nx, ny = blocked
    tx, ty = (-ny, nx) if side > 0 else (ny, -nx)
    speed = min(math.hypot(float(u_star[0]), float(u_star[1])), v_max)
    return speed * tx, speed * ty


def detour_side(u_star, blocked: tuple[float, float]) -> int:
    """The side of a detour that turns least away from u*: +1 if u* points left of the
    blocking direction's inward normal, -1 if right, +1 (left, a fixed rule) if dead on."""
    nx, ny = blocked
    cross = nx * float(u_star[1]) - ny * float(u_star[0])
    return -1 if cross < -1e-6 * math.hypot(float(u_star[0]), float(u_star[1])) else 1


@dataclass(frozen=True, slots=True)
class Escape:
    """One step of an escape round a cluster of obstacles.

    direction: (2,) unit vector to drive along; side: +1 round the cluster's left edge
    (as seen along the wish), -1 its right; seeds: the ids of the obstacles it started
    against (the cluster is grown from them at every step, so that it stays the same
    cluster)."""

    direction: tuple[float, float]
    side: int
    seeds: tuple[int, ...]


def _cluster(pts: list[tuple[float, float]], seeds: list[int], radius: float) -> set[int]:
    """The obstacles joined to ``seeds`` by gaps narrower than 2 radius (impassable)."""
    out, todo = set(seeds), list(seeds)
    while todo:
        ax, ay = pts[todo.pop()]
        for j, (bx, by) in enumerate(pts):
            if j not in out and math.hypot(bx - ax, by - ay) < 2.0 * radius:
                out.add(j)
                todo.append(j)
    return out


def _blocked_cone(q, ga: float, pts, members: set[int], radius: float):
    """The union of the angles (relative to ``ga``) the grown obstacles cover, as seen
    from q: merged intervals, sorted."""
    qx, qy = q
    iv = []
    for k in members:
        bx, by = pts[k]
        d = math.hypot(bx - qx, by - qy)
        half = math.pi / 2 if d <= radius else math.asin(radius / d)
        c = (math.atan2(by - qy, bx - qx) - ga + math.pi) % (2 * math.pi) - math.pi
        iv.append((c - half, c + half))
    iv.sort()
    merged = [list(iv[0])]
    for a, b in iv[1:]:
        if a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return merged


def escape_direction(q, wish, obstacles: Sequence[tuple[int, float, float]], radius: float,
                     side: int = 0, seeds: Sequence[int] | None = None,
                     margin_rad: float = 0.15, touch_m: float = 0.15) -> Escape | None:
    """The way round the cluster of obstacles that blocks a robot's wish (docs/math.md
    section 5, "Deadlock").

    Obstacles (bodies, and robots that stand still) closer to each other than 2 ``radius``
    leave no way between them: they form a cluster, grown from the ones the robot is
    against (``seeds``; at the first step those within radius + ``touch_m`` of q).  Seen
    from q, each grown obstacle covers an angle; while the wish points into the cluster's
    cone, the robot heads just past the cone's edge on its side, chosen at the first step
    as the edge nearer the wish and kept: it goes round the cluster as a bug algorithm
    follows an obstacle, and the cone's edge turns as it moves, so it never heads back.

    Args:
        q: (2,) the robot's reference point.
        wish: (2,) the velocity it would drive (u*).
        obstacles: (id, x, y) of the bodies and the still robots it knows.
        radius: how close it may come to an obstacle, m (epsilon plus a margin).
        side: 0 at the first step, then the side returned.
        seeds: None at the first step, then the seeds returned.
        margin_rad: how far past the cone's edge to head, rad.
        touch_m: at the first step, the obstacles within radius + this are the seeds.

    Returns:
        The step, or None when nothing is to be escaped: no seed, the wish is clear of
        the cluster, or the cluster surrounds the robot.
    """
    qx, qy = float(q[0]), float(q[1])
    wx, wy = float(wish[0]), float(wish[1])
    if math.hypot(wx, wy) < 1e-9 or not obstacles:
        return None
    ids = [int(o[0]) for o in obstacles]
    pts = [(float(o[1]), float(o[2])) for o in obstacles]
    if seeds:
        wanted = set(seeds)
        start = [k for k, i in enumerate(ids) if i in wanted]
    else:
        start = [k for k, (bx, by) in enumerate(pts)
                 if math.hypot(bx - qx, by - qy) <= radius + touch_m]
    if not start:
        return None
    ga = math.atan2(wy, wx)
    cone = _blocked_cone((qx, qy), ga, pts, _cluster(pts, start, radius), radius)
    hit = next((m for m in cone if m[0] <= 0.0 <= m[1]), None)
    if hit is None or hit[1] - hit[0] >= 2 * math.pi - 1e-6:
        return None
    if side == 0:
        side = 1 if hit[1] <= -hit[0] else -1
    a = ga + (hit[1] + margin_rad if side > 0 else hit[0] - margin_rad)
    return Escape((math.cos(a), math.sin(a)), side, tuple(ids[k] for k in start))
