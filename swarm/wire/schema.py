"""Every message kind, defined once: its fields, their types and ranges (docs/wire.md).

One definition serves three purposes: :func:`validate` checks a decoded message against
it, :data:`JSON_SCHEMAS` is generated from it (the MCAP schema records, the docs), and the
builders of :mod:`swarm.wire.messages` are tested against it.  The JSON Schemas follow
the rules of the viewers' schema parsers (Foxglove, Lichtblick): every property has a
``type``, no ``const``, no untyped ``enum``, no arrays of arrays, and every object lists
its properties.

Pure: msgpack is decoded elsewhere; nothing here knows Zenoh.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

__all__ = [
    "SCHEMA_VERSION", "WireError", "MAX_ID", "MAX_ABS", "MAX_BODIES", "MODES", "EST_CHANNELS",
    "MAX_KNOTS",
    "QP_STATUSES", "KINDS", "FAULT_EVENTS", "ROBOT_EVENTS", "SPECS", "JSON_SCHEMAS",
    "validate", "DecodeCounter",
    "Num", "Int", "Bool", "Str", "Vec", "NumList", "Ids", "Obj", "ObjList", "Kind",
]

#: Version of the payloads; a receiver drops any other.  2: bodies as objects, typed
#: event details, auction queries and replies validated like every other message.
#: 3: the clearance stress (an abstract state's ``stress``, the estimator's eight
#: channels), the mode "rejoin", the events "cut-off" and "rejoined", the trajectory.
SCHEMA_VERSION = 3
MAX_ID = 1_000_000
MAX_BODIES = 10_000  # silent bodies in one message
MAX_ABS = 1e6  # positions, velocities: anything larger is hostile or broken
#: Values a robot's estimate averages (swarm.core.consensus.CHANNELS): five moments, three
#: of the clearance stress
EST_CHANNELS = 8
_MAX_LIST = 100_000

#: A robot's mode (the ``mode`` of its state): "run" (the control law drove it),
#: "watchdog" (its abstract state, its goal or every live neighbour's state was stale: it
#: stopped), "no-group" (nothing to
#: steer by yet), "fallback" (the QP failed: it stopped), "detour" (stuck behind a body or
#: a neighbour, it leaves by the detour rule of docs/math.md section 5), "warmup" (its own
#: estimate of the abstract state is still settling: it holds still), "rejoin" (consensus
#: mode: cut off from its group, it heads for its goal's centroid, docs/consensus.md).
MODES = ("run", "watchdog", "no-group", "fallback", "detour", "warmup", "rejoin")
QP_STATUSES = ("solved", "relaxed", "fallback")


class WireError(ValueError):
    """A payload that does not fit the schema."""


# --- field types -------------------------------------------------------------------------

class _T:
    """A field type: ``check(value, name)`` raises WireError, ``json()`` is its schema."""

    __slots__ = ("desc",)

    def __init__(self, desc: str = "") -> None:
        self.desc = desc

    def _with_desc(self, s: dict) -> dict:
        if self.desc:
            s["description"] = self.desc
        return s


class Num(_T):
    """A finite number in [lo, hi] (ints accepted; bools not)."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo: float = -MAX_ABS, hi: float = MAX_ABS, desc: str = "") -> None:
        super().__init__(desc)
        self.lo, self.hi = lo, hi

    def check(self, v: Any, name: str) -> None:
        if v.__class__ is float:
            if self.lo <= v <= self.hi:  # NaN fails both comparisons
                return
            raise WireError(f"{name}: non-finite or out of range")
        if v.__class__ is not int:
            raise WireError(f"{name}: expected a number")
        if not self.lo <= v <= self.hi:
            raise WireError(f"{name}: out of range")

    def json(self) -> dict:
        return self._with_desc({"type": "number"})


