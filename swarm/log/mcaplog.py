"""MCAP recording and reading of the wire messages (docs/architecture.md, "Recording").

Layout of a log: one channel per key expression (topic = key), the msgpack
bytes stored as they came (``message_encoding`` "msgpack"), one schema record
per message kind holding that kind's JSON Schema (:data:`swarm.wire.JSON_SCHEMAS`,
schema encoding "jsonschema"), ``log_time`` = receive time and ``publish_time``
= the sender's ``t_ns``, and a metadata record named "swarm" (scenario, seed,
command line, versions, rho and tolerances for the analysis).  Chunks are zstd,
about 1 MiB; :meth:`McapRecorder.flush` ends the chunk in progress so that a
killed recorder loses only what came after the last flush, and
:func:`recover` rewrites the complete chunks of a truncated file into a valid,
indexed one.  The lockstep twin writes the same layout, so one analysis serves
both.

Pure: no Zenoh.  Writing goes through a small chunk writer of this module
(:class:`_ChunkWriter`: the records of ``mcap.records``, messages packed with
one struct call, 5x faster than ``mcap.writer.Writer.add_message``); the files
are checked with mcap's readers in the tests.  Reading is a bulk read in file
order (the summary with mcap's SeekingReader, then each chunk parsed with
struct, as ``iter_messages(log_time_order=False)`` would, at a tenth of its
cost) followed by a stable numpy sort on log time.  Truncated files are read
with mcap's StreamReader, which yields complete records until the damage.
"""

from __future__ import annotations

import io
import json
import os
import platform
import shlex
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from swarm.wire import JSON_SCHEMAS, SCHEMA_VERSION, WireError, decode, encode, kind_of_key

__all__ = [
    "LogError", "McapRecorder", "run_metadata", "RawLog", "LogMessages", "read_raw",
    "read_messages", "read_metadata", "is_truncated", "recover",
    "METADATA_NAME", "MESSAGE_ENCODING", "UNKNOWN_SCHEMA",
]

METADATA_NAME = "swarm"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
#: The schema of keys whose kind swarm.wire does not know: any msgpack map.
UNKNOWN_SCHEMA: dict = {"type": "object"}

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_OPCODE = 0x02
_FOOTER_LEN = 20  # summary_start u64, summary_offset_start u64, summary_crc u32
_FOOTER_RECORD = 1 + 8 + _FOOTER_LEN
_PROGRESS_EVERY = 4096
_COMPRESSIONS = ("zstd", "lz4", "none")

#: progress(stage, done, total): stage "read" (messages read from chunks) or
#: "decode" (messages decoded), called every few thousand messages and at the end.
Progress = Callable[[str, int, int], None]


class LogError(ValueError):
    """A log that cannot be read as asked (missing, not MCAP, corrupt, truncated).

    The message is one line naming the file and the problem."""


# --- writing -------------------------------------------------------------------------

def _schema_text(kind: str | None) -> bytes:
    schema = JSON_SCHEMAS.get(kind, UNKNOWN_SCHEMA) if kind else UNKNOWN_SCHEMA
    return json.dumps(schema, separators=(",", ":")).encode()


