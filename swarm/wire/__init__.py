"""The wire contract, written once (docs/wire.md): key expressions (:mod:`.keys`), the
fields of every message kind with their JSON Schemas (:mod:`.schema`), the builders of
every message (:mod:`.messages`) and the neighbour brief (:mod:`.brief`).

Payloads are msgpack maps with ``"schema": SCHEMA_VERSION``.  :func:`decode` validates
types, finiteness and ranges and raises :class:`WireError` on anything that does not
fit; receivers drop and count such messages.  Units are in the field names (``t_ns``,
``_m``, ``_mps``, ``_radps``, ``_s``).  Pure: no Zenoh.
"""

from __future__ import annotations

import msgpack

from swarm.wire.brief import BRIEF, Brief, brief_of, encode_brief, unpack_brief
from swarm.wire.keys import id_of_key, key_matches, keys, kind_of_key, prefix_of_key
from swarm.wire.messages import (
    abstract_msg,
    bid_reply,
    bid_request,
    bodies_msg,
    bodies_request,
    control_msg,
    estimate_msg,
    event_msg,
    goal_msg,
    hub_time_msg,
    members_msg,
    robot_state_msg,
    trajectory_msg,
)
from swarm.wire.schema import (
    FAULT_EVENTS,
    JSON_SCHEMAS,
    KINDS,
    MAX_ABS,
    MAX_BODIES,
    MAX_ID,
    MODES,
    QP_STATUSES,
    ROBOT_EVENTS,
    SCHEMA_VERSION,
    DecodeCounter,
    WireError,
    validate,
)

__all__ = [
    "SCHEMA_VERSION", "WireError", "keys", "encode", "decode", "unpack", "KINDS",
    "kind_of_key", "prefix_of_key", "id_of_key", "key_matches", "validate", "JSON_SCHEMAS",
    "DecodeCounter", "encode_brief", "decode_brief", "unpack_brief", "brief_of", "BRIEF",
    "Brief", "MAX_ID", "MAX_ABS", "MAX_BODIES", "MODES", "QP_STATUSES",
    "robot_state_msg", "estimate_msg", "abstract_msg", "goal_msg", "trajectory_msg",
    "members_msg", "event_msg",
    "control_msg", "bodies_msg", "bodies_request", "bid_request", "bid_reply", "hub_time_msg",
    "FAULT_EVENTS",
]

#: Kinds whose payload names a robot, and the kinds that name a group: the id in the key
#: must be the payload's (a spoofed or misrouted message is dropped).
_ROBOT_KEYED = ("robot_state", "robot_state_brief", "estimate", "bid_reply")
_GROUP_KEYED = ("abstract", "abstract_brief", "goal", "members", "trajectory")


def encode(msg: dict) -> bytes:
    """msgpack bytes of a message dict (adds the schema version if it is missing)."""
    if "schema" not in msg:
        msg = {"schema": SCHEMA_VERSION, **msg}
    return msgpack.packb(msg, use_bin_type=True)


def unpack(data: bytes) -> object:
    """The msgpack value of a payload; WireError if it is not msgpack."""
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types on garbage
        raise WireError(f"not msgpack ({exc.__class__.__name__})") from None


def decode(data: bytes, kind: str, key: str | None = None) -> dict:
    """Decode and validate one payload of ``kind``; raises WireError if it does not fit.

    With ``key``, the id in the key must match the payload's: ``robot/{id}/...`` for a
    robot's messages, ``group/{g}/...`` for a group's; and an event's kind must be the
    one its key names (``event/{kind}``; ``event/fault`` carries the faults).
    """
    m = validate(unpack(data), kind)
    if key is not None:
        check_key(m, kind, key)
    return m


def check_key(m: dict, kind: str, key: str) -> None:
    """WireError unless the id in ``key`` is the message's own (see :func:`decode`)."""
    if kind in _ROBOT_KEYED:
        if id_of_key(key) != str(m["id"]):
            raise WireError(f"id {m['id']} does not match key {key}")
    elif kind in _GROUP_KEYED and id_of_key(key) != str(m["group"]):
        raise WireError(f"group {m['group']} does not match key {key}")
    elif kind == "event":
        # a robot's own events (stuck, free again) live under its own keys; any other
        # key names its kind: who may publish on a key may publish that kind only
        parts = key.split("/")
        if len(parts) >= 4 and parts[-3] == "robot" and parts[-1] == "event":
            if str(m.get("robot")) != parts[-2] or m["kind"] not in ROBOT_EVENTS:
                raise WireError(f"a robot's event {m['kind']!r} of robot {m.get('robot')} "
                                f"on key {key}")
            return
        k = parts[-1]
        if m["kind"] != k and not (k == "fault" and m["kind"] in FAULT_EVENTS):
            raise WireError(f"event kind {m['kind']!r} does not match key {key}")


def decode_brief(data: bytes, key: str | None = None) -> dict:
    """A neighbour brief as a ``robot_state_brief`` message dict (id, group, t_ns, p, u)."""
    rid, group, t_ns, px, py, ux, uy = unpack_brief(data, key)[:7]
    return {"schema": SCHEMA_VERSION, "id": rid, "group": group, "t_ns": t_ns,
            "p": [px, py], "u": [ux, uy]}
