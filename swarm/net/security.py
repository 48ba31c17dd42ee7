"""A secure swarm: its key directory, each process's identity, and the hub's access control
(docs/security.md).

``swarm keys init DIR`` makes a CA and, signed by it, a certificate and key for every
identity of a swarm: each hub (``hub-0``, ``hub-1``, ...), each robot (``robot-{id}``), the
observer, the supervisor, the recorder and the launcher.  The identity is the
certificate's common name.  A hub listens on TLS and demands a client certificate of the
same CA (mutual TLS); its Zenoh access control names the subjects by those common names
and gives each role the rights of :func:`role_rights`, denying everything else.

Pure: file names, the ACL as a dict, and the key directory's files (made with
:mod:`swarm.net.pki`).  Zenoh itself is configured in :mod:`swarm.net.zenoh_bus`.
"""

from __future__ import annotations

import json
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path

from swarm.wire import keys

__all__ = ["SecurityError", "Identity", "KeyDir", "Rights", "role_rights", "acl_config",
           "create_key_dir", "identity_name", "MANIFEST", "ROLES", "SUPERVISOR_EVENTS",
           "LAUNCHER_EVENTS"]

#: The manifest of a key directory (what ``swarm keys init`` made).
MANIFEST = "swarm-keys.json"
_FORMAT = 1

#: The roles that connect to a hub as clients, besides the robots (``agent``).
ROLES = ("observer", "supervisor", "recorder", "launcher")

#: The event kinds each role publishes (docs/wire.md): the right to publish on
#: ``{prefix}/event/{kind}`` is given for these alone; receivers check that an event's
#: kind is the one its key names.
SUPERVISOR_EVENTS = ("start", "split", "split-rule", "merge")
LAUNCHER_EVENTS = ("stop", "fault", "security")

#: Every message type of Zenoh's access control.
_ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecurityError(Exception):
    """A key directory or identity that cannot be used (one line)."""


def identity_name(role: str, ident: int | str = 0) -> str:
    """The common name of a role's certificate: ``robot-{id}``, ``hub-{k}``, or the role."""
    if role == "agent":
        return f"robot-{ident}"
    if role == "hub":
        return f"hub-{ident}"
    if role not in ROLES:
        raise SecurityError(f"no identity for role {role!r}")
    return role


@dataclass(frozen=True)
class Identity:
    """What one process presents to its hub: the swarm's CA, its certificate and key."""

    name: str
    ca: Path
    cert: Path
    key: Path
    hub: bool = False  # a hub: it also listens with this certificate

    def tls_config(self) -> dict:
        """The ``transport/link/tls`` settings of Zenoh for this identity (mutual TLS)."""
        conf = {"root_ca_certificate": str(self.ca), "enable_mtls": True,
                "connect_certificate": str(self.cert), "connect_private_key": str(self.key)}
        if self.hub:
            conf.update(listen_certificate=str(self.cert), listen_private_key=str(self.key))
        return conf


@dataclass
class KeyDir:
    """A key directory made by :func:`create_key_dir` (``swarm keys init``)."""

    path: Path
    robots: int
    hubs: int
    addresses: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, path: str | os.PathLike) -> KeyDir:
        """Read ``DIR/swarm-keys.json`` (SecurityError, one line, if it is not a key
        directory)."""
        p = Path(path)
        man = p / MANIFEST
        if not p.is_dir():
            raise SecurityError(f"--secure {path}: no such directory (make one with "
                                f"'swarm keys init {path}')")
        try:
            m = json.loads(man.read_text())
            if m.get("format") != _FORMAT:
                raise ValueError(f"format {m.get('format')!r}")
            return cls(p, int(m["robots"]), int(m["hubs"]), [str(a) for a in m["addresses"]])
        except FileNotFoundError:
            raise SecurityError(f"--secure {path}: not a key directory (no {MANIFEST}; make "
                                f"one with 'swarm keys init DIR')") from None
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SecurityError(f"--secure {path}: unreadable {MANIFEST} ({exc})") from None

    def identity(self, role: str, ident: int | str = 0) -> Identity:
        """The identity of a role (``agent`` with the robot's id, ``hub`` with its index):
        its files must exist, and its key must be readable by its owner only."""
        name = identity_name(role, ident)
        if role == "agent" and not 0 <= int(ident) < self.robots:
            raise SecurityError(f"--secure {self.path}: no identity for robot {ident} (the "
                                f"keys cover robots 0..{self.robots - 1}; make new ones with "
                                f"'swarm keys init DIR --robots N --force')")
        if role == "hub" and not 0 <= int(ident) < self.hubs:
            raise SecurityError(f"--secure {self.path}: no identity for hub {ident} (the keys "
                                f"cover hubs 0..{self.hubs - 1})")
        ident_ = Identity(name, self.path / "ca.crt", self.path / f"{name}.crt",
                          self.path / f"{name}.key", hub=role == "hub")
        for f in (ident_.ca, ident_.cert, ident_.key):
            if not f.is_file():
                raise SecurityError(f"--secure {self.path}: {f.name} is missing (copy it "
                                    f"from the directory 'swarm keys init' made)")
        check_private(ident_.key)
        return ident_