def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def run_metadata(sc: Any | None, argv: Iterable[str], mode: str, prefix: str = "swarm",
                 extra: dict[str, Any] | None = None) -> dict[str, str]:
    """The "swarm" metadata record of a log (every value a str).

    Args:
        sc: the :class:`swarm.mission.scenario.Scenario` of the run (None: unknown, e.g. a
            stand-alone ``swarm record``).
        argv: the command line that started the run.
        mode: "sim" (lockstep twin), "launch" (emulator) or "record".
        prefix: key-expression prefix of the recorded keys.
        extra: more entries (converted with str()).
    """
    md: dict[str, str] = {
        "mode": mode,
        "prefix": prefix,
        "command": shlex.join(str(a) for a in argv),
        "schema_version": str(SCHEMA_VERSION),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": platform.node(),
        "python": platform.python_version(),
    }
    for name, dist in (("swarm", "swarm-shapes"), ("numpy", "numpy"), ("piqp", "piqp"),
                       ("zenoh", "eclipse-zenoh"), ("mcap", "mcap"), ("msgpack", "msgpack")):
        md[f"version_{name}"] = _version(dist)
    if sc is not None:
        md.update({
            "scenario": str(sc.name),
            "scenario_source": str(getattr(sc, "source", "")),
            "seed": str(sc.seed),
            "robots": str(sc.robots),
            "duration_s": repr(float(sc.duration_s)),
            "rho_m": repr(float(sc.robot.rho)),
            "tolerance": json.dumps([float(v) for v in sc.tolerance]),
            "hold_s": repr(float(sc.hold_s)),
            "goals": json.dumps([list(g.x) for g in sc.goals]),
            "estimator": str(getattr(sc, "estimator", "observer")),
            "obstacles": json.dumps([np.asarray(o, dtype=float).tolist()
                                     for o in getattr(sc, "obstacles", ())]),
        })
    for k, v in (extra or {}).items():
        md[str(k)] = str(v)
    return md