class Int(_T):
    """An integer in [lo, hi] (not a bool, not a float)."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo: int = 0, hi: int = 2**63 - 1, desc: str = "") -> None:
        super().__init__(desc)
        self.lo, self.hi = lo, hi

    def check(self, v: Any, name: str) -> None:
        if v.__class__ is not int or not self.lo <= v <= self.hi:
            raise WireError(f"{name}: expected an integer in [{self.lo}, {self.hi}]")

    def json(self) -> dict:
        return self._with_desc({"type": "integer", "minimum": self.lo, "maximum": self.hi})


class Bool(_T):
    __slots__ = ()

    def check(self, v: Any, name: str) -> None:
        if v is not True and v is not False:
            raise WireError(f"{name}: expected a bool")

    def json(self) -> dict:
        return self._with_desc({"type": "boolean"})


class Str(_T):
    """A string of at most ``maxlen`` characters, one of ``choices`` if given."""

    __slots__ = ("choices", "maxlen")

    def __init__(self, choices: tuple[str, ...] | None = None, maxlen: int = 64,
                 desc: str = "") -> None:
        super().__init__(desc)
        self.choices, self.maxlen = choices, maxlen

    def check(self, v: Any, name: str) -> None:
        if v.__class__ is not str or len(v) > self.maxlen or (
                self.choices is not None and v not in self.choices):
            raise WireError(f"{name}: expected a string"
                            + (f" in {self.choices}" if self.choices else ""))

    def json(self) -> dict:
        s: dict = {"type": "string", "maxLength": self.maxlen}
        if self.choices is not None:
            s["enum"] = list(self.choices)
        return self._with_desc(s)


def _numbers(v: Any, name: str, lim: float) -> None:
    for e in v:
        c = e.__class__
        if c is float:
            if -lim <= e <= lim:  # NaN fails both comparisons
                continue
            raise WireError(f"{name}: non-finite or out of range")
        if c is not int:
            raise WireError(f"{name}: expected numbers")
        if not -lim <= e <= lim:
            raise WireError(f"{name}: out of range")


class Vec(_T):
    """Exactly ``n`` finite numbers, each within +-lim."""

    __slots__ = ("n", "lim")

    def __init__(self, n: int, lim: float = MAX_ABS, desc: str = "") -> None:
        super().__init__(desc)
        self.n, self.lim = n, lim

    def check(self, v: Any, name: str) -> None:
        if (v.__class__ is not list and v.__class__ is not tuple) or len(v) != self.n:
            raise WireError(f"{name}: expected {self.n} numbers")
        _numbers(v, name, self.lim)

    def json(self) -> dict:
        return self._with_desc({"type": "array", "items": {"type": "number"},
                                "minItems": self.n, "maxItems": self.n})


class NumList(_T):
    """Up to ``maxlen`` finite numbers, each within +-lim."""

    __slots__ = ("maxlen", "lim")

    def __init__(self, maxlen: int = _MAX_LIST, lim: float = MAX_ABS, desc: str = "") -> None:
        super().__init__(desc)
        self.maxlen, self.lim = maxlen, lim

    def check(self, v: Any, name: str) -> None:
        if (v.__class__ is not list and v.__class__ is not tuple) or len(v) > self.maxlen:
            raise WireError(f"{name}: expected a list of at most {self.maxlen} numbers")
        _numbers(v, name, self.lim)

    def json(self) -> dict:
        return self._with_desc({"type": "array", "items": {"type": "number"},
                                "maxItems": self.maxlen})


class Ids(_T):
    """A list of integers in [lo, hi] (robot or group ids, slots)."""

    __slots__ = ("lo", "hi", "maxlen")

    def __init__(self, lo: int = 0, hi: int = MAX_ID, maxlen: int = MAX_ID,
                 desc: str = "") -> None:
        super().__init__(desc)
        self.lo, self.hi, self.maxlen = lo, hi, maxlen

    def check(self, v: Any, name: str) -> None:
        if (v.__class__ is not list and v.__class__ is not tuple) or len(v) > self.maxlen:
            raise WireError(f"{name}: expected a list of ids")
        lo, hi = self.lo, self.hi
        for e in v:
            if e.__class__ is not int or not lo <= e <= hi:
                raise WireError(f"{name}: expected ids in [{lo}, {hi}]")

    def json(self) -> dict:
        return self._with_desc({"type": "array", "maxItems": self.maxlen, "items": {
            "type": "integer", "minimum": self.lo, "maximum": self.hi}})


class Obj(_T):
    """A map with ``required`` and ``optional`` fields (unknown fields are ignored, so that
    a newer sender's extra fields do not break an older receiver)."""

    __slots__ = ("required", "optional", "_req", "_opt")

    def __init__(self, required: dict[str, _T], optional: dict[str, _T] | None = None,
                 desc: str = "") -> None:
        super().__init__(desc)
        self.required = required
        self.optional = optional or {}
        self._req = tuple(required.items())
        self._opt = tuple(self.optional.items())

    def check(self, v: Any, name: str = "") -> None:
        if v.__class__ is not dict:
            raise WireError(f"{name or 'payload'}: expected a map")
        get = v.get
        for k, t in self._req:
            x = get(k, _MISSING)
            if x is _MISSING:
                raise WireError(f"{_join(name, k)}: missing")
            t.check(x, _join(name, k))
        for k, t in self._opt:
            x = get(k, _MISSING)
            if x is not _MISSING:
                t.check(x, _join(name, k))

    def json(self) -> dict:
        props = {k: t.json() for k, t in (*self._req, *self._opt)}
        return self._with_desc({"type": "object", "properties": props,
                                "required": list(self.required)})


class ObjList(_T):
    """A list of up to ``maxlen`` maps of one type."""

    __slots__ = ("item", "maxlen")

    def __init__(self, item: Obj, maxlen: int = _MAX_LIST, desc: str = "") -> None:
        super().__init__(desc)
        self.item, self.maxlen = item, maxlen

    def check(self, v: Any, name: str) -> None:
        if (v.__class__ is not list and v.__class__ is not tuple) or len(v) > self.maxlen:
            raise WireError(f"{name}: expected a list of at most {self.maxlen} maps")
        for e in v:
            self.item.check(e, f"{name}[]")

    def json(self) -> dict:
        return self._with_desc({"type": "array", "maxItems": self.maxlen,
                                "items": self.item.json()})


_MISSING = object()


def _join(a: str, b: str) -> str:
    return f"{a}.{b}" if a else b


class Kind:
    """One message kind: its name and its top-level map (the schema version is checked
    for every kind by :func:`validate`)."""

    __slots__ = ("name", "body", "title")

    def __init__(self, name: str, title: str, required: dict[str, _T],
                 optional: dict[str, _T] | None = None) -> None:
        self.name, self.title = name, title
        self.body = Obj({"schema": Int(SCHEMA_VERSION, SCHEMA_VERSION,
                                       "schema version of the payload"), **required},
                        optional)

    def subset(self, name: str, title: str, fields: tuple[str, ...],
               optional: tuple[str, ...] = ()) -> Kind:
        """The kind restricted to ``fields`` and the ``optional`` fields (what a receiver
        that reads only those checks: every field it reads must be among them)."""
        req = {k: self.body.required[k] for k in fields}
        return Kind(name, title, req, {k: self.body.optional[k] for k in optional})

    def json(self) -> dict:
        s = self.body.json()
        s["title"] = f"swarm.{self.name}"
        s["description"] = self.title
        return s


# --- the kinds ----------------------------------------------------------------------------

_ID = Int(0, MAX_ID, "robot id")
_GROUP = Int(0, MAX_ID, "group id")
_T_NS = Int(0, 2**63 - 1, "sender's clock at sending, ns")
_SEQ = Int(0, 2**63 - 1, "sequence number of the sender")
_X = Vec(5, desc="abstract state [mu1 m, mu2 m, theta rad, s1 m^2, s2 m^2]")

_QP = Obj(desc="what the tick's QP did", required={
    "status": Str(QP_STATUSES, desc="solved, relaxed (a slack was needed) or fallback"),
    "conv_active": Bool(desc="the convergence row a_i . u >= 0 is active"),
    "conv_relaxed": Bool(desc="the convergence row needed its slack"),
    "safety_active": Int(0, MAX_ID, "active safety rows"),
    "safety_relaxed": Bool(desc="the safety rows needed their slack"),
    "slack_c": Num(0.0, desc="the convergence row's slack"),
    "slack_s": Num(0.0, desc="the safety rows' shared slack, m/s"),
})

_EST = Obj(desc="the robot's own estimate of its group (consensus mode, docs/consensus.md)",
           required={
               "z": Vec(EST_CHANNELS, MAX_ABS * MAX_ABS, "estimate of the group's mean moments "
                                              "(x, y, x^2, x y, y^2), m and m^2, and of "
                                              "its robots' mean clearance stress (Txx, "
                                              "Txy, Tyy), m^2/s"),
               "eta": Vec(EST_CHANNELS, MAX_ABS * MAX_ABS, "the estimator's integral state"),
               "degree": Int(0, MAX_ID, "neighbours the estimate used this tick"),
               "n": Int(0, MAX_ID, "the group's size as this robot counts it (the flood)"),
               "heard": Ids(desc="robots of its group heard of (directly or relayed)"),
               "beats": Ids(0, 2**63 - 1, desc="their highest heartbeats (state seq), in "
                                                "the order of heard"),
           }, optional={
               "x": Vec(5, desc="the abstract state it steers by [mu1 m, mu2 m, theta rad, "
                                "s1 m^2, s2 m^2] (absent while unusable)"),
           })

ROBOT_STATE = Kind("robot_state", "a robot's state after its control tick", {
    "id": _ID,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "group": Int(-1, MAX_ID, "group id, -1 before the first membership"),
    "pose": Vec(3, desc="axle x m, y m, heading psi rad, as of t_ns"),
    "p": Vec(2, desc="reference point P, m, as of t_ns"),
    "u": Vec(2, desc="inertial velocity of P, m/s, as of t_ns"),
    "u_star": Vec(2, desc="the tick's unconstrained optimum, inertial, m/s"),
    "nu": Vec(2, desc="the tick's velocity in the group frame, m/s"),
    "nu_star": Vec(2, desc="nu* in the group frame, m/s"),
    "v_mps": Num(desc="forward speed of the axle, m/s"),
    "omega_radps": Num(desc="turn rate, rad/s"),
    "mode": Str(MODES, desc="what drove the robot this tick (swarm.wire.schema.MODES)"),
    "period_s": Num(0.0, 3600.0, "the robot's control period"),
    "dt_s": Num(0.0, 3600.0, "time since the previous tick"),
    "age_abstract_s": Num(-1.0, 1e9, "age of the abstract state the tick used (-1: none)"),
    "age_neighbour_s": Num(-1.0, 1e9, "median age of the neighbours' states in range "
                                      "(-1: none)"),
    "neighbours": Int(0, MAX_ID, "neighbours in range"),
    "nu_star_violates": Bool(desc="a_i . nu* < 0 (Proposition 1 fails here)"),
    "qp": _QP,
}, {
    "lat_abstract_ms": Num(-1.0, 1e9, "median one-way latency of the abstract states since "
                                      "the previous tick (latency probes; -1: none)"),
    "lat_neighbour_ms": Num(-1.0, 1e9, "median age of the neighbours' states when read at "
                                       "the tick, since the previous tick (-1: none)"),
    "tick_ms": Num(-1.0, 1e9, "the tick's computation, from its start to sending"),
    "missed": Int(desc="ticks skipped so far (too late for them)"),
    "cut": Int(desc="ticks so far that came after the drive watchdog had stopped the wheels "
                    "(docs/math.md section 6, \"Under any load\")"),
    "invalid": Int(desc="malformed messages this process dropped so far"),
    "pid": Int(desc="the robot process's id"),
    "lost": Int(desc="outgoing states dropped so far by an injected loss"),
    "stuck_s": Num(0.0, 1e9, "how long the robot has been stuck (0: it is not)"),
    "idle": Bool(desc="waiting for its first goal: it ticks every 0.25 s "
                      "(swarm.nodes.robot.IDLE_PERIOD_S), not at its rate"),
    "detours": Int(desc="detours this robot started since it began"),
    "clock_offset_ms": Num(-1e9, 1e9, "the robot process's clock: the swarm's time minus "
                                      "its own wall clock (docs/security.md, \"One clock\")"),
    "clock_rtt_ms": Num(0.0, 1e9, "round trip of the hub-time query that offset rests on"),
    "est": _EST,
})

ESTIMATE = Kind("estimate", "a robot's estimate between its states (consensus mode, at "
                           "[estimator] rate_hz)", {
    "id": _ID,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "group": Int(-1, MAX_ID, "group id, -1 before the first membership"),
    "p": Vec(2, desc="reference point P, m, as of t_ns"),
    "u": Vec(2, desc="inertial velocity of P, m/s, as of t_ns"),
    "est": _EST,
})

ABSTRACT = Kind("abstract", "a group's abstract state, computed by the observer", {
    "group": _GROUP,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "x": _X,
    "n": Int(3, MAX_ID, "robots in the estimate"),
    "members": Ids(desc="ids of those robots"),
}, {
    "lat_in_ms": Num(-1.0, 1e9, "median one-way latency of the robots' states to the "
                                "observer since its previous step (-1: none)"),
    "stress": Vec(3, desc="the group's clearance stress (Txx, Txy, Tyy), m^2/s, inertial "
                          "(docs/math.md section 6)"),
    "reach": Num(0.0, 1e6, "how far out its farthest robot is: max sqrt(x_i^2/s1 + "
                           "y_i^2/s2), standard deviations (docs/math.md section 12)"),
    "invalid": Int(desc="malformed messages the observer dropped so far"),
})

GOAL = Kind("goal", "a group's desired abstract state, from the supervisor", {
    "group": _GROUP,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "x": _X,
    "gains": Vec(5, desc="diagonal of K, 1/s"),
    "index": Int(0, MAX_ID, "index of the goal in the group's list"),
    "final": Bool(desc="the last goal of the mission"),
}, {
    "invalid": Int(desc="malformed messages the supervisor dropped so far"),
})

#: The most knots a trajectory message may hold.
MAX_KNOTS = 20_000

TRAJECTORY = Kind("trajectory", "a group's timed reference x_d(t), from the supervisor "
                                "(docs/math.md section 12)", {
    "group": _GROUP,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "t0_ns": Int(0, 2**63 - 1, "the trajectory's time origin on the swarm's clock, ns"),
    "t": NumList(MAX_KNOTS, desc="knot times, s from t0_ns, increasing"),
    "x": NumList(5 * MAX_KNOTS, desc="the knots, flat [mu1, mu2, theta, s1, s2, ...] "
                                     "(theta unwrapped mod pi along the knots)"),
    "m": NumList(5 * MAX_KNOTS, desc="the cubic Hermite spline's derivatives at the knots, "
                                     "flat like x, per s"),
    "gains": Vec(5, desc="diagonal of K, 1/s"),
    "lead_s": Num(0.0, 1e9, "the lead-in from the group's state to the first given knot "
                            "(its tracking error is not counted)"),
})

MEMBERS = Kind("members", "a group's members (empty: the group is retired)", {
    "group": _GROUP,
    "seq": _SEQ,
    "t_ns": _T_NS,
    "members": Ids(desc="robot ids; empty: the group is retired"),
})

EVENT = Kind("event", "something that happened in the run", {
    "t_ns": _T_NS,
    "kind": Str(desc="start, stop, net-fault, cpu-load, drop, freeze, stall-robot, "
                     "resume-robot, kill-observer, restart-observer, kill-hub, restart-hub, "
                     "split, split-rule, merge, stall, stall-end (a group), stuck, free, "
                     "cut-off, rejoined (a robot)"),
    "text": Str(maxlen=1000, desc="what happened, in words"),
}, {
    "robot": Int(0, MAX_ID, "the robot concerned (a fault, a stall)"),
    "robots": Int(0, MAX_ID, "robots alive at the start"),
    "group": Int(0, MAX_ID, "the group concerned (a split)"),
    "groups": Int(0, MAX_ID, "groups merged away"),
    "rule": Str(("auction", "stochastic"), desc="how a split assigned the robots"),
    "rounds": Int(desc="auction rounds of a split"),
    "messages": Int(desc="queries and replies of a split"),
    "time_s": Num(0.0, 1e9, "how long a split took"),
    "out": Ids(desc="robots that left an auction (no answer in time)"),
    "unfinished": Ids(desc="robots the auction could not place"),
    "members": Ids(desc="the robots of a stochastic split"),
    "probs": NumList(lim=1.0, desc="odds of each subgroup (stochastic split)"),
    "new_groups": Ids(desc="ids of the subgroups (stochastic split)"),
    "side": Int(-1, 1, "the side of a stuck robot's detour: 1 left, -1 right"),
    "stuck_s": Num(0.0, 1e9, "how long the robot had been stuck"),
    "L": Num(0.0, 1e12, "the group's Lyapunov function 1/2 x~^T K x~ (a stall)"),
})

CONTROL = Kind("control", "a command to a process", {
    "t_ns": _T_NS,
    "command": Str(desc="what to do"),
})

_BODY = Obj({"id": _ID, "x": Num(desc="P, m"), "y": Num(desc="P, m"),
             "t_ns": Int(0, 2**63 - 1, "the time of that state, ns")},
            desc="a silent body: P of its last state and that state's t_ns")

BODIES = Kind("bodies", "silent bodies: robots whose token is gone, where they stopped", {
    "t_ns": _T_NS,
    "seq": _SEQ,
    "bodies": ObjList(_BODY, MAX_BODIES, "every silent body known"),
})

BODIES_REQUEST = Kind("bodies_request", "the observer asks a robot for the bodies it holds", {
    "t_ns": _T_NS,
})

BID_REQUEST = Kind("bid_request", "one round of a split auction (docs/wire.md)", {
    "auction": Int(desc="the auction's id"),
    "round": Int(desc="the round, from 0"),
    "group": Int(0, MAX_ID, "the group being split"),
    "members": Ids(desc="robots still in the auction"),
    "unassigned": Ids(desc="robots without a slot: they bid"),
    "centres": NumList(desc="centre of each subgroup's first goal, flat [x0, y0, x1, y1...]"),
    "slot_group": Ids(0, MAX_ID, desc="subgroup of each slot"),
    "prices": NumList(desc="price of each slot"),
    "eps": Num(1e-12, MAX_ABS, "the round's bid increment"),
})

BID_REPLY = Kind("bid_reply", "a robot's answer to an auction round", {
    "id": _ID,
    "auction": Int(desc="the auction's id"),
    "round": Int(desc="the round answered"),
    "slot": Int(-1, MAX_ID, "the slot bid for; -1: holding one"),
    "bid": Num(desc="the price bid"),
})

HUB_TIME = Kind("hub_time", "a hub's clock, the reply to a hub-time query (docs/security.md)", {
    "t_ns": Int(0, 2**63 - 1, "the swarm's time at the hub when it answered, ns"),
    "synced": Bool(desc="the hub's clock is the swarm's: a root hub, or synced to one"),
    "hub": Str(desc="the hub's Zenoh id"),
}, {
    "rtt_ms": Num(-1.0, 1e9, "round trip of the hub's own estimate against the hub it "
                            "takes its clock from (-1: a root hub)"),
})

#: The kinds of event each event key carries: ``{prefix}/event/{kind}`` carries events of
#: that kind, and ``{prefix}/event/fault`` the faults.  A receiver drops any other pairing,
#: so that the right to publish on a key (docs/security.md) is the right to one kind.
FAULT_EVENTS = ("drop", "freeze", "stall-robot", "resume-robot", "kill-observer",
                "restart-observer", "kill-hub", "restart-hub", "net-fault", "cpu-load")
#: The events a robot publishes under its own key ``{prefix}/robot/{id}/event``.
ROBOT_EVENTS = ("stuck", "free", "cut-off", "rejoined")

_KINDS: tuple[Kind, ...] = (ROBOT_STATE, ESTIMATE, ABSTRACT, GOAL, TRAJECTORY, MEMBERS, EVENT,
                            CONTROL, BODIES, BODIES_REQUEST, BID_REQUEST, BID_REPLY, HUB_TIME)
#: The kinds published (each has keys, :mod:`swarm.wire.keys`), and the query kinds.
KINDS = ("robot_state", "estimate", "abstract", "goal", "trajectory", "members", "event",
         "control", "bodies")

#: What a receiver that reads only a few fields checks (a robot reads a neighbour's id,
#: time, group, P and u; the abstract state without its member list).
ROBOT_STATE_BRIEF = ROBOT_STATE.subset("robot_state_brief", "the fields a neighbour reads",
                                       ("id", "t_ns", "group", "p", "u"))
ABSTRACT_BRIEF = ABSTRACT.subset("abstract_brief", "the fields a robot reads",
                                 ("group", "seq", "t_ns", "x", "n"), ("stress", "reach"))

SPECS: dict[str, Kind] = {k.name: k for k in (*_KINDS, ROBOT_STATE_BRIEF, ABSTRACT_BRIEF)}

#: The JSON Schema of each kind (MCAP schema records, docs/wire.md).
JSON_SCHEMAS: dict[str, dict] = {k.name: k.json() for k in _KINDS}


def _abstract_ranges(m: dict) -> None:
    x = m["x"]
    if not (x[3] >= x[4] >= 0.0):
        raise WireError("x: needs s1 >= s2 >= 0")
    if not -math.pi / 2 - 1e-9 <= x[2] <= math.pi / 2 + 1e-9:
        raise WireError("x: theta must be in (-pi/2, pi/2]")


def _abstract_members(m: dict) -> None:
    _abstract_ranges(m)
    if len(m["members"]) != m["n"]:
        raise WireError("members: length must equal n")


def _goal_ranges(m: dict) -> None:
    x, g = m["x"], m["gains"]
    if not (x[3] > 0.0 and x[4] > 0.0):
        raise WireError("x: s1, s2 must be > 0")
    if not all(v > 0 for v in g):
        raise WireError("gains: must be > 0")


def _trajectory_knots(m: dict) -> None:
    t, x = m["t"], m["x"]
    if len(t) < 2 or len(x) != 5 * len(t) or len(m["m"]) != len(x):
        raise WireError("t, x, m: at least 2 knots, five numbers each in x and in m")
    if any(b <= a for a, b in zip(t, t[1:], strict=False)):
        raise WireError("t: the knot times must increase")
    if not all(x[5 * k + 3] > 0.0 and x[5 * k + 4] > 0.0 for k in range(len(t))):
        raise WireError("x: s1, s2 must be > 0 at every knot")
    if not all(v > 0 for v in m["gains"]):
        raise WireError("gains: must be > 0")


def _bid_shapes(m: dict) -> None:
    c, sg, pr = m["centres"], m["slot_group"], m["prices"]
    if len(c) % 2 or not c:
        raise WireError("centres: expected x, y pairs")
    if len(sg) != len(pr) or any(g >= len(c) // 2 for g in sg):
        raise WireError("slot_group, prices: one of each per slot, groups among the centres")


def _state_estimate(m: dict) -> None:
    e = m.get("est")
    if e is not None and len(e["heard"]) != len(e["beats"]):
        raise WireError("est.heard, est.beats: one heartbeat per robot heard of")


#: Checks across fields, after the fields themselves.
_CROSS = {"abstract": _abstract_members, "abstract_brief": _abstract_ranges,
          "goal": _goal_ranges, "trajectory": _trajectory_knots, "bid_request": _bid_shapes,
          "robot_state": _state_estimate,
          "estimate": _state_estimate}


def validate(m: Any, kind: str) -> dict:
    """Check a decoded message map of ``kind``; returns it, or raises WireError.

    The schema version, every field's type and range, and the checks across fields (the
    abstract state's conventions, docs/math.md section 1; a goal's positive shape).
    """
    check_header(m)
    spec = SPECS.get(kind)
    if spec is None:
        raise WireError(f"unknown kind {kind!r}")
    return run_checks(m, kind, spec.body.check)


def check_header(m: Any) -> None:
    """WireError unless ``m`` is a map of this schema version (every kind's first check)."""
    if m.__class__ is not dict:
        raise WireError("payload is not a map")
    v = m.get("schema")
    if v.__class__ is not int or v != SCHEMA_VERSION:
        raise WireError(f"schema version {v!r} is not {SCHEMA_VERSION}")


def run_checks(m: dict, kind: str, body_check: Callable[[dict], None]) -> dict:
    """Run a kind's field checks, then its checks across fields; any other exception a
    hostile payload raises comes out as a WireError.  Returns ``m``."""
    try:
        body_check(m)
        cross = _CROSS.get(kind)
        if cross is not None:
            cross(m)
    except WireError:
        raise
    except Exception as exc:  # never let a hostile payload escape as another error type
        raise WireError(f"invalid ({exc.__class__.__name__})") from None
    return m


class DecodeCounter:
    """Dropped messages, by kind, and the last reason."""

    def __init__(self) -> None:
        self.invalid: Counter[str] = Counter()
        self.last_error: str = ""

    def drop(self, kind: str, err: Exception) -> None:
        self.invalid[kind] += 1
        self.last_error = f"{kind}: {err}"

    @property
    def total(self) -> int:
        return sum(self.invalid.values())
