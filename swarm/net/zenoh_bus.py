"""The one module that talks to Eclipse Zenoh (docs/architecture.md, "Transports"; docs/wire.md).

Session configuration (a star: one router hub per machine, every other process a
client of it, multicast scouting off; TLS, mutual authentication and access control for
a secure swarm, docs/security.md; a user's own Zenoh settings merged in), key
expressions under a prefix, the hub's clock service, and the codec (:mod:`swarm.wire`).
Every received payload is decoded and validated here; what fails is dropped and counted
in ``Bus.invalid``, so a malformed message never reaches a callback, let alone the math.

Callbacks run on the Python thread zenoh-python hands each sample to, or with
``direct=True`` on Zenoh's own receive thread: either way they only decode, validate
and store.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import ssl
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

from swarm.net import DEFAULT_PORT
from swarm.net.clock import ClockSample, ClockSync, WallClock, best_offset
from swarm.net.errors import HubRefused, ZenohConfigError
from swarm.net.ports import parse_endpoint, port_open
from swarm.net.sched import ZENOH_POOLS, nice_at_least, nice_of, thread_names
from swarm.net.security import Identity
from swarm.wire import (
    DecodeCounter,
    WireError,
    decode,
    decode_brief,
    encode,
    hub_time_msg,
    keys,
    kind_of_key,
    unpack,
    unpack_brief,
    validate,
)
from swarm.wire.compiled import decode_compiled

__all__ = ["Bus", "BusError", "zenoh_config", "DEFAULT_PORT", "HubRefused",
           "ZenohConfigError", "load_zenoh_config", "run_hub", "use_runtime",
           "ONE_THREAD_RUNTIME"]


class BusError(HubRefused):
    """A session that could not open, in one line that says why and what to do."""

#: Zenoh's runtimes start two worker threads each for receiving and for application
#: tasks.  With dozens of processes on a few cores, one each costs less: about 20 % less
#: receive CPU measured at N = 20, 20 Hz (bench/bench_emulator.py).
DEFAULT_RUNTIME = "(rx: (worker_threads: 1), app: (worker_threads: 1))"

#: A robot's runtime: one worker thread does all of Zenoh's work (rx, tx, acc and net
#: handed over to app).  A robot sends one state a tick and reads a few dozen; one thread
#: saves the hand-overs between pools, a wake-up each (docs/architecture.md, "Cost of a
#: robot").
ONE_THREAD_RUNTIME = ("(app: (worker_threads: 1), rx: (handover: app), "
                      "tx: (handover: app), acc: (handover: app), net: (handover: app))")

_OURS = "SWARM_ZENOH_RUNTIME"  # set beside ZENOH_RUNTIME when this module chose it


def use_runtime(spec: str) -> None:
    """Ask for Zenoh's runtime ``spec`` (zenoh-runtime's syntax) in this process and the
    processes it starts, unless the user set ZENOH_RUNTIME (that wins).  Zenoh reads it
    when the process's first session opens."""
    if "ZENOH_RUNTIME" not in os.environ or os.environ.get(_OURS) == "1":
        os.environ["ZENOH_RUNTIME"] = spec
        os.environ[_OURS] = "1"


use_runtime(DEFAULT_RUNTIME)


_ENCODING = zenoh.Encoding("application/msgpack")
_log = logging.getLogger("swarm.net.zenoh_bus")


#: How long a client waits for its hub at start (it may be started first).
CONNECT_TIMEOUT_MS = 10000


def _why(exc: Exception, listen: list[str] | None, connect: list[str] | None) -> str:
    """zenoh's error as one line, with the fix where there is one."""
    text = " ".join(str(exc).split())
    short = text.split(" at /")[0][:200]
    if "Address already in use" in text:
        where = ", ".join(listen or [])
        return (f"{where}: the port is in use (another program, or another hub, listens "
                f"there): choose another port, or 0 for a free one")
    if "Unable to connect" in text or "Timeout" in text:
        where = ", ".join(connect or [])
        return (f"no hub answered at {where}: start one there (swarm hub --port PORT), check "
                f"the address, or give --port 0 where a command can start its own")
    return short


_log_ready = False


