"""What the viewers show: the run as Foxglove's well-known messages and plot-friendly
channels, in JSON (docs/architecture.md, "Recording"; docs/viewer.md).

One module serves the three places that make a viewer's channels, so that a recorded
run, the twin's run and an export look the same:

- the recorder process feeds it every message it receives (:meth:`ViewerFeed.feed_raw`)
  and writes a second MCAP file beside the raw log, and serves a live
  ``--foxglove`` view from the same bytes;
- ``swarm sim --record`` feeds it the twin's messages (:meth:`ViewerFeed.write_message`,
  the twin's sink);
- ``swarm export`` feeds it a raw log (:func:`export_viewer`).

The channels (topic: schema):

- ``/scene`` (``foxglove.SceneUpdate``, :data:`SCENE_HZ` of log time): every robot as a
  disc of radius rho at its reference point P with a heading arrow and its id, coloured
  by group; robots that are silent (no state for :data:`STALE_S`), that a fault event
  dropped or froze, or that the observer lists as bodies, in grey; each group's 1-sigma
  ellipse (filled, with its outline) and its desired one (dashed): the goal, or, for a
  group that follows a trajectory, its reference x_d at the time of the group's state
  (docs/math.md section 12), with the reference's centroid path ahead of it;
- ``/scene/map`` (``foxglove.SceneUpdate``, once a second): the obstacles and, when the
  scenario plans, the plan's waypoints;
- ``/tf`` (``foxglove.FrameTransforms``, with the scene): ``world`` -> ``robot/{id}`` (the
  axle pose) and ``world`` -> ``group/{g}`` (centroid and orientation);
- ``/events`` (``foxglove.Log``): the run's events (start, stop, faults, splits, merges,
  stalls) and what the robots' states tell: a watchdog stop, a QP fallback, a robot
  that falls silent, a new silent body;
- ``/robot/{id}/state`` (``swarm.robot_state``): one topic per robot, each state once
  (the copy a robot sends to its old cell is dropped: :class:`RecentSeqs`), whatever
  key it came on, so that a plot addresses ``/robot/3/state.v_mps``;
- ``/group/{g}/abstract``, ``/group/{g}/goal``, ``/group/{g}/trajectory`` (the wire
  kinds) and ``/group/{g}/error``
  (``swarm.group_error``: x_des - x, angle wrapped, per component, and its norm).

Every message is JSON with a JSON Schema that the viewers' parsers take (tests check
each channel with the rules of Lichtblick's parser and each well-known message against
Foxglove's official schemas).  The well-known schemas are Foxglove's own, shipped in
``foxglove_schemas.json`` (copied from the ``@foxglove/schemas`` package).  The MCAP
``sequence`` of a message is its ``seq``, its publish time the sender's ``t_ns``.

The scene is written from string templates, not dicts through a JSON encoder: it is
most of the work, and the recorder's budget for all of this is a fifth of its CPU
(``bench/bench_viewer.py``).  Pure: no Zenoh, no sockets; a live view is a sink
(:class:`Sink`) given the same outputs.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import orjson

from swarm.core.abstraction import abstract_error
from swarm.core.trajectory import Trajectory
from swarm.log.summary import FAULT_KINDS, RecentSeqs
from swarm.wire import JSON_SCHEMAS, WireError, kind_of_key
from swarm.wire.compiled import decode_compiled
from swarm.wire.schema import Int, Num, Obj

__all__ = [
    "SCENE_HZ", "MAP_HZ", "STALE_S", "TOPIC_SCENE", "TOPIC_MAP", "TOPIC_TF", "TOPIC_EVENTS",
    "SceneInfo", "Out", "Sink", "Viewer", "ViewerFile", "ViewerFeed", "channel_schemas",
    "schema_of_topic", "foxglove_schemas", "export_viewer", "viewer_path_for", "robot_topic",
    "group_topic", "LAYOUT_KEY", "LAYOUT_NAME", "ERROR_SCHEMA",
]

#: Scene updates per second of log time (the viewer's 3D panel redraws at this rate).
SCENE_HZ = 20.0
#: The static map (obstacles, plan) is sent again this often, for a live viewer that
#: connects late and a file opened in the middle.
MAP_HZ = 1.0
#: A robot with no state for this long is drawn grey (the observer's freshness, 1 s).
STALE_S = 1.0
#: How far ahead the scene draws a trajectory's centroid path, s.
REFERENCE_AHEAD_S = 10.0

TOPIC_SCENE = "/scene"
TOPIC_MAP = "/scene/map"
TOPIC_TF = "/tf"
TOPIC_EVENTS = "/events"
WORLD = "world"

#: The viewer file's metadata says what it is, so that replay and analyze refuse it.
LAYOUT_KEY = "layout"
LAYOUT_NAME = "foxglove"

_SCENE_SCHEMA = "foxglove.SceneUpdate"
_TF_SCHEMA = "foxglove.FrameTransforms"
_LOG_SCHEMA = "foxglove.Log"

#: The error channel of a group: x_des - x per component (the summary's final_error).
ERROR_SCHEMA: dict = Obj({
    "t_ns": Int(0, 2**63 - 1, "the abstract state's t_ns"),
    "seq": Int(0, 2**63 - 1, "the abstract state's seq"),
    "goal_index": Int(0, 1_000_000, "index of the goal in the group's list"),
    "mu1": Num(desc="mu1 error, m"),
    "mu2": Num(desc="mu2 error, m"),
    "theta": Num(desc="theta error, rad, wrapped mod pi"),
    "s1": Num(desc="s1 error, m^2"),
    "s2": Num(desc="s2 error, m^2"),
    "norm": Num(0.0, desc="norm of the error vector"),
}, desc="a group's error x_des - x when its abstract state arrived").json()
ERROR_SCHEMA["title"] = "swarm.group_error"


def robot_topic(rid: int) -> str:
    return f"/robot/{rid}/state"


def group_topic(group: int, what: str) -> str:
    return f"/group/{group}/{what}"


def viewer_path_for(raw_path: str | os.PathLike) -> str:
    """The viewer file beside a raw log: ``run.mcap`` -> ``run.foxglove.mcap``."""
    p = str(raw_path)
    stem = p[:-5] if p.endswith(".mcap") else p
    return f"{stem}.foxglove.mcap"


_FOXGLOVE: dict[str, dict] | None = None


def foxglove_schemas() -> dict[str, dict]:
    """Foxglove's JSON Schemas of the well-known messages written here, by name."""
    global _FOXGLOVE
    if _FOXGLOVE is None:
        text = resources.files("swarm.log").joinpath("foxglove_schemas.json").read_text()
        _FOXGLOVE = json.loads(text)["schemas"]
    return _FOXGLOVE


