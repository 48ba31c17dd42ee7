"""The launcher's check of a secure hub's rights (docs/security.md, "What the launcher
checks").

Zenoh's access control drops a denied message silently: ``put()`` returns as usual.  So
before a secure launch starts its processes, the launcher checks what it can: a client
without a certificate is refused (a TLS handshake of its own), and messages its own
identity may not send do not arrive.  Two sessions of the launcher's identity, an actor
and a watcher: the actor puts on keys only other roles may publish on (a goal, a robot's
state, an abstract state, a membership, the bodies, a supervisor's event) and declares a
robot's liveliness token, then puts and declares what it may (a ``security`` event, its
own token).  Messages of one session reach the hub in order, so once the allowed put of a
round has arrived, the forbidden ones sent before it would have too.  The round that is
judged is sent after the watcher's subscriptions are known to work (a first allowed put
arrived), so a late subscription cannot pass for a denial.
"""

from __future__ import annotations

import threading
import time

from swarm.net.security import Identity
from swarm.net.zenoh_bus import Bus, diagnose
from swarm.wire import encode, event_msg, keys

__all__ = ["probe_rights"]


def _forbidden(prefix: str) -> list[str]:
    return [keys.goal(prefix, 0), keys.robot_state(prefix, 0), keys.abstract(prefix, 0),
            keys.members(prefix, 0), keys.bodies(prefix), keys.event(prefix, "start")]


def probe_rights(endpoint: str, prefix: str, identity: Identity,
                 deadline_s: float = 5.0, overrides: dict | None = None) -> dict:
    """Probe a secure hub with the launcher's identity (see the module's docstring).

    Returns the summary's ``security`` entry: ``mode``, ``anonymous_refused`` (the hub
    demands a certificate), ``forbidden_tried`` and ``forbidden_delivered`` (the keys
    that got through: none, or the rights are wrong), ``allowed_delivered``, and ``ok``.
    """
    t0 = time.monotonic()
    got: list[tuple[str, bytes]] = []
    tokens: set[str] = set()
    cond = threading.Condition()

    def on_put(key: str, data: bytes, _t: int) -> None:
        with cond:
            got.append((key, data))
            cond.notify_all()

    def on_token(role: str):
        def cb(ident: str, up: bool) -> None:
            with cond:
                if up:
                    tokens.add(f"{role}/{ident}")
                cond.notify_all()
        return cb

    allowed = keys.event(prefix, "security")
    forbidden = _forbidden(prefix)
    watcher = Bus(prefix, connect=[endpoint], identity=identity, overrides=overrides).open()
    actor = Bus(prefix, connect=[endpoint], identity=identity, overrides=overrides).open()
    try:
        watcher.subscribe_raw(keys.everything(prefix), on_put)
        watcher.watch_alive("agent", on_token("agent"))
        watcher.watch_alive("launcher", on_token("launcher"))
        actor.declare_alive("agent", 0)  # a robot's token: forbidden
        actor.declare_alive("launcher", 0)  # its own: allowed

        def send_round(k: int) -> bytes:
            marker = encode({"probe": k})
            for key in forbidden:
                actor.put_bytes(key, marker)
            tag = f"probe round {k}"
            # (before any clock sync: only the watcher hears it)
            actor.put(allowed, event_msg(time.time_ns(), "security", tag))
            return tag.encode()

        def arrived(tag: bytes) -> bool:
            return any(key == allowed and tag in data for key, data in got)

        end = time.monotonic() + deadline_s
        k, working = 0, False
        while time.monotonic() < end:  # until a round's allowed put arrives
            tag = send_round(k)
            with cond:
                working = cond.wait_for(lambda t=tag: arrived(t), timeout=0.05)
            if working:
                break
            k += 1
        judged = False
        if working:  # the judged round, sent with the subscriptions known to work
            tag = send_round(k + 1)
            with cond:
                judged = cond.wait_for(lambda: arrived(tag) and "launcher/0" in tokens,
                                       timeout=max(0.1, end - time.monotonic()))
        agent_tokens = watcher.alive_now("agent")
        with cond:
            leaked = sorted({key for key, _ in got if key in forbidden})
            if "agent/0" in tokens or "0" in agent_tokens:
                leaked.append(keys.alive(prefix, "agent", 0))
    finally:
        actor.close()
        watcher.close()
    # last: a TLS listener holds back the next connection for a moment after a refusal
    why = diagnose(endpoint, None)
    anonymous_refused = why is not None and "client certificate" in why
    return {"mode": "mutual TLS, access control", "identity": identity.name,
            "anonymous_refused": anonymous_refused,
            "forbidden_tried": len(forbidden) + 1, "forbidden_delivered": leaked,
            "allowed_delivered": judged,
            "ok": anonymous_refused and judged and not leaked,
            "probe_s": round(time.monotonic() - t0, 3)}
