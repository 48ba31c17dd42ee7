"""The viewer file, opened the way a viewer opens it: every channel parses under the
rules of Lichtblick's JSON channel parser, every well-known message validates against
Foxglove's official schemas (the ``@foxglove/schemas`` package, with the ``jsonschema``
validator), and the picture says what the run did.

One twin run (a planned corridor, an observer restart and a dropped robot) is recorded
with ``swarm sim --record``; its raw log and viewer file serve most tests.
"""

from __future__ import annotations

import functools
import json
import math
from collections import defaultdict
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from viewer_rules import (
    field_types,
    mcap_channel_errors,
    official_foxglove_schemas,
    schema_errors,
)

from swarm.launch.cli import main
from swarm.log.mcaplog import read_raw
from swarm.log.viewer import (
    SCENE_HZ,
    STALE_S,
    Out,
    SceneInfo,
    ViewerFeed,
    ViewerFile,
    export_viewer,
    foxglove_schemas,
    schema_of_topic,
    viewer_path_for,
)
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.nodes.from_scenario import first_goals
from swarm.wire import decode, encode, keys, kind_of_key

ROOT = Path(__file__).resolve().parent.parent
WELL_KNOWN = ("foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log")


@pytest.fixture(scope="module")
def official():
    return official_foxglove_schemas()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A twin run with obstacles, a plan, an observer killed at 3 s for 1 s (the robots
    stop on their watchdog) and robot 3 dropped at 4 s; both files of its recording."""
    d = tmp_path_factory.mktemp("viewer")
    raw = d / "run.mcap"
    rc = main(["sim", "plan-corridor-7", "--record", str(raw), "-q", "--duration", "12",
               "--drop", "3@4", "--kill-observer", "3:1", "--json", str(d / "s.json")])
    assert rc in (0, 1)
    return raw, Path(viewer_path_for(raw))


@functools.lru_cache(maxsize=4)
def _read(path: str, mtime_ns: int) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages(log_time_order=True):
            assert channel.message_encoding == "json"
            out[channel.topic].append((schema.name, m.sequence, m.log_time, m.publish_time,
                                       json.loads(m.data)))
    return out


def _messages(path) -> dict[str, list]:
    """topic -> [(schema name, sequence, log_time, publish_time, decoded JSON)] (read once
    per file; the tests only read it)"""
    return _read(str(path), Path(path).stat().st_mtime_ns)


def _state_at(msgs, t_ns):
    """The last message of a list at or before t_ns."""
    best = None
    for item in msgs:
        if item[2] <= t_ns:
            best = item
    return best


# --- the files a viewer opens --------------------------------------------------------------

def test_the_shipped_schemas_are_foxgloves_own(official):
    for name in WELL_KNOWN:
        assert foxglove_schemas()[name] == official[name], name


def test_every_channel_of_the_viewer_file_parses(run):
    _, view = run
    assert mcap_channel_errors(view) == {}
    with open(view, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {"/scene", "/scene/map", "/tf", "/events", "/group/0/abstract", "/group/0/goal",
            "/group/0/error"} <= topics
    assert {f"/robot/{i}/state" for i in range(7)} <= topics


def test_the_raw_logs_schemas_parse_too(run):
    """The raw log is msgpack (for analyze, replay, PlotJuggler), which Lichtblick does not
    read; its schemas follow the parser's rules all the same."""
    raw, _ = run
    with open(raw, "rb") as f:
        summary = make_reader(f).get_summary()
    for ch in summary.channels.values():
        assert ch.message_encoding == "msgpack"
        s = summary.schemas[ch.schema_id]
        assert schema_errors(json.loads(s.data)) == [], ch.topic


def test_an_export_is_the_file_the_recording_wrote(run, tmp_path):
    raw, view = run
    out = tmp_path / "export.mcap"
    counts = export_viewer(raw, out)
    assert mcap_channel_errors(out) == {}
    got, want = _messages(out), _messages(view)
    assert counts["messages"] == sum(len(v) for v in want.values())
    assert got == want


def test_every_well_known_message_validates_against_the_official_schema(run, official):
    _, view = run
    checked = defaultdict(int)
    validators = {}
    for name in WELL_KNOWN:
        cls = jsonschema.validators.validator_for(official[name])
        cls.check_schema(official[name])
        validators[name] = cls(official[name])
    for msgs in _messages(view).values():
        for name, *_rest, m in msgs:
            if name in WELL_KNOWN:
                validators[name].validate(m)
                checked[name] += 1
    assert checked["foxglove.SceneUpdate"] > 200
    assert checked["foxglove.FrameTransforms"] > 200
    assert checked["foxglove.Log"] >= 5