def check_private(path: Path) -> None:
    """SecurityError unless the key file is readable by its owner only (as ssh does)."""
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise SecurityError(f"{path} is readable by others (mode {mode:04o}): "
                            f"chmod 600 {path}")


# --- rights ----------------------------------------------------------------------------------

@dataclass
class Rights:
    """What one identity may do, as key expressions.

    publish: keys it may put (and delete) on.
    tokens: liveliness tokens it may hold.
    answer: keys of its queryables (and its replies).
    ask: selectors it may query (and get the replies of).
    read: keys it may subscribe to and be delivered (puts, tokens, queries to answer).
    """

    publish: list[str] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    answer: list[str] = field(default_factory=list)
    ask: list[str] = field(default_factory=list)
    read: list[str] = field(default_factory=list)


def role_rights(prefix: str, role: str, ident: int | str = 0) -> Rights:
    """The rights of a role (docs/security.md has the table).

    A robot publishes only under its own ``robot/{id}/...`` keys, holds only its own
    token and answers only on its own queryables; only the supervisor publishes goals
    and memberships and asks for bids; only the observer publishes abstract states and
    bodies; only the launcher publishes run events (stop, faults).  Each role reads what
    it needs; the recorder and the launcher read everything.
    """
    p = prefix
    every_state = keys.robot_states(p)
    if role == "agent":
        return Rights(
            publish=[keys.robot_any(p, ident)],
            tokens=[keys.alive(p, "agent", ident)],
            answer=[keys.robot_bid(p, ident), keys.robot_bodies(p, ident)],
            read=[every_state, keys.robot_estimates(p), keys.all_cell_updates(p),
                  keys.groups(p), keys.events(p), keys.bodies(p),
                  keys.alive_of(p, "agent"), keys.robot_bids(p), keys.robots_bodies(p)])
    if role == "observer":
        return Rights(
            publish=[keys.abstracts(p), keys.bodies(p)],
            tokens=[keys.alive(p, "observer", "*")],
            ask=[keys.robots_bodies(p)],
            read=[every_state, keys.alive_of(p, "agent")])
    if role == "supervisor":
        return Rights(
            publish=[keys.goals(p), keys.trajectories(p), keys.all_members(p),
                     *(keys.event(p, k) for k in SUPERVISOR_EVENTS)],
            tokens=[keys.alive(p, "supervisor", "*")],
            ask=[keys.robot_bids(p)],
            # the states too: in consensus mode a group's state is its robots' estimates
            read=[keys.abstracts(p), every_state, keys.alive_of(p, "agent")])
    if role == "launcher":
        return Rights(
            publish=[*(keys.event(p, k) for k in LAUNCHER_EVENTS), f"{p}/control/**"],
            tokens=[keys.alive(p, "launcher", "*")],
            read=[keys.everything(p), f"{p}/alive/**"])
    if role == "recorder":
        return Rights(tokens=[keys.alive(p, "recorder", "*")],
                      read=[keys.everything(p), f"{p}/alive/**"])
    raise SecurityError(f"no rights for role {role!r}")


def _rule(rid: str, messages: tuple[str, ...], flows: tuple[str, ...],
          key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": list(messages), "flows": list(flows),
            "permission": "allow", "key_exprs": list(key_exprs)}


