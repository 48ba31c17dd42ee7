"""What a node is, to the transports that run it (docs/architecture.md, "Nodes").

A node is a plain object in the style of a pydrake system: its state lives in the
object, and it is driven from outside:

* :meth:`Node.subscriptions` says what it listens to; :meth:`Node.on_message` and
  :meth:`Node.on_brief` hand it what arrived, with the receive time;
* :meth:`Node.on_alive` hands it the liveliness of the roles it watches (or of the nodes
  it asked about, :class:`AliveQuery`), and :meth:`Node.on_link` whether its transport has
  the hub;
* :meth:`Node.step` is called at :meth:`Node.next_step_ns`, with the time and the
  clock; it returns what to send: :class:`Put` (publish) and :class:`Query` (ask every
  matching queryable), whose replies come back through :meth:`Node.on_replies`;
* :meth:`Node.on_query` answers the queries on the keys of :meth:`Node.queryables`.

A node never touches a network, a thread or a sleep.  The processes run one node on a
Zenoh bus with the wall clock (:mod:`swarm.net.host`); the lockstep twin runs all of a
run's nodes on the in-memory bus with a simulated clock (:mod:`swarm.sim.twin`).  Calls
into one node never overlap: each transport serialises them.

Times are integer nanoseconds of the swarm's clock (the sender's ``t_ns`` on the wire).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["Subscription", "Put", "Query", "AliveQuery", "Node", "Clock", "LinkStats",
           "NEVER"]

#: A clock: the swarm's time now, in ns.
Clock = Callable[[], int]

#: ``next_step_ns`` of a node with nothing scheduled.
NEVER = 2**63 - 1


@dataclass(frozen=True, slots=True)
class Subscription:
    """What a node listens to.

    key_expr: the key expression (wildcards of :mod:`swarm.wire.keys`).
    kind: the wire kind each sample is validated as (``robot_state_brief`` hands robot
        states to :meth:`Node.on_brief` as brief fields; None: the kind of each key).
    on_arrival: stamp each sample when it arrives (a latency probe, the observer's
        inputs); otherwise samples wait in a ring and are handed over, stamped, just
        before the node's next step.
    capacity: how many samples the ring keeps (the newest).
    """

    key_expr: str
    kind: str | None
    on_arrival: bool = False
    capacity: int = 1024


@dataclass(slots=True)
class Put:
    """Publish ``msg`` (a wire dict of ``kind``) on ``key``.  ``brief`` marks a robot state
    that carries the neighbour brief (:mod:`swarm.wire.brief`)."""

    key: str
    msg: dict
    kind: str
    brief: bool = False


@dataclass(slots=True)
class Query:
    """Ask every queryable matching ``selector``; the replies (validated as
    ``reply_kind``) come back through :meth:`Node.on_replies` with ``qid``, once all have
    answered or ``timeout_s`` has passed."""

    qid: int
    selector: str
    request: dict
    reply_kind: str
    timeout_s: float


@dataclass(slots=True)
class AliveQuery:
    """Ask whether these nodes of ``role`` hold their liveliness token now: the answer
    comes back through :meth:`Node.on_alive`, one call per ident, as if they were watched.

    A robot asks only about the neighbours it holds that fell silent: liveliness scoped as
    its states are, where watching every robot's token is N^2 deliveries at start
    (docs/architecture.md, "Bodies")."""

    role: str
    idents: tuple[str, ...]


@dataclass(slots=True)
class LinkStats:
    """What the transport tells a node about its link: messages it dropped as invalid,
    messages lost by an injected fault, the process id (0 in the twin), and the offset of
    the process's clock from its own wall clock with the round trip it rests on (None in
    the twin, or before any estimate; docs/security.md, "One clock")."""

    invalid: int = 0
    lost: int = 0
    pid: int = 0
    clock_offset_ns: int | None = None
    clock_rtt_ns: int | None = None


@dataclass
class Node:
    """The base of every node: identity, token and the default (empty) behaviour."""

    role: str
    ident: int
    prefix: str = "swarm"
    link: LinkStats = field(default_factory=LinkStats)

    #: Roles whose liveliness tokens this node watches.
    watches: tuple[str, ...] = ()

    def subscriptions(self) -> tuple[Subscription, ...]:
        """What the node listens to now (it may change after a step: compare
        :attr:`subs_version`)."""
        return ()

    @property
    def subs_version(self) -> int:
        """Changes whenever :meth:`subscriptions` changes."""
        return 0

    def queryables(self) -> dict[str, str]:
        """Keys this node answers queries on, with the request kind of each."""
        return {}

    def next_step_ns(self) -> int:
        return NEVER

    def on_message(self, kind: str, key: str, msg: dict, recv_ns: int) -> None:
        """A validated message of a subscription."""

    def on_brief(self, fields: tuple, recv_ns: int) -> None:
        """A robot state's brief ``(id, group, t_ns, px, py, ux, uy)``."""

    def on_alive(self, role: str, ident: str, up: bool, now_ns: int) -> None:
        """A liveliness token of a watched role appeared (``up``) or went."""

    def on_link(self, connected: bool, now_ns: int) -> None:
        """Whether the transport has the hub (a Zenoh router) right now."""

    def on_query(self, key: str, request: dict, now_ns: int) -> dict | None:
        """Answer a validated query on one of :meth:`queryables` (None: no reply)."""
        return None

    def on_replies(self, qid: int, replies: list[dict], now_ns: int) -> None:
        """The validated replies to :class:`Query` ``qid``."""

    def step(self, now_ns: int, clock: Clock) -> list[Put | Query]:
        """Run the node's periodic work at ``now_ns``; ``clock()`` reads the time again
        (a robot stamps its state when the tick's computation is done)."""
        return []
