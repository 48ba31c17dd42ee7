"""The recorder process: every message under the prefix to an MCAP file (docs/architecture.md,
"Processes" and "Recording"), and what the viewers show, to a second file and a live view.

The Zenoh callback only appends (key, bytes, receive time) to a deque, so it
never slows a publisher; the main loop drains the deque into
:class:`swarm.log.mcaplog.McapRecorder` (log time = receive time, publish time =
the payload's ``t_ns``), ends a chunk about every second (a SIGKILL then loses
about a second) and, on SIGINT/SIGTERM, closes the session, stores what is
still queued and finishes the file with its summary and index.

The same drain feeds :class:`swarm.log.viewer.ViewerFeed`: it decodes and validates
each payload (what fails is counted, never shown) and writes the viewer file beside
the raw log (``run.foxglove.mcap``: JSON channels, Foxglove's scene, one topic per
robot) and, with a live view, sends the same bytes over Foxglove's WebSocket protocol.
The raw log stays the bytes as they came, every copy included; the viewer file is
made from them (README, "Seeing the swarm": why two files).
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable

import msgpack

from swarm.log.mcaplog import McapRecorder
from swarm.log.viewer import SceneInfo, ViewerFeed, ViewerFile
from swarm.net.clock import ClockSync, WallClock
from swarm.net.security import Identity
from swarm.net.signals import install_stop_handlers
from swarm.net.zenoh_bus import Bus
from swarm.wire import keys

__all__ = ["run_recorder", "publish_time_of", "open_bus"]

FLUSH_S = 1.0
DRAIN_S = 0.05  # how often the queue is written (20 wake-ups/s; nothing to do when idle)
_SLICE = 1000  # messages written between two yields of the GIL (a few ms)
_YIELD_S = 0.0002


_T_NS_KEY = b"\xa4t_ns"  # the msgpack fixstr "t_ns"


def publish_time_of(data: bytes, default: int) -> int:
    """The sender's ``t_ns`` of a payload, or ``default`` if it has none (or is garbage).

    Reads just the key: the msgpack encoding of "t_ns" is found in the bytes and the
    integer after it read (1 us instead of 7 us for decoding a robot state); a
    payload where that does not work is unpacked in full.
    """
    i = data.find(_T_NS_KEY)
    if i >= 0 and i + 5 < len(data):
        j = i + 5
        b = data[j]
        if b == 0xCF and j + 9 <= len(data):  # uint64, what time.time_ns() packs to
            return int.from_bytes(data[j + 1:j + 9], "big")
        if b == 0xCE and j + 5 <= len(data):  # uint32
            return int.from_bytes(data[j + 1:j + 5], "big")
        if b < 0x80:  # positive fixint (a twin clock at 0)
            return b
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
        t = m.get("t_ns") if isinstance(m, dict) else None
    except Exception:  # hostile bytes are stored anyway, with the receive time
        return default
    if isinstance(t, int) and not isinstance(t, bool) and 0 <= t < 2**64:
        return t
    return default


def run_recorder(
    prefix: str,
    connect: list[str],
    path: str | os.PathLike | None,
    metadata: dict[str, str] | None = None,
    stop: threading.Event | None = None,
    flush_s: float = FLUSH_S,
    viewer_path: str | os.PathLike | None = None,
    live: tuple[str, int] | None = None,
    on_live: Callable[[str], None] | None = None,
    identity: Identity | None = None,
    overrides: dict | None = None,
) -> dict:
    """Record ``{prefix}/**`` into ``path`` until ``stop`` is set (or SIGINT/SIGTERM).

    The file appears once the subscriber is declared (the launcher waits for it),
    then the liveliness token ``{prefix}/alive/recorder/0`` is declared.  Log times are
    on the swarm's clock (:mod:`swarm.net.clock`), like every sender's ``t_ns``.

    Args:
        path: the raw log (None: none, e.g. a live view alone).
        viewer_path: the viewer file (None: none).
        live: (host, port) of a live Foxglove WebSocket view (None: none); it listens
            once the subscriber is declared, and ``on_live(url)`` is told its address.

    Returns:
        counters: messages written, per-kind counts are in the file; ``no_t_ns``
        counts payloads stored with their receive time as publish time;
        ``viewer_messages`` and ``viewer_invalid`` what the viewer wrote and refused.
    """
    stop = stop or threading.Event()
    restore_signals = install_stop_handlers(stop)
    drainer = _Drainer(path)
    try:
        bus = open_bus(prefix, connect, identity, overrides)
        clock = WallClock()
        sync = ClockSync(clock, bus.hub_time_sample)
        sync.wait_synced(5.0)
        sync.start()
        bus.clock = clock
        try:
            bus.subscribe_raw(keys.everything(prefix), drainer.on_sample)
            opened: list = []  # closed in the order opened: the files before the view
            try:
                rec, view, feed = _open_sinks(opened, path, viewer_path, live, on_live,
                                              metadata)
                bus.declare_alive("recorder", 0)
                _record(stop, drainer, rec, view, feed, flush_s)
                bus.close()  # no more callbacks; then store what is still queued
                drainer.drain(rec, feed)
                if feed is not None:
                    drainer.stats["viewer_messages"] = feed.messages
                    drainer.stats["viewer_invalid"] = feed.invalid
            finally:
                for sink in opened:
                    sink.close()
        finally:
            sync.stop()
            bus.close()
    finally:
        restore_signals()
    return drainer.stats


class _Drainer:
    """The queue Zenoh's callback appends to, and its drain into the files: in slices,
    with a short sleep between them (the writer holds the GIL while it works, and
    Zenoh's thread needs it for every sample it hands over)."""

    def __init__(self, path) -> None:
        self.queue: deque[tuple[str, bytes, int]] = deque()
        self.on_sample = lambda key, data, recv_ns: self.queue.append((key, data, recv_ns))
        self.stats = {"messages": 0, "no_t_ns": 0, "flushes": 0, "max_backlog": 0,
                      "path": None if path is None else str(path), "viewer_messages": 0,
                      "viewer_invalid": 0}

    def drain(self, rec: McapRecorder | None, feed: ViewerFeed | None) -> None:
        queue, stats = self.queue, self.stats
        while queue:
            n = min(len(queue), _SLICE)
            stats["max_backlog"] = max(stats["max_backlog"], len(queue))
            pop = queue.popleft
            batch = []
            for _ in range(n):
                key, data, recv_ns = pop()
                t = publish_time_of(data, -1)
                if t < 0:
                    stats["no_t_ns"] += 1
                    t = recv_ns
                batch.append((key, data, recv_ns, t))
            if rec is not None:
                stats["messages"] += rec.write_raw_many(batch)
            if feed is not None:
                feed_raw = feed.feed_raw
                for key, data, recv_ns, _t in batch:
                    feed_raw(key, data, recv_ns)
            if queue:
                time.sleep(_YIELD_S)


def _open_sinks(opened: list, path, viewer_path, live, on_live, metadata):
    """The raw log, the viewer file and the live view that are asked for, each appended
    to ``opened`` as it opens (the caller closes them, in that order, whatever fails);
    returns (recorder, viewer file, the viewer feed into file and view)."""
    rec = view = None
    sinks: list = []
    if path is not None:
        rec = McapRecorder(path, metadata=metadata)
        opened.append(rec)
    if viewer_path is not None:
        md = dict(metadata or {})
        if path is not None:
            md["raw_log"] = str(path)
        view = ViewerFile(viewer_path, metadata=md)
        opened.append(view)
        sinks.append(view)
    if live is not None:
        from swarm.log.viewer import channel_schemas, expected_topics
        from swarm.net.foxglove_ws import LiveView

        server = LiveView(live[0], live[1], channel_schemas,
                          topics=expected_topics(metadata or {}))
        opened.append(server)
        sinks.append(server)
        if on_live is not None:
            on_live(server.url)
    feed = ViewerFeed(SceneInfo.from_metadata(metadata or {}), sinks) if sinks else None
    return rec, view, feed


def _record(stop: threading.Event, drainer: _Drainer, rec, view, feed, flush_s: float) -> None:
    """Drain every DRAIN_S, flush (and fsync the raw log) every flush_s, until stopped."""
    next_flush = time.monotonic() + flush_s
    while not stop.wait(DRAIN_S):
        drainer.drain(rec, feed)
        if time.monotonic() >= next_flush:
            if rec is not None:
                rec.flush(fsync=True)
            if view is not None:
                view.flush()
            drainer.stats["flushes"] += 1
            next_flush = time.monotonic() + flush_s


def open_bus(prefix: str, connect: list[str], identity: Identity | None = None,
             overrides: dict | None = None) -> Bus:
    """An open client Bus, or :class:`swarm.net.zenoh_bus.HubRefused` (a ConnectionError,
    one line) if no hub answers in time or the hub refuses this process."""
    return Bus(prefix, connect=connect, identity=identity, overrides=overrides).open()