class _ChunkWriter:
    """An MCAP writer with a fast message path (docs/benchmarks.md: >= 50,000 msg/s).

    ``mcap.writer.Writer`` costs about 6-10 us per message (a Message object, a
    RecordBuilder write per field); the recorder's budget is a few us.  This
    writer packs each message record with one struct call into the chunk buffer
    and leaves every other record to ``mcap.records``; the file has the layout
    ``mcap.writer.Writer`` produces: chunks (schema and channel records inside
    the chunk where they are first used) each followed by its message indexes,
    then DataEnd, a summary (schemas, channels, statistics, chunk and metadata
    indexes, summary offsets) and the footer with its CRC.  ``flush()`` ends the
    chunk in progress like ``Writer.flush()`` of mcap >= 1.6.
    """

    _MSG = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, times

    def __init__(self, stream: Any, chunk_size: int, compression: str, library: str,
                 level: int = 3) -> None:
        self._out = stream
        self._pos = 0
        self._chunk_size = chunk_size
        self._compression = compression
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=level).compress
        elif compression == "lz4":
            import lz4.frame  # optional dependency, as in mcap

            self._compress = lz4.frame.compress
        else:
            self._compress = None
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._buf = bytearray()
        self._index: dict[int, list[int]] = {}  # channel -> [log_time, offset, ...]
        self._n_chunk = 0
        self._t_lo = self._t_hi = 0
        self.message_count = 0
        self._t_first = self._t_last = 0
        self._channel_counts: dict[int, int] = {}
        self._write(b"\x89MCAP0\r\n")
        self._record(Header(profile="", library=library))

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._out.write(data)
        self._pos += len(data)

    def _record(self, rec: Any) -> int:
        rb = RecordBuilder()
        rec.write(rb)
        start = self._pos
        self._write(rb.end())
        return start

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sch = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(sch)
        rb = RecordBuilder()
        sch.write(rb)
        self._buf += rb.end()
        return sch.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        ch = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                     metadata=metadata, schema_id=schema_id)
        self._channels.append(ch)
        self._channel_counts[ch.id] = 0
        rb = RecordBuilder()
        ch.write(rb)
        self._buf += rb.end()
        return ch.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = Metadata(name=name, metadata=data)
        start = self._record(rec)
        self._metadata_indexes.append(MetadataIndex(offset=start, length=self._pos - start,
                                                    name=name))

    def add_message(self, channel_id: int, log_time: int, data: bytes,
                    publish_time: int, sequence: int = 0) -> None:
        head = self._MSG.pack(5, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf = self._buf  # (packed first: a bad time raises struct.error before any change)
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        idx += (log_time, len(buf))
        buf += head
        buf += data
        self._channel_counts[channel_id] += 1
        if self._n_chunk:
            if log_time < self._t_lo:
                self._t_lo = log_time
            elif log_time > self._t_hi:
                self._t_hi = log_time
        else:
            self._t_lo = self._t_hi = log_time
        self._n_chunk += 1
        if len(buf) > self._chunk_size:
            self._end_chunk()

    def _end_chunk(self) -> None:
        if not self._n_chunk:
            return
        raw = bytes(self._buf)
        data = self._compress(raw) if self._compress is not None else raw
        chunk = Chunk(compression=self._compression if self._compress else "", data=data,
                      message_start_time=self._t_lo, message_end_time=self._t_hi,
                      uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        start = self._record(chunk)
        length = self._pos - start
        offsets: dict[int, int] = {}
        idx_start = self._pos
        parts = []
        for cid, flat in self._index.items():
            entries = np.asarray(flat, dtype="<u8").tobytes()
            offsets[cid] = idx_start + sum(len(p) for p in parts)
            parts.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(entries), cid,
                                     len(entries)) + entries)
        for part in parts:
            self._write(part)
        self._chunk_indexes.append(ChunkIndex(
            chunk_length=length, chunk_start_offset=start, compression=chunk.compression,
            compressed_size=len(data), message_end_time=self._t_hi,
            message_index_length=self._pos - idx_start, message_index_offsets=offsets,
            message_start_time=self._t_lo, uncompressed_size=len(raw)))
        if self.message_count == 0:
            self._t_first, self._t_last = self._t_lo, self._t_hi
        else:
            self._t_first = min(self._t_first, self._t_lo)
            self._t_last = max(self._t_last, self._t_hi)
        self.message_count += self._n_chunk
        self._buf = bytearray()
        self._index = {}
        self._n_chunk = 0

    def flush(self) -> None:
        """End the chunk in progress (if it has messages) and flush the stream."""
        self._end_chunk()
        self._out.flush()

    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary and the footer."""
        self._end_chunk()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        rb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list) -> None:
            if not records:
                return
            start = rb.count
            for r in records:
                r.write(rb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=rb.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts=dict(self._channel_counts),
            chunk_count=len(self._chunk_indexes), message_count=self.message_count,
            message_end_time=self._t_last, message_start_time=self._t_first,
            metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + rb.count
        for o in offsets:
            o.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start),
                         crc)
        self._write(summary)
        self._record(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                            summary_crc=crc))
        self._write(b"\x89MCAP0\r\n")
        self._out.flush()


class McapRecorder:
    """Writes wire messages to an MCAP file; thread-safe (Zenoh callbacks write from
    several threads).

    Args:
        path: the file to write (its directory is created; an existing file is replaced).
        metadata: the "swarm" metadata record (str -> str), e.g. :func:`run_metadata`.
        chunk_size: bytes of uncompressed messages per chunk.
        compression: "zstd", "lz4" or "none".
    """

    def __init__(self, path: str | os.PathLike, metadata: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20, compression: str = "zstd") -> None:
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {_COMPRESSIONS}")
        if metadata:
            bad = [k for k, v in metadata.items() if not isinstance(k, str)
                   or not isinstance(v, str)]
            if bad:
                raise TypeError(f"metadata values must be str (not {bad[:3]})")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = _ChunkWriter(self._file, chunk_size, compression,
                                    f"swarm-shapes {_version('swarm-shapes')}")
        self._schemas: dict[str | None, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.closed = False
        if metadata:
            self._writer.add_metadata(METADATA_NAME, dict(metadata))
        # the header and metadata are on disk before the first message
        self._writer.flush()

    def _channel(self, key: str) -> int:
        kind = kind_of_key(key)
        sid = self._schemas.get(kind)
        if sid is None:
            sid = self._writer.register_schema(
                name=f"swarm.{kind}" if kind else "swarm.unknown",
                encoding=SCHEMA_ENCODING, data=_schema_text(kind))
            self._schemas[kind] = sid
        cid = self._writer.register_channel(
            topic=key, message_encoding=MESSAGE_ENCODING, schema_id=sid,
            metadata={"kind": kind or ""})
        self._channels[key] = cid
        return cid

    def write_raw(self, key: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Store one payload as it came (log time: receive; publish time: sender's)."""
        with self._lock:
            if self.closed:
                raise ValueError(f"{self.path}: the recorder is closed")
            cid = self._channels.get(key)
            if cid is None:
                cid = self._channel(key)
            self._writer.add_message(cid, log_time_ns, data, publish_time_ns)
            self.messages += 1

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per key so far."""
        with self._lock:
            per_id = dict(self._writer._channel_counts)
        return {key: per_id[cid] for key, cid in self._channels.items()}

    def write_raw_many(self, items: Iterable[tuple[str, bytes, int, int]]) -> int:
        """:meth:`write_raw` for each (key, data, log_time_ns, publish_time_ns), under one
        lock (the recorder's drain loop); returns how many were written."""
        n = 0
        with self._lock:
            if self.closed:
                raise ValueError(f"{self.path}: the recorder is closed")
            channels, add = self._channels, self._writer.add_message
            try:
                for key, data, log_ns, pub_ns in items:
                    cid = channels.get(key)
                    if cid is None:
                        cid = self._channel(key)
                    add(cid, log_ns, data, pub_ns)
                    n += 1
            finally:
                self.messages += n
        return n

    def write_message(self, key: str, msg: dict, log_ns: int | None = None) -> None:
        """Encode and store a message dict: publish time ``msg["t_ns"]``, log time
        ``log_ns`` (when it arrived; default: the publish time).  The twin's sink."""
        t = int(msg["t_ns"])
        self.write_raw(key, encode(msg), t if log_ns is None else int(log_ns), t)

    def flush(self, fsync: bool = False) -> None:
        """End the chunk in progress and push everything written so far to the file,
        so a killed process loses nothing before this call (``fsync``: to the disk too)."""
        with self._lock:
            if self.closed:
                return
            self._writer.flush()
        if fsync:
            try:
                os.fsync(self._file.fileno())
            except (OSError, ValueError):
                pass

    def close(self) -> None:
        """Write the last chunk, the summary and the indexes, and close the file."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading -------------------------------------------------------------------------

def _check_file(path: str | os.PathLike, recovering: bool = False) -> int:
    """Size of an MCAP file, or LogError for a missing, empty or non-MCAP one."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror})") from None
    if p.is_dir():
        raise LogError(f"{path}: is a directory, not an MCAP log")
    if size == 0:
        raise LogError(f"{path}: empty file, not an MCAP log")
    try:
        with open(p, "rb") as f:
            head = f.read(len(_MAGIC))
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror})") from None
    if head != _MAGIC[:len(head)] or len(head) < len(_MAGIC):
        if head == _MAGIC[:len(head)]:
            if recovering:
                raise LogError(f"{path}: truncated in its first bytes, nothing to recover")
            raise LogError(f"{path}: truncated; run `swarm recover {path}`")
        raise LogError(f"{path}: not an MCAP file")
    return size


