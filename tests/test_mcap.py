"""MCAP recording, reading, truncation recovery and JSON export (swarm.log.mcaplog)."""

from __future__ import annotations

import json
import os
import shutil
import threading
from collections import Counter

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from swarm.log.mcaplog import (
    UNKNOWN_SCHEMA,
    LogError,
    McapRecorder,
    is_truncated,
    read_messages,
    read_raw,
    recover,
)
from swarm.wire import JSON_SCHEMAS, SCHEMA_VERSION, decode, encode, keys, kind_of_key

PREFIX = "swarm"
UNKNOWN_KEY = f"{PREFIX}/something/else"


def robot_state(rid: int, seq: int, t_ns: int) -> dict:
    """A valid robot state message (checked against swarm.wire below)."""
    a = 0.01 * seq
    return {
        "schema": SCHEMA_VERSION, "id": rid, "seq": seq, "t_ns": t_ns, "group": 0,
        "pose": [rid + a, 0.5 * rid - a, 0.1 * a], "p": [rid + a + 0.1, 0.5 * rid - a],
        "u": [0.1, -0.05 * rid], "u_star": [0.3, 0.2], "nu": [0.1, 0.0], "nu_star": [0.3, 0.1],
        "v_mps": 0.1, "omega_radps": -0.2, "mode": "run", "period_s": 0.1, "dt_s": 0.1,
        "age_abstract_s": 0.02, "age_neighbour_s": 0.05, "neighbours": 2,
        "nu_star_violates": bool(seq % 3 == 0),
        "qp": {"status": "solved", "conv_active": bool(seq % 2), "conv_relaxed": False,
               "safety_active": seq % 3, "safety_relaxed": False, "slack_c": 0.0,
               "slack_s": 0.0},
    }


def sample_messages(n_robots: int = 3, ticks: int = 40, t0_ns: int = 1_000_000_000,
                    prefix: str = PREFIX) -> list[tuple[str, bytes, int]]:
    """(key, payload, t_ns) of every kind, in time order, plus two payloads that are
    stored as they came although they are not valid (an unknown key, garbage bytes)."""
    out: list[tuple[str, bytes, int]] = []
    t = t0_ns
    out.append((keys.event(prefix, "start"), encode(
        {"t_ns": t, "kind": "start", "text": "mission started"}), t))
    out.append((keys.goal(prefix, 0), encode(
        {"group": 0, "seq": 1, "t_ns": t, "x": [2.0, 2.0, 0.5, 0.2, 0.1],
         "gains": [1.0, 1.0, 0.8, 0.8, 0.8], "index": 0, "final": True}), t))
    for k in range(1, ticks + 1):
        t = t0_ns + k * 50_000_000
        for rid in range(n_robots):
            out.append((keys.robot_state(prefix, rid), encode(robot_state(rid, k, t + rid)),
                        t + rid))
        if k % 2 == 0:
            out.append((keys.abstract(prefix, 0), encode(
                {"group": 0, "seq": k // 2, "t_ns": t, "x": [1.0, 1.0, 0.3, 0.5, 0.2],
                 "n": n_robots, "members": list(range(n_robots))}), t))
    t += 1
    out.append((keys.control(prefix, "agent-1"), encode(
        {"t_ns": t, "command": "freeze"}), t))
    out.append((f"{prefix}/something/else", msgpack.packb({"t_ns": t, "x": 1}), t))
    out.append((keys.robot_state(prefix, 0), b"\xc1 garbage", t))
    return out


def test_sample_messages_are_valid_wire_messages():
    for key, data, _t in sample_messages()[:-2]:
        kind = kind_of_key(key)
        if kind is not None:
            decode(data, kind, key)


def write_log(path, msgs, metadata=None, **kw) -> McapRecorder:
    rec = McapRecorder(path, metadata=metadata, **kw)
    for key, data, t in msgs:
        rec.write_raw(key, data, t + 7, t)
    rec.close()
    return rec