def schema_of_topic(topic: str) -> tuple[str, dict]:
    """(schema name, JSON Schema) of a viewer topic."""
    if topic in (TOPIC_SCENE, TOPIC_MAP):
        return _SCENE_SCHEMA, foxglove_schemas()[_SCENE_SCHEMA]
    if topic == TOPIC_TF:
        return _TF_SCHEMA, foxglove_schemas()[_TF_SCHEMA]
    if topic == TOPIC_EVENTS:
        return _LOG_SCHEMA, foxglove_schemas()[_LOG_SCHEMA]
    last = topic.rsplit("/", 1)[-1]
    if topic.startswith("/robot/") and last == "state":
        return "swarm.robot_state", JSON_SCHEMAS["robot_state"]
    if topic.startswith("/group/") and last in ("abstract", "goal", "trajectory"):
        return f"swarm.{last}", JSON_SCHEMAS[last]
    if topic.startswith("/group/") and last == "error":
        return "swarm.group_error", ERROR_SCHEMA
    raise KeyError(f"not a viewer topic: {topic}")


_SCHEMA_BYTES: dict[str, bytes] = {}


def _dumps(obj: Any) -> bytes:
    """JSON bytes (numpy scalars as numbers: the twin's messages may carry them)."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def channel_schemas(topic: str) -> tuple[str, bytes]:
    """(schema name, schema bytes) of a viewer topic, the bytes made once per name."""
    name, schema = schema_of_topic(topic)
    data = _SCHEMA_BYTES.get(name)
    if data is None:
        data = _SCHEMA_BYTES[name] = json.dumps(schema, separators=(",", ":")).encode()
    return name, data


def expected_topics(md: dict[str, str]) -> list[str]:
    """The viewer topics a run is sure to have, from its "swarm" metadata record: the
    scene's, every robot's state and the first group's.  A live view creates their
    channels before it listens (:class:`swarm.net.foxglove_ws.LiveView`): a viewer that
    subscribes to a channel in the instant it is first advertised can be left without its
    messages (foxglove-sdk 0.30; docs/limitations.md)."""
    out = [TOPIC_SCENE, TOPIC_MAP, TOPIC_TF, TOPIC_EVENTS]
    robots = md.get("robots", "")
    if robots.isdigit():
        out += [robot_topic(r) for r in range(min(int(robots), 10_000))]
    return out + [group_topic(0, w) for w in ("abstract", "goal", "error")]


# --- the scenario's part ------------------------------------------------------------------

@dataclass
class SceneInfo:
    """What the scene needs that the messages do not carry."""

    rho: float = 0.25
    obstacles: list[list[tuple[float, float]]] = field(default_factory=list)
    waypoints: list[list[float]] = field(default_factory=list)  # the plan, 5-vectors
    name: str = ""

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> SceneInfo:
        """From a log's "swarm" metadata record (``run_metadata``): ``rho_m``,
        ``obstacles`` and ``plan_waypoints`` (JSON); what is missing or unreadable is
        left out (an older log, a stand-alone ``swarm record``)."""
        info = cls(name=md.get("scenario", ""))
        try:
            info.rho = float(md.get("rho_m", info.rho))
            if not (info.rho > 0 and math.isfinite(info.rho)):
                info.rho = 0.25
        except ValueError:
            pass
        info.obstacles = _polygons(_json_or(md.get("obstacles"), []))
        info.waypoints = [list(map(float, w)) for w in _json_or(md.get("plan_waypoints"), [])
                          if isinstance(w, list) and len(w) == 5
                          and all(isinstance(v, int | float) and math.isfinite(v) for v in w)]
        return info


def _json_or(text: str | None, default: Any) -> Any:
    if not text:
        return default
    try:
        v = json.loads(text)
    except ValueError:
        return default
    return v if isinstance(v, type(default)) else default


def _polygons(raw: list) -> list[list[tuple[float, float]]]:
    out = []
    for poly in raw:
        if not isinstance(poly, list) or len(poly) < 3:
            continue
        pts = []
        for p in poly:
            if (isinstance(p, list) and len(p) == 2 and all(
                    isinstance(v, int | float) and math.isfinite(v) for v in p)):
                pts.append((float(p[0]), float(p[1])))
        if len(pts) >= 3:
            out.append(pts)
    return out


# --- JSON pieces ----------------------------------------------------------------------------

def _ts(t_ns: int) -> str:
    t_ns = max(0, int(t_ns))
    return f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'


def _ts_obj(t_ns: int) -> dict:
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _color(r: float, g: float, b: float, a: float) -> str:
    return f'{{"r":{r:.3f},"g":{g:.3f},"b":{b:.3f},"a":{a:.3f}}}'


def _pose(x: float, y: float, z: float, yaw: float) -> str:
    return (f'{{"position":{{"x":{x:.4f},"y":{y:.4f},"z":{z:.3f}}},"orientation":{{"x":0,"y":0,'
            f'"z":{math.sin(yaw / 2):.5f},"w":{math.cos(yaw / 2):.5f}}}}}')


_IDENTITY = _pose(0.0, 0.0, 0.0, 0.0)
_EMPTY = {k: "[]" for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles",
                            "texts", "models")}


def _entity(ts: str, eid: str, metadata: Sequence[tuple[str, str]] = (), frame: str = WORLD,
            **prims: str) -> str:
    """One SceneEntity (every field the schema requires; absent primitives empty); in a
    frame other than the world it is ``frame_locked``: it moves with that frame."""
    md = ",".join(f'{{"key":{json.dumps(k)},"value":{json.dumps(v)}}}' for k, v in metadata)
    p = {**_EMPTY, **prims}
    locked = "true" if frame != WORLD else "false"
    return (f'{{"timestamp":{ts},"frame_id":{json.dumps(frame)},"id":{json.dumps(eid)},'
            f'"lifetime":{{"sec":0,"nsec":0}},"frame_locked":{locked},"metadata":[{md}],'
            f'"arrows":{p["arrows"]},"cubes":{p["cubes"]},"spheres":{p["spheres"]},'
            f'"cylinders":{p["cylinders"]},"lines":{p["lines"]},'
            f'"triangles":{p["triangles"]},"texts":{p["texts"]},"models":{p["models"]}}}')


def _points(xy: Iterable[tuple[float, float]], z: float = 0.0) -> str:
    return ",".join(f'{{"x":{x:.4f},"y":{y:.4f},"z":{z:.3f}}}' for x, y in xy)


def _line(kind: int, points: str, thickness: float, color: str) -> str:
    """A LinePrimitive (kind 0 strip, 1 loop, 2 list) in world coordinates."""
    return (f'{{"type":{kind},"pose":{_IDENTITY},"thickness":{thickness:.3f},'
            f'"scale_invariant":false,"points":[{points}],"color":{color},"colors":[],'
            f'"indices":[]}}')


def _scene(ts: str, entities: list[str]) -> bytes:
    """A SceneUpdate that first deletes every entity of its topic, then draws these:
    each message is the whole picture (a viewer that seeks, or connects late, needs no
    history)."""
    return (f'{{"deletions":[{{"timestamp":{ts},"type":1,"id":""}}],'
            f'"entities":[{",".join(entities)}]}}').encode()


_N_ELLIPSE = 32
_CIRCLES: dict[int, list[tuple[float, float]]] = {}


def _ellipse_xy(x: Sequence[float], n: int = _N_ELLIPSE) -> list[float]:
    """The n points of the 1-sigma ellipse of abstract state x, flat [x0, y0, x1, ...]:
    semi-axes sqrt(s1), sqrt(s2) along theta (docs/math.md section 1).  Plain floats:
    for 32 points, numpy's calls cost more than the arithmetic."""
    circle = _CIRCLES.get(n)
    if circle is None:
        circle = _CIRCLES[n] = [(math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n))
                                for k in range(n)]
    a, b = math.sqrt(max(0.0, x[3])), math.sqrt(max(0.0, x[4]))
    ct, st = math.cos(x[2]), math.sin(x[2])
    ax, ay, bx, by = a * ct, a * st, -b * st, b * ct
    mx, my = x[0], x[1]
    out: list[float] = []
    for c, s in circle:
        out += (mx + ax * c + bx * s, my + ay * c + by * s)
    return out