def _has_footer(path: str | os.PathLike, size: int) -> bool:
    if size < 2 * len(_MAGIC) + _FOOTER_RECORD:
        return False
    with open(path, "rb") as f:
        f.seek(size - len(_MAGIC) - _FOOTER_RECORD)
        tail = f.read()
    if tail[-len(_MAGIC):] != _MAGIC:
        return False
    opcode, length = struct.unpack_from("<BQ", tail, 0)
    return opcode == _FOOTER_OPCODE and length == _FOOTER_LEN


def is_truncated(path: str | os.PathLike) -> bool:
    """True if the file is an MCAP log without its footer and summary (a recorder that
    was killed); LogError if it is no MCAP log at all."""
    try:
        size = _check_file(path)
    except LogError as exc:
        if "truncated" in str(exc):
            return True
        raise
    return not _has_footer(path, size)


@dataclass
class RawLog:
    """Every message of a log, in file order, undecoded.

    ``channel[i]`` indexes ``topics``/``kinds``; ``data[i]`` are the stored bytes.
    """

    path: str
    topics: list[str]
    kinds: list[str | None]
    channel: np.ndarray  # (M,) int32
    log_time: np.ndarray  # (M,) int64 ns
    publish_time: np.ndarray  # (M,) int64 ns
    data: list[bytes]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, tuple[str, str, bytes]] = field(default_factory=dict)  # topic -> ...
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    truncated: bool = False
    damaged: bool = False  # reading stopped at damage (a truncated or corrupt record)

    def __len__(self) -> int:
        return len(self.data)

    def order(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Indices in log-time order (stable: ties keep file order); only ``mask``."""
        idx = np.arange(len(self.data)) if mask is None else np.flatnonzero(mask)
        return idx[np.argsort(self.log_time[idx], kind="stable")]

    def kind_mask(self, kinds: Iterable[str | None]) -> np.ndarray:
        want = set(kinds)
        sel = np.array([k in want for k in self.kinds] + [False], dtype=bool)
        return sel[self.channel] if len(self.channel) else np.zeros(0, dtype=bool)

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        n = np.bincount(self.channel, minlength=len(self.topics)) if len(self.channel) else \
            np.zeros(len(self.topics), dtype=int)
        return {t: int(c) for t, c in zip(self.topics, n, strict=True)}

    @property
    def info(self) -> dict[str, str]:
        """The "swarm" metadata record (empty if the log has none)."""
        return self.metadata.get(METADATA_NAME, {})


class _Collector:
    """Accumulates messages and channel facts while a reader walks a file."""

    def __init__(self, path: str, total: int, progress: Progress | None) -> None:
        self.path = path
        self.total = total
        self.progress = progress
        self.chan_index: dict[int, int] = {}  # mcap channel id -> our index
        self.topics: list[str] = []
        self.kinds: list[str | None] = []
        self.schemas: dict[str, tuple[str, str, bytes]] = {}
        self.encodings: dict[str, str] = {}
        self.ch: list[int] = []
        self.lt: list[int] = []
        self.pt: list[int] = []
        self.data: list[bytes] = []
        self.metadata: dict[str, dict[str, str]] = {}

    def channel(self, channel, schema) -> int:
        idx = self.chan_index.get(channel.id)
        if idx is None:
            idx = len(self.topics)
            self.chan_index[channel.id] = idx
            self.topics.append(channel.topic)
            self.kinds.append(kind_of_key(channel.topic))
            self.encodings[channel.topic] = channel.message_encoding
            if schema is not None:
                self.schemas[channel.topic] = (schema.name, schema.encoding, bytes(schema.data))
        return idx

    def tick_chunk(self) -> None:
        if self.progress is not None:
            self.progress("read", len(self.data), max(self.total, len(self.data)))

    def tick(self) -> None:
        if self.progress is not None and len(self.data) % _PROGRESS_EVERY == 0:
            self.progress("read", len(self.data), max(self.total, len(self.data)))

    def result(self, truncated: bool, damaged: bool) -> RawLog:
        if self.progress is not None:
            self.progress("read", len(self.data), len(self.data))
        return RawLog(
            path=self.path, topics=self.topics, kinds=self.kinds,
            channel=np.asarray(self.ch, dtype=np.int32),
            log_time=np.asarray(self.lt, dtype=np.int64),
            publish_time=np.asarray(self.pt, dtype=np.int64),
            data=self.data, metadata=self.metadata, schemas=self.schemas,
            encodings=self.encodings, truncated=truncated, damaged=damaged)


_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")


def _chunk_records(chunk: Chunk) -> bytes:
    """The uncompressed records of a chunk."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError("chunk size does not match its header")
    return data


def _read_indexed(path: str, progress: Progress | None) -> RawLog:
    """Bulk read of a complete file: the summary from mcap's SeekingReader, then each
    chunk (in file order) parsed with struct, which costs about a tenth of
    ``iter_messages(log_time_order=False)`` per message (Message objects and a read
    call per field there)."""
    with open(path, "rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        total = 0
        if summary is not None and summary.statistics is not None:
            total = summary.statistics.message_count
        col = _Collector(path, total, progress)
        ch_map = col.chan_index
        ch, lt, pt, data = col.ch, col.lt, col.pt, col.data
        if summary is None or not summary.chunk_indexes:  # unchunked: mcap's linear read
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                idx = ch_map.get(channel.id)
                if idx is None:
                    idx = col.channel(channel, schema)
                ch.append(idx)
                lt.append(message.log_time)
                pt.append(message.publish_time)
                data.append(message.data)
        else:
            channels, schemas = summary.channels, summary.schemas
            unpack_rec, unpack_msg = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                f.seek(ci.chunk_start_offset)
                op, length = _REC_HEAD.unpack(f.read(9))
                if op != Opcode.CHUNK:
                    raise ValueError(f"chunk index points at opcode {op:#x}")
                buf = _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(f.read(length)))))
                pos, end = 0, len(buf)
                while pos < end:
                    op, length = unpack_rec(buf, pos)
                    pos += 9
                    if op == 0x05:  # Message
                        cid, _seq, log_t, pub_t = unpack_msg(buf, pos)
                        idx = ch_map.get(cid)
                        if idx is None:
                            c = channels[cid]
                            idx = col.channel(c, schemas.get(c.schema_id))
                        ch.append(idx)
                        lt.append(log_t)
                        pt.append(pub_t)
                        data.append(buf[pos + 22:pos + length])
                    pos += length
                if pos != end:
                    raise ValueError("a record runs past the end of its chunk")
                col.tick_chunk()
        for md in reader.iter_metadata():
            col.metadata[md.name] = dict(md.metadata)
    return col.result(truncated=False, damaged=False)


