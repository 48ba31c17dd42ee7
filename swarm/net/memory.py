"""The in-memory transport of the lockstep twin: deterministic routing of the nodes'
messages, queries and liveliness in one process (docs/architecture.md, "Transports").

It behaves like the Zenoh bus as a node sees it: subscriptions by key expression
(``*`` and ``**``), messages handed over in the order they arrive (a stable order for
one time: the order they were sent), queries answered by every matching queryable,
liveliness tokens that come and go.  It adds what the twin needs to emulate a network:
per-sender latency, jitter and loss (:class:`swarm.net.faults.LinkFaults`), tokens
that outlive a frozen process until its lease expires, and suspended nodes (a stalled
process: what is sent to it waits, its token lapses with its lease and comes back when
it goes on).  Messages are the senders' dicts,
not copies and not encoded: a node never changes what it received or sent.

Nothing here sleeps or reads a clock: the caller (the twin) says what time it is.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, field

from swarm.net.faults import FAULTED_KINDS, LinkFaults
from swarm.nodes.base import Node, Put, Query, Subscription
from swarm.wire import brief_of, validate

__all__ = ["MemoryBus", "Endpoint"]


class _Trie:
    """Subscriptions by the chunks of their key expressions."""

    __slots__ = ("children", "star", "dstar", "subs")

    def __init__(self) -> None:
        self.children: dict[str, _Trie] = {}
        self.star: _Trie | None = None
        self.dstar: _Trie | None = None
        self.subs: dict[int, tuple] = {}  # order -> entry

    def _child(self, chunk: str) -> _Trie:
        if chunk == "*":
            if self.star is None:
                self.star = _Trie()
            return self.star
        if chunk == "**":
            if self.dstar is None:
                self.dstar = _Trie()
            return self.dstar
        c = self.children.get(chunk)
        if c is None:
            c = self.children[chunk] = _Trie()
        return c

    def insert(self, chunks: list[str], order: int, entry: tuple) -> None:
        node = self
        for c in chunks:
            node = node._child(c)
        node.subs[order] = entry

    def remove(self, chunks: list[str], order: int) -> None:
        node = self
        for c in chunks:
            node = node._child(c)
        node.subs.pop(order, None)

    def match(self, key: list[str], i: int, out: dict[int, tuple]) -> None:
        if self.dstar is not None:
            d = self.dstar
            for j in range(i, len(key) + 1):  # ** takes zero or more chunks
                d.match(key, j, out)
        if i == len(key):
            out.update(self.subs)
            return
        c = self.children.get(key[i])
        if c is not None:
            c.match(key, i + 1, out)
        if self.star is not None:
            self.star.match(key, i + 1, out)


@dataclass(eq=False)
class Endpoint:
    """One node's attachment to the bus: its inbox and what it declared."""

    node: Node
    order: int
    faults: LinkFaults | None = None
    inbox: list = field(default_factory=list)  # heap of (deliver_ns, n, sub, kind, key, msg)
    subs: dict[Subscription, int] = field(default_factory=dict)  # sub -> its order
    subs_version: int = -1
    queryables: dict[str, str] = field(default_factory=dict)
    token: tuple[str, str] | None = None
    # suspended (MemoryBus.suspend): when its token lapses (None: it has lapsed), the
    # queryables it answers again and the liveliness changes it hears when it goes on
    suspended: bool = False
    lapse_ns: int | None = None
    held_queryables: dict[str, str] = field(default_factory=dict)
    held_alive: list = field(default_factory=list)  # (role, ident, up)


