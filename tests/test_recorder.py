"""The recorder process over Zenoh, replay, and ``swarm launch`` with recording.

Every process a test starts is ended by its PID in a ``finally``; every wait has a
deadline; only 127.0.0.1 and free ports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from swarm.log.analysis import analyze
from swarm.log.mcaplog import is_truncated, read_messages, read_raw, recover
from swarm.mission.scenario import EXAMPLES_DIR
from swarm.net.ports import free_port, wait_for_port
from swarm.net.zenoh_bus import Bus
from swarm.nodes.robot import LEAVE_REPEATS
from swarm.wire import kind_of_key

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers_proc import end_process  # noqa: E402
from test_mcap import sample_messages  # noqa: E402

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent


def _spawn(*args: str, log: Path | None = None) -> subprocess.Popen:
    out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "swarm", *args], cwd=ROOT,
                            stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                            env=env)


@pytest.fixture(scope="module")
def hub():
    port = free_port()
    proc = _spawn("hub", "--port", str(port))
    try:
        assert wait_for_port("127.0.0.1", port, 20.0), "the hub did not listen"
        yield f"tcp/127.0.0.1:{port}"
    finally:
        end_process(proc)


def _wait_alive(bus: Bus, role: str, deadline_s: float = 20.0) -> None:
    seen = threading.Event()
    bus.watch_alive(role, lambda _ident, up: seen.set() if up else None)
    assert seen.wait(deadline_s), f"no liveliness token of the {role} within {deadline_s} s"


def _publish(bus: Bus, msgs, pace_every: int = 20) -> Counter:
    sent: Counter[str] = Counter()
    for i, (key, data, _t) in enumerate(msgs):
        bus.put_bytes(key, data)
        sent[key] += 1
        if i % pace_every == pace_every - 1:
            time.sleep(0.002)  # about 10,000 msg/s: never a burst that congestion drops
    return sent


def _wait_exit(proc: subprocess.Popen, deadline_s: float = 20.0) -> int:
    return proc.wait(timeout=deadline_s)


def test_recorder_stores_every_message_and_finishes_on_sigint(hub, tmp_path):
    prefix = "rec1"
    path = tmp_path / "rec.mcap"
    rec = _spawn("record", str(path), "--connect", hub, "--prefix", prefix,
                 log=tmp_path / "recorder.log")
    try:
        msgs = sample_messages(n_robots=4, ticks=150, prefix=prefix)
        with Bus(prefix, connect=[hub]) as bus:
            _wait_alive(bus, "recorder")
            sent = _publish(bus, msgs)
            time.sleep(1.0)  # let the last samples arrive before the stop
        rec.send_signal(signal.SIGINT)
        assert _wait_exit(rec) == 0
    finally:
        end_process(rec)
    assert not is_truncated(path)
    raw = read_raw(path)
    assert raw.counts() == dict(sent)  # exact, per channel
    assert len(set(raw.topics)) >= 5 and {kind_of_key(t) for t in raw.topics} >= {
        "robot_state", "abstract", "goal", "event", "control", None}
    by_key: dict[str, list[bytes]] = {}
    for c, d in zip(raw.channel.tolist(), raw.data, strict=True):
        by_key.setdefault(raw.topics[c], []).append(d)
    for key in sent:
        assert by_key[key] == [d for k, d, _t in msgs if k == key]  # bytes, in order
    # publish time = the payload's t_ns; a payload without one gets its receive time
    bad = raw.data.index(b"\xc1 garbage")
    assert raw.publish_time[bad] == raw.log_time[bad]
    others = [t for i, t in enumerate(raw.publish_time.tolist()) if i != bad]
    assert Counter(others) == Counter(t for _k, d, t in msgs if d != b"\xc1 garbage")
    decoded = list(read_messages(path))
    assert len(decoded) == len(msgs) - 1  # the garbage payload is stored, not decoded
    for _k, _kind, m, lt, pt in decoded:
        assert pt == m["t_ns"]
        assert lt > 1_500_000_000 * 10**9  # log time: receive time on the wall clock
    assert raw.info["mode"] == "record" and raw.info["prefix"] == prefix


def test_sigkilled_recorder_file_recovers(hub, tmp_path):
    prefix = "rec2"
    path = tmp_path / "killed.mcap"
    rec = _spawn("record", str(path), "--connect", hub, "--prefix", prefix)
    try:
        early = sample_messages(n_robots=3, ticks=100, prefix=prefix)[:-2]
        late = sample_messages(n_robots=3, ticks=20, t0_ns=9 * 10**18, prefix=prefix)[:-2]
        with Bus(prefix, connect=[hub]) as bus:
            _wait_alive(bus, "recorder")
            sent_early = _publish(bus, early)
            time.sleep(3.0)  # three flush periods
            _publish(bus, late)
            time.sleep(0.05)
            rec.send_signal(signal.SIGKILL)
            assert _wait_exit(rec) == -signal.SIGKILL
    finally:
        end_process(rec)
    assert is_truncated(path)
    out = tmp_path / "killed.recovered.mcap"
    saved = recover(path, out)
    assert not is_truncated(out)
    raw = read_raw(out)
    assert len(early) <= len(raw) == saved <= len(early) + len(late)
    counts = raw.counts()
    early_keys = Counter()
    for c, pt in zip(raw.channel.tolist(), raw.publish_time.tolist(), strict=True):
        if pt < 9 * 10**18:
            early_keys[raw.topics[c]] += 1
    assert early_keys == sent_early  # everything published 3 s before the kill
    assert sum(counts.values()) == saved


def test_replay_republishes_the_log_with_its_timing(hub, tmp_path):
    """Replay a twin log into the hub while a recorder records it again."""
    from swarm.launch.cli import main

    twin = tmp_path / "twin.mcap"
    assert main(["sim", str(EXAMPLES_DIR / "paper-4-robots.toml"), "--record", str(twin),
                 "-q", "--duration", "4"]) in (0, 1)
    prefix = "rec3"
    again = tmp_path / "again.mcap"
    rec = _spawn("record", str(again), "--connect", hub, "--prefix", prefix)
    rep = None
    try:
        with Bus(prefix, connect=[hub]) as bus:
            _wait_alive(bus, "recorder")
        t = time.monotonic()
        rep = _spawn("replay", str(twin), "--connect", hub, "--prefix", prefix, "--speed", "4",
                     "--wait", "1", log=tmp_path / "replay.log")
        assert _wait_exit(rep, 60) == 0, (tmp_path / "replay.log").read_text()
        wall = time.monotonic() - t
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
        assert _wait_exit(rec) == 0
    finally:
        if rep is not None:
            end_process(rep)
        end_process(rec)
    orig = read_raw(twin)
    got = read_raw(again)
    # the same messages under the new prefix, bytes as they were
    assert got.counts() == {f"{prefix}/" + k.split("/", 1)[1]: n for k, n in orig.counts().items()}
    assert sorted(got.data) == sorted(orig.data)
    span = (orig.log_time.max() - orig.log_time.min()) * 1e-9
    assert wall >= span / 4  # the recorded timing, scaled
    # timing kept: receive times spread like the recorded times / speed
    spread = (got.log_time.max() - got.log_time.min()) * 1e-9
    assert spread == pytest.approx(span / 4, rel=0.3, abs=0.3)
    assert "messages_replayed" in (tmp_path / "replay.log").read_text()


def test_launch_records_and_analyze_agrees(tmp_path):
    port = free_port()
    log, js = tmp_path / "launch.mcap", tmp_path / "launch.json"
    proc = _spawn("launch", str(EXAMPLES_DIR / "paper-4-robots.toml"), "--headless",
                  "--record", str(log), "--json", str(js), "--port", str(port),
                  log=tmp_path / "launch.log")
    try:
        rc = proc.wait(timeout=120)
    finally:
        end_process(proc)
    assert rc == 0, (tmp_path / "launch.log").read_text()[-2000:]
    live = json.loads(js.read_text())
    assert live["record"] == str(log)
    assert not is_truncated(log)  # the recorder was stopped cleanly, before the hub
    summary, traces = analyze(log)
    for k in ("converged", "collisions", "robots"):
        assert summary[k] == live[k], k
    assert summary["time_to_converge_s"] == pytest.approx(live["time_to_converge_s"], abs=0.5)
    # per robot: every state the robot published reached the log (seq without gaps).  A
    # robot that moved to another cell sends that tick's state and the next ones to the
    # cells it left within its last LEAVE_REPEATS ticks too: the same message under
    # several cell keys, which the analysis counts once.
    seqs: dict[int, dict[int, list[tuple[str, int]]]] = {}
    for key, _kind, m, _lt, _pt in read_messages(log, kinds=("robot_state",)):
        seqs.setdefault(m["id"], {}).setdefault(m["seq"], []).append((key, m["t_ns"]))
    assert sorted(seqs) == list(range(4))
    moves = 0
    for rid, by_seq in seqs.items():
        assert sorted(by_seq) == list(range(min(by_seq), max(by_seq) + 1)), rid
        for copies in by_seq.values():
            assert len(copies) <= 1 + LEAVE_REPEATS
            if len(copies) >= 2:
                moves += 1
                assert len({t for _k, t in copies}) == 1
                assert len({k for k, _t in copies}) == len(copies)
                assert all("/cell/" in k for k, _t in copies)
        assert traces.robots[rid].seq.size <= len(by_seq)
        assert len(set(traces.robots[rid].seq.tolist())) == traces.robots[rid].seq.size
    assert moves > 0  # the four robots cross cells on their way to the goal
    # the launcher saw a subset of what the recorder stored (it stops listening first)
    assert live["qp"]["ticks"] <= summary["qp"]["ticks"] <= live["qp"]["ticks"] + 4 * 20
    assert traces.metadata["mode"] == "launch" and traces.metadata["robots"] == "4"