def _walk_stream(path: str, on_record: Callable[[Any], None]) -> bool:
    """Feed every complete record of a (possibly truncated) file to ``on_record``, chunks
    broken up and checked (CRC); returns True if reading stopped at damage."""
    with open(path, "rb") as f:
        records = StreamReader(io.BufferedReader(f, 1 << 20), emit_chunks=True,
                               record_size_limit=1 << 31).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return False
            except Exception:  # a record cut short or garbage: stop at the damage
                return True
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception:
                    return True
                for r in inner:
                    on_record(r)
            else:
                on_record(rec)


def _read_stream(path: str, progress: Progress | None, truncated: bool) -> RawLog:
    col = _Collector(path, 0, progress)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    bad_channels: set[int] = set()

    def on_record(r: Any) -> None:
        if isinstance(r, Message):
            c = channels.get(r.channel_id)
            if c is None:
                bad_channels.add(r.channel_id)
                return
            idx = col.chan_index.get(r.channel_id)
            if idx is None:
                idx = col.channel(c, schemas.get(c.schema_id))
            col.ch.append(idx)
            col.lt.append(r.log_time)
            col.pt.append(r.publish_time)
            col.data.append(r.data)
            if len(col.data) % _PROGRESS_EVERY == 0:
                col.tick()
        elif isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels.setdefault(r.id, r)
        elif isinstance(r, Metadata):
            col.metadata.setdefault(r.name, dict(r.metadata))

    damaged = _walk_stream(path, on_record)
    return col.result(truncated=truncated, damaged=damaged)


