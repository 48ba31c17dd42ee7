"""The wire contract: key expressions and msgpack payloads (DESIGN.md section 4).

This module is the one place where the message schema is written down.  It is
pure (no Zenoh): the bus, the recorder, the twin and the analysis all use it.
Every payload is a msgpack map with ``"schema": SCHEMA_VERSION``.  Decoders
validate types, finiteness and ranges and raise :class:`WireError` on anything
that does not fit; receivers drop and count such messages.

Units are in the field names: ``t_ns`` (sender wall clock, ns), ``_m``, ``_mps``,
``_radps``, ``_s``.  Vectors are lists of floats; the abstract state is
``x = [mu1, mu2, theta, s1, s2]`` (m, m, rad, m^2, m^2).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from typing import Any

import msgpack

__all__ = [
    "SCHEMA_VERSION", "WireError", "keys", "encode", "decode", "KINDS", "kind_of_key",
    "prefix_of_key", "validate",
    "JSON_SCHEMAS", "DecodeCounter", "encode_brief", "decode_brief", "unpack_brief", "BRIEF",
]

SCHEMA_VERSION = 1
MAX_ID = 1_000_000
MAX_BODIES = 10_000  # silent bodies in one message
_MAX_ABS = 1e6  # positions, velocities: anything larger is hostile or broken


class WireError(ValueError):
    """A payload that does not fit the schema."""


class keys:  # noqa: N801 - a namespace of key-expression builders
    """Key expressions under a prefix (DESIGN.md section 4)."""

    @staticmethod
    def robot_state(prefix: str, rid: int | str, cell: tuple[int, int] | None = None) -> str:
        """``{prefix}/robot/{id}/state``, or with spatial scoping
        ``{prefix}/robot/{id}/state/cell/{cx}/{cy}`` (subscribe to ``.../state/**`` for
        every robot, to ``{prefix}/robot/*/state/cell/{cx}/{cy}`` for one cell)."""
        base = f"{prefix}/robot/{rid}/state"
        return base if cell is None else f"{base}/cell/{cell[0]}/{cell[1]}"

    @staticmethod
    def robot_states(prefix: str) -> str:
        """Every robot's state, scoped by cell or not."""
        return f"{prefix}/robot/*/state/**"

    @staticmethod
    def robot_bid(prefix: str, rid: int | str) -> str:
        return f"{prefix}/robot/{rid}/bid"

    @staticmethod
    def robot_bodies(prefix: str, rid: int | str) -> str:
        """A robot's queryable: the bodies it holds (the observer asks when it starts)."""
        return f"{prefix}/robot/{rid}/bodies"

    @staticmethod
    def abstract(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/abstract"

    @staticmethod
    def goal(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/goal"

    @staticmethod
    def members(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/members"

    @staticmethod
    def bodies(prefix: str) -> str:
        """The observer's list of silent bodies: robots that lost their liveliness token,
        where they stopped (what a robot that never heard them needs to avoid them)."""
        return f"{prefix}/bodies"

    @staticmethod
    def alive(prefix: str, role: str, rid: int | str) -> str:
        return f"{prefix}/alive/{role}/{rid}"

    @staticmethod
    def event(prefix: str, kind: str) -> str:
        return f"{prefix}/event/{kind}"

    @staticmethod
    def control(prefix: str, target: str) -> str:
        """Commands from the launcher to a process (fault injection, stop)."""
        return f"{prefix}/control/{target}"


KINDS = ("robot_state", "abstract", "goal", "members", "event", "control", "bodies")


def _key_parts(key: str) -> list[str]:
    """The levels of a key, without the cell suffix of a scoped robot state
    (``.../robot/{id}/state/cell/{cx}/{cy}`` reads as ``.../robot/{id}/state``)."""
    parts = key.split("/")
    if len(parts) >= 7 and parts[-4] == "state" and parts[-3] == "cell":
        return parts[:-3]
    return parts


def kind_of_key(key: str) -> str | None:
    """The message kind a key expression carries (None if it is not ours)."""
    parts = _key_parts(key)
    if len(parts) >= 4 and parts[-3] == "robot" and parts[-1] == "state":
        return "robot_state"
    if len(parts) >= 4 and parts[-3] == "group" and parts[-1] in ("abstract", "goal", "members"):
        return parts[-1]
    if len(parts) >= 3 and parts[-2] == "event":
        return "event"
    if len(parts) >= 3 and parts[-2] == "control":
        return "control"
    if len(parts) >= 2 and parts[-1] == "bodies":
        return "bodies"
    return None


def prefix_of_key(key: str) -> str | None:
    """The prefix of one of our keys (``lab/a/robot/3/state/cell/0/1`` -> ``lab/a``), None
    if the key is not ours."""
    kind = kind_of_key(key)
    if kind is None:
        return None
    levels = {"robot_state": 3, "abstract": 3, "goal": 3, "members": 3, "bodies": 1}
    return "/".join(_key_parts(key)[:-levels.get(kind, 2)])


def encode(msg: dict) -> bytes:
    """msgpack bytes of a message dict (adds the schema version)."""
    if "schema" not in msg:
        msg = {"schema": SCHEMA_VERSION, **msg}
    return msgpack.packb(msg, use_bin_type=True)


# --- validation ----------------------------------------------------------------------

def _num(m: dict, k: str, lo: float = -_MAX_ABS, hi: float = _MAX_ABS) -> float:
    v = m.get(k)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError(f"{k}: expected a number")
    v = float(v)
    if not math.isfinite(v) or v < lo or v > hi:
        raise WireError(f"{k}: out of range")
    return v


def _int(m: dict, k: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = m.get(k)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or v > hi:
        raise WireError(f"{k}: expected an integer in [{lo}, {hi}]")
    return v


def _vec(m: dict, k: str, n: int, lim: float = _MAX_ABS) -> list[float]:
    v = m.get(k)
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise WireError(f"{k}: expected {n} numbers")
    out = []
    for e in v:
        if isinstance(e, bool) or not isinstance(e, (int, float)):
            raise WireError(f"{k}: expected numbers")
        f = float(e)
        if not math.isfinite(f) or abs(f) > lim:
            raise WireError(f"{k}: non-finite or out of range")
        out.append(f)
    return out


def _str(m: dict, k: str, choices: tuple[str, ...] | None = None, maxlen: int = 64) -> str:
    v = m.get(k)
    if not isinstance(v, str) or len(v) > maxlen or (choices and v not in choices):
        raise WireError(f"{k}: expected a string" + (f" in {choices}" if choices else ""))
    return v


def _bool(m: dict, k: str) -> bool:
    v = m.get(k)
    if not isinstance(v, bool):
        raise WireError(f"{k}: expected a bool")
    return v


def _ids(m: dict, k: str) -> list[int]:
    v = m.get(k)
    if not isinstance(v, (list, tuple)) or len(v) > MAX_ID:
        raise WireError(f"{k}: expected a list of ids")
    for e in v:
        if isinstance(e, bool) or not isinstance(e, int) or not 0 <= e <= MAX_ID:
            raise WireError(f"{k}: expected ids in [0, {MAX_ID}]")
    return list(v)


MODES = ("run", "watchdog", "no-group", "fallback", "frozen")
QP_STATUSES = ("solved", "relaxed", "fallback")


def _validate_robot_state(m: dict) -> None:
    _int(m, "id", 0, MAX_ID)
    _int(m, "seq")
    _int(m, "t_ns")
    _int(m, "group", -1, MAX_ID)
    _vec(m, "pose", 3)
    _vec(m, "p", 2)
    for k in ("u", "u_star", "nu", "nu_star"):
        _vec(m, k, 2)
    _num(m, "v_mps")
    _num(m, "omega_radps")
    _str(m, "mode", MODES)
    _num(m, "period_s", 0.0, 3600.0)
    _num(m, "dt_s", 0.0, 3600.0)
    _num(m, "age_abstract_s", -1.0, 1e9)
    _num(m, "age_neighbour_s", -1.0, 1e9)
    _int(m, "neighbours", 0, MAX_ID)
    _bool(m, "nu_star_violates")
    for k in ("lat_abstract_ms", "lat_neighbour_ms", "tick_ms"):  # optional, agents
        if k in m:
            _num(m, k, -1.0, 1e9)
    for k in ("missed", "invalid", "pid", "lost"):
        if k in m:
            _int(m, k)
    qp = m.get("qp")
    if not isinstance(qp, dict):
        raise WireError("qp: expected a map")
    _str(qp, "status", QP_STATUSES)
    _bool(qp, "conv_active")
    _bool(qp, "conv_relaxed")
    _int(qp, "safety_active", 0, MAX_ID)
    _bool(qp, "safety_relaxed")
    _num(qp, "slack_c", 0.0)
    _num(qp, "slack_s", 0.0)


def _validate_robot_state_brief(m: dict) -> None:
    """Only the fields a neighbour or the observer uses (id, time, group, P, u): a robot
    receives every neighbour's state at every tick, and the full check costs about
    five times more.  What is not checked is not read."""
    _int(m, "id", 0, MAX_ID)
    _int(m, "t_ns")
    _int(m, "group", -1, MAX_ID)
    _vec(m, "p", 2)
    _vec(m, "u", 2)


def _validate_abstract_brief(m: dict) -> dict:
    """The fields a robot uses (group, seq, t_ns, x, n): a robot never reads the member
    list, whose check grows with N, at the observer's rate."""
    _int(m, "group", 0, MAX_ID)
    _int(m, "seq")
    _int(m, "t_ns")
    x = _vec(m, "x", 5)
    if not (x[3] >= x[4] >= 0.0):
        raise WireError("x: needs s1 >= s2 >= 0")
    if not -math.pi / 2 - 1e-9 <= x[2] <= math.pi / 2 + 1e-9:
        raise WireError("x: theta must be in (-pi/2, pi/2]")
    _int(m, "n", 3, MAX_ID)
    return m


def _validate_abstract(m: dict) -> None:
    n = _validate_abstract_brief(m)["n"]
    if len(_ids(m, "members")) != n:
        raise WireError("members: length must equal n")
    if "lat_in_ms" in m:
        _num(m, "lat_in_ms", -1.0, 1e9)
    if "invalid" in m:
        _int(m, "invalid")


def _validate_goal(m: dict) -> None:
    _int(m, "group", 0, MAX_ID)
    _int(m, "seq")
    _int(m, "t_ns")
    x = _vec(m, "x", 5)
    if not (x[3] > 0.0 and x[4] > 0.0):
        raise WireError("x: s1, s2 must be > 0")
    g = _vec(m, "gains", 5)
    if any(v <= 0 for v in g):
        raise WireError("gains: must be > 0")
    _int(m, "index", 0, MAX_ID)
    _bool(m, "final")
    if "invalid" in m:
        _int(m, "invalid")


def _validate_members(m: dict) -> None:
    _int(m, "group", 0, MAX_ID)
    _int(m, "seq")
    _int(m, "t_ns")
    _ids(m, "members")


def _validate_event(m: dict) -> None:
    _int(m, "t_ns")
    _str(m, "kind")
    _str(m, "text", maxlen=1000)
    if "robot" in m:
        _int(m, "robot", 0, MAX_ID)


def _validate_control(m: dict) -> None:
    _int(m, "t_ns")
    _str(m, "command")


def _validate_bodies(m: dict) -> None:
    _int(m, "t_ns")
    _int(m, "seq")
    v = m.get("bodies")
    if not isinstance(v, (list, tuple)) or len(v) > MAX_BODIES:
        raise WireError(f"bodies: expected a list of at most {MAX_BODIES}")
    for b in v:
        if not isinstance(b, (list, tuple)) or len(b) != 4:
            raise WireError("bodies: expected [id, x, y, t_ns] items")
        rid, x, y, t = b
        if isinstance(rid, bool) or not isinstance(rid, int) or not 0 <= rid <= MAX_ID:
            raise WireError(f"bodies: id must be an integer in [0, {MAX_ID}]")
        if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < 2**63:
            raise WireError("bodies: t_ns must be a non-negative integer")
        for c in (x, y):
            if isinstance(c, bool) or not isinstance(c, (int, float)) or \
                    not -_MAX_ABS <= c <= _MAX_ABS:  # NaN fails both comparisons
                raise WireError("bodies: x, y must be finite numbers")


_VALIDATORS = {
    "robot_state": _validate_robot_state,
    "robot_state_brief": _validate_robot_state_brief,
    "abstract_brief": _validate_abstract_brief,
    "abstract": _validate_abstract,
    "goal": _validate_goal,
    "members": _validate_members,
    "event": _validate_event,
    "control": _validate_control,
    "bodies": _validate_bodies,
}


def validate(m: dict, kind: str) -> dict:
    """Check a decoded message map of ``kind`` (schema version, fields, ranges); returns
    it, or raises WireError.  :func:`decode` does this; a query's reply needs it alone."""
    if not isinstance(m, dict):
        raise WireError("payload is not a map")
    if type(m.get("schema")) is not int or m["schema"] != SCHEMA_VERSION:
        raise WireError(f"schema version {m.get('schema')!r} is not {SCHEMA_VERSION}")
    try:
        _VALIDATORS[kind](m)
    except WireError:
        raise
    except Exception as exc:  # never let a hostile payload escape as another error type
        raise WireError(f"invalid ({exc.__class__.__name__})") from None
    return m


def decode(data: bytes, kind: str, key: str | None = None) -> dict:
    """Decode and validate one payload of ``kind``; raises WireError if it does not fit.

    With ``key``, the id in the key must match the payload's (a spoofed or
    misrouted message is dropped): ``robot/{id}/state`` and ``group/{g}/...``.
    """
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types on garbage
        raise WireError(f"not msgpack ({exc.__class__.__name__})") from None
    validate(m, kind)
    if key is not None:
        parts = _key_parts(key)
        if kind.startswith("robot_state") and parts[-2] != str(m["id"]):
            raise WireError(f"id {m['id']} does not match key {key}")
        if kind in ("abstract", "abstract_brief", "goal", "members") and \
                parts[-2] != str(m["group"]):
            raise WireError(f"group {m['group']} does not match key {key}")
    return m


#: The neighbour brief: a robot state's attachment with only what a neighbour or the
#: observer reads (little-endian: schema u8, id u32, group i32, t_ns i64, P x y f64,
#: u x y f64; 49 bytes).  It repeats fields of the msgpack payload so that the N x k
#: receivers of each state decode 49 bytes instead of the whole map; a state without
#: it is decoded from its payload.
BRIEF = struct.Struct("<BIiqdddd")


def encode_brief(rid: int, group: int, t_ns: int, p, u) -> bytes:
    """The attachment of a robot state message (see :data:`BRIEF`)."""
    return BRIEF.pack(SCHEMA_VERSION, rid, group, t_ns, float(p[0]), float(p[1]),
                      float(u[0]), float(u[1]))


def unpack_brief(data: bytes, key: str | None = None
                 ) -> tuple[int, int, int, float, float, float, float]:
    """Unpack and validate a neighbour brief; raises WireError if it does not fit.

    Returns ``(id, group, t_ns, px, py, ux, uy)``: what a neighbour reads of a robot
    state, as plain values (the per-message path of every agent's drain, which builds
    no dict).  With ``key``, the id in the key must match: ``.../robot/{id}/state``,
    with or without the cell suffix.
    """
    if len(data) != BRIEF.size:
        raise WireError(f"brief: expected {BRIEF.size} bytes, got {len(data)}")
    ver, rid, group, t_ns, px, py, ux, uy = fields = BRIEF.unpack(data)
    if ver != SCHEMA_VERSION:
        raise WireError(f"brief: schema version {ver} is not {SCHEMA_VERSION}")
    if rid > MAX_ID or not -1 <= group <= MAX_ID or t_ns < 0:
        raise WireError("brief: id, group or t_ns out of range")
    # one chained test: NaN fails every comparison, so this rejects NaN, inf and huge
    if not (abs(px) <= _MAX_ABS and abs(py) <= _MAX_ABS and abs(ux) <= _MAX_ABS
            and abs(uy) <= _MAX_ABS):
        raise WireError("brief: non-finite or out of range")
    if key is not None:
        parts = _key_parts(key)
        if len(parts) < 2 or parts[-2] != str(rid):
            raise WireError(f"id {rid} does not match key {key}")
    return fields[1:]


def decode_brief(data: bytes, key: str | None = None) -> dict:
    """Decode and validate a neighbour brief into a message dict (see
    :func:`unpack_brief`): the fields of a ``robot_state_brief``, id, group, t_ns, p, u."""
    rid, group, t_ns, px, py, ux, uy = unpack_brief(data, key)
    return {"schema": SCHEMA_VERSION, "id": rid, "group": group, "t_ns": t_ns,
            "p": [px, py], "u": [ux, uy]}


class DecodeCounter:
    """Counts dropped messages by kind and reason (thread-safe enough: Counter updates
    under the GIL)."""

    def __init__(self) -> None:
        self.invalid: Counter[str] = Counter()
        self.last_error: str = ""

    def drop(self, kind: str, err: Exception) -> None:
        self.invalid[kind] += 1
        self.last_error = f"{kind}: {err}"

    @property
    def total(self) -> int:
        return sum(self.invalid.values())


# --- JSON Schema of each kind (for MCAP schema records and the README) ---------------

def _obj(props: dict[str, Any], required: list[str] | None = None) -> dict:
    return {"type": "object", "properties": props,
            "required": list(props) if required is None else required}


_N = {"type": "number"}
_I = {"type": "integer"}
_B = {"type": "boolean"}
_S = {"type": "string"}


def _arr(n: int) -> dict:
    return {"type": "array", "items": _N, "minItems": n, "maxItems": n}


_IDS = {"type": "array", "items": _I}
_HEAD = {"schema": {"const": SCHEMA_VERSION}, "t_ns": _I, "seq": _I}

JSON_SCHEMAS: dict[str, dict] = {
    "robot_state": _obj({
        **_HEAD, "id": _I, "group": _I,
        "pose": _arr(3), "p": _arr(2), "u": _arr(2), "u_star": _arr(2), "nu": _arr(2),
        "nu_star": _arr(2), "v_mps": _N, "omega_radps": _N,
        "mode": {"enum": list(MODES)}, "period_s": _N, "dt_s": _N,
        "age_abstract_s": _N, "age_neighbour_s": _N, "neighbours": _I, "nu_star_violates": _B,
        "qp": _obj({"status": {"enum": list(QP_STATUSES)}, "conv_active": _B,
                    "conv_relaxed": _B, "safety_active": _I, "safety_relaxed": _B,
                    "slack_c": _N, "slack_s": _N}),
    }),
    "abstract": _obj({**_HEAD, "group": _I, "x": _arr(5), "n": _I, "members": _IDS}),
    "goal": _obj({**_HEAD, "group": _I, "x": _arr(5), "gains": _arr(5), "index": _I,
                  "final": _B}),
    "members": _obj({**_HEAD, "group": _I, "members": _IDS}),
    "event": _obj({"schema": {"const": SCHEMA_VERSION}, "t_ns": _I, "kind": _S, "text": _S},
                  ["schema", "t_ns", "kind", "text"]),
    "control": _obj({"schema": {"const": SCHEMA_VERSION}, "t_ns": _I, "command": _S},
                    ["schema", "t_ns", "command"]),
    "bodies": _obj({**_HEAD, "bodies": {"type": "array", "items": {
        "type": "array", "prefixItems": [_I, _N, _N, _I], "minItems": 4, "maxItems": 4}}}),
}


def robot_state_msg(
    rid: int, seq: int, t_ns: int, group: int, pose, p, tick, period_s: float, dt_s: float,
    age_abstract_s: float, age_neighbour_s: float, u=None,
) -> dict:
    """Build a robot state message from a :class:`swarm.core.tick.TickResult`.

    ``pose``, ``p`` and ``u`` are the body at ``t_ns``; ``u`` None: the tick's own
    (the twin, whose states are sent at the tick)."""
    r = tick.report
    u = tick.u if u is None else u
    return {
        "schema": SCHEMA_VERSION, "id": rid, "seq": seq, "t_ns": t_ns, "group": group,
        "pose": [float(pose[0]), float(pose[1]), float(pose[2])],
        "p": [float(p[0]), float(p[1])],
        "u": [float(u[0]), float(u[1])],
        "u_star": [float(tick.u_star[0]), float(tick.u_star[1])],
        "nu": [float(tick.nu[0]), float(tick.nu[1])],
        "nu_star": [float(tick.nu_star[0]), float(tick.nu_star[1])],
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


def _finite(v: float) -> float:
    return float(v) if math.isfinite(v) else 0.0
