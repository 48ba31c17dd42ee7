"""The neighbour brief: a robot state's attachment with only what a neighbour or the
observer reads (docs/wire.md).

Little-endian: schema u8, id u32, group i32, t_ns i64, P x y f64, u x y f64; 49 bytes.
With the consensus estimator (docs/consensus.md) an estimator tail follows: z and eta,
8 f64 each (the five moments and the three of the clearance stress), the degree u16 and
the count m u16 of the flood's table, then m pairs (id u32, heartbeat u32); 132 + 8 m
bytes more.  It repeats fields of the msgpack payload
so that the many receivers of each state decode a few fixed fields instead of the whole
map; a state without it is decoded from its payload.
"""

from __future__ import annotations

import struct

from swarm.wire.keys import id_of_key
from swarm.wire.schema import EST_CHANNELS as CHANNELS
from swarm.wire.schema import MAX_ABS, MAX_ID, SCHEMA_VERSION, WireError

__all__ = ["BRIEF", "EST_TAIL", "Brief", "encode_brief", "unpack_brief", "brief_of"]

BRIEF = struct.Struct("<BIiqdddd")
EST_TAIL = struct.Struct(f"<{2 * CHANNELS}dHH")
_PAIR = struct.Struct("<II")
#: The largest value z may hold: second moments of positions up to MAX_ABS.
MAX_MOMENT = MAX_ABS * MAX_ABS
_MAX_PAIRS = 65535

#: ``(id, group, t_ns, px, py, ux, uy)``, and with the estimator tail an eighth element
#: ``(z, eta, degree, heard ids, their heartbeats)``: what a neighbour reads of a state.
Brief = tuple


def encode_brief(rid: int, group: int, t_ns: int, p, u, est=None) -> bytes:
    """The attachment of a robot state message (``est``: the estimator tail,
    :meth:`swarm.nodes.estimate.GroupEstimate.tail`)."""
    head = BRIEF.pack(SCHEMA_VERSION, rid, group, t_ns, float(p[0]), float(p[1]),
                      float(u[0]), float(u[1]))
    if est is None:
        return head
    z, eta, degree, ids, beats = est
    m = min(len(ids), _MAX_PAIRS)
    pairs = b"".join(_PAIR.pack(ids[k], beats[k] & 0xFFFFFFFF) for k in range(m))
    return head + EST_TAIL.pack(*z, *eta, min(degree, 65535), m) + pairs


def brief_of(msg: dict) -> Brief:
    """The brief fields of a robot state message (the in-memory bus's attachment)."""
    p, u = msg["p"], msg["u"]
    e = msg.get("est")
    if e is None:
        return (msg["id"], msg["group"], msg["t_ns"], p[0], p[1], u[0], u[1])
    est = (tuple(e["z"]), tuple(e["eta"]), e["degree"], tuple(e["heard"]),
           tuple(b & 0xFFFFFFFF for b in e["beats"]))
    return (msg["id"], msg["group"], msg["t_ns"], p[0], p[1], u[0], u[1], est)


def unpack_brief(data: bytes, key: str | None = None) -> Brief:
    """Unpack and validate a neighbour brief (with its estimator tail, if any); raises
    WireError if it does not fit.

    With ``key``, the id in the key must match: ``.../robot/{id}/state``, with or without
    the cell suffix.
    """
    n = len(data)
    if n != BRIEF.size and n < BRIEF.size + EST_TAIL.size:
        raise WireError(f"brief: expected {BRIEF.size} bytes or an estimator tail, got {n}")
    ver, rid, group, t_ns, px, py, ux, uy = fields = BRIEF.unpack_from(data)
    if ver != SCHEMA_VERSION:
        raise WireError(f"brief: schema version {ver} is not {SCHEMA_VERSION}")
    if rid > MAX_ID or not -1 <= group <= MAX_ID or t_ns < 0:
        raise WireError("brief: id, group or t_ns out of range")
    # one chained test: NaN fails every comparison, so this rejects NaN, inf and huge
    if not (abs(px) <= MAX_ABS and abs(py) <= MAX_ABS and abs(ux) <= MAX_ABS
            and abs(uy) <= MAX_ABS):
        raise WireError("brief: non-finite or out of range")
    if key is not None and id_of_key(key) != str(rid):
        raise WireError(f"id {rid} does not match key {key}")
    if n == BRIEF.size:
        return fields[1:]
    tail = EST_TAIL.unpack_from(data, BRIEF.size)
    m = tail[2 * CHANNELS + 1]
    if n != BRIEF.size + EST_TAIL.size + m * _PAIR.size:
        raise WireError(f"brief: an estimator tail of {m} pairs must be "
                        f"{EST_TAIL.size + m * _PAIR.size} bytes")
    vals = tail[:2 * CHANNELS]
    for v in vals:
        if not abs(v) <= MAX_MOMENT:  # NaN fails it too
            raise WireError("brief: estimator values non-finite or out of range")
    flat = struct.unpack_from(f"<{2 * m}I", data, BRIEF.size + EST_TAIL.size)
    ids = flat[0::2]
    if m and max(ids) > MAX_ID:
        raise WireError("brief: a heard id out of range")
    return (*fields[1:], (vals[:CHANNELS], vals[CHANNELS:], tail[2 * CHANNELS], ids,
                          flat[1::2]))