def test_round_trip_counts_bytes_and_times(tmp_path):
    path = tmp_path / "a.mcap"
    msgs = sample_messages()
    rec = write_log(path, msgs, metadata={"scenario": "test", "seed": "3"})
    assert rec.messages == len(msgs)
    assert not is_truncated(path)

    raw = read_raw(path)
    assert len(raw) == len(msgs)
    want: dict[str, list[bytes]] = {}
    for key, data, _t in msgs:
        want.setdefault(key, []).append(data)
    got: dict[str, list[bytes]] = {}
    for c, d in zip(raw.channel.tolist(), raw.data, strict=True):
        got.setdefault(raw.topics[c], []).append(d)
    assert got == want  # one channel per key, bytes as they came, in order
    assert raw.counts() == {k: len(v) for k, v in want.items()}
    assert sorted(raw.publish_time.tolist()) == sorted(t for _k, _d, t in msgs)
    assert np.array_equal(raw.log_time - raw.publish_time, np.full(len(msgs), 7))

    it = read_messages(path)
    decoded = list(it)
    # the garbage robot state payload is stored but not decoded: skipped and counted
    assert len(decoded) == len(msgs) - 1
    assert it.invalid == Counter({"robot_state": 1})
    per_key = Counter(k for k, *_ in decoded)
    assert per_key[keys.robot_state(PREFIX, 0)] == len(want[keys.robot_state(PREFIX, 0)]) - 1
    assert per_key[keys.robot_state(PREFIX, 2)] == len(want[keys.robot_state(PREFIX, 2)])
    assert per_key[keys.abstract(PREFIX, 0)] == 20
    log_times = [lt for *_x, lt, _pt in decoded]
    assert log_times == sorted(log_times)
    for key, kind, msg, lt, pt in decoded:
        assert kind == kind_of_key(key)
        assert lt == pt + 7
        assert msg["t_ns"] == pt
    unknown = [m for k, kind, m, *_ in decoded if k == UNKNOWN_KEY]
    assert unknown == [{"t_ns": msgs[-2][2], "x": 1}]

    only = read_messages(path, kinds=("abstract", "goal"))
    assert Counter(kind for _k, kind, *_ in only) == {"abstract": 20, "goal": 1}


def test_schema_and_metadata_records(tmp_path):
    path = tmp_path / "a.mcap"
    md = {"scenario": "test", "seed": "3", "rho_m": "0.25"}
    write_log(path, sample_messages(), metadata=md)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metas = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert metas == {"swarm": md}
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {k for k, _d, _t in sample_messages()}
    for topic, ch in topics.items():
        assert ch.message_encoding == "msgpack"
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        kind = kind_of_key(topic)
        assert json.loads(schema.data) == (JSON_SCHEMAS[kind] if kind else UNKNOWN_SCHEMA)
    assert summary.statistics.message_count == len(sample_messages())
    assert len(summary.chunk_indexes) >= 1


def test_metadata_values_must_be_strings(tmp_path):
    with pytest.raises(TypeError):
        McapRecorder(tmp_path / "a.mcap", metadata={"seed": 3})


def test_write_message_uses_t_ns_for_both_times(tmp_path):
    path = tmp_path / "twin.mcap"
    rec = McapRecorder(path)
    m = robot_state(1, 1, 123_456)
    rec.write_message(keys.robot_state(PREFIX, 1), m)
    rec.close()
    (key, kind, msg, lt, pt), = list(read_messages(path))
    assert (key, kind, lt, pt) == (keys.robot_state(PREFIX, 1), "robot_state", 123_456, 123_456)
    assert msg == m


