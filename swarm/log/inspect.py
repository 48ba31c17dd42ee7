"""What a log holds, for ``swarm info`` (docs/viewer.md).

Works on both files of a run: the raw log (wire keys, msgpack) and the viewer file
(``/robot/{id}/state``..., JSON).  Everything is read off the file itself: the span of
its log times, each channel's count and rate, the robots and groups its topics name,
its metadata record, and the faults its events announce.  A raw log's robot states come
under one key per cell a robot crossed; :func:`streams` folds them into one stream per
robot, as the viewer file names them.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict

import numpy as np

from swarm.log.mcaplog import read_raw
from swarm.log.summary import FAULT_KINDS
from swarm.wire import WireError, decode, id_of_key, kind_of_key

__all__ = ["log_info", "streams"]


def _rate(count: int, first: int, last: int) -> float | None:
    """Messages per second between a channel's first and last message."""
    if count < 2 or last <= first:
        return None
    return (count - 1) / ((last - first) * 1e-9)


def streams(topics: list[str]) -> dict[str, str]:
    """Each topic's stream: a raw log's ``{prefix}/robot/{id}/state/cell/{cx}/{cy}`` is
    ``{prefix}/robot/{id}/state``; every other topic is its own."""
    out = {}
    for t in topics:
        parts = t.split("/")
        if len(parts) >= 7 and parts[-4] == "state" and parts[-3] == "cell":
            out[t] = "/".join(parts[:-3])
        else:
            out[t] = t
    return out


def log_info(path: str | os.PathLike, allow_truncated: bool = False) -> dict:
    """What ``swarm info`` shows of a log, as a dict (LogError on a bad file).

    Keys: ``file``, ``bytes``, ``layout`` ("raw" or "foxglove"), ``messages``,
    ``start_ns``, ``end_ns``, ``duration_s``, ``robots``, ``groups``, ``channels``
    (topic -> count, rate_hz, encoding, schema), ``streams`` (the same per robot state
    stream), ``metadata`` (every record), ``faults`` (t_s after the start, kind, text),
    ``invalid`` (raw logs: messages that fail validation, by kind), ``truncated``.
    """
    raw = read_raw(path, allow_truncated=allow_truncated)
    viewer = raw.info.get("layout") == "foxglove"
    n = len(raw)
    lt = raw.log_time
    start = int(lt.min()) if n else 0
    end = int(lt.max()) if n else 0
    ch = raw.channel
    counts = np.bincount(ch, minlength=len(raw.topics)) if n else np.zeros(len(raw.topics),
                                                                          dtype=int)
    firsts = np.full(len(raw.topics), np.iinfo(np.int64).max, dtype=np.int64)
    lasts = np.full(len(raw.topics), np.iinfo(np.int64).min, dtype=np.int64)
    if n:
        np.minimum.at(firsts, ch, lt)
        np.maximum.at(lasts, ch, lt)
    channels = {}
    for i, t in enumerate(raw.topics):
        c = int(counts[i])
        schema = raw.schemas.get(t)
        channels[t] = {"count": c, "rate_hz": _rate(c, int(firsts[i]), int(lasts[i])),
                       "encoding": raw.encodings.get(t, ""),
                       "schema": schema[0] if schema else ""}
    # streams: the cells of one robot's states folded into one
    by_stream: dict[str, list[int]] = defaultdict(list)
    stream_of = streams(raw.topics) if not viewer else {t: t for t in raw.topics}
    for i, t in enumerate(raw.topics):
        by_stream[stream_of[t]].append(i)
    stream_info = {}
    robots: set[int] = set()
    groups: set[int] = set()
    faults = []
    invalid: dict[str, int] = defaultdict(int)
    for s, idx in sorted(by_stream.items()):
        c = int(sum(counts[i] for i in idx))
        f = min(int(firsts[i]) for i in idx)
        la = max(int(lasts[i]) for i in idx)
        stream_info[s] = {"count": c, "rate_hz": _rate(c, f, la), "topics": len(idx)}
    for t in raw.topics:
        kind = _kind(t, viewer)
        parts = t.split("/")
        ident = (parts[2] if len(parts) > 2 else "") if viewer else id_of_key(t)
        if kind == "robot_state" and ident.isdigit():
            robots.add(int(ident))
        elif kind in ("abstract", "goal", "members", "error") and ident.isdigit():
            groups.add(int(ident))
    # faults: the events that announce one
    for i in np.flatnonzero(np.isin(ch, [k for k, t in enumerate(raw.topics)
                                         if _kind(t, viewer) in ("event", "log")])):
        t = raw.topics[ch[i]]
        try:
            if viewer:
                m = json.loads(raw.data[i])
                kind = m.get("name", "").removeprefix("event/")
                text = m.get("message", "")
            else:
                m = decode(raw.data[i], "event", t)
                kind, text = m["kind"], m["text"]
        except (WireError, ValueError, AttributeError):
            invalid["event"] += 1
            continue
        if kind in FAULT_KINDS:
            faults.append({"t_s": round((int(lt[i]) - start) * 1e-9, 3), "kind": kind,
                           "text": text})
    faults.sort(key=lambda f: f["t_s"])
    return {
        "file": str(path), "bytes": os.path.getsize(path),
        "layout": "foxglove" if viewer else "raw", "messages": n,
        "start_ns": start, "end_ns": end, "duration_s": round((end - start) * 1e-9, 3),
        "robots": sorted(robots), "groups": sorted(groups), "channels": channels,
        "streams": stream_info, "metadata": raw.metadata, "faults": faults,
        "invalid": dict(invalid), "truncated": raw.truncated,
    }


def _kind(topic: str, viewer: bool) -> str | None:
    if not viewer:
        return kind_of_key(topic)
    parts = topic.split("/")
    if topic == "/events":
        return "log"
    if len(parts) == 4 and parts[1] == "robot" and parts[3] == "state":
        return "robot_state"
    if len(parts) == 4 and parts[1] == "group":
        return parts[3]
    return None