def init_zenoh_log() -> None:
    """Let Zenoh log as the environment says (``RUST_LOG=info``, ``RUST_LOG=zenoh=debug``,
    ...), to stderr; nothing without ``RUST_LOG``.  Once per process."""
    global _log_ready
    if not _log_ready:
        _log_ready = True
        if os.environ.get("RUST_LOG"):
            try:
                zenoh.try_init_log_from_env()
            except Exception as exc:  # a logger set already: keep it
                _log.debug("zenoh log: %s", exc)


#: Settings of the command line that a user's Zenoh file may not change.
_RESERVED = ("mode", "listen", "connect")
#: How long a client's first connection attempt may take when the hub's port answers: a
#: healthy hub opens a session in milliseconds; a refusing one never does.
FIRST_TRY_MS = 1000
#: How long a client waits for a hub that is not listening yet (it retries meanwhile).
CONNECT_TIMEOUT_MS = 10000


def _leaves(d: dict, path: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        key = f"{path}/{k}" if path else str(k)
        if isinstance(v, dict) and v:
            yield from _leaves(v, key)
        else:
            yield key, v


def load_zenoh_config(path: str | os.PathLike) -> dict:
    """A user's Zenoh settings from a JSON5 file (``--zenoh-config``), checked against
    Zenoh's own configuration (ZenohConfigError, one line, naming the setting)."""
    import json5

    try:
        data = json5.loads(Path(path).read_text())
    except OSError as exc:
        raise ZenohConfigError(f"--zenoh-config {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise ZenohConfigError(f"--zenoh-config {path}: not JSON5 ({exc})") from None
    if not isinstance(data, dict):
        raise ZenohConfigError(f"--zenoh-config {path}: expected an object of settings")
    _apply_overrides(zenoh.Config(), data, str(path))
    return data


def _apply_overrides(conf: zenoh.Config, data: dict, where: str = "--zenoh-config") -> None:
    for key, value in _leaves(data):
        top = key.split("/", 1)[0]
        if top in _RESERVED:
            raise ZenohConfigError(f"{where}: {key} is set by the command line (--connect, "
                                   f"--host, --port), not in a Zenoh file")
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            text = " ".join(str(exc).split()).split(" at /")[0]
            raise ZenohConfigError(f"{where}: {key}: {text}") from None


def zenoh_config(
    mode: str = "client",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    lease_ms: int = 2000,
    identity: Identity | None = None,
    acl: dict | None = None,
    overrides: dict | None = None,
    timeout_ms: int = CONNECT_TIMEOUT_MS,
) -> zenoh.Config:
    """Build a Zenoh config for the topology of docs/architecture.md, "Zenoh, as measured".

    Args:
        mode: "router" for a hub, "client" for every other process.
        listen: endpoints to listen on, e.g. ["tcp/127.0.0.1:7447"].
        connect: endpoints to connect to.
        lease_ms: the lease this process announces; a frozen process is seen as
            gone after about this long (its socket-close is seen at once).
        identity: this process's certificate (mutual TLS, docs/security.md).
        acl: a hub's ``access_control`` (:func:`swarm.net.security.acl_config`).
        overrides: a user's Zenoh settings (:func:`load_zenoh_config`), applied last:
            they win over the project's, except mode and endpoints.
        timeout_ms: how long a client waits for its hub at open.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    else:
        conf.insert_json5("listen/endpoints", "[]")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("connect/timeout_ms", str(int(timeout_ms)))
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", "4")
    if identity is not None:
        conf.insert_json5("transport/link/tls", json.dumps(identity.tls_config()))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    if overrides:
        _apply_overrides(conf, overrides)
    return conf


def diagnose(ep: str, identity: Identity | None, timeout_s: float = 1.0) -> str | None:
    """Why a hub's endpoint refuses this process, told by a TLS handshake of our own (Zenoh
    says only "Timeout"); None if nothing definite is wrong (the hub may be slow, or not
    listening yet)."""
    try:
        proto, host, port = parse_endpoint(ep)
    except ValueError:
        return None
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    if proto == "tls" and identity is not None:
        ctx.load_verify_locations(str(identity.ca))
        ctx.load_cert_chain(str(identity.cert), str(identity.key))
    else:
        ctx.check_hostname = False
        ctx.verify_mode = ssl.CERT_NONE
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw:
            with ctx.wrap_socket(raw, server_hostname=host) as tls:
                tls.settimeout(timeout_s / 2)
                try:
                    tls.recv(1)  # TLS 1.3: the server's verdict on our certificate
                except TimeoutError:
                    pass
                if proto != "tls":
                    return (f"{host}:{port} is a secure hub (TLS): connect to "
                            f"tls/{host}:{port} with --secure DIR")
                return None
    except ssl.SSLError as exc:
        reason = (exc.reason or str(exc)).upper()
        if proto != "tls":
            if "CERTIFICATE_REQUIRED" in reason or "ALERT" in reason:
                return (f"{host}:{port} is a secure hub (TLS): connect to "
                        f"tls/{host}:{port} with --secure DIR")
            return None
        if "CERTIFICATE_REQUIRED" in reason:
            return "the hub requires a client certificate: give --secure DIR"
        if "UNKNOWN_CA" in reason or "BAD_CERTIFICATE" in reason or "DECRYPT" in reason:
            return ("the hub refused this process's certificate (not signed by the CA the "
                    "hub trusts: keys from another 'swarm keys init'?)")
        if "EXPIRED" in reason:
            return "a certificate has expired: make new keys with 'swarm keys init --force'"
        if "VERIFY_FAILED" in reason:
            why = getattr(exc, "verify_message", "") or reason.lower()
            if "mismatch" in why or "not valid for" in why:
                return (f"the hub's certificate is not valid for {host} (give "
                        f"'swarm keys init --address {host}')")
            return (f"the hub's certificate is not signed by this swarm's CA "
                    f"({identity.ca if identity else 'none'}): {why}")
        if "WRONG_VERSION" in reason or "RECORD" in reason or "PACKET" in reason:
            return f"{host}:{port} does not speak TLS (a plain hub: connect to tcp/{host}:{port})"
        return f"TLS handshake failed: {reason.lower()}"
    except (ConnectionResetError, BrokenPipeError, EOFError) as exc:
        if proto == "tls":
            return f"{host}:{port} closed the TLS handshake ({exc.__class__.__name__}): not a " \
                   f"secure hub?"
        return None
    except OSError:
        return None


class Bus:
    """A Zenoh session with the project's keys and codec.

    Use as a context manager; every declared entity is undeclared when the
    session closes.

    Args:
        prefix: key-expression prefix (several swarms can share one network).
        connect: endpoints of the hub (clients).
        listen: endpoints to listen on (the hub).
        mode: "client" or "router".
        lease_ms: see :func:`zenoh_config`.
        identity: this process's certificate and key (a secure swarm).
        acl: the hub's access control (a secure hub).
        overrides: a user's Zenoh settings (``--zenoh-config``).
    """

    def __init__(
        self,
        prefix: str = "swarm",
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        mode: str = "client",
        lease_ms: int = 2000,
        identity: Identity | None = None,
        acl: dict | None = None,
        overrides: dict | None = None,
    ) -> None:
        self.prefix = prefix
        #: The swarm's clock (ns) that stamps what arrives: the wall clock by default, the
        #: host's clock once a node runs on the bus (:mod:`swarm.net.host`).
        self.clock: Callable[[], int] = time.time_ns
        self.invalid = DecodeCounter()
        self.received = 0
        self.mode = mode
        self.connect = list(connect or [])
        self.identity = identity
        self._conf_args = dict(mode=mode, listen=listen, connect=connect, lease_ms=lease_ms,
                               identity=identity, acl=acl, overrides=overrides)
        zenoh_config(**self._conf_args)  # a bad setting fails here, before any network
        self._listen = listen
        self._session: zenoh.Session | None = None
        self._keep: list[Any] = []  # tokens and subscribers must stay referenced
        self._publishers: dict[str, Any] = {}
        self._lock = threading.Lock()

    # -- lifecycle ------------------------------------------------------------------
    def open(self) -> Bus:
        """Open the session (HubRefused, one line, if a client's hub refuses it or cannot
        be reached).

        A client whose hub's port answers (or whose endpoint is tls/) gets
        :data:`FIRST_TRY_MS` for its first attempt; if that fails, a TLS handshake of our
        own tells why (a missing or foreign certificate, a hub certificate for another
        address, a plain hub dialled with TLS or the other way round).  Only if nothing is
        definitely wrong (a hub not listening yet, or slow) does it wait the full
        :data:`CONNECT_TIMEOUT_MS`.
        """
        init_zenoh_log()
        if self.mode != "client" or not self.connect:
            try:
                self._session = zenoh.open(zenoh_config(**self._conf_args))
            except Exception as exc:  # zenoh.ZError: a port in use, a refused link
                raise BusError(_why(exc, self._listen, self.connect)) from None
            return self
        reachable = []
        for ep in self.connect:
            try:
                proto, host, port = parse_endpoint(ep)
            except ValueError:
                continue
            # (a TLS listener that sees a connection close before its handshake holds
            # back the next one by about 100 ms: tls/ is tried without looking first)
            if proto == "tls" or port_open(host, port):
                reachable.append(ep)
        if reachable:
            try:
                self._session = zenoh.open(zenoh_config(**self._conf_args,
                                                        timeout_ms=FIRST_TRY_MS))
                return self
            except Exception as exc:
                _log.debug("first try: %s", exc)
                for ep in reachable:
                    why = diagnose(ep, self.identity)
                    if why is not None:
                        raise HubRefused(f"cannot connect to {ep}: {why}") from None
        if not reachable:
            _log.info("no hub at %s yet: waiting up to %d s for one", ", ".join(self.connect),
                      CONNECT_TIMEOUT_MS // 1000)
        try:
            self._session = zenoh.open(zenoh_config(**self._conf_args))
        except Exception as exc:
            why = next((w for w in (diagnose(ep, self.identity) for ep in self.connect)
                        if w is not None), None)
            if why is not None:
                raise HubRefused(f"cannot connect to {', '.join(self.connect)}: {why}") from None
            raise BusError(_why(exc, self._listen, self.connect)) from None
        return self

    def close(self) -> None:
        if self._session is not None:
            try:
                for ent in self._keep:
                    try:
                        ent.undeclare()
                    except Exception:  # already gone with the session
                        pass
                self._keep.clear()
                self._publishers.clear()
                self._session.close()
            except Exception as exc:  # closing must never raise on the way out
                _log.debug("close: %s", exc)
            self._session = None

    def lower_io_priority(self, by: int) -> int:
        """Put Zenoh's own threads in this process ``by`` nice levels below the calling
        thread (:mod:`swarm.net.sched`; Linux only); returns how many threads it changed.

        These are the runtime's threads, named after their pools (``rx-0``, ``tx-0``,
        ``app-0``, ``net-0``, ...): the workers, which live as long as the session, and
        blocking threads, which come and go.  Idempotent, so a robot calls it at start
        and again every few seconds, for the threads started since.  What Zenoh
        receives waits in a ring for the next tick anyway, and on a busy machine the
        control loop then gets the CPU first.  At N = 100 and 10 Hz that kept
        97.4-97.9 % of ticks on time in three runs, against 90.5-94.9 % without.
        """
        if by <= 0:
            return 0
        target = nice_of(threading.get_native_id()) + by
        n = 0
        for tid, name in thread_names().items():
            pool, _, idx = name.partition("-")
            if pool in ZENOH_POOLS and idx.isdigit() and nice_at_least(target, tid):
                n += 1
        return n

    def __enter__(self) -> Bus:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the bus is not open")
        return self._session

    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self.session.zid())

    def hub_time_sample(self, clock: WallClock, timeout_s: float = 0.5) -> ClockSample | None:
        """One NTP-style sample of this client's hub's clock (:mod:`swarm.net.clock`): the
        query's send and receive times on ``clock.local()``, the hub's time in between.
        None if no hub answers, or it is not synced itself."""
        try:
            zids = self.session.info.routers_zid()
        except Exception:
            return None
        if not zids:
            return None
        got = self._hub_times(keys.hub_time(str(zids[0])), clock, timeout_s)
        return best_offset([s for s, m in got if m["synced"]])

    def _hub_times(self, selector: str, clock: WallClock,
                   timeout_s: float) -> list[tuple[ClockSample, dict]]:
        """Query hub clocks; each reply stamped on arrival, on Zenoh's thread."""
        done = threading.Event()
        out: list[tuple[int, dict]] = []

        def on_reply(reply: Any) -> None:
            t4 = clock.local()
            ok = reply.ok
            if ok is None:
                return
            try:
                out.append((t4, decode(ok.payload.to_bytes(), "hub_time")))
            except Exception as err:
                self.invalid.drop("hub_time", err)

        t1 = clock.local()
        try:
            self.session.get(selector, zenoh.handlers.Callback(on_reply, done.set,
                                                               indirect=False),
                             target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        except Exception as exc:
            _log.debug("hub time: %s", exc)
            return []
        done.wait(timeout_s + 1.0)
        return [(ClockSample(t1, m["t_ns"], t4), m) for t4, m in out]

    def serve_hub_time(self, clock: WallClock, synced: Callable[[], bool]) -> str:
        """Answer hub-time queries on this hub's key with ``clock``; returns the key."""
        zid = self.zid()
        key = keys.hub_time(zid)

        def on_query(query: zenoh.Query) -> None:
            with query:
                try:
                    t = clock()
                    rtt = -1.0 if clock.rtt_ns is None else clock.rtt_ns * 1e-6
                    query.reply(key, encode(hub_time_msg(t, synced(), zid, rtt)),
                                encoding=_ENCODING)
                except Exception as exc:
                    _log.debug("hub time reply: %s", exc)

        self._keep.append(self.session.declare_queryable(
            key, zenoh.handlers.Callback(on_query, indirect=False), complete=True))
        return key

    def hub_connected(self) -> bool:
        """True while this client has a router (the hub) connected."""
        try:
            return len(self.session.info.routers_zid()) > 0
        except Exception:
            return False

    # -- publishing -----------------------------------------------------------------
    def put(self, key: str, msg: dict, attachment: bytes | None = None) -> None:
        """Publish a message dict on a key (never raises: a lost hub loses the message).

        ``attachment``: a robot state's neighbour brief (:func:`swarm.wire.encode_brief`).
        """
        self.put_bytes(key, encode(msg), attachment)

    def put_bytes(self, key: str, data: bytes, attachment: bytes | None = None) -> None:
        pub = self._publishers.get(key)
        try:
            if pub is None:
                pub = self.session.declare_publisher(key, encoding=_ENCODING)
                self._publishers[key] = pub
            if attachment is None:
                pub.put(data)
            else:
                pub.put(data, attachment=attachment)
        except Exception as exc:
            _log.debug("put %s: %s", key, exc)

    # -- subscribing ----------------------------------------------------------------
    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[str, dict, int], None],
        kind: str | None = None,
        direct: bool = False,
    ) -> Any:
        """Subscribe; ``callback(key, msg, recv_ns)`` gets only valid messages.

        ``kind`` is the message kind to validate against; by default it is
        taken from each sample's key (:func:`swarm.wire.kind_of_key`).

        ``direct``: run the handler on the Zenoh thread that read the sample, not on
        the Python thread zenoh-python hands each sample to by default.  That saves a
        wake-up per message, for a few messages a second on the latency path (a latency
        probe's abstract state: 7 of 10 paired runs faster at N = 20, 20 Hz).  It is
        wrong for a busy subscription: that thread then waits for the GIL for every
        message and reads nothing meanwhile.  The observer's 1,000 states a second at
        N = 100 queued up to 150 ms median behind it, against 80 ms handed over.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            recv_ns = self.clock()
            got = self._receive(sample, kind)
            if got is None:
                return
            key, msg = got
            try:
                callback(key, msg, recv_ns)
            except Exception:  # a bug in a handler must not kill Zenoh's thread
                _log.exception("handler for %s failed", key)

        sub = self.session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=not direct))
        self._keep.append(sub)
        return sub

    def subscribe_briefs(self, key_expr: str, callback: Callable[[tuple, int], None]) -> Any:
        """Subscribe to robot states as their briefs: ``callback(fields, recv_ns)`` with
        ``fields = (id, group, t_ns, px, py, ux, uy)`` of each valid sample, stamped on
        arrival (on the Python thread zenoh-python hands each sample to)."""

        def on_sample(sample: zenoh.Sample) -> None:
            recv_ns = self.clock()
            fields = self._brief(sample)
            if fields is None:
                return
            try:
                callback(fields, recv_ns)
            except Exception:
                _log.exception("brief handler for %s failed", key_expr)

        sub = self.session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample))
        self._keep.append(sub)
        return sub

    def _brief(self, sample: zenoh.Sample) -> tuple | None:
        """The brief fields of a robot state sample (from its attachment, else from its
        payload); None, dropped and counted, if it does not fit."""
        key = str(sample.key_expr)
        try:
            att = sample.attachment
            if att is not None:
                fields = unpack_brief(att.to_bytes(), key)
            else:
                m = decode_compiled(sample.payload.to_bytes(), "robot_state_brief", key)
                fields = (m["id"], m["group"], m["t_ns"], *m["p"], *m["u"])
        except Exception as err:  # WireError, or a payload that cannot even be read
            self.invalid.drop("robot_state_brief", err)
            return None
        self.received += 1
        return fields

    def _receive(self, sample: zenoh.Sample, kind: str | None) -> tuple[str, dict] | None:
        """(key, message) of a sample that decodes and validates; otherwise None, dropped
        and counted.  ``kind`` None: taken from the key."""
        key = str(sample.key_expr)
        k = kind or kind_of_key(key)
        try:
            if k is None:
                raise WireError("unknown key")
            msg = _decode_sample(sample, k, key)
        except Exception as err:  # WireError, or a payload that cannot even be read
            self.invalid.drop(k or "unknown", err)
            return None
        self.received += 1
        return key, msg

    def subscribe_drained(self, key_expr: str, kind: str | None,
                          capacity: int = 1024) -> Drained:
        """Subscribe into a ring buffer that the caller drains at its own pace.

        No Python callback runs per sample: Zenoh queues samples (keeping the newest
        ``capacity``), and :meth:`Drained.drain` decodes and validates them when the
        control loop asks, once per tick.  A Python callback per sample costs a thread
        hand-over and a decode each time (docs/architecture.md, "Zenoh, as measured"); with
        every robot receiving every other robot's state that dominates an agent's CPU.
        """
        sub = self.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        self._keep.append(sub)
        return Drained(self, sub, kind)

    def unsubscribe(self, sub: Any) -> None:
        """Undeclare a subscriber returned by :meth:`subscribe`."""
        try:
            self._keep.remove(sub)
            sub.undeclare()
        except Exception as exc:
            _log.debug("unsubscribe: %s", exc)

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes, int], None]) -> None:
        """Subscribe to raw payloads (the recorder stores bytes as they came)."""

        def on_sample(sample: zenoh.Sample) -> None:
            recv_ns = self.clock()
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes(), recv_ns)
            except Exception:
                _log.exception("raw handler for %s failed", key_expr)

        self._keep.append(self.session.declare_subscriber(key_expr, on_sample))

    # -- liveliness -----------------------------------------------------------------
    def declare_alive(self, role: str, ident: int | str) -> None:
        """Declare this process's liveliness token (:meth:`swarm.wire.keys.alive`)."""
        self._keep.append(
            self.session.liveliness().declare_token(keys.alive(self.prefix, role, ident)))

    def watch_alive(self, role: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(ident, alive)`` for every token of ``role`` (present ones first)."""

        def on_sample(sample: zenoh.Sample) -> None:
            ident = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                callback(ident, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                _log.exception("liveliness handler failed")

        self._keep.append(self.session.liveliness().declare_subscriber(
            keys.alive_of(self.prefix, role), on_sample, history=True))

    def alive_query_async(self, role: str, idents: tuple[str, ...],
                          on_answer: Callable[[str, str, bool], None],
                          timeout_s: float = 1.0) -> None:
        """Ask the hub whether each of ``idents`` of ``role`` holds its token now, without
        blocking: ``on_answer(role, ident, held)`` for each, on Zenoh's thread, once its
        query ends.  A query that ends at its timeout with no token says nothing (an
        overloaded hub that did not answer in time is not a robot gone): no answer."""
        t0 = time.monotonic()
        for ident in idents:
            held = [False]

            def on_reply(reply: Any, held: list[bool] = held) -> None:
                if reply.ok is not None:
                    held[0] = True

            def on_end(ident: str = ident, held: list[bool] = held) -> None:
                if not held[0] and time.monotonic() - t0 >= 0.9 * timeout_s:
                    return  # timed out: unknown
                try:
                    on_answer(role, ident, held[0])
                except Exception:
                    _log.exception("liveliness answer failed")

            try:
                self.session.liveliness().get(keys.alive(self.prefix, role, ident),
                                              zenoh.handlers.Callback(on_reply, on_end),
                                              timeout=timeout_s)
            except Exception as exc:  # no session (closing): no token
                _log.debug("liveliness query %s: %s", ident, exc)
                on_end()

    def alive_now(self, role: str, timeout_s: float = 1.0) -> list[str]:
        """The ids of ``role`` that hold a token now (a liveliness query; blocks)."""
        try:
            replies = self.session.liveliness().get(keys.alive_of(self.prefix, role),
                                                    timeout=timeout_s)
            return [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok]
        except Exception as exc:
            _log.debug("alive_now: %s", exc)
            return []

    # -- queries ------------------------------------------------------------------------
    def queryable(self, key: str, request_kind: str,
                  handler: Callable[[str, dict], dict | None]) -> None:
        """Answer queries on ``key``: ``handler(key, request) -> reply`` (None: no reply).

        The request is validated as ``request_kind`` (an empty query as an empty map);
        what does not fit is dropped and counted, and so is a handler's exception."""

        def on_query(query: zenoh.Query) -> None:
            with query:  # finalise every query, or the querier waits for its timeout
                try:
                    payload = query.payload
                    req = validate(unpack(payload.to_bytes()) if payload is not None else {},
                                   request_kind)
                    rep = handler(key, req)
                    if rep is not None:
                        query.reply(key, encode(rep), encoding=_ENCODING)
                except Exception as err:
                    self.invalid.drop(request_kind, err)

        self._keep.append(self.session.declare_queryable(key, on_query))

    def query(self, selector: str, request: dict, reply_kind: str,
              timeout_s: float) -> list[dict]:
        """Send a query to every matching queryable; the valid replies once all have
        answered or ``timeout_s`` has passed (blocks)."""
        done = threading.Event()
        out: list[dict] = []
        self.query_async(selector, request, reply_kind, timeout_s,
                         lambda replies: (out.extend(replies), done.set()))
        done.wait(timeout_s + 5.0)
        return out

    def query_async(self, selector: str, request: dict, reply_kind: str, timeout_s: float,
                    on_done: Callable[[list[dict]], None]) -> None:
        """Send a query; ``on_done(replies)`` (on a Zenoh thread) gets the valid replies,
        each validated as ``reply_kind`` and checked against its key, once all have
        answered or the timeout has passed.  Never raises."""
        replies: list[dict] = []

        def on_reply(reply: Any) -> None:
            try:
                ok = reply.ok
                if ok is None:
                    return
                m = decode_compiled(ok.payload.to_bytes(), reply_kind, str(ok.key_expr))
                replies.append(m)
            except Exception as err:  # WireError, or a reply that cannot be read
                self.invalid.drop(reply_kind, err)

        def on_end() -> None:
            try:
                on_done(replies)
            except Exception:
                _log.exception("query handler failed")

        try:
            self.session.get(selector, zenoh.handlers.Callback(on_reply, on_end),
                             target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE,
                             payload=encode(request), encoding=_ENCODING, timeout=timeout_s)
        except Exception as exc:  # no session (closing): no replies
            _log.debug("query %s: %s", selector, exc)
            on_end()


def _decode_sample(sample: zenoh.Sample, kind: str, key: str) -> dict:
    """Decode one sample; for ``robot_state_brief`` from its attachment when it has one
    (49 bytes instead of the whole map, :data:`swarm.wire.BRIEF`).  The payload's checks
    are the compiled ones (:mod:`swarm.wire.compiled`: the same checks, straight-line)."""
    if kind == "robot_state_brief":
        att = sample.attachment
        if att is not None:
            return decode_brief(att.to_bytes(), key)
    return decode_compiled(sample.payload.to_bytes(), kind, key)


class Drained:
    """A ring-buffered subscription (see :meth:`Bus.subscribe_drained`)."""

    def __init__(self, bus: Bus, sub: Any, kind: str | None) -> None:
        self.bus, self.sub, self.kind = bus, sub, kind  # kind None: from each key

    def _queued(self, limit: int = 100000, budget_s: float | None = None) -> Iterator[Any]:
        """The queued samples, oldest first: at most ``limit``, and for at most
        ``budget_s`` seconds (checked every 64 samples)."""
        end = None if budget_s is None else time.monotonic() + budget_s
        n = 0
        while n < limit and (end is None or (n & 63) or time.monotonic() < end):
            try:
                sample = self.sub.try_recv()
            except Exception:  # the subscriber is gone (session closing)
                return
            if sample is None:
                return
            n += 1
            yield sample

    def drain(self, callback: Callable[[str, dict, int], None], limit: int = 100000,
              budget_s: float | None = None, skip: str | None = None) -> int:
        """Decode, validate and hand over the queued samples; returns how many.

        Stops after ``limit`` samples or ``budget_s`` seconds, so that a caller that
        cannot keep up still gets its loop back (the ring then drops the oldest).
        ``skip``: samples whose key holds this part are passed over undecoded (the
        launcher's monitor and the robots' estimate messages, which it does not use).
        """
        n = 0
        for sample in self._queued(limit, budget_s):
            n += 1
            if skip is not None and skip in str(sample.key_expr):
                continue
            got = self.bus._receive(sample, self.kind)
            if got is not None:
                callback(got[0], got[1], self.bus.clock())
        return n

    def drain_briefs(self, callback: Callable[..., None], *args: Any) -> int:
        """Drain a robot-state subscription as neighbour briefs; returns how many samples.

        ``callback(fields, *args)`` gets ``(id, group, t_ns, px, py, ux, uy)``
        (:func:`swarm.wire.unpack_brief`) of each valid sample, in arrival order: the
        path of every agent's neighbour states, which builds no message dict (a plain
        loop: it runs for every ring of every robot, every tick).  A state without a
        brief is decoded from its payload; what does not fit is dropped and counted, as
        by :meth:`drain`.
        """
        brief, try_recv, n = self.bus._brief, self.sub.try_recv, 0
        while True:
            try:
                sample = try_recv()
            except Exception:  # the subscriber is gone (session closing)
                return n
            if sample is None:
                return n
            n += 1
            fields = brief(sample)
            if fields is not None:
                callback(fields, *args)


def run_hub(port: int, host: str = "127.0.0.1", stop: threading.Event | None = None,
            extra_listen: list[str] | None = None, connect: list[str] | None = None,
            identity: Identity | None = None, acl: dict | None = None,
            overrides: dict | None = None,
            on_ready: Callable[[str], None] | None = None, skew_ns: int = 0) -> None:
    """Run a Zenoh router on ``tcp/host:port`` (``tls/`` with an identity) until ``stop``
    is set.

    It answers hub-time queries with its clock (:mod:`swarm.net.clock`).  A hub without
    ``connect`` is a root: its clock is the swarm's.  A hub with ``connect`` takes its
    clock from the closest synced hub it reaches, and says it is not synced until then.
    ``on_ready(zid)`` is called once the router is open.  ``skew_ns``: an injected error
    of the hub's own wall clock (tests: a linked hub must undo it).
    """
    proto = "tls" if identity is not None else "tcp"
    listen = [f"{proto}/{host}:{port}"] + list(extra_listen or [])
    stop = stop or threading.Event()
    clock = WallClock(skew_ns=skew_ns)
    with Bus(listen=listen, connect=connect, mode="router", identity=identity, acl=acl,
             overrides=overrides) as bus:
        sync: ClockSync | None = None
        if connect:
            own = bus.zid()

            def sample(c: WallClock, timeout_s: float) -> ClockSample | None:
                got = bus._hub_times(keys.hub_times(), c, timeout_s)
                return best_offset([s for s, m in got if m["synced"] and m["hub"] != own])

            sync = ClockSync(clock, sample).start()
        bus.serve_hub_time(clock, (lambda: True) if sync is None else (lambda: sync.synced))
        if on_ready is not None:
            on_ready(bus.zid())
        try:
            while not stop.wait(0.5):
                pass
        finally:
            if sync is not None:
                sync.stop()
