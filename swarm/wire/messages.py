"""Builders of every message kind: the only place a message map is made (docs/wire.md).

Each returns a plain dict of Python values (floats, ints, lists) that
:func:`swarm.wire.schema.validate` accepts for its kind (a test checks every builder).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from swarm.wire.schema import SCHEMA_VERSION

__all__ = ["robot_state_msg", "estimate_msg", "abstract_msg", "goal_msg", "trajectory_msg",
           "members_msg",
           "event_msg", "control_msg", "bodies_msg", "bodies_request", "bid_request", "bid_reply",
           "hub_time_msg"]

_V = SCHEMA_VERSION


def _f2(v) -> list[float]:
    return [float(v[0]), float(v[1])]


def _finite(v: float) -> float:
    return float(v) if math.isfinite(v) else 0.0


def robot_state_msg(
    rid: int, seq: int, t_ns: int, group: int, pose, p, tick, period_s: float, dt_s: float,
    age_abstract_s: float, age_neighbour_s: float, u=None, extra: dict | None = None,
) -> dict:
    """A robot's state after a control tick.

    Args:
        rid, seq, t_ns, group: who, which tick, when (the sender's clock), which group.
        pose: (x, y, psi) of the axle at ``t_ns``; ``p`` its reference point P.
        tick: the :class:`swarm.core.tick.TickResult` of the tick.
        period_s, dt_s: the robot's period and the time since its previous tick.
        age_abstract_s, age_neighbour_s: ages of what the tick used (-1: none).
        u: the inertial velocity of P at ``t_ns`` (None: the tick's own).
        extra: optional fields (``lat_abstract_ms``, ``tick_ms``, ``missed``, ...).
    """
    r = tick.report
    u = tick.u if u is None else u
    msg = {
        "schema": _V, "id": rid, "seq": seq, "t_ns": t_ns, "group": group,
        "pose": [float(pose[0]), float(pose[1]), float(pose[2])],
        "p": _f2(p), "u": _f2(u), "u_star": _f2(tick.u_star), "nu": _f2(tick.nu),
        "nu_star": _f2(tick.nu_star),
        "v_mps": float(tick.v), "omega_radps": float(tick.omega),
        "mode": tick.mode, "period_s": float(period_s), "dt_s": float(dt_s),
        "age_abstract_s": float(age_abstract_s), "age_neighbour_s": float(age_neighbour_s),
        "neighbours": int(tick.neighbours_in_range),
        "nu_star_violates": bool(tick.nu_star_violates),
        "qp": {
            "status": r.status, "conv_active": bool(r.convergence_active),
            "conv_relaxed": bool(r.convergence_relaxed), "safety_active": int(r.safety_active),
            "safety_relaxed": bool(r.safety_relaxed),
            "slack_c": _finite(r.slack_convergence), "slack_s": _finite(r.slack_safety),
        },
    }
    if extra:
        msg.update(extra)
    return msg


def abstract_msg(group: int, seq: int, t_ns: int, x, members: Sequence[int],
                 **optional: Any) -> dict:
    """A group's abstract state (``optional``: ``lat_in_ms``, ``invalid``)."""
    return {"schema": _V, "group": group, "seq": seq, "t_ns": t_ns,
            "x": [float(v) for v in x], "n": len(members), "members": [int(r) for r in members],
            **optional}


def estimate_msg(rid: int, seq: int, t_ns: int, group: int, p, u, est: dict) -> dict:
    """A robot's estimate between its states (consensus mode): who, which estimator step,
    when, its group, P and u as of ``t_ns``, and ``est`` (GroupEstimate.wire())."""
    return {"schema": _V, "id": rid, "seq": seq, "t_ns": t_ns, "group": group,
            "p": _f2(p), "u": _f2(u), "est": est}


def goal_msg(group: int, seq: int, t_ns: int, x, gains, index: int, final: bool,
             **optional: Any) -> dict:
    """A group's desired abstract state and gains (``optional``: ``invalid``)."""
    return {"schema": _V, "group": group, "seq": seq, "t_ns": t_ns,
            "x": [float(v) for v in x], "gains": [float(v) for v in gains],
            "index": int(index), "final": bool(final), **optional}


def trajectory_msg(group: int, seq: int, t_ns: int, t0_ns: int, t, x, m, gains,
                   lead_s: float = 0.0) -> dict:
    """A group's timed reference: knot times ``t`` (K,) in s from ``t0_ns``, knots ``x``
    (K, 5) and the spline's derivatives there ``m`` (K, 5), sent flat (docs/math.md
    section 12)."""
    return {"schema": _V, "group": group, "seq": seq, "t_ns": t_ns, "t0_ns": int(t0_ns),
            "t": [float(v) for v in t], "x": [float(v) for row in x for v in row],
            "m": [float(v) for row in m for v in row],
            "gains": [float(v) for v in gains], "lead_s": float(lead_s)}


def members_msg(group: int, seq: int, t_ns: int, members: Iterable[int]) -> dict:
    """A group's members; empty retires the group."""
    return {"schema": _V, "group": group, "seq": seq, "t_ns": t_ns,
            "members": [int(r) for r in members]}


def event_msg(t_ns: int, kind: str, text: str, **details: Any) -> dict:
    """An event (start, stop, a fault, a split, a merge, a stall...) with its details."""
    return {"schema": _V, "t_ns": t_ns, "kind": kind, "text": text, **details}


def control_msg(t_ns: int, command: str) -> dict:
    return {"schema": _V, "t_ns": t_ns, "command": command}


def bodies_msg(t_ns: int, seq: int, bodies: Iterable[tuple[int, float, float, int]]) -> dict:
    """Silent bodies, each ``(id, x, y, t_ns)``: P of its last state and that state's time."""
    return {"schema": _V, "t_ns": t_ns, "seq": seq,
            "bodies": [{"id": int(r), "x": float(x), "y": float(y), "t_ns": int(t)}
                       for r, x, y, t in bodies]}


def bodies_request(t_ns: int) -> dict:
    return {"schema": _V, "t_ns": t_ns}


def bid_request(auction: int, rnd: int, group: int, members: Sequence[int],
                unassigned: Sequence[int], centres, slot_group: Sequence[int],
                prices: Sequence[float], eps: float) -> dict:
    """One auction round: the prices of the slots, for the unassigned robots to bid on.

    ``centres`` (K, 2) is sent flat, ``[x0, y0, x1, y1, ...]``."""
    return {"schema": _V, "auction": int(auction), "round": int(rnd), "group": int(group),
            "members": [int(r) for r in members], "unassigned": [int(r) for r in unassigned],
            "centres": [float(v) for c in centres for v in c],
            "slot_group": [int(g) for g in slot_group], "prices": [float(v) for v in prices],
            "eps": float(eps)}


def bid_reply(rid: int, auction: int, rnd: int, slot: int, bid: float) -> dict:
    """A robot's answer to a round: its bid, or ``slot`` -1 when it holds a slot."""
    return {"schema": _V, "id": int(rid), "auction": int(auction), "round": int(rnd),
            "slot": int(slot), "bid": float(bid)}


def hub_time_msg(t_ns: int, synced: bool, hub: str, rtt_ms: float = -1.0) -> dict:
    """A hub's clock, in answer to a hub-time query (docs/security.md, "One clock")."""
    return {"schema": _V, "t_ns": int(t_ns), "synced": bool(synced), "hub": str(hub),
            "rtt_ms": float(rtt_ms)}