def _ellipse_points(x: Sequence[float], z: float, n: int = _N_ELLIPSE) -> str:
    """The JSON points of the 1-sigma ellipse, formatted in one C call."""
    fmt = _PT_FMT.get((n, z))
    if fmt is None:
        fmt = _PT_FMT[(n, z)] = ",".join(['{"x":%.3f,"y":%.3f,"z":' + f"{z:g}}}"] * n)
    return fmt % tuple(_ellipse_xy(x, n))


_PT_FMT: dict[tuple[int, float], str] = {}
_Q0 = '{"x":0,"y":0,"z":0,"w":1}'
_LABEL = ('"billboard":true,"font_size":14,"scale_invariant":true,'
          '"color":{"r":1,"g":1,"b":1,"a":1},')

#: Group colours (Tableau 10 without its grey, which marks a dead robot).
_PALETTE = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173),
            (0.839, 0.153, 0.157), (0.58, 0.404, 0.741), (0.549, 0.337, 0.294),
            (0.89, 0.467, 0.761), (0.737, 0.741, 0.133), (0.09, 0.745, 0.812))
_GREY = (0.55, 0.55, 0.55)
_NO_GROUP = (0.85, 0.85, 0.85)


def group_color(group: int) -> tuple[float, float, float]:
    return _NO_GROUP if group < 0 else _PALETTE[group % len(_PALETTE)]


