"""The compiled validation (swarm/wire/compiled.py) accepts and refuses exactly what
swarm.wire.validate does, with the same messages: on every kind's valid message, on
mutations of each of its fields (missing, wrong types, NaN, infinities, out of range,
nested garbage) and on random maps."""

from __future__ import annotations

import copy
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_wire import VALID

from swarm import wire
from swarm.wire import WireError, encode, validate
from swarm.wire.compiled import decode_compiled, validate_compiled
from swarm.wire.schema import SPECS

_EXTRA_VALID = {
    "event": wire.event_msg(3, "split", "x", rule="auction", rounds=4, messages=9,
                            time_s=0.01, out=[], unfinished=[], group=0, probs=[0.5, 0.5]),
    "bid_request": wire.bid_request(1, 0, 0, [1, 2], [1], [(0.0, 1.0), (2.0, 3.0)], [0, 1],
                                    [0.0, 0.5], 0.01),
    "bid_reply": wire.bid_reply(2, 1, 0, 1, 0.52),
    "bodies_request": wire.bodies_request(3),
    "hub_time": wire.hub_time_msg(10**18, True, "a1b2c3", rtt_ms=0.4),
    "robot_state_brief": {k: VALID["robot_state"][k]
                          for k in ("schema", "id", "t_ns", "group", "p", "u")},
}
SAMPLES = {**VALID, **_EXTRA_VALID}

WEIRD = [None, True, False, 0, -1, 1, 2**63, -(2**63) - 1, 0.5, -0.0, math.nan, math.inf,
         -math.inf, 1e300, "", "run", "x" * 2000, [], [1], [1.0, 2.0], [1.0, math.nan, 0.0],
         [True, 1.0], ["a"], [[1.0]], {}, {"a": 1}, [{"id": 1}], b"\x00", (1.0, 2.0)]


def _outcome(fn, m, kind):
    try:
        fn(copy.deepcopy(m), kind)
    except WireError as exc:
        return ("refused", str(exc))
    return ("accepted", None)


def _paths(m, prefix=()):
    """Every field path of a message, nested maps and lists of maps included."""
    for k, v in m.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from _paths(v, (*prefix, k))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            yield from _paths(v[0], (*prefix, k, 0))


def _set(m, path, value):
    m = copy.deepcopy(m)
    node = m
    for p in path[:-1]:
        node = node[p]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return m


_DELETE = object()


def test_every_sample_is_valid_both_ways():
    assert set(SAMPLES) >= set(SPECS) - {"abstract_brief"}
    for kind, m in SAMPLES.items():
        assert _outcome(validate, m, kind) == ("accepted", None) == _outcome(
            validate_compiled, m, kind), kind


@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_each_field_mutated_gives_the_same_answer(kind):
    m = SAMPLES[kind]
    refused = 0
    for path in _paths(m):
        for value in (_DELETE, *WEIRD):
            bad = _set(m, path, value)
            want = _outcome(validate, bad, kind)
            assert _outcome(validate_compiled, bad, kind) == want, (path, value)
            refused += want[0] == "refused"
    assert refused > 0


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(sorted(SAMPLES)),
       extra=st.dictionaries(st.sampled_from(["id", "seq", "t_ns", "x", "p", "qp", "mode",
                                              "members", "bodies", "schema", "kind", "n"]),
                             st.recursive(st.none() | st.booleans() | st.integers() |
                                          st.floats() | st.text(max_size=5),
                                          lambda c: st.lists(c, max_size=4) |
                                          st.dictionaries(st.text(max_size=3), c, max_size=3),
                                          max_leaves=8),
                             max_size=3))
def test_random_changes_give_the_same_answer(kind, extra):
    m = {**SAMPLES[kind], **extra}
    assert _outcome(validate_compiled, m, kind) == _outcome(validate, m, kind)


def test_decode_compiled_checks_the_key_and_the_bytes():
    m = SAMPLES["robot_state"]
    key = wire.keys.robot_state("swarm", m["id"], (0, 1))
    assert decode_compiled(encode(m), "robot_state", key) == wire.decode(encode(m),
                                                                       "robot_state", key)
    with pytest.raises(WireError):
        decode_compiled(encode(m), "robot_state", wire.keys.robot_state("swarm", 99))
    with pytest.raises(WireError):
        decode_compiled(b"\xc1garbage", "robot_state")
    with pytest.raises(WireError):
        validate_compiled(m, "no_such_kind")
