"""Live runs seen from outside: a Foxglove WebSocket client subscribed to ``swarm launch
--foxglove`` and to ``swarm replay --foxglove``, ``swarm echo`` and ``swarm hz`` on a
running swarm, the viewer file of a launch beside its raw log, and a crashed process's
last lines in the summary.

Every process a test starts is ended by its PID in a ``finally``; every wait has a
deadline; only 127.0.0.1 and free ports.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
from helpers_proc import EXAMPLES, end_process, swarm_cmd
from viewer_rules import mcap_channel_errors, official_foxglove_schemas

from swarm.net.ports import free_port, wait_for_port

pytestmark = pytest.mark.slow
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk's server speaks (Foxglove's app too)


class FoxgloveClient:
    """A minimal client of Foxglove's WebSocket protocol: it subscribes to the topics it
    is asked for as they are advertised and collects their messages."""

    def __init__(self, url: str, topics: set[str]) -> None:
        from websockets.sync.client import connect

        self._conn = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None)
        self.ws = self._conn.__enter__()
        assert self.ws.subprotocol == SUBPROTOCOL
        self.topics = topics
        self.channels: dict[int, dict] = {}  # channel id -> advertised channel
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.got: dict[str, list[tuple[int, dict]]] = {t: [] for t in topics}
        self.server_info: dict | None = None

    def pump(self, until, deadline_s: float) -> bool:
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            if until():
                return True
            try:
                frame = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "serverInfo":
                    self.server_info = m
                elif m["op"] == "advertise":
                    new = []
                    for ch in m["channels"]:
                        self.channels[ch["id"]] = ch
                        if ch["topic"] in self.topics:
                            sid = len(self.subs) + 1
                            self.subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame[0] == 0x01:  # message data: subscription, log time, payload
                sid, log_ns = struct.unpack_from("<IQ", frame, 1)
                self.got[self.subs[sid]].append((log_ns, json.loads(frame[13:])))
        return until()

    def schema(self, topic: str) -> tuple[str, dict]:
        ch = next(c for c in self.channels.values() if c["topic"] == topic)
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        return ch["schemaName"], json.loads(ch["schema"])

    def close(self) -> None:
        self._conn.__exit__(None, None, None)


def _validator(official: dict, name: str):
    cls = jsonschema.validators.validator_for(official[name])
    return cls(official[name])


def test_a_launch_streams_its_scene_writes_its_viewer_file_and_answers_echo_and_hz(tmp_path):
    official = official_foxglove_schemas()
    hub, view = free_port(), free_port()
    raw = tmp_path / "run.mcap"
    out = tmp_path / "summary.json"
    # a goal 11 m away, which the robots cannot reach in the 25 s: the launch runs its
    # whole duration, not until the group converges (about 11 s of paper-4-robots), so
    # that the view, echo and hz below find it running on a loaded machine too
    proc = subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--port",
                  str(hub), "--duration", "25", "--goal", "8,8,0,0.5,0.3", "--record",
                  str(raw), "--foxglove", str(view), "--json", str(out)),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    client = None
    try:
        assert wait_for_port("127.0.0.1", view, 60.0), "the live view did not listen"
        client = FoxgloveClient(f"ws://127.0.0.1:{view}", {"/scene", "/tf", "/robot/1/state"})
        assert client.pump(lambda: len(client.got["/scene"]) >= 40
                           and len(client.got["/robot/1/state"]) >= 5, 60.0), \
            {t: len(v) for t, v in client.got.items()}
        name, schema = client.schema("/scene")
        assert name == "foxglove.SceneUpdate" and schema == official[name]
        check = _validator(official, "foxglove.SceneUpdate")
        for _t, m in client.got["/scene"]:
            check.validate(m)
        last = client.got["/scene"][-1][1]
        assert {e["id"] for e in last["entities"]} >= {f"robot/{i}" for i in range(4)}
        tfs = _validator(official, "foxglove.FrameTransforms")
        for _t, m in client.got["/tf"]:
            tfs.validate(m)
        assert all(m["id"] == 1 for _t, m in client.got["/robot/1/state"])

        # echo and hz, as ros2 topic echo / hz would be used on the same swarm
        connect = ["--connect", f"tcp/127.0.0.1:{hub}"]
        echo = subprocess.run(swarm_cmd("echo", "robot/1/state", *connect, "-n", "3",
                                        "--duration", "20"),
                              capture_output=True, text=True, timeout=60)
        assert echo.returncode == 0, echo.stderr
        lines = echo.stdout.strip().splitlines()
        assert len(lines) == 3
        for line in lines:
            key, text = line.split(" ", 1)
            assert key.startswith("swarm/robot/1/state") and json.loads(text)["id"] == 1
        hz_json = tmp_path / "hz.json"
        hz = subprocess.run(swarm_cmd("hz", "group/0/abstract", *connect, "--duration", "3",
                                      "--json", str(hz_json)),
                            capture_output=True, text=True, timeout=60)
        assert hz.returncode == 0, hz.stderr
        rep = json.loads(hz_json.read_text())
        assert rep["rate_hz"] == pytest.approx(20.0, rel=0.25), rep  # the observer's rate
        assert set(rep["streams"]) == {"swarm/group/0/abstract"}
        assert proc.wait(120) in (0, 1)
    finally:
        if client is not None:
            client.close()
        end_process(proc)
    summary = json.loads(out.read_text())
    viewer = Path(summary["viewer"])
    assert viewer == tmp_path / "run.foxglove.mcap" and viewer.exists()
    assert mcap_channel_errors(viewer) == {}
    assert summary["live_view"] == f"ws://127.0.0.1:{view}"
    # every child's output in the run folder beside the log
    folder = Path(summary["output"])
    assert folder == tmp_path / "run"
    assert {p.name for p in folder.iterdir()} >= {"hub-0.log", "recorder-0.log",
                                                  "observer-0.log", "agent-3.log"}
    # the same topics as the twin's viewer file of the same scenario
    from mcap.reader import make_reader

    from swarm.launch.cli import main

    twin = tmp_path / "twin.mcap"
    main(["sim", str(EXAMPLES / "paper-4-robots.toml"), "--record", str(twin), "-q"])

    def topics(p):
        with open(p, "rb") as f:
            return {c.topic for c in make_reader(f).get_summary().channels.values()}

    assert topics(viewer) == topics(tmp_path / "twin.foxglove.mcap")


def test_replay_serves_a_log_to_a_viewer_without_a_hub(tmp_path):
    from swarm.launch.cli import main

    raw = tmp_path / "twin.mcap"
    main(["sim", "paper-4-robots", "--record", str(raw), "-q", "--duration", "6",
          "--no-viewer"])
    view = free_port()
    # 4 s for the client to connect and subscribe before the replay starts, then 6 s of
    # scenes at 20 Hz: the 20 wanted come in the first second (a loaded machine once
    # needed more than the 2 s this gave, and the replay ended first)
    proc = subprocess.Popen(swarm_cmd("replay", str(raw), "--foxglove", str(view), "--speed",
                                      "1", "--wait", "4"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    client = None
    try:
        assert wait_for_port("127.0.0.1", view, 30.0)
        client = FoxgloveClient(f"ws://127.0.0.1:{view}", {"/scene", "/group/0/error"})
        assert client.pump(lambda: len(client.got["/scene"]) >= 20
                           and client.got["/group/0/error"], 30.0)
        check = _validator(official_foxglove_schemas(), "foxglove.SceneUpdate")
        for _t, m in client.got["/scene"]:
            check.validate(m)
        # the log's own times: the scene's clock is the recording's (the twin's from 0)
        assert client.got["/scene"][0][0] < 10 * 10**9
        assert proc.wait(60) == 0
    finally:
        if client is not None:
            client.close()
        end_process(proc)


def test_a_crashed_process_shows_its_last_lines_and_where_its_output_is(tmp_path):
    """Agent 2 raises at its start (a sitecustomize of the test's replaces its loop); no
    --logs is given: its traceback is in the run folder and in the summary."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import sys\n"
        "a = getattr(sys, 'orig_argv', [])\n"
        "if 'agent' in a and a[a.index('--id') + 1] == '2':\n"
        "    import swarm.agents.agent as agent\n"
        "    def boom(*_a, **_k):\n"
        "        raise RuntimeError('agent 2 fails on purpose (test)')\n"
        "    agent.run_agent = boom\n")
    out = tmp_path / "summary.json"
    env = dict(os.environ, PYTHONPATH=str(site))
    proc = subprocess.Popen(
        swarm_cmd("launch", str(EXAMPLES / "paper-4-robots.toml"), "--headless", "--no-record",
                  "--port", str(free_port()), "--duration", "30", "--json", str(out)),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path, env=env)
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        end_process(proc)
    assert proc.returncode == 1
    s = json.loads(out.read_text())
    assert "agent-2" in s["crashed"]
    tail = s["crash_output"]["agent-2"]
    path = tmp_path / tail["output"]  # relative to where swarm launch ran, as printed
    assert path.is_file() and path.parent.parent == tmp_path / "runs"
    assert tail["last_lines"][-1] == "RuntimeError: agent 2 fails on purpose (test)"
    assert "Traceback" in path.read_text()
    text = err.decode()
    assert "agent-2 crashed" in text and tail["output"] in text
    assert "RuntimeError: agent 2 fails on purpose (test)" in text


@pytest.mark.parametrize("argv", [["hz", "robot/$x"], ["echo", ""],
                                  ["launch", "--foxglove", "70000"],
                                  ["record", "--connect", "tcp/127.0.0.1:1"]])
def test_bad_viewer_options_are_one_line(argv):
    r = subprocess.run([sys.executable, "-m", "swarm", *argv], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_a_taken_view_port_is_refused_before_anything_starts(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        r = subprocess.run(swarm_cmd("launch", "paper-4-robots", "--no-record", "--headless",
                                     "--foxglove", str(s.getsockname()[1])),
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
    finally:
        s.close()
    assert r.returncode == 2
    assert "cannot serve the live view" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "runs").exists()  # refused before any process or file