def _convex(pts: list[tuple[float, float]]) -> bool:
    sign = 0
    n = len(pts)
    for i in range(n):
        (ax, ay), (bx, by), (cx, cy) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
        cross = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
        if abs(cross) < 1e-12:
            continue
        s = 1 if cross > 0 else -1
        if sign and s != sign:
            return False
        sign = s
    return True


# --- the viewer ----------------------------------------------------------------------------

@dataclass(slots=True)
class Out:
    """One viewer message: its topic, log time (receive), publish time (the sender's),
    MCAP sequence and JSON bytes."""

    topic: str
    log_ns: int
    pub_ns: int
    seq: int
    data: bytes


class Sink(Protocol):
    """Where viewer messages go: a file (:class:`ViewerFile`), a live WebSocket view."""

    def write(self, out: Out) -> None: ...


@dataclass
class _Robot:
    msg: dict
    log_ns: int
    silent: bool = False
    tf: str = ""  # its transform as of this state (made at the first /tf after it)


_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4}
_WARN_EVENTS = (*FAULT_KINDS, "stall")


class Viewer:
    """The state a viewer's picture needs, fed the run's messages in order.

    :meth:`feed` takes one decoded message with its log (receive) time and returns the
    viewer messages it gives: its own channel's JSON, events, and the scene and
    transforms whenever :data:`SCENE_HZ` of log time have passed.
    """

    def __init__(self, info: SceneInfo | None = None, scene_hz: float = SCENE_HZ) -> None:
        self.info = info or SceneInfo()
        self.scene_every_ns = round(1e9 / scene_hz)
        self.map_every_ns = round(1e9 / MAP_HZ)
        self.stale_ns = round(STALE_S * 1e9)
        self.robots: dict[int, _Robot] = {}
        self.groups: dict[int, dict] = {}  # abstract messages
        self.goals: dict[int, dict] = {}
        # each group's trajectory: (the spline, its t0 on the swarm's clock, ns)
        self.trajectories: dict[int, tuple[Trajectory, int]] = {}
        self.bodies: set[int] = set()
        self.stopped: set[int] = set()  # dropped or frozen by a fault
        self.retired: set[int] = set()  # groups an empty membership retired
        self.seen = RecentSeqs()
        self.copies = 0  # robot states heard twice (a cell change), written once
        self._next_scene = -1
        self._next_map = -1
        self._seq: dict[str, int] = {}
        self._robot_cache: dict[int, tuple[tuple, str]] = {}
        self._goal_cache: dict[int, tuple[tuple, str]] = {}
        self._group_t: dict[int, int] = {}  # log time of each group's abstract state
        self._group_cache: dict[int, tuple[tuple, str]] = {}

    def _next_seq(self, topic: str) -> int:
        s = self._seq.get(topic, 0)
        self._seq[topic] = s + 1
        return s

    # -- messages ---------------------------------------------------------------------
    def feed(self, kind: str | None, msg: dict, log_ns: int) -> list[Out]:
        """The viewer messages that one decoded wire message gives."""
        outs: list[Out] = []
        if kind == "robot_state":
            rid, seq = msg["id"], msg["seq"]
            if not self.seen.first(rid, seq):
                self.copies += 1
                return outs
            old = self.robots.get(rid)
            self._transitions(rid, old, msg, log_ns, outs)
            self.robots[rid] = _Robot(msg, log_ns)
            if rid in self.stopped:  # it speaks again: not stopped after all
                self.stopped.discard(rid)
            outs.append(Out(robot_topic(rid), log_ns, msg["t_ns"], seq, _dumps(msg)))
        elif kind == "abstract":
            g = msg["group"]
            if g not in self.retired:  # (the observer's last word on a group just retired
                self.groups[g] = msg  # is on its topic, but not in the picture)
                self._group_t[g] = log_ns
            outs.append(Out(group_topic(g, "abstract"), log_ns, msg["t_ns"], msg["seq"],
                            _dumps(msg)))
            goal = self.goals.get(g)
            if goal is not None:
                e = abstract_error(np.asarray(goal["x"]), np.asarray(msg["x"]))
                err = {"t_ns": msg["t_ns"], "seq": msg["seq"], "goal_index": goal["index"],
                       "mu1": float(e[0]), "mu2": float(e[1]), "theta": float(e[2]),
                       "s1": float(e[3]), "s2": float(e[4]),
                       "norm": float(np.linalg.norm(e))}
                outs.append(Out(group_topic(g, "error"), log_ns, msg["t_ns"], msg["seq"],
                                _dumps(err)))
        elif kind == "goal":
            g = msg["group"]
            self.goals[g] = msg
            outs.append(Out(group_topic(g, "goal"), log_ns, msg["t_ns"], msg["seq"],
                            _dumps(msg)))
        elif kind == "trajectory":
            g = msg["group"]
            old = self.trajectories.get(g)
            if old is None or old[1] != msg["t0_ns"]:
                self.trajectories[g] = (Trajectory.of_message(msg), int(msg["t0_ns"]))
            outs.append(Out(group_topic(g, "trajectory"), log_ns, msg["t_ns"], msg["seq"],
                            _dumps(msg)))
        elif kind == "members":
            g = msg["group"]
            if not msg["members"]:  # the group is retired: it leaves the picture
                self.retired.add(g)
                self.groups.pop(g, None)
                self.goals.pop(g, None)
                self.trajectories.pop(g, None)
            else:
                self.retired.discard(g)
        elif kind == "bodies":
            now = {b["id"] for b in msg["bodies"]}
            for rid in sorted(now - self.bodies):
                b = next(b for b in msg["bodies"] if b["id"] == rid)
                outs.append(self._log(log_ns, msg["t_ns"], "warning", "observer",
                                      f"robot {rid} is a silent body at "
                                      f"({b['x']:.2f}, {b['y']:.2f})"))
            self.bodies = now
        elif kind == "event":
            ev = msg["kind"]
            if ev in ("drop", "freeze", "stall-robot") and "robot" in msg:
                self.stopped.add(msg["robot"])
            elif ev == "resume-robot" and "robot" in msg:  # (and its next state says so)
                self.stopped.discard(msg["robot"])
            level = "warning" if ev in _WARN_EVENTS else "info"
            outs.append(self._log(log_ns, msg["t_ns"], level, f"event/{ev}", msg["text"]))
        self.tick(log_ns, outs)
        return outs

    def _transitions(self, rid: int, old: _Robot | None, msg: dict, log_ns: int,
                     outs: list[Out]) -> None:
        """Log what a robot's new state says that its previous one did not."""
        mode = msg["mode"]
        prev = old.msg["mode"] if old is not None else None
        name = f"robot/{rid}"
        if old is not None and old.silent:
            outs.append(self._log(log_ns, msg["t_ns"], "info", name,
                                  f"robot {rid} speaks again ({mode})"))
        if mode == prev:
            return
        if mode == "watchdog":
            outs.append(self._log(log_ns, msg["t_ns"], "warning", name,
                                  f"robot {rid} stopped by its watchdog (abstract state or "
                                  f"goal stale)"))
        elif mode == "fallback":
            outs.append(self._log(log_ns, msg["t_ns"], "warning", name,
                                  f"robot {rid}: the QP failed, it stopped (fallback)"))
        elif prev in ("watchdog", "fallback"):
            outs.append(self._log(log_ns, msg["t_ns"], "info", name,
                                  f"robot {rid} resumed ({mode})"))

    def _log(self, log_ns: int, t_ns: int, level: str, name: str, text: str) -> Out:
        m = {"timestamp": _ts_obj(t_ns), "level": _LEVEL[level], "message": text,
             "name": name, "file": "", "line": 0}
        return Out(TOPIC_EVENTS, log_ns, t_ns, self._next_seq(TOPIC_EVENTS), _dumps(m))

    # -- the picture ----------------------------------------------------------------------
    def tick(self, log_ns: int, outs: list[Out] | None = None) -> list[Out]:
        """The scene, transforms and map if their time has come by ``log_ns``."""
        outs = [] if outs is None else outs
        if self._next_map < 0 or log_ns >= self._next_map:
            self._next_map = log_ns + self.map_every_ns
            outs.append(Out(TOPIC_MAP, log_ns, log_ns, self._next_seq(TOPIC_MAP),
                            self.map_json(log_ns)))
        if self.robots or self.groups:
            if self._next_scene < 0 or log_ns >= self._next_scene:
                nxt = self._next_scene + self.scene_every_ns
                self._next_scene = nxt if nxt > log_ns else log_ns + self.scene_every_ns
                self._silences(log_ns, outs)
                outs.append(Out(TOPIC_SCENE, log_ns, log_ns, self._next_seq(TOPIC_SCENE),
                                self.scene_json(log_ns)))
                outs.append(Out(TOPIC_TF, log_ns, log_ns, self._next_seq(TOPIC_TF),
                                self.tf_json(log_ns)))
        return outs

    def _silences(self, log_ns: int, outs: list[Out]) -> None:
        for rid, r in self.robots.items():
            if not r.silent and log_ns - r.log_ns > self.stale_ns:
                r.silent = True
                outs.append(self._log(log_ns, log_ns, "warning", f"robot/{rid}",
                                      f"robot {rid} silent for {STALE_S:g} s (dead or frozen)"))

    def dead(self, rid: int, log_ns: int) -> bool:
        r = self.robots.get(rid)
        return (rid in self.stopped or rid in self.bodies or r is None
                or log_ns - r.log_ns > self.stale_ns)

    def scene_json(self, log_ns: int) -> bytes:
        """The ``/scene`` SceneUpdate at ``log_ns``: robots and groups.

        A robot's entity is drawn in its own frame ``robot/{id}`` (``frame_locked``), which
        ``/tf`` moves: the entity itself changes only with the robot's group, mode or
        death, so it is made once and reused by every scene until then, and a scene costs
        a join.  A group's entity, in ``group/{g}``, changes with each abstract state (its
        shape) and goal."""
        ents = []
        for rid in sorted(self.robots):
            r = self.robots[rid]
            m = r.msg
            dead = self.dead(rid, log_ns)
            key = (m["group"], "dead" if dead else m["mode"])
            cached = self._robot_cache.get(rid)
            if cached is None or cached[0] != key:
                cached = self._robot_cache[rid] = (key, self._robot_entity(rid, m, log_ns,
                                                                           dead))
            ents.append(cached[1])
        for g in sorted(self.groups):
            goal = self.goals.get(g)
            key = (self.groups[g]["seq"], self._group_t.get(g, 0),
                   None if goal is None else (goal["index"], *goal["x"]))
            cached = self._group_cache.get(g)
            if cached is None or cached[0] != key:
                cached = self._group_cache[g] = (key, self._group_entity(g))
            ents.append(cached[1])
        return _scene(_ts(log_ns), ents)

    def _robot_entity(self, rid: int, m: dict, t_ns: int, dead: bool) -> str:
        """Disc of radius rho at P, heading arrow and id, in the frame ``robot/{id}`` (the
        axle pose): P is ``l`` ahead of the axle on the frame's x axis."""
        x, y, _psi = m["pose"]
        off = math.hypot(m["p"][0] - x, m["p"][1] - y)
        g = m["group"]
        if dead:
            r, gg, b = _GREY
            a = 0.55
        else:
            r, gg, b = group_color(g)
            a = 0.9
        state = "dead" if dead else m["mode"]
        rho = self.info.rho
        return (f'{{"timestamp":{_ts(t_ns)},"frame_id":"robot/{rid}","id":"robot/{rid}",'
                f'"lifetime":{{"sec":0,"nsec":0}},"frame_locked":true,"metadata":['
                f'{{"key":"group","value":"{g}"}},{{"key":"mode","value":"{state}"}}],'
                f'"arrows":[{{"pose":{{"position":{{"x":{off:.4f},"y":0,"z":0.06}},'
                f'"orientation":{_Q0}}},"shaft_length":{1.2 * rho:.3f},'
                f'"shaft_diameter":{0.2 * rho:.3f},"head_length":{0.5 * rho:.3f},'
                f'"head_diameter":{0.45 * rho:.3f},"color":{_color(1, 1, 1, a)}}}],'
                f'"cubes":[],"spheres":[],"cylinders":[{{"pose":{{"position":{{"x":{off:.4f},'
                f'"y":0,"z":0.025}},"orientation":{_Q0}}},"size":{{"x":{2 * rho:.4f},'
                f'"y":{2 * rho:.4f},"z":0.05}},"bottom_scale":1,"top_scale":1,'
                f'"color":{_color(r, gg, b, a)}}}],"lines":[],"triangles":[],'
                f'"texts":[{{"pose":{{"position":{{"x":{off:.4f},"y":0,"z":0.25}},'
                f'"orientation":{_Q0}}},{_LABEL}"text":"{rid}"}}],"models":[]}}')

    def _group_entity(self, g: int) -> str:
        """The group's 1-sigma ellipse (filled, outlined) and centroid in its frame
        ``group/{g}`` (centroid, theta), and its desired ellipse (dashed) in the world."""
        m = self.groups[g]
        x = m["x"]
        r, gg, b = group_color(g)
        ts = _ts(self._group_t.get(g, 0))
        a1, a2 = math.sqrt(max(0.0, x[3])), math.sqrt(max(0.0, x[4]))
        fill = (f'[{{"pose":{{"position":{{"x":0,"y":0,"z":0.005}},"orientation":{_Q0}}},'
                f'"size":{{"x":{2 * a1:.4f},"y":{2 * a2:.4f},"z":0.01}},"bottom_scale":1,'
                f'"top_scale":1,"color":{_color(r, gg, b, 0.15)}}}]')
        outline = _line(1, _ellipse_points((0.0, 0.0, 0.0, x[3], x[4]), 0.01), 0.03,
                        _color(r, gg, b, 0.9))
        centre = (f'[{{"pose":{{"position":{{"x":0,"y":0,"z":0.02}},"orientation":{_Q0}}},'
                  f'"size":{{"x":0.12,"y":0.12,"z":0.12}},"color":{_color(r, gg, b, 1)}}}]')
        text = (f'[{{"pose":{{"position":{{"x":0,"y":0,"z":0.4}},"orientation":{_Q0}}},'
                f'"billboard":true,"font_size":16,"scale_invariant":true,'
                f'"color":{_color(r, gg, b, 1)},"text":"group {g} (n={m["n"]})"}}]')
        ents = _entity(ts, f"group/{g}", (("group", str(g)), ("n", str(m["n"]))),
                       frame=f"group/{g}", cylinders=fill, lines=f"[{outline}]",
                       spheres=centre, texts=text)
        traj = self.trajectories.get(g)
        if traj is not None:
            return ents + "," + self._reference_entity(ts, g, m["t_ns"], *traj)
        goal = self.goals.get(g)
        if goal is not None:
            gkey = (g, goal["index"], *goal["x"])
            desired = self._goal_cache.get(g)
            if desired is None or desired[0] != gkey:
                desired = self._goal_cache[g] = (gkey, self._goal_entity(ts, g, goal))
            ents += "," + desired[1]
        return ents

    def _reference_entity(self, ts: str, g: int, t_ns: int, traj: Trajectory,
                          t0_ns: int) -> str:
        """A trajectory's reference ellipse x_d(t) (dashed) at the group state's time
        ``t_ns``, and the centroid's path over the next REFERENCE_AHEAD_S (dotted)."""
        t = (t_ns - t0_ns) * 1e-9
        xd = traj.at(t)[0]
        r, gg, b = group_color(g)
        dashed = _line(2, _ellipse_points(xd, 0.012), 0.025, _color(r, gg, b, 0.8))
        ahead = [tuple(traj.at(t + k * REFERENCE_AHEAD_S / 20)[0][:2]) for k in range(21)]
        path = _line(0, _points(ahead, 0.012), 0.02, _color(1, 1, 1, 0.5))
        centre = (f'[{{"pose":{_pose(xd[0], xd[1], 0.02, 0.0)},"size":{{"x":0.08,"y":0.08,'
                  f'"z":0.08}},"color":{_color(1, 1, 1, 0.8)}}}]')
        return _entity(ts, f"group/{g}/goal", (("group", str(g)), ("reference", f"{t:.2f}")),
                       lines=f"[{dashed},{path}]", spheres=centre)

    def _goal_entity(self, ts: str, g: int, goal: dict) -> str:
        xd = goal["x"]
        r, gg, b = group_color(g)
        dashed = _line(2, _ellipse_points(xd, 0.012), 0.025, _color(r, gg, b, 0.8))
        centre = (f'[{{"pose":{_pose(xd[0], xd[1], 0.02, 0.0)},"size":{{"x":0.08,"y":0.08,'
                  f'"z":0.08}},"color":{_color(1, 1, 1, 0.8)}}}]')
        return _entity(ts, f"group/{g}/goal", (("group", str(g)), ("goal", str(goal["index"]))),
                       lines=f"[{dashed}]", spheres=centre)

    def map_json(self, log_ns: int) -> bytes:
        """The ``/scene/map`` SceneUpdate: obstacles and the plan."""
        ts = _ts(log_ns)
        ents = []
        for k, poly in enumerate(self.info.obstacles):
            grey = _color(0.6, 0.6, 0.65, 1)
            prims = {"lines": f"[{_line(1, _points(poly, 0.02), 0.05, grey)}]"}
            if _convex(poly):
                tri = []
                for i in range(1, len(poly) - 1):
                    tri += [poly[0], poly[i], poly[i + 1]]
                prims["triangles"] = (f'[{{"pose":{_IDENTITY},"points":[{_points(tri, 0.01)}],'
                                      f'"color":{_color(0.45, 0.45, 0.5, 0.6)},"colors":[],'
                                      f'"indices":[]}}]')
            ents.append(_entity(ts, f"obstacle/{k}", (("obstacle", str(k)),), **prims))
        wps = self.info.waypoints
        if wps:
            c = _color(0.95, 0.85, 0.3, 0.9)
            lines = [_line(0, _points([(w[0], w[1]) for w in wps], 0.015), 0.02, c)]
            lines += [_line(1, _ellipse_points(w, 0.015, 24), 0.01,
                            _color(0.95, 0.85, 0.3, 0.4)) for w in wps]
            spheres = ",".join(f'{{"pose":{_pose(w[0], w[1], 0.02, 0.0)},"size":{{"x":0.07,'
                               f'"y":0.07,"z":0.07}},"color":{c}}}' for w in wps)
            ents.append(_entity(ts, "plan", (("waypoints", str(len(wps))),),
                                lines=f"[{','.join(lines)}]", spheres=f"[{spheres}]"))
        return _scene(ts, ents)

    def tf_json(self, log_ns: int) -> bytes:
        """``/tf``: world -> robot/{id} (the axle pose, stamped with its state's time)
        and world -> group/{g} (centroid and orientation)."""
        parts = []
        for rid in sorted(self.robots):
            r = self.robots[rid]
            if not r.tf:
                x, y, psi = r.msg["pose"]
                r.tf = self._transform(_ts(r.log_ns), f"robot/{rid}", x, y, psi)
            parts.append(r.tf)
        for g in sorted(self.groups):
            x = self.groups[g]["x"]
            parts.append(self._transform(_ts(self._group_t.get(g, 0)), f"group/{g}", x[0],
                                         x[1], x[2]))
        return f'{{"transforms":[{",".join(parts)}]}}'.encode()

    @staticmethod
    def _transform(ts: str, child: str, x: float, y: float, yaw: float) -> str:
        return (f'{{"timestamp":{ts},"parent_frame_id":"{WORLD}","child_frame_id":"{child}",'
                f'"translation":{{"x":{x:.4f},"y":{y:.4f},"z":0}},"rotation":{{"x":0,"y":0,'
                f'"z":{math.sin(yaw / 2):.5f},"w":{math.cos(yaw / 2):.5f}}}}}')