def read_raw(path: str | os.PathLike, progress: Progress | None = None,
             allow_truncated: bool = False) -> RawLog:
    """Read every message of a log undecoded, in file order.

    Raises LogError for a missing, empty, non-MCAP or corrupt file, and for a
    truncated one unless ``allow_truncated`` (then every complete chunk is read).
    """
    path = str(path)
    size = _check_file(path)
    complete = _has_footer(path, size)
    if not complete and not allow_truncated:
        raise LogError(f"{path}: truncated; run `swarm recover {path}`")
    try:
        if complete:
            return _read_indexed(path, progress)
        return _read_stream(path, progress, truncated=True)
    except LogError:
        raise
    except Exception as exc:  # mcap, struct, zstd, unicode errors: a damaged file
        text = " ".join(str(exc).split())[:160]
        raise LogError(f"{path}: corrupt MCAP file ({exc.__class__.__name__}"
                       f"{': ' + text if text else ''})") from None


def read_metadata(path: str | os.PathLike, allow_truncated: bool = True) -> dict[str, dict]:
    """The metadata records of a log by name (reads the whole file)."""
    return read_raw(path, allow_truncated=allow_truncated).metadata


_BATCH = 8192
_PARALLEL_FROM = 50_000  # messages; below this a helper process costs more than it saves