def test_every_plot_channel_message_fits_its_declared_schema(run):
    _, view = run
    n = 0
    for topic, msgs in _messages(view).items():
        name, schema = schema_of_topic(topic)
        if name in WELL_KNOWN:
            continue
        validator = jsonschema.Draft202012Validator(schema)
        for *_x, m in msgs:
            validator.validate(m)
            n += 1
    assert n > 1000


def test_the_validator_catches_a_broken_message(official):
    """The official validation above can fail: a scene whose colour lacks alpha does."""
    ts = {"sec": 0, "nsec": 0}
    bad = {"deletions": [], "entities": [{
        "timestamp": ts, "frame_id": "world", "id": "x", "lifetime": ts,
        "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [{
            "pose": {"position": {"x": 0, "y": 0, "z": 0},
                     "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            "size": {"x": 1, "y": 1, "z": 1}, "color": {"r": 1, "g": 0, "b": 0}}],
        "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}]}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, official["foxglove.SceneUpdate"])


# --- what the picture says ----------------------------------------------------------------

def test_one_topic_per_robot_each_state_once_with_its_seq(run):
    raw, view = run
    got = _messages(view)
    rl = read_raw(raw)
    by_robot: dict[int, list[int]] = defaultdict(list)
    copies = 0
    for i in rl.order().tolist():
        topic = rl.topics[rl.channel[i]]
        if kind_of_key(topic) == "robot_state":
            m = msgpack.unpackb(rl.data[i])
            if m["seq"] in by_robot[m["id"]]:
                copies += 1
            else:
                by_robot[m["id"]].append(m["seq"])
    assert copies > 0, "no robot changed cells: the test shows nothing"
    for rid, seqs in by_robot.items():
        msgs = got[f"/robot/{rid}/state"]
        assert [m[4]["seq"] for m in msgs] == seqs
        assert [m[1] for m in msgs] == seqs  # the MCAP sequence is the message's seq
        assert all(m[3] == m[4]["t_ns"] for m in msgs)  # publish time: the sender's


def test_the_plot_paths_are_typed_fields():
    name, schema = schema_of_topic("/robot/3/state")
    paths = field_types(schema)
    assert paths[".v_mps"] == "number" and paths[".qp.status"] == "string"
    assert paths[".p[]"] == "number"
    err = field_types(schema_of_topic("/group/0/error")[1])
    assert {k: err[f".{k}"] for k in ("mu1", "mu2", "theta", "s1", "s2")} == dict.fromkeys(
        ("mu1", "mu2", "theta", "s1", "s2"), "number")


def test_the_error_channel_is_the_goal_minus_the_abstract_state(run):
    from swarm.core.abstraction import abstract_error

    _, view = run
    got = _messages(view)
    goals = got["/group/0/goal"]
    # an error for every abstract state from the first goal on (none before it), at the
    # same log time and with the same seq (a restarted observer counts from 0 again)
    errors = {(seq, lt): e for _n, seq, lt, _p, e in got["/group/0/error"]}
    abstracts = got["/group/0/abstract"]
    first = goals[0][2]
    assert {(a["seq"], lt) for _n, _s, lt, _p, a in abstracts if lt >= first} <= set(errors)
    assert len(errors) <= len(abstracts)
    n = 0
    for _n, _s, lt, _p, a in abstracts:
        if (a["seq"], lt) not in errors:
            continue
        e = errors[(a["seq"], lt)]
        goal = _state_at(goals, lt)[4]
        want = abstract_error(np.asarray(goal["x"]), np.asarray(a["x"]))
        assert [e[k] for k in ("mu1", "mu2", "theta", "s1", "s2")] == pytest.approx(want)
        n += 1
    assert n > 100


def test_the_scene_runs_at_its_rate(run):
    _, view = run
    t = [m[2] for m in _messages(view)["/scene"]]
    rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)
    assert rate == pytest.approx(SCENE_HZ, rel=0.02)


def _transform(tf_msg, child):
    for tr in tf_msg["transforms"]:
        if tr["child_frame_id"] == child:
            q = tr["rotation"]
            yaw = 2 * math.atan2(q["z"], q["w"])
            return tr["translation"]["x"], tr["translation"]["y"], yaw
    return None


def _entity(scene, eid):
    for e in scene["entities"]:
        if e["id"] == eid:
            return e
    return None


def test_robots_are_discs_of_radius_rho_at_p_coloured_by_group_dead_in_grey(run):
    raw, view = run
    sc = load_scenario("plan-corridor-7")
    got = _messages(view)
    # a scene after the drop (4 s) and its robot 3 silence (STALE_S), and one before
    t_drop = 4e9
    early = _state_at(got["/scene"], int(3e9))
    late = _state_at(got["/scene"], int(t_drop + (STALE_S + 1.0) * 1e9))
    for scene_item in (early, late):
        t = scene_item[2]
        scene = scene_item[4]
        tf = _state_at(got["/tf"], t)[4]
        colours = {}
        for rid in range(7):
            e = _entity(scene, f"robot/{rid}")
            assert e["frame_id"] == f"robot/{rid}" and e["frame_locked"] is True
            disc = e["cylinders"][0]
            assert disc["size"]["x"] == pytest.approx(2 * sc.robot.rho, abs=1e-4)
            assert len(e["arrows"]) == 1 and e["texts"][0]["text"] == str(rid)
            # the disc at P: the frame's pose (the axle) moved l ahead along the heading
            x, y, yaw = _transform(tf, f"robot/{rid}")
            off = disc["pose"]["position"]["x"]
            state = _state_at(got[f"/robot/{rid}/state"], t)[4]
            assert (x + off * math.cos(yaw), y + off * math.sin(yaw)) == pytest.approx(
                tuple(state["p"]), abs=2e-3)
            colours[rid] = tuple(disc["color"][k] for k in "rgb")
        alive = [c for r, c in colours.items() if r != 3]
        assert len(set(alive)) == 1  # one group, one colour
        grey = colours[3][0] == colours[3][1] == colours[3][2]
        assert grey == (scene_item is late)
        assert alive[0][0] != alive[0][1] or alive[0][1] != alive[0][2]  # not grey


def test_group_ellipses_now_and_desired(run):
    _, view = run
    got = _messages(view)
    item = _state_at(got["/scene"], int(8e9))
    scene, t = item[4], item[2]
    g = _entity(scene, "group/0")
    # the abstract state the entity shows: the one received at the entity's time
    t_ab = g["timestamp"]["sec"] * 10**9 + g["timestamp"]["nsec"]
    ab = next(m[4] for m in got["/group/0/abstract"] if m[2] == t_ab)
    goal = _state_at(got["/group/0/goal"], t)[4]
    tf = next(m[4] for m in got["/tf"] if m[2] == t)
    assert g["frame_id"] == "group/0"
    assert _transform(tf, "group/0") == pytest.approx((ab["x"][0], ab["x"][1], ab["x"][2]),
                                                      abs=1e-3)
    s1, s2 = ab["x"][3], ab["x"][4]
    for p in g["lines"][0]["points"]:  # the outline, in the group's frame
        assert p["x"] ** 2 / s1 + p["y"] ** 2 / s2 == pytest.approx(1.0, abs=0.01)
    assert g["cylinders"][0]["size"]["x"] == pytest.approx(2 * math.sqrt(s1), abs=1e-3)
    desired = _entity(scene, "group/0/goal")
    # the plan is timed (a trajectory): the desired ellipse is x_d at the state's time,
    # which the goal messages (x_d at 5 Hz) follow
    from swarm.core.trajectory import Trajectory

    tm = _state_at(got["/group/0/trajectory"], t)[4]
    xd = Trajectory.of_message(tm).at((ab["t_ns"] - tm["t0_ns"]) * 1e-9)[0]
    assert goal["x"][:2] == pytest.approx(xd[:2], abs=0.1)
    c, s = math.cos(xd[2]), math.sin(xd[2])
    for p in desired["lines"][0]["points"]:  # dashed, in the world
        dx, dy = p["x"] - xd[0], p["y"] - xd[1]
        u, v = c * dx + s * dy, -s * dx + c * dy
        assert u * u / xd[3] + v * v / xd[4] == pytest.approx(1.0, abs=0.01)
    assert desired["lines"][0]["type"] == 2  # LINE_LIST: every other segment, dashed
    ahead = desired["lines"][1]["points"]  # the centroid's path ahead, from x_d on
    assert (ahead[0]["x"], ahead[0]["y"]) == pytest.approx(tuple(xd[:2]), abs=1e-3)


def test_the_map_has_the_obstacles_and_the_plans_waypoints(run):
    _, view = run
    sc = load_scenario("plan-corridor-7")
    mp = _messages(view)["/scene/map"][-1][4]
    for k, poly in enumerate(sc.obstacles):
        e = _entity(mp, f"obstacle/{k}")
        pts = [(p["x"], p["y"]) for p in e["lines"][0]["points"]]
        np.testing.assert_allclose(pts, poly, atol=1e-3)
    plan = _entity(mp, "plan")
    wps = first_goals(sc)
    strip = plan["lines"][0]["points"]
    assert len(wps) >= 3 and len(strip) == len(wps)
    np.testing.assert_allclose([(p["x"], p["y"]) for p in strip],
                               [(w.x[0], w.x[1]) for w in wps], atol=1e-3)


def test_events_faults_and_watchdog_stops_are_logged(run):
    _, view = run
    logs = [m[4] for m in _messages(view)["/events"]]
    said = [(m["level"], m["name"], m["message"]) for m in logs]
    names = [n for _lvl, n, _t in said]
    assert names[0] == "event/start"
    assert "event/kill-observer" in names and "event/drop" in names
    watchdog = [s for s in said if "watchdog" in s[2]]
    # every robot stopped by its watchdog while the observer was down (one may stop once
    # more, hearing nothing fresh from its neighbours: docs/math.md section 6)
    assert {n for _lvl, n, _t in watchdog} == {f"robot/{i}" for i in range(7)}
    assert len(watchdog) >= 7 and all(lvl == 3 for lvl, _n, _t in watchdog)
    resumed = {n for _lvl, n, t in said if "resumed" in t}
    assert resumed == {f"robot/{i}" for i in range(7) if i != 3}
    assert any(n == "robot/3" and "silent" in t for _lvl, n, t in said)
    assert any(n == "observer" and "robot 3 is a silent body" in t for _lvl, n, t in said)


# --- robustness -----------------------------------------------------------------------------

def test_invalid_payloads_are_counted_not_shown(tmp_path):
    f = ViewerFile(tmp_path / "v.mcap")
    feed = ViewerFeed(SceneInfo(), [f])
    key = keys.robot_state("swarm", 2, (0, 0))
    good = json.loads(json.dumps(decode(_state_bytes(2), "robot_state")))
    bad_id = dict(good, id=5)  # a spoofed id: not the key's
    nan = dict(good, v_mps=float("nan"))
    for data in (b"\x00garbage", msgpack.packb([1, 2]), encode(bad_id), encode(nan),
                 msgpack.packb(dict(good, schema=1))):
        feed.feed_raw(key, data, 1_000)
    assert feed.invalid == 5 and feed.messages == 0  # nothing of them reaches a viewer
    feed.feed_raw(key, _state_bytes(2), 2_000)
    f.close()
    got = _messages(tmp_path / "v.mcap")
    assert [m[4]["id"] for m in got["/robot/2/state"]] == [2]


def _state_bytes(rid: int) -> bytes:
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    from bench_recorder import state_payload

    return state_payload(rid, 7)


# --- the layout ---------------------------------------------------------------------------------

def test_the_layout_shows_channels_the_file_has(run):
    _, view = run
    layout = json.loads((EXAMPLES_DIR / "foxglove-layout.json").read_text())
    with open(view, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    panels = layout["configById"]
    kinds = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Plot", "RosOut"} <= kinds
    for pid, cfg in panels.items():
        if pid.startswith("3D!"):
            for topic in cfg["topics"]:
                assert schemas[topic].name == "foxglove.SceneUpdate"
        elif pid.startswith("RosOut!"):
            assert schemas[cfg["topicToRender"]].name == "foxglove.Log"
        elif pid.startswith("Plot!"):
            for series in cfg["paths"]:
                topic, path = series["value"].split(".", 1)
                fields = field_types(json.loads(schemas[topic].data))
                assert fields[f".{path}"] == "number", series["value"]
    error_plot = [c for p, c in panels.items() if p.startswith("Plot!") and any(
        "error" in s["value"] for s in c["paths"])]
    assert sorted(s["value"].rsplit(".", 1)[1] for s in error_plot[0]["paths"]) == sorted(
        ["mu1", "mu2", "theta", "s1", "s2"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(
            node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


# --- the commands ---------------------------------------------------------------------------------

def test_sim_record_without_viewer_writes_the_raw_log_alone(tmp_path):
    raw = tmp_path / "a.mcap"
    main(["sim", "paper-4-robots", "--record", str(raw), "-q", "--duration", "2",
          "--no-viewer"])
    assert raw.exists() and not Path(viewer_path_for(raw)).exists()


def test_replay_analyze_and_export_refuse_a_viewer_file(run, capsys):
    _, view = run
    for argv in (["replay", str(view), "--foxglove", "0"], ["analyze", str(view), "-q"],
                 ["export", str(view), str(view) + ".again.mcap"]):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "viewer file" in err and "\n" not in err, argv


def test_info_agrees_with_the_file(run, tmp_path):
    raw, view = run
    for path in (raw, view):
        out = tmp_path / "info.json"
        assert main(["info", str(path), "--json", str(out)]) == 0
        info = json.loads(out.read_text())
        counts: dict[str, int] = defaultdict(int)
        times = []
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _s, ch, m in reader.iter_messages():
                counts[ch.topic] += 1
                times.append(m.log_time)
            md = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
        assert {t: c["count"] for t, c in info["channels"].items()} == dict(counts)
        assert info["messages"] == len(times)
        assert info["duration_s"] == pytest.approx((max(times) - min(times)) * 1e-9, abs=1e-3)
        assert info["metadata"] == md
        assert info["robots"] == list(range(7)) and info["groups"] == [0]
        assert [f["kind"] for f in info["faults"]] == ["kill-observer", "drop",
                                                       "restart-observer"]
    rl = read_raw(raw)
    rates = json.loads(out.read_text())["channels"]["/scene"]["rate_hz"]
    assert rates == pytest.approx(SCENE_HZ, rel=0.02)
    assert len(rl) > 0


def test_a_split_and_a_merge_change_the_groups_drawn(tmp_path):
    raw = tmp_path / "split.mcap"
    main(["sim", "split-auction", "--record", str(raw), "-q"])
    got = _messages(viewer_path_for(raw))
    events = {m[4]["name"]: m[2] for m in got["/events"]}
    t_split, t_merge = events["event/split"], events["event/merge"]

    def groups_at(t):
        scene = _state_at(got["/scene"], t)[4]
        return sorted(e["id"] for e in scene["entities"]
                      if e["id"].startswith("group/") and not e["id"].endswith("/goal"))

    assert groups_at(t_split - 10**8) == ["group/0"]
    assert groups_at(t_split + 5 * 10**8) == ["group/1", "group/2"]  # group 0 retired
    assert groups_at(t_merge + 5 * 10**8) == ["group/3"]
    # each robot's disc takes its new group's colour
    scene = _state_at(got["/scene"], t_split + 5 * 10**8)[4]
    members = {}
    for e in scene["entities"]:
        if e["id"].startswith("robot/"):
            md = {kv["key"]: kv["value"] for kv in e["metadata"]}
            members.setdefault(md["group"], set()).add(
                tuple(e["cylinders"][0]["color"][k] for k in "rgb"))
    assert set(members) == {"1", "2"} and all(len(c) == 1 for c in members.values())
    assert members["1"] != members["2"]


def test_a_truncated_viewer_file_is_recovered_whole_to_its_last_flush(run, tmp_path):
    """A recorder killed mid-run leaves its viewer file without a footer, like the raw log;
    swarm recover makes it a valid file with every message flushed, its channels still
    parseable."""
    _, view = run
    src = _messages(view)
    cut = tmp_path / "cut.foxglove.mcap"
    f = ViewerFile(cut)
    n = 0
    for topic, msgs in src.items():
        for _name, seq, lt, pt, m in msgs[:50]:
            f.write(Out(topic, lt, pt, seq, json.dumps(m).encode()))
            n += 1
    f.flush()  # what a killed recorder leaves: no summary, no footer
    f._file.close()
    out = tmp_path / "fixed.mcap"
    assert main(["recover", str(cut), str(out)]) == 0
    assert mcap_channel_errors(out) == {}
    got = _messages(out)
    assert sum(len(v) for v in got.values()) == n
    assert {t: [m[1] for m in v] for t, v in got.items()} == {
        t: [m[1] for m in v[:50]] for t, v in src.items()}