# --- writing -------------------------------------------------------------------------------

class ViewerFile:
    """An MCAP file of viewer messages: JSON channels, zstd chunks, a "swarm" metadata
    record marked ``layout = foxglove`` (so that ``swarm replay`` and ``analyze``, which
    need the raw log, refuse it).  Not thread-safe: one feeder (the recorder's drain
    loop, the twin, an export)."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20) -> None:
        from swarm.log.mcaplog import _ChunkWriter, _version

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # zstd level 1: on these JSON chunks as small as level 3 (10-12 x) at 1.4 x its
        # speed, and compression is a third of what the viewer costs the recorder
        self._w = _ChunkWriter(self._file, chunk_size, "zstd",
                               f"swarm-shapes {_version('swarm-shapes')} (viewer)", level=1)
        md = dict(metadata or {})
        md[LAYOUT_KEY] = LAYOUT_NAME
        self._w.add_metadata("swarm", md)
        self._w.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.closed = False

    def write(self, out: Out) -> None:
        cid = self._channels.get(out.topic)
        if cid is None:
            name, data = channel_schemas(out.topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self._w.register_schema(name, "jsonschema", data)
            cid = self._channels[out.topic] = self._w.register_channel(out.topic, "json", sid,
                                                                      {})
        self._w.add_message(cid, out.log_ns, out.data, out.pub_ns, out.seq & 0xFFFFFFFF)
        self.messages += 1

    def flush(self) -> None:
        """End the chunk in progress (a killed recorder loses only what came after)."""
        if not self.closed:
            self._w.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
        finally:
            self._file.close()


class ViewerFeed:
    """A :class:`Viewer` and the sinks its messages go to.

    ``feed_raw`` decodes and validates a payload first: what does not fit its kind is
    dropped and counted in ``invalid`` (as every receiver does), so a hostile message
    never reaches a viewer.
    """

    def __init__(self, info: SceneInfo | None = None, sinks: Iterable[Sink] = (),
                 scene_hz: float = SCENE_HZ) -> None:
        self.viewer = Viewer(info, scene_hz)
        self.sinks: list[Sink] = list(sinks)
        self.invalid = 0  # payloads that failed validation
        self.errors = 0  # valid messages the viewer failed on (a bug: please report it)
        self.last_error = ""
        self.messages = 0

    def _emit(self, outs: list[Out]) -> None:
        self.messages += len(outs)
        for s in self.sinks:
            for o in outs:
                s.write(o)

    def feed(self, kind: str | None, msg: dict, log_ns: int) -> None:
        self._emit(self.viewer.feed(kind, msg, log_ns))

    def write_message(self, key: str, msg: dict, log_ns: int | None = None) -> None:
        """The twin's sink: (key, message dict, receive time)."""
        self.feed(kind_of_key(key), msg, int(msg["t_ns"]) if log_ns is None else int(log_ns))

    def feed_raw(self, key: str, data: bytes, log_ns: int) -> None:
        """A payload as it came (the recorder); invalid ones are counted, not shown."""
        kind = kind_of_key(key)
        if kind is None or kind == "control":
            return
        try:
            msg = decode_compiled(data, kind, key)
        except WireError as exc:
            self.invalid += 1
            self.last_error = f"{kind}: {exc}"
            return
        try:
            outs = self.viewer.feed(kind, msg, log_ns)
        except Exception as exc:  # a bug here must not stop the recording: count it
            self.errors += 1
            self.last_error = f"viewer failed on {kind}: {type(exc).__name__}: {exc}"
            return
        self._emit(outs)


