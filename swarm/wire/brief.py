"""The neighbour brief: a robot state's attachment with only what a neighbour or the
observer reads (docs/wire.md).

Little-endian: schema u8, id u32, group i32, t_ns i64, P x y f64, u x y f64; 49 bytes.
It repeats fields of the msgpack payload so that the many receivers of each state decode
49 bytes instead of the whole map; a state without it is decoded from its payload.
"""

from __future__ import annotations

import struct

from swarm.wire.keys import id_of_key
from swarm.wire.schema import MAX_ABS, MAX_ID, SCHEMA_VERSION, WireError

__all__ = ["BRIEF", "Brief", "encode_brief", "unpack_brief", "brief_of"]

BRIEF = struct.Struct("<BIiqdddd")

#: ``(id, group, t_ns, px, py, ux, uy)``: what a neighbour reads of a robot state.
Brief = tuple[int, int, int, float, float, float, float]


def encode_brief(rid: int, group: int, t_ns: int, p, u) -> bytes:
    """The attachment of a robot state message."""
    return BRIEF.pack(SCHEMA_VERSION, rid, group, t_ns, float(p[0]), float(p[1]),
                      float(u[0]), float(u[1]))


def brief_of(msg: dict) -> Brief:
    """The brief fields of a robot state message (the in-memory bus's attachment)."""
    p, u = msg["p"], msg["u"]
    return (msg["id"], msg["group"], msg["t_ns"], p[0], p[1], u[0], u[1])


def unpack_brief(data: bytes, key: str | None = None) -> Brief:
    """Unpack and validate a neighbour brief; raises WireError if it does not fit.

    With ``key``, the id in the key must match: ``.../robot/{id}/state``, with or without
    the cell suffix.
    """
    if len(data) != BRIEF.size:
        raise WireError(f"brief: expected {BRIEF.size} bytes, got {len(data)}")
    ver, rid, group, t_ns, px, py, ux, uy = fields = BRIEF.unpack(data)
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
    return fields[1:]