def acl_config(prefix: str, robots: int, hubs: int) -> dict:
    """Zenoh's ``access_control`` for a hub of a swarm of ``robots`` under ``prefix``:
    deny by default; each identity (subject: its certificate's common name) gets the
    rules of :func:`role_rights`; hubs (linked to each other) may do everything: each hub
    enforces the rights of its own clients."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    clock = [keys.hub_times()]
    # every client: ask its hub the time; be told who declares what (declarations carry
    # no data, and a publisher learns that way whether anyone listens)
    rules.append(_rule("clock", ("query",), ("ingress",), clock))
    rules.append(_rule("clock-reply", ("reply",), ("egress",), clock))
    rules.append(_rule("declarations", ("declare_subscriber", "declare_queryable",
                                        "declare_liveliness_subscriber"), ("egress",),
                       [keys.everything(prefix), f"{prefix}/alive/**"]))
    common = ["clock", "clock-reply", "declarations"]

    def add(sid: str, names: list[str], r: Rights) -> None:
        ids = list(common)

        def put(suffix: str, messages: tuple[str, ...], flows: tuple[str, ...],
                exprs: list[str]) -> None:
            if exprs:
                rules.append(_rule(f"{sid}/{suffix}", messages, flows, exprs))
                ids.append(f"{sid}/{suffix}")

        put("publish", ("put", "delete"), ("ingress",), r.publish)
        put("tokens", ("liveliness_token",), ("ingress",), r.tokens)
        put("answer", ("declare_queryable", "reply"), ("ingress",), r.answer)
        put("ask", ("query",), ("ingress",), r.ask)
        put("replies", ("reply",), ("egress",), r.ask)
        put("subscribe", ("declare_subscriber", "declare_liveliness_subscriber",
                          "liveliness_query"), ("ingress",), r.read)
        put("deliver", ("put", "delete", "liveliness_token", "query"), ("egress",), r.read)
        subjects.append({"id": sid, "cert_common_names": names})
        policies.append({"rules": ids, "subjects": [sid]})

    for i in range(robots):
        add(f"robot-{i}", [identity_name("agent", i)], role_rights(prefix, "agent", i))
    for role in ROLES:
        add(role, [role], role_rights(prefix, role))
    rules.append(_rule("hubs", _ALL_MESSAGES, ("ingress", "egress"),
                       [keys.everything(prefix), f"{prefix}/alive/**", "@swarm/**"]))
    subjects.append({"id": "hubs", "cert_common_names": [identity_name("hub", k)
                                                         for k in range(hubs)]})
    policies.append({"rules": ["hubs"], "subjects": ["hubs"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --- the key directory -----------------------------------------------------------------------

def create_key_dir(path: str | os.PathLike, robots: int, hubs: int = 1,
                   addresses: list[str] | None = None, days: int = 365,
                   force: bool = False) -> KeyDir:
    """Make a swarm's keys in ``path`` (``swarm keys init``): ``ca.crt``/``ca.key``, and a
    ``NAME.crt``/``NAME.key`` pair for every identity, plus the manifest.  Key files are
    0600 and the directory 0700.  A directory that already holds keys is refused unless
    ``force``.

    ``addresses``: where clients reach the hubs (IP addresses or DNS names), besides
    127.0.0.1 and localhost: every hub's certificate is valid for all of them.
    """
    from swarm.net.pki import CertAuthority, make_dir_private, write_private, write_public

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise SecurityError(f"{path} exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise SecurityError(f"{path} is not empty: give --force to make new keys there "
                            f"(every process then needs the new ones)")
    if robots < 1 or hubs < 1:
        raise SecurityError("--robots and --hubs must be at least 1")
    addrs = ["127.0.0.1", "localhost"] + [a for a in addresses or []
                                          if a not in ("127.0.0.1", "localhost")]
    make_dir_private(p)
    for old in p.glob("*.key"):  # --force: no stale identity stays behind
        old.unlink()
    for old in p.glob("*.crt"):
        old.unlink()
    ca = CertAuthority.create(days=days)
    write_public(p / "ca.crt", ca.cert_pem())
    write_private(p / "ca.key", ca.key_pem())
    names = [(identity_name("hub", k), True) for k in range(hubs)]
    names += [(identity_name("agent", i), False) for i in range(robots)]
    names += [(r, False) for r in ROLES]
    for name, server in names:
        cert, key = ca.issue(name, days=days, server=server, addresses=addrs)
        write_public(p / f"{name}.crt", cert)
        write_private(p / f"{name}.key", key)
    man = {"format": _FORMAT, "robots": robots, "hubs": hubs, "addresses": addrs,
           "days": days, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    write_public(p / MANIFEST, (json.dumps(man, indent=2) + "\n").encode())
    return KeyDir(p, robots, hubs, addrs)
