"""The wire contract: round trips, and decode never lets anything but WireError out
(swarm/wire/, docs/wire.md)."""

from __future__ import annotations

import copy
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from viewer_rules import schema_errors

from swarm.core.params import ControlParams, RobotParams
from swarm.core.qp import SafetyQP
from swarm.core.tick import NO_NEIGHBOURS, control_tick
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.sim.twin import run_twin
from swarm.wire import (
    BRIEF,
    JSON_SCHEMAS,
    MAX_ID,
    SCHEMA_VERSION,
    WireError,
    decode,
    decode_brief,
    encode,
    encode_brief,
    keys,
    kind_of_key,
    prefix_of_key,
    robot_state_msg,
    unpack_brief,
    validate,
)


def _robot_state() -> dict:
    pose = np.array([0.3, -0.2, 0.7])
    x = np.array([0.0, 0.0, 0.4, 1.0, 0.5])
    res = control_tick(pose, x, 5, np.array([1.0, 1.0, 0.2, 1.2, 0.6]),
                       np.diag([1.0, 1.0, 0.8, 0.8, 0.8]), NO_NEIGHBOURS, RobotParams(),
                       ControlParams(), SafetyQP(), 0.1)
    return robot_state_msg(3, 17, 123_456_789, 0, pose, [0.38, -0.13], res, 0.1, 0.1, 0.02,
                           -1.0)


VALID = {
    "robot_state": _robot_state(),
    "abstract": {"schema": SCHEMA_VERSION, "group": 0, "seq": 4, "t_ns": 10**18,
                 "x": [1.0, -2.0, 0.3, 1.5, 0.2], "n": 3, "members": [0, 5, 9]},
    "goal": {"schema": SCHEMA_VERSION, "group": 1, "seq": 2, "t_ns": 5,
             "x": [3.0, 3.0, 0.5, 1.5, 1.0], "gains": [1.0, 1.0, 0.8, 0.8, 0.8], "index": 0,
             "final": True},
    "trajectory": {"schema": SCHEMA_VERSION, "group": 0, "seq": 3, "t_ns": 10**18,
                   "t0_ns": 10**18 - 5, "t": [0.0, 2.0, 5.0],
                   "x": [0.0, 0.0, 0.0, 1.0, 0.5, 1.0, 0.5, 0.4, 1.5, 0.5,
                         2.0, 1.0, 3.5, 2.0, 0.5],
                   "m": [0.0] * 5 + [0.5, 0.25, 0.3, 0.1, 0.0] + [0.0] * 5,
                   "gains": [1.0, 1.0, 0.8, 0.8, 0.8], "lead_s": 0.0},
    "members": {"schema": SCHEMA_VERSION, "group": 2, "seq": 1, "t_ns": 7, "members": [1, 2]},
    "event": {"schema": SCHEMA_VERSION, "t_ns": 9, "kind": "drop", "text": "robot 3 dropped"},
    "control": {"schema": SCHEMA_VERSION, "t_ns": 11, "command": "stop"},
    "bodies": {"schema": SCHEMA_VERSION, "seq": 3, "t_ns": 13,
               "bodies": [{"id": 4, "x": 0.5, "y": -1.25, "t_ns": 10**18},
                          {"id": 9, "x": -3.0, "y": 2.0, "t_ns": 12}]},
    "estimate": {"schema": SCHEMA_VERSION, "id": 3, "seq": 40, "t_ns": 10**18, "group": 0,
                 "p": [1.0, 2.0], "u": [0.1, 0.0],
                 "est": {"z": [1.0, 2.0, 1.5, 2.1, 4.5, 0.2, 0.0, 0.1],
                         "eta": [0.0, 0.1, 0.0, 0.0, -0.2, 0.0, 0.0, 0.0],
                         "degree": 2, "n": 3, "heard": [1, 3, 4], "beats": [38, 40, 39],
                         "x": [1.0, 2.0, 0.3, 0.6, 0.3]}},
}
DECODABLE = sorted(VALID)


def _valid(kind: str) -> dict:
    return copy.deepcopy(VALID[kind])


@pytest.mark.parametrize("kind", DECODABLE)
def test_round_trip(kind):
    msg = _valid(kind)
    assert decode(encode(msg), kind) == msg
    # encode adds the schema version when it is missing
    bare = {k: v for k, v in msg.items() if k != "schema"}
    assert decode(encode(bare), kind) == msg


@pytest.mark.parametrize("kind", DECODABLE)
def test_schema_lists_every_field(kind):
    assert set(JSON_SCHEMAS[kind]["properties"]) >= set(VALID[kind])
    assert set(JSON_SCHEMAS[kind]["required"]) <= set(VALID[kind])