class MemoryBus:
    """The in-memory bus (see the module's docstring)."""

    def __init__(self) -> None:
        self._trie = _Trie()
        self._routes: dict[str, list[tuple]] = {}
        self._version = 0
        self._route_version = 0
        self._n = 0  # a counter that orders messages of the same time
        self._orders = 0
        self.endpoints: list[Endpoint] = []
        self._tokens: dict[tuple[str, str], int] = {}  # (role, ident) -> holders
        self._watchers: dict[str, list[Endpoint]] = {}  # role -> endpoints watching it
        self._token_drops: list[tuple[int, int, tuple[str, str]]] = []  # (t, n, token)
        self._taps: list[Callable[[str, str, dict, int], None]] = []
        self._tap_heap: list = []
        self._suspended: list[Endpoint] = []  # in the order they were suspended

    # -- nodes -------------------------------------------------------------------------
    def attach(self, node: Node, now_ns: int, faults: LinkFaults | None = None) -> Endpoint:
        """Declare a node's subscriptions, queryables and token; it hears the tokens of
        the roles it watches that exist already (as Zenoh's liveliness history does)."""
        ep = Endpoint(node, len(self.endpoints), faults)
        self.endpoints.append(ep)
        self.sync(ep)
        ep.queryables = dict(node.queryables())
        node.on_link(True, now_ns)
        if node.watches:
            for (role, ident), holders in sorted(self._tokens.items()):
                if holders > 0 and role in node.watches:
                    node.on_alive(role, ident, True, now_ns)
        for role in node.watches:
            self._watchers.setdefault(role, []).append(ep)
        ep.token = (node.role, str(node.ident))
        self._token(ep.token, True, now_ns)
        return ep

    def detach(self, ep: Endpoint, now_ns: int, token_until_ns: int | None = None) -> None:
        """The node is gone: it hears nothing more and answers nothing.  Its token goes
        now (a killed process's socket closes at once), or at ``token_until_ns`` (a
        frozen process, whose lease the hub waits out)."""
        if ep.suspended:  # (a stalled process killed or frozen: its token may be gone)
            self._suspended.remove(ep)
            ep.suspended, ep.held_queryables, ep.held_alive = False, {}, []
            if ep.lapse_ns is None:
                ep.token = None
        for sub, order in ep.subs.items():
            self._trie.remove(sub.key_expr.split("/"), order)
        ep.subs.clear()
        ep.queryables = {}
        ep.inbox.clear()
        self._version += 1
        if ep in self.endpoints:
            self.endpoints.remove(ep)
        for watching in self._watchers.values():
            if ep in watching:
                watching.remove(ep)
        if ep.token is not None:
            if token_until_ns is None or token_until_ns <= now_ns:
                self._token(ep.token, False, now_ns)
            else:
                self._n += 1
                heapq.heappush(self._token_drops, (token_until_ns, self._n, ep.token))
            ep.token = None

    def suspend(self, ep: Endpoint, now_ns: int, token_until_ns: int) -> None:
        """The node's process is stopped for a while (SIGSTOP, later SIGCONT): it keeps
        its subscriptions, so that what is sent to it waits in its inbox (as in Zenoh's
        buffers) until it steps again; it answers no query, and the liveliness changes it
        watches wait for :meth:`resume`; its token lapses at ``token_until_ns`` (the lease
        the hub waits out), unless it is resumed before."""
        if ep.suspended:
            return
        ep.suspended = True
        ep.lapse_ns = token_until_ns
        ep.held_queryables, ep.queryables = ep.queryables, {}
        self._suspended.append(ep)
        self.expire_tokens(now_ns)

    def resume(self, ep: Endpoint, now_ns: int) -> None:
        """A suspended node goes on: it answers queries again, hears the liveliness
        changes it missed (now), and its token, if it had lapsed, comes back."""
        if not ep.suspended:
            return
        self._suspended.remove(ep)
        ep.suspended = False
        ep.queryables, ep.held_queryables = ep.held_queryables, {}
        held, ep.held_alive = ep.held_alive, []
        for role, ident, up in held:
            ep.node.on_alive(role, ident, up, now_ns)
        if ep.lapse_ns is None and ep.token is not None:
            self._token(ep.token, True, now_ns)
        ep.lapse_ns = None

    def _token(self, token: tuple[str, str], up: bool, now_ns: int) -> None:
        n = self._tokens.get(token, 0) + (1 if up else -1)
        self._tokens[token] = n
        if (up and n == 1) or (not up and n == 0):
            for ep in self._watchers.get(token[0], ()):
                if ep.token == token:
                    continue
                if ep.suspended:
                    ep.held_alive.append((token[0], token[1], up))
                else:
                    ep.node.on_alive(token[0], token[1], up, now_ns)

    def alive_now(self, role: str, idents) -> set[str]:
        """Which of these idents of ``role`` hold a token now (a liveliness query)."""
        tokens = self._tokens
        return {i for i in idents if tokens.get((role, i), 0) > 0}

    def answer_alive(self, node: Node, q, now_ns: int) -> None:
        """Answer an :class:`swarm.nodes.base.AliveQuery` through ``node.on_alive``."""
        held = self.alive_now(q.role, q.idents)
        for ident in q.idents:
            node.on_alive(q.role, ident, ident in held, now_ns)

    def expire_tokens(self, now_ns: int) -> None:
        """Tokens of frozen and suspended nodes whose lease ran out by ``now_ns``."""
        while self._token_drops and self._token_drops[0][0] <= now_ns:
            _, _, token = heapq.heappop(self._token_drops)
            self._token(token, False, now_ns)
        for ep in self._suspended:
            if ep.lapse_ns is not None and ep.lapse_ns <= now_ns:
                ep.lapse_ns = None
                if ep.token is not None:
                    self._token(ep.token, False, now_ns)

    def next_token_drop_ns(self) -> int | None:
        out = [ep.lapse_ns for ep in self._suspended if ep.lapse_ns is not None]
        if self._token_drops:
            out.append(self._token_drops[0][0])
        return min(out, default=None)

    def sync(self, ep: Endpoint) -> None:
        """Bring an endpoint's declared subscriptions in line with its node's."""
        node = ep.node
        if node.subs_version == ep.subs_version:
            return
        ep.subs_version = node.subs_version
        want = set(node.subscriptions())
        for sub in [s for s in ep.subs if s not in want]:
            self._trie.remove(sub.key_expr.split("/"), ep.subs.pop(sub))
        for sub in node.subscriptions():
            if sub not in ep.subs:
                self._orders += 1
                ep.subs[sub] = self._orders
                self._trie.insert(sub.key_expr.split("/"), self._orders, (ep, sub))
        self._version += 1

    # -- messages ----------------------------------------------------------------------
    def tap(self, callback: Callable[[str, str, dict, int], None]) -> None:
        """``callback(kind, key, msg, recv_ns)`` for every message as it arrives (the
        recorder and the summary of the twin: what a subscriber to every key receives)."""
        self._taps.append(callback)

    def _route(self, key: str) -> list[tuple]:
        if self._route_version != self._version:
            self._routes.clear()
            self._route_version = self._version
        r = self._routes.get(key)
        if r is None:
            found: dict[int, tuple] = {}
            self._trie.match(key.split("/"), 0, found)
            r = self._routes[key] = [found[k] for k in sorted(found)]
        return r

    def publish(self, sender: Endpoint | None, put: Put, now_ns: int) -> None:
        """Send ``put`` at ``now_ns``: it reaches every matching subscriber after the
        sender's injected delay for robot states (or is lost), at once otherwise."""
        deliver = now_ns
        if sender is not None and sender.faults is not None and put.kind in FAULTED_KINDS:
            d = sender.faults.delay()
            sender.node.link.lost = sender.faults.lost
            if d is None:
                return
            deliver = now_ns + round(d * 1e9)
        self._n += 1
        n = self._n
        msg, key, kind = put.msg, put.key, put.kind
        for ep, sub in self._route(key):
            if ep is sender:  # (Zenoh would hand it back; no node reads its own messages)
                continue
            heapq.heappush(ep.inbox, (deliver, n, sub, kind, key, msg))
        if self._taps:
            heapq.heappush(self._tap_heap, (deliver, n, kind, key, msg))

    def deliver(self, ep: Endpoint, now_ns: int) -> None:
        """Hand an endpoint's node what has arrived by ``now_ns``, in arrival order."""
        inbox, node = ep.inbox, ep.node
        pop = heapq.heappop
        while inbox and inbox[0][0] <= now_ns:
            t, _, sub, kind, key, msg = pop(inbox)
            recv = t if sub.on_arrival else now_ns
            if sub.kind == "robot_state_brief":
                node.on_brief(brief_of(msg), recv)
            else:
                node.on_message(sub.kind or kind, key, msg, recv)

    def deliver_taps(self, now_ns: int) -> None:
        """Hand the taps what has arrived by ``now_ns``."""
        heap, taps = self._tap_heap, self._taps
        while heap and heap[0][0] <= now_ns:
            t, _, kind, key, msg = heapq.heappop(heap)
            for cb in taps:
                cb(kind, key, msg, t)

    def next_delivery_ns(self) -> int | None:
        """The earliest time something waits to be delivered to a tap."""
        return self._tap_heap[0][0] if self._tap_heap else None

    def query(self, sender: Endpoint | None, q: Query, now_ns: int) -> list[dict]:
        """Ask every matching queryable (in the order the nodes were attached); the
        replies, validated as the query says."""
        from swarm.wire import key_matches

        replies = []
        for ep in list(self.endpoints):
            if ep is sender:
                continue
            for key, req_kind in ep.queryables.items():
                if key_matches(q.selector, key):
                    validate(q.request, req_kind)
                    rep = ep.node.on_query(key, q.request, now_ns)
                    if rep is not None:
                        replies.append(validate(rep, q.reply_kind))
        return replies