def _validate_batch(items: list[tuple[str | None, str, bytes]]) -> bytes:
    """1 for each (kind, key, payload) that :func:`swarm.wire.decode` accepts (kind None:
    any msgpack map), else 0.  Runs in a helper process (see :class:`LogMessages`)."""
    out = bytearray(len(items))
    for j, (kind, key, data) in enumerate(items):
        try:
            if kind is None:
                out[j] = isinstance(msgpack.unpackb(data, raw=False, strict_map_key=False), dict)
            else:
                decode(data, kind, key)
                out[j] = 1
        except Exception:  # invalid: a 0
            pass
    return bytes(out)


class LogMessages:
    """Decoded messages of a log in log-time order; iterate for
    ``(key, kind, msg, log_time_ns, publish_time_ns)``.

    Messages that fail validation (:func:`swarm.wire.decode`) are skipped and
    counted in ``invalid`` (by kind).  Keys of unknown kind yield the plain
    msgpack map (kind None) when it is one.

    Validation costs about twice the msgpack decoding.  With ``workers`` > 0 (by
    default 1 for logs of 50,000 messages or more on a machine with two cores or
    more) helper processes (spawned, never forked: the caller may hold a Zenoh
    session) validate batches ahead of the iteration, which then only decodes
    with msgpack the messages they accepted; a batch not validated yet when the
    iteration reaches it is decoded and validated here, as without workers.  The
    result is the same either way.
    """

    def __init__(self, raw: RawLog, kinds: Iterable[str | None] | None = None,
                 progress: Progress | None = None, workers: int | None = None) -> None:
        self.raw = raw
        self.metadata = raw.metadata
        self.invalid: Counter[str] = Counter()
        self.progress = progress
        self._order = raw.order(None if kinds is None else raw.kind_mask(kinds))
        if workers is None:
            workers = 1 if (os.cpu_count() or 1) >= 2 and self._order.size >= _PARALLEL_FROM \
                else 0
        self.workers = workers
        self.batches_validated_ahead = 0

    def __len__(self) -> int:
        return int(self._order.size)

    def __iter__(self) -> Iterator[tuple[str, str | None, dict, int, int]]:
        raw = self.raw
        topics, kinds, data = raw.topics, raw.kinds, raw.data
        ch = raw.channel[self._order].tolist()
        lt = raw.log_time[self._order].tolist()
        pt = raw.publish_time[self._order].tolist()
        order = self._order.tolist()
        total = len(order)
        progress = self.progress
        invalid = self.invalid
        unpackb = msgpack.unpackb
        starts = range(0, total, _BATCH)
        futures: list = []
        pool = None
        if self.workers > 0 and total > _BATCH:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(self.workers,
                                       mp_context=multiprocessing.get_context("spawn"))
            futures = [pool.submit(_validate_batch, [
                (kinds[ch[j]], topics[ch[j]], data[order[j]])
                for j in range(a, min(a + _BATCH, total))]) for a in starts]
        try:
            for b, a in enumerate(starts):
                if progress is not None:
                    progress("decode", a, total)
                flags = None
                if futures:
                    fut = futures[b]
                    if fut.done() and not fut.cancelled() and fut.exception() is None:
                        flags = fut.result()
                        self.batches_validated_ahead += 1
                    else:
                        fut.cancel()  # do it here; the helper has not got that far
                for j in range(a, min(a + _BATCH, total)):
                    i, c = order[j], ch[j]
                    kind = kinds[c]
                    if flags is not None:
                        if not flags[j - a]:
                            invalid[kind or "unknown"] += 1
                            continue
                        msg = unpackb(data[i], raw=False, strict_map_key=False)
                    else:
                        try:
                            if kind is None:
                                msg = unpackb(data[i], raw=False, strict_map_key=False)
                                if not isinstance(msg, dict):
                                    raise WireError("payload is not a map")
                            else:
                                msg = decode(data[i], kind, topics[c])
                        except Exception:  # WireError, or anything a hostile payload raises
                            invalid[kind or "unknown"] += 1
                            continue
                    yield topics[c], kind, msg, lt[j], pt[j]
        finally:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        if progress is not None:
            progress("decode", total, total)

    @property
    def invalid_total(self) -> int:
        return sum(self.invalid.values())