@pytest.mark.parametrize("kind", DECODABLE)
def test_missing_fields_are_refused(kind):
    for field in VALID[kind]:
        msg = _valid(kind)
        del msg[field]
        with pytest.raises(WireError):
            decode(msgpack.packb(msg), kind)


def test_missing_nested_qp_fields_are_refused():
    for field in VALID["robot_state"]["qp"]:
        msg = _valid("robot_state")
        del msg["qp"][field]
        with pytest.raises(WireError):
            decode(encode(msg), "robot_state")


@pytest.mark.parametrize("schema", [SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, 0, "2", None, [2],
                                    -1, 2.0])
def test_wrong_schema_version_is_refused(schema):
    msg = _valid("control")
    msg["schema"] = schema
    with pytest.raises(WireError):
        decode(msgpack.packb(msg), "control")


def test_boolean_schema_is_refused():
    msg = _valid("control")
    msg["schema"] = True
    with pytest.raises(WireError):
        decode(msgpack.packb(msg), "control")


# (kind, field path, bad value): wrong types, non-finite numbers, ranges, ids, huge numbers
BAD_FIELDS = [
    ("robot_state", ("id",), -1),
    ("robot_state", ("id",), MAX_ID + 1),
    ("robot_state", ("id",), 1.0),
    ("robot_state", ("id",), True),
    ("robot_state", ("id",), "3"),
    ("robot_state", ("seq",), 2**63),
    ("robot_state", ("t_ns",), 2**64 - 1),
    ("robot_state", ("t_ns",), -5),
    ("robot_state", ("group",), -2),
    ("robot_state", ("pose",), [0.0, 0.0]),
    ("robot_state", ("pose",), [0.0, 0.0, math.nan]),
    ("robot_state", ("p",), [math.inf, 0.0]),
    ("robot_state", ("u",), [1e300, 0.0]),
    ("robot_state", ("u",), "fast"),
    ("robot_state", ("nu",), [True, 0.0]),
    ("robot_state", ("v_mps",), math.nan),
    ("robot_state", ("v_mps",), -math.inf),
    ("robot_state", ("omega_radps",), 1e7),
    ("robot_state", ("omega_radps",), None),
    ("robot_state", ("mode",), "dancing"),
    ("robot_state", ("mode",), 3),
    ("robot_state", ("period_s",), -0.1),
    ("robot_state", ("neighbours",), -1),
    ("robot_state", ("nu_star_violates",), 0),
    ("robot_state", ("qp",), [1, 2]),
    ("robot_state", ("qp", "status"), "maybe"),
    ("robot_state", ("qp", "safety_active"), -1),
    ("robot_state", ("qp", "slack_c"), -1.0),
    ("robot_state", ("qp", "slack_s"), math.nan),
    ("abstract", ("x",), [0.0, 0.0, 0.0, 0.1, 0.5]),  # s1 < s2
    ("abstract", ("x",), [0.0, 0.0, 0.0, 0.5, -0.1]),  # s2 < 0
    ("abstract", ("x",), [0.0, 0.0, 2.0, 0.5, 0.1]),  # theta outside (-pi/2, pi/2]
    ("abstract", ("x",), [0.0, 0.0, 0.0, 0.5]),
    ("abstract", ("n",), 2),
    ("abstract", ("n",), 4),  # members has 3
    ("abstract", ("members",), [0, 1, -1]),
    ("abstract", ("members",), [0, 1, MAX_ID + 1]),
    ("abstract", ("members",), [0, 1, 2.0]),
    ("abstract", ("members",), "0,1,2"),
    ("abstract", ("group",), -1),
    ("goal", ("x",), [0.0, 0.0, 0.0, 1.0, 0.0]),
    ("goal", ("gains",), [1.0, 1.0, 0.8, 0.8, 0.0]),
    ("goal", ("gains",), [1.0, 1.0, 0.8, 0.8]),
    ("goal", ("final",), "yes"),
    ("goal", ("index",), -1),
    ("trajectory", ("t",), [0.0]),  # one knot: nothing to interpolate
    ("trajectory", ("t",), [0.0, 2.0, 2.0]),  # times must increase
    ("trajectory", ("t",), [0.0, 5.0, 2.0]),
    ("trajectory", ("t",), [0.0, 2.0, 5.0, 6.0]),  # x holds three knots
    ("trajectory", ("x",), [0.0] * 14),
    ("trajectory", ("m",), [0.0] * 10),
    ("trajectory", ("x",), [0.0, 0.0, 0.0, 1.0, 0.5, 1.0, 0.5, 0.4, 0.0, 0.5,
                            2.0, 1.0, 3.5, 2.0, 0.5]),  # s1 = 0
    ("trajectory", ("x",), [0.0, 0.0, math.nan, 1.0, 0.5] + [1.0] * 10),
    ("trajectory", ("gains",), [1.0, 1.0, 0.8, 0.8, 0.0]),
    ("trajectory", ("lead_s",), -1.0),
    ("trajectory", ("t0_ns",), -1),
    ("members", ("members",), None),
    ("event", ("text",), "x" * 5000),
    ("event", ("kind",), 7),
    ("control", ("command",), b"stop"),
    ("bodies", ("bodies",), "4 at 0.5, -1.25"),
    ("bodies", ("bodies",), [[4, 0.5, -1.25, 12]]),
    ("bodies", ("bodies",), [{"id": 4, "x": 0.5, "y": -1.25}]),
    ("bodies", ("bodies",), [{"id": -1, "x": 0.5, "y": -1.25, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": MAX_ID + 1, "x": 0.5, "y": -1.25, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": True, "x": 0.5, "y": -1.25, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": math.nan, "y": -1.25, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": 0.5, "y": math.inf, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": 1e300, "y": 0.0, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": "0.5", "y": 0.0, "t_ns": 12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": 0.5, "y": 0.0, "t_ns": -12}]),
    ("bodies", ("bodies",), [{"id": 4, "x": 0.5, "y": 0.0, "t_ns": 12.5}]),
    ("bodies", ("bodies",), [{"id": 4, "x": 0.5, "y": 0.0, "t_ns": 12}] * 10_001),
    ("bodies", ("seq",), -1),
]


def _put(msg: dict, path: tuple, value) -> None:
    for k in path[:-1]:
        msg = msg[k]
    msg[path[-1]] = value


@pytest.mark.parametrize("kind,path,value", BAD_FIELDS)
def test_bad_fields_are_refused(kind, path, value):
    msg = _valid(kind)
    _put(msg, path, value)
    with pytest.raises(WireError):
        decode(msgpack.packb(msg, use_bin_type=True), kind)


@pytest.mark.parametrize("kind", DECODABLE)
def test_non_maps_and_garbage_are_refused(kind):
    for payload in (b"", b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb("text"),
                    msgpack.packb(None), msgpack.packb(VALID[kind])[:-1],
                    msgpack.packb(VALID[kind]) + b"\x00"):
        with pytest.raises(WireError):
            decode(payload, kind)


def test_unknown_kind_is_a_wire_error():
    with pytest.raises(WireError):
        decode(encode(VALID["control"]), "nonsense")


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200), st.sampled_from(DECODABLE))
def test_random_bytes_give_wire_error_only(data, kind):
    try:
        decode(data, kind)
    except WireError:
        pass


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats()
    | st.text(max_size=8) | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=4),
    max_leaves=12,
)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(DECODABLE), st.data())
def test_mutated_valid_messages_decode_or_give_wire_error(kind, data):
    # Replace one field (maybe nested) of a valid message with an arbitrary value.
    msg = _valid(kind)
    fields = [(k,) for k in msg] + ([("qp", k) for k in msg["qp"]] if "qp" in msg else [])
    path = data.draw(st.sampled_from(fields))
    _put(msg, path, data.draw(_json))
    try:
        out = decode(msgpack.packb(msg, use_bin_type=True), kind)
    except WireError:
        return
    # whatever passes holds only finite numbers, at any depth
    stack = [out]
    while stack:
        v = stack.pop()
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, float):
            assert math.isfinite(v)


