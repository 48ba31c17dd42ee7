"""The recorder process: every message under the prefix to an MCAP file (docs/architecture.md
sections 2 and 8).

The Zenoh callback only appends (key, bytes, receive time) to a deque, so it
never slows a publisher; the main loop drains the deque into
:class:`swarm.log.mcaplog.McapRecorder` (log time = receive time, publish time =
the payload's ``t_ns``), ends a chunk about every second (a SIGKILL then loses
about a second) and, on SIGINT/SIGTERM, closes the session, stores what is
still queued and finishes the file with its summary and index.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque

import msgpack

from swarm.log.mcaplog import McapRecorder
from swarm.net.clock import ClockSync, WallClock
from swarm.net.security import Identity
from swarm.net.zenoh_bus import Bus, HubRefused, install_stop_handlers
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
    path: str | os.PathLike,
    metadata: dict[str, str] | None = None,
    stop: threading.Event | None = None,
    flush_s: float = FLUSH_S,
    identity: Identity | None = None,
    overrides: dict | None = None,
) -> dict:
    """Record ``{prefix}/**`` into ``path`` until ``stop`` is set (or SIGINT/SIGTERM).

    The file appears once the subscriber is declared (the launcher waits for it),
    then the liveliness token ``{prefix}/alive/recorder/0`` is declared.  Log times are
    on the swarm's clock (:mod:`swarm.net.clock`), like every sender's ``t_ns``.

    Returns:
        counters: messages written, per-kind counts are in the file; ``no_t_ns``
        counts payloads stored with their receive time as publish time.
    """
    stop = stop or threading.Event()
    restore_signals = install_stop_handlers(stop)
    queue: deque[tuple[str, bytes, int]] = deque()
    append = queue.append
    stats = {"messages": 0, "no_t_ns": 0, "flushes": 0, "max_backlog": 0, "path": str(path)}

    def on_sample(key: str, data: bytes, recv_ns: int) -> None:
        append((key, data, recv_ns))

    def drain(rec: McapRecorder) -> None:
        # in slices, with a short sleep between them: the writer holds the GIL while it
        # works, and Zenoh's thread needs it for every sample it hands over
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
            stats["messages"] += rec.write_raw_many(batch)
            if queue:
                time.sleep(_YIELD_S)

    try:
        bus = open_bus(prefix, connect, identity, overrides)
        clock = WallClock()
        sync = ClockSync(clock, bus.hub_time_sample)
        sync.wait_synced(5.0)
        sync.start()
        bus.clock = clock
        try:
            bus.subscribe_raw(keys.everything(prefix), on_sample)
            rec = McapRecorder(path, metadata=metadata)
            try:
                bus.declare_alive("recorder", 0)
                next_flush = time.monotonic() + flush_s
                while not stop.wait(DRAIN_S):
                    drain(rec)
                    if time.monotonic() >= next_flush:
                        rec.flush(fsync=True)
                        stats["flushes"] += 1
                        next_flush = time.monotonic() + flush_s
                bus.close()  # no more callbacks; then store what is still queued
                drain(rec)
            finally:
                rec.close()
        finally:
            sync.stop()
            bus.close()
    finally:
        restore_signals()
    return stats


def open_bus(prefix: str, connect: list[str], identity: Identity | None = None,
             overrides: dict | None = None) -> Bus:
    """An open client Bus, or ConnectionError (one line) if no hub answers in time or the
    hub refuses this process (:class:`swarm.net.zenoh_bus.HubRefused`)."""
    bus = Bus(prefix, connect=connect, identity=identity, overrides=overrides)
    try:
        bus.open()
    except HubRefused:
        raise
    except Exception as exc:  # zenoh's error type: this module does not import zenoh
        text = " ".join(str(exc).split()).split(" at /")[0][:160]
        raise ConnectionError(f"cannot connect to {', '.join(connect)}: {text}") from None
    return bus