def read_messages(path: str | os.PathLike, kinds: Iterable[str | None] | None = None,
                  progress: Progress | None = None,
                  allow_truncated: bool = False) -> LogMessages:
    """Messages of a log, decoded and in log-time order (see :class:`LogMessages`).

    Args:
        path: the MCAP file.
        kinds: only these message kinds (None: all).
        progress: ``progress(stage, done, total)`` while reading and decoding.
        allow_truncated: read the complete chunks of a truncated file instead of
            raising LogError.
    """
    raw = read_raw(path, progress=progress, allow_truncated=allow_truncated)
    return LogMessages(raw, kinds, progress)


# --- recovery -------------------------------------------------------------

def _same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def recover(path: str | os.PathLike, out: str | os.PathLike) -> int:
    """Rewrite every complete chunk of a (truncated) log into a valid indexed file;
    returns the number of messages saved."""
    _check_file(path, recovering=True)
    if _same_file(path, out):
        raise LogError(f"{out}: the recovered file must not be the damaged one")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    saved = 0
    with open(out, "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"swarm-shapes {_version('swarm-shapes')} (recovered)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        pending_channels: dict[int, Any] = {}
        schemas: dict[int, Any] = {}

        def on_record(r: Any) -> None:
            nonlocal saved
            if isinstance(r, Message):
                cid = channel_ids.get(r.channel_id)
                if cid is None:
                    c = pending_channels.get(r.channel_id)
                    if c is None:
                        return  # a message whose channel record was lost
                    sid = 0
                    if c.schema_id:
                        s = schemas.get(c.schema_id)
                        if s is not None:
                            sid = schema_ids.get(s.id) or w.register_schema(
                                s.name, s.encoding, s.data)
                            schema_ids[s.id] = sid
                    cid = w.register_channel(c.topic, c.message_encoding, sid,
                                             dict(c.metadata))
                    channel_ids[r.channel_id] = cid
                w.add_message(cid, r.log_time, r.data, r.publish_time, r.sequence)
                saved += 1
            elif isinstance(r, Schema):
                schemas.setdefault(r.id, r)
            elif isinstance(r, Channel):
                pending_channels.setdefault(r.id, r)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))

        try:
            _walk_stream(str(path), on_record)
        finally:
            w.finish()
    return saved