def test_keys_and_kinds():
    p = "swarm"
    assert kind_of_key(keys.robot_state(p, 7)) == "robot_state"
    assert kind_of_key(keys.abstract(p, 0)) == "abstract"
    assert kind_of_key(keys.goal(p, 0)) == "goal"
    assert kind_of_key(keys.trajectory(p, 0)) == "trajectory"
    assert kind_of_key(keys.members(p, 2)) == "members"
    assert kind_of_key(keys.event(p, "split")) == "event"
    assert kind_of_key(keys.control(p, "robot-3")) == "control"
    assert kind_of_key(keys.bodies(p)) == "bodies"
    assert kind_of_key(keys.alive(p, "agent", 3)) is None
    assert kind_of_key("other/thing") is None
    assert keys.robot_state("lab/a", 7) == "lab/a/robot/7/state"


def test_the_prefix_is_read_off_every_kind_of_key():
    for prefix in ("swarm", "lab/a"):
        for key in (keys.robot_state(prefix, 7), keys.robot_state(prefix, 7, (-2, 3)),
                    keys.abstract(prefix, 0), keys.goal(prefix, 1), keys.members(prefix, 2),
                    keys.event(prefix, "drop"), keys.control(prefix, "robot-3"),
                    keys.bodies(prefix)):
            assert prefix_of_key(key) == prefix, key
    assert prefix_of_key(keys.alive("swarm", "agent", 3)) is None
    assert prefix_of_key("other/thing") is None