def test_concurrent_writers_lose_nothing(tmp_path):
    path = tmp_path / "threads.mcap"
    rec = McapRecorder(path, chunk_size=8192)
    data = encode(robot_state(0, 1, 5))

    def work(w: int) -> None:
        for i in range(500):
            rec.write_raw(keys.robot_state(PREFIX, w), data, i, i)
            if i % 100 == 0:
                rec.flush()

    threads = [threading.Thread(target=work, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    assert read_raw(path).counts() == {keys.robot_state(PREFIX, w): 500 for w in range(4)}


def _flushed_log(path, batches: int = 6) -> tuple[list[tuple[str, bytes, int]], list[int],
                                                   list[int]]:
    """A log written in batches with a flush after each: (messages, file size after
    each flush, messages written before each flush)."""
    msgs = sample_messages(ticks=60)
    per = len(msgs) // batches + 1
    rec = McapRecorder(path, metadata={"scenario": "cut"}, chunk_size=4096)
    sizes, counts = [], []
    n = 0
    for b in range(batches):
        for key, data, t in msgs[b * per:(b + 1) * per]:
            rec.write_raw(key, data, t, t)
            n += 1
        rec.flush()
        sizes.append(os.path.getsize(path))
        counts.append(n)
    rec.close()
    assert n == len(msgs)
    return msgs, sizes, counts


def test_truncated_file_is_detected_and_recovered(tmp_path):
    src = tmp_path / "full.mcap"
    msgs, sizes, counts = _flushed_log(src)
    full = os.path.getsize(src)
    rng = np.random.default_rng(7)
    cuts = sorted({*sizes[:-1], sizes[1] + 3, full - 1, full - 30,
                   *rng.integers(sizes[0], full - 1, 6).tolist()})
    for cut in cuts:
        cut_path = tmp_path / f"cut-{cut}.mcap"
        shutil.copyfile(src, cut_path)
        with open(cut_path, "r+b") as f:
            f.truncate(cut)
        assert is_truncated(cut_path), cut
        with pytest.raises(LogError, match="truncated; run `swarm recover"):
            read_messages(cut_path)
        out = tmp_path / f"rec-{cut}.mcap"
        saved = recover(cut_path, out)
        assert not is_truncated(out)
        flushed = max([c for s, c in zip(sizes, counts, strict=True) if s <= cut] or [0])
        assert saved >= flushed, (cut, saved, flushed)
        raw = read_raw(out)
        assert len(raw) == saved
        assert raw.info == {"scenario": "cut"}  # the metadata record survives
        # what was saved is the start of the log, bytes as they came
        assert [(raw.topics[c], d) for c, d in zip(raw.channel.tolist(), raw.data,
                                                  strict=True)] == \
            [(k, d) for k, d, _t in msgs[:saved]]
        # and it reads like any log, schemas included
        assert len(list(read_messages(out))) >= saved - 1
        partial = read_raw(cut_path, allow_truncated=True)
        assert partial.truncated and len(partial) == saved


def test_recover_of_a_complete_file_keeps_everything(tmp_path):
    src = tmp_path / "full.mcap"
    msgs, _sizes, _counts = _flushed_log(src)
    out = tmp_path / "copy.mcap"
    assert recover(src, out) == len(msgs)
    with pytest.raises(LogError):
        recover(src, src)


@pytest.mark.parametrize("content", [b"", os.urandom(3000), b"\x89MCAP0\r\n" + os.urandom(500)],
                         ids=["empty", "random", "magic-then-garbage"])
def test_bad_files_raise_one_line_log_errors(tmp_path, content):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as info:
        read_messages(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_missing_file_and_corrupt_chunk(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        read_raw(tmp_path / "nope.mcap")
    path = tmp_path / "a.mcap"
    write_log(path, sample_messages(ticks=200))
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(path.read_bytes())
    # the middle of the first chunk's compressed records; magic and footer intact
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid:mid + 64] = np.random.default_rng(3).integers(0, 256, 64, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    assert not is_truncated(path)
    with pytest.raises(LogError) as info:
        list(read_messages(path))
    assert "\n" not in str(info.value)


def test_file_structure_indexes_and_crcs(tmp_path):
    """McapRecorder's own chunk writer: every index points where it should and every CRC
    checks, read back by mcap's seeking and streaming readers."""
    import struct
    import zlib

    import zstandard
    from mcap.records import Chunk, ChunkIndex, Footer, MessageIndex
    from mcap.stream_reader import StreamReader

    path = tmp_path / "s.mcap"
    msgs = sample_messages(ticks=300)
    rec = McapRecorder(path, metadata={"a": "b"}, chunk_size=16384)
    for i, (key, data, t) in enumerate(msgs):
        rec.write_raw(key, data, t + 5, t)
        if i == 100:
            rec.flush()
    rec.close()
    blob = path.read_bytes()
    with open(path, "rb") as f:  # streaming, CRCs of every chunk checked
        streamed = [r for r in StreamReader(f, validate_crcs=True).records]
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        ordered = [m.log_time for _s, _c, m in reader.iter_messages(log_time_order=True)]
        summary = reader.get_summary()
    assert ordered == sorted(t + 5 for _k, _d, t in msgs)
    st = summary.statistics
    assert st.message_count == len(msgs) and st.chunk_count == len(summary.chunk_indexes) > 3
    by_topic = Counter(k for k, _d, _t in msgs)
    assert {summary.channels[c].topic: n for c, n in st.channel_message_counts.items()} == \
        by_topic
    assert st.message_start_time == min(t for *_x, t in msgs) + 5
    assert st.metadata_count == 1 and st.schema_count == len(summary.schemas)
    # chunk indexes point at chunk records, their message index offsets at MessageIndex
    for ci in summary.chunk_indexes:
        assert blob[ci.chunk_start_offset] == 0x06
        for cid, off in ci.message_index_offsets.items():
            assert blob[off] == 0x07
            assert struct.unpack_from("<H", blob, off + 9)[0] == cid
    # message indexes inside each chunk point at the message records they name
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records
                  if isinstance(r, (Chunk, MessageIndex, ChunkIndex))]
    current = None
    checked = 0
    for r in chunks:
        if isinstance(r, Chunk):
            current = zstandard.decompress(r.data, r.uncompressed_size)
            assert zlib.crc32(current) == r.uncompressed_crc
        elif isinstance(r, MessageIndex) and current is not None:
            for t, off in r.records:
                op, _len, cid, _seq, lt = struct.unpack_from("<BQHIQ", current, off)
                assert (op, cid, lt) == (0x05, r.channel_id, t)
                checked += 1
    assert checked == len(msgs)
    footer = [r for r in streamed if isinstance(r, Footer)][0]
    crc = zlib.crc32(blob[footer.summary_start:len(blob) - 8 - 29])
    crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 20, footer.summary_start,
                                 footer.summary_offset_start), crc)
    assert crc == footer.summary_crc


def test_validation_in_a_helper_process_gives_the_same_messages(tmp_path):
    """LogMessages with a spawned validating helper: same messages, same invalid counts,
    whether the helper's batches arrive in time or not."""
    from swarm.log.mcaplog import LogMessages

    msgs = sample_messages(n_robots=4, ticks=4000)
    rng = np.random.default_rng(3)
    for pos in sorted(rng.integers(0, len(msgs), 25).tolist(), reverse=True):
        t = msgs[pos][2]
        bad = encode({**robot_state(1, 1, t), "p": [float("nan"), 0.0]})
        msgs.insert(pos, (keys.robot_state(PREFIX, 1), bad, t))
    path = tmp_path / "big.mcap"
    write_log(path, msgs)
    raw = read_raw(path)
    inline = LogMessages(raw, workers=0)
    want = list(inline)
    helped = LogMessages(raw, workers=1)
    got = list(helped)
    assert got == want
    assert helped.invalid == inline.invalid == Counter({"robot_state": 26})
    assert len(want) == len(msgs) - 26
    # the helper's verdicts are swarm.wire.decode's
    from swarm.log.mcaplog import _validate_batch

    items = [(kind_of_key(k), k, d) for k, d, _t in msgs[:3000]]
    flags = _validate_batch(items)
    for (kind, key, data), ok in zip(items, flags, strict=True):
        try:
            decode(data, kind, key) if kind else msgpack.unpackb(data)
            accepted = True
        except Exception:  # WireError, or msgpack's errors for a key of no kind
            accepted = False
        assert ok == int(accepted), (kind, key)


def test_recorder_counts_and_closed_state(tmp_path):
    rec = McapRecorder(tmp_path / "c.mcap")
    n = rec.write_raw_many([(UNKNOWN_KEY, b"\x80", 1, 1), (keys.goal(PREFIX, 0), b"\x80", 2, 2),
                            (UNKNOWN_KEY, b"\x80", 3, 3)])
    assert n == 3 and rec.messages == 3
    assert rec.counts == {UNKNOWN_KEY: 2, keys.goal(PREFIX, 0): 1}
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(ValueError):
        rec.write_raw(UNKNOWN_KEY, b"\x80", 4, 4)
    assert read_raw(tmp_path / "c.mcap").counts() == {UNKNOWN_KEY: 2, keys.goal(PREFIX, 0): 1}