def export_viewer(path: str | os.PathLike, out: str | os.PathLike,
                  allow_truncated: bool = False,
                  progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Write the viewer file of a raw log (what the recorder writes beside it live);
    returns counts: ``messages`` written, ``invalid`` payloads left out, ``copies``
    (robot states heard twice, written once)."""
    from swarm.log.mcaplog import LogError, LogMessages, _same_file, read_raw

    if _same_file(path, out):
        raise LogError(f"{out}: the export must not overwrite the log")
    raw = read_raw(path, progress=progress, allow_truncated=allow_truncated)
    if raw.info.get(LAYOUT_KEY) == LAYOUT_NAME:
        raise LogError(f"{path}: is a viewer file already, not a raw log")
    md = dict(raw.info)
    md["raw_log"] = str(path)
    f = ViewerFile(out, metadata=md)
    feed = ViewerFeed(SceneInfo.from_metadata(raw.info), [f])
    msgs = LogMessages(raw, progress=progress, workers=0)
    try:
        for _key, kind, msg, log_ns, _pub in msgs:
            if kind is not None and kind != "control":
                feed.feed(kind, msg, log_ns)
    finally:
        f.close()
    return {"messages": f.messages, "invalid": msgs.invalid_total,
            "copies": feed.viewer.copies}