def test_every_message_the_twin_publishes_decodes():
    sc = load_scenario(EXAMPLES_DIR / "paper-4-robots.toml").with_overrides(duration_s=3.0)
    counts: dict[str, int] = {}
    states: set[tuple[int, int]] = set()

    def sink(key: str, msg: dict, recv_ns: int) -> None:
        kind = kind_of_key(key)
        assert kind is not None
        assert decode(encode(msg), kind, key) == msg
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "robot_state":
            states.add((msg["id"], msg["seq"]))

    s = run_twin(sc, sink=sink, stop_when_converged=False).summary
    # every tick's state, and a copy to the old cell for each move to another cell
    assert len(states) == s["robot_ticks"] < counts["robot_state"]
    assert counts["abstract"] > 0 and counts["goal"] >= 1


def test_brief_round_trip_matches_the_payload_fields():
    m = _robot_state()
    brief = encode_brief(m["id"], m["group"], m["t_ns"], m["p"], m["u"])
    assert len(brief) == BRIEF.size == 49
    got = decode_brief(brief, keys.robot_state("swarm", m["id"], (2, -1)))
    want = decode(encode(m), "robot_state_brief", keys.robot_state("swarm", m["id"]))
    for k in ("id", "group", "t_ns", "p", "u"):
        assert got[k] == want[k]


@pytest.mark.parametrize("fields", [
    (SCHEMA_VERSION + 1, 3, 0, 1, 0.0, 0.0, 0.0, 0.0),  # another schema
    (SCHEMA_VERSION, MAX_ID + 1, 0, 1, 0.0, 0.0, 0.0, 0.0),  # id out of range
    (SCHEMA_VERSION, 3, -2, 1, 0.0, 0.0, 0.0, 0.0),  # group below -1
    (SCHEMA_VERSION, 3, 0, -5, 0.0, 0.0, 0.0, 0.0),  # time before the epoch
    (SCHEMA_VERSION, 3, 0, 1, math.nan, 0.0, 0.0, 0.0),
    (SCHEMA_VERSION, 3, 0, 1, 0.0, 0.0, math.inf, 0.0),
    (SCHEMA_VERSION, 3, 0, 1, 0.0, 2e6, 0.0, 0.0),
    (SCHEMA_VERSION, 3, 0, 1, 0.0, 0.0, 0.0, -math.inf),
    (SCHEMA_VERSION, 3, 0, 1, -2e6, 0.0, 0.0, 0.0),
])
@pytest.mark.parametrize("reader", [decode_brief, unpack_brief])
def test_bad_briefs_are_refused(fields, reader):
    with pytest.raises(WireError):
        reader(BRIEF.pack(*fields))


def test_unpack_brief_gives_the_fields_of_decode_brief():
    brief = encode_brief(7, 2, 123, (1.5, -2.0), (0.25, -0.5))
    key = keys.robot_state("swarm", 7, (1, -1))
    assert unpack_brief(brief, key) == (7, 2, 123, 1.5, -2.0, 0.25, -0.5)
    m = decode_brief(brief, key)
    assert (m["id"], m["group"], m["t_ns"], *m["p"], *m["u"]) == unpack_brief(brief, key)
    with pytest.raises(WireError):
        unpack_brief(brief, keys.robot_state("swarm", 8, (1, -1)))


def test_brief_with_another_id_than_its_key_is_refused():
    brief = encode_brief(4, 0, 1, (0.0, 0.0), (0.0, 0.0))
    assert decode_brief(brief, keys.robot_state("swarm", 4))["id"] == 4
    with pytest.raises(WireError):
        decode_brief(brief, keys.robot_state("swarm", 5))
    with pytest.raises(WireError):
        decode_brief(brief, keys.robot_state("swarm", 5, (0, 0)))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80))
def test_random_attachments_give_wire_error_only(data):
    try:
        m = decode_brief(data, keys.robot_state("swarm", 3))
    except WireError:
        return
    assert m["id"] == 3 and all(math.isfinite(v) for v in m["p"] + m["u"])


def test_abstract_brief_skips_only_the_member_list():
    m = copy.deepcopy(VALID["abstract"])
    key = keys.abstract("swarm", m["group"])
    assert decode(encode(m), "abstract_brief", key)["x"] == m["x"]
    m["members"] = "not a list"  # a robot never reads it
    assert decode(encode(m), "abstract_brief", key)["n"] == m["n"]
    with pytest.raises(WireError):
        decode(encode(m), "abstract", key)
    for field, bad in (("x", [0, 0, 0, -1.0, 2.0]), ("n", 2), ("t_ns", -1), ("group", "0")):
        with pytest.raises(WireError):
            decode(encode({**VALID["abstract"], field: bad}), "abstract_brief", key)
    with pytest.raises(WireError):  # another group's key
        decode(encode(VALID["abstract"]), "abstract_brief", keys.abstract("swarm", 9))


def test_the_wire_document_holds_the_tables_of_the_code():
    from pathlib import Path

    from swarm.wire.doc import markdown

    doc = (Path(__file__).resolve().parent.parent / "docs" / "wire.md").read_text()
    assert markdown() in doc, "docs/wire.md is stale: run python -m swarm.wire.doc --write"


@pytest.mark.parametrize("kind", sorted(JSON_SCHEMAS))
def test_every_json_schema_is_one_a_viewer_parses(kind):
    assert schema_errors(JSON_SCHEMAS[kind]) == []


def test_the_viewer_rules_reject_what_they_should():
    assert schema_errors({"type": "object", "properties": {"a": {"const": 2}}})
    assert schema_errors({"type": "object", "properties": {"a": {"enum": ["x"]}}})
    assert schema_errors({"type": "object", "properties": {
        "a": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}})
    assert schema_errors({"type": "object"})
    assert schema_errors({"type": "object", "properties": {"a": {"type": "object"}}})


@pytest.mark.parametrize("kind", ["robot_state", "abstract", "goal", "trajectory", "members",
                                  "event",
                                  "bodies", "control", "bodies_request", "bid_request",
                                  "bid_reply"])
def test_every_builder_makes_a_message_its_kind_accepts(kind):
    from swarm import wire

    built = {
        "robot_state": lambda: _robot_state(),
        "abstract": lambda: wire.abstract_msg(1, 2, 3, [0.0, 1.0, 0.2, 1.0, 0.5], [4, 5, 6],
                                              lat_in_ms=0.5, invalid=0),
        "goal": lambda: wire.goal_msg(1, 2, 3, [1, 2, 0.1, 1.0, 0.4], [1, 1, 0.8, 0.8, 0.8],
                                      0, True, invalid=2),
        "trajectory": lambda: wire.trajectory_msg(
            1, 2, 3, 1, [0.0, 1.5], [[0, 0, 0, 1, 0.5], [1, 1, 0.2, 1.2, 0.5]],
            np.zeros((2, 5)), [1, 1, 0.8, 0.8, 0.8], lead_s=0.5),
        "members": lambda: wire.members_msg(1, 2, 3, (4, 5)),
        "event": lambda: wire.event_msg(3, "split", "x", rule="auction", rounds=4, messages=9,
                                        time_s=0.01, out=[], unfinished=[], group=0),
        "bodies": lambda: wire.bodies_msg(3, 1, [(4, 0.5, 1.0, 7)]),
        "control": lambda: wire.control_msg(3, "stop"),
        "bodies_request": lambda: wire.bodies_request(3),
        "bid_request": lambda: wire.bid_request(1, 0, 0, [1, 2], [1], [(0.0, 1.0), (2.0, 3.0)],
                                                [0, 1], [0.0, 0.5], 0.01),
        "bid_reply": lambda: wire.bid_reply(2, 1, 0, 1, 0.52),
    }[kind]()
    assert validate(built, kind) is built
    assert decode(encode(built), kind) == built


def test_a_brief_kind_checks_the_optional_fields_its_reader_reads():
    """A robot reads an abstract state's stress (and reach) from the brief kind too: a
    malformed one is refused there, not handed to the control law."""
    m = {k: v for k, v in VALID["abstract"].items() if k != "members"}
    assert validate(dict(m, stress=[0.1, 0.0, 0.2]), "abstract_brief")
    for bad in (["a", None, 1.0], [0.1, 0.2], [math.nan, 0.0, 0.0]):
        with pytest.raises(WireError, match="stress"):
            validate(dict(m, stress=bad), "abstract_brief")
    with pytest.raises(WireError, match="reach"):
        validate(dict(m, reach=-1.0), "abstract_brief")
