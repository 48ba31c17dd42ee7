"""A secure swarm (docs/security.md): its keys, the rights of each role enforced by a real
hub, refused clients that say why at once, a user's Zenoh settings, Zenoh's log."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import threading
import time

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from helpers_proc import EXAMPLES, end_process, swarm_cmd, wait_until

from swarm.launch.cli import main
from swarm.net.errors import HubRefused
from swarm.net.ports import free_port, wait_for_port
from swarm.net.security import (
    LAUNCHER_EVENTS,
    MANIFEST,
    SUPERVISOR_EVENTS,
    KeyDir,
    SecurityError,
    acl_config,
    create_key_dir,
    role_rights,
)
from swarm.net.zenoh_bus import Bus
from swarm.wire import WireError, decode, encode, event_msg, goal_msg, key_matches, keys


@pytest.fixture(scope="module")
def keydir(tmp_path_factory):
    return create_key_dir(tmp_path_factory.mktemp("keys") / "swarm", robots=6, hubs=2)


@pytest.fixture(scope="module")
def other_keys(tmp_path_factory):
    """Keys of another swarm: another CA."""
    return create_key_dir(tmp_path_factory.mktemp("other") / "k", robots=6, hubs=1)


@pytest.fixture(scope="module")
def secure_hub(keydir, tmp_path_factory):
    """A real secure hub (``swarm hub --secure``), on a free port."""
    port = free_port()
    log = tmp_path_factory.mktemp("hub") / "hub.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(swarm_cmd("hub", "--port", str(port), "--secure",
                                          str(keydir.path)),
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_for_port("127.0.0.1", port, 15.0), log.read_text()
        yield f"tls/127.0.0.1:{port}"
    finally:
        end_process(proc)


# --- keys ----------------------------------------------------------------------------------

def test_keys_init_makes_an_identity_per_role_readable_by_its_owner_only(tmp_path, capsys):
    d = tmp_path / "k"
    assert main(["keys", "init", str(d), "--robots", "3", "--hubs", "2",
                 "--address", "192.0.2.10"]) == 0
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = ["hub-0", "hub-1", "robot-0", "robot-1", "robot-2", "observer", "supervisor",
             "recorder", "launcher"]
    ca = x509.load_pem_x509_certificate((d / "ca.crt").read_bytes())
    assert stat.S_IMODE((d / "ca.key").stat().st_mode) == 0o600
    for name in names:
        key = d / f"{name}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, name
        cert = x509.load_pem_x509_certificate((d / f"{name}.crt").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={name}"
        assert cert.issuer == ca.subject
        # signed by this CA (raises otherwise)
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes,
                               ec.ECDSA(cert.signature_hash_algorithm))
        if name.startswith("hub-"):  # the addresses a client dials are in the certificate
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert "192.0.2.10" in [str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
    assert json.loads((d / MANIFEST).read_text())["robots"] == 3
    # a directory that holds keys is not overwritten by mistake
    assert main(["keys", "init", str(d)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["keys", "init", str(d), "--robots", "4", "--force"]) == 0
    assert KeyDir.load(d).identity("agent", 3).name == "robot-3"


def test_identities_the_key_directory_lacks_are_refused_in_one_line(keydir, tmp_path):
    with pytest.raises(SecurityError, match="robots 0..5"):
        keydir.identity("agent", 6)
    with pytest.raises(SecurityError, match="not a key directory"):
        KeyDir.load(tmp_path)
    loose = tmp_path / "loose"
    kd = create_key_dir(loose, robots=1)
    os.chmod(loose / "robot-0.key", 0o644)
    with pytest.raises(SecurityError, match="chmod 600"):
        kd.identity("agent", 0)


def test_each_role_publishes_only_what_it_speaks_for():
    p = "swarm"

    def may_publish(role, ident, key):
        return any(key_matches(e, key) for e in role_rights(p, role, ident).publish)

    assert may_publish("agent", 3, keys.robot_state(p, 3, (1, 2)))
    assert not may_publish("agent", 3, keys.robot_state(p, 4))
    for role in ("agent", "observer", "launcher", "recorder"):
        assert not may_publish(role, 0, keys.goal(p, 0)), role
        assert not may_publish(role, 0, keys.members(p, 0)), role
    assert may_publish("supervisor", 0, keys.goal(p, 7))
    assert may_publish("observer", 0, keys.abstract(p, 7))
    assert not may_publish("supervisor", 0, keys.abstract(p, 7))
    for kind in SUPERVISOR_EVENTS:
        assert may_publish("supervisor", 0, keys.event(p, kind))
        assert not may_publish("launcher", 0, keys.event(p, kind))
    for kind in LAUNCHER_EVENTS:
        assert may_publish("launcher", 0, keys.event(p, kind))
        assert not may_publish("supervisor", 0, keys.event(p, kind))
    assert role_rights(p, "supervisor").ask == [keys.robot_bids(p)]  # auctions
    assert role_rights(p, "recorder").publish == []
    acl = acl_config(p, 4, 2)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} >= {"robot-0", "robot-3", "supervisor", "hubs"}


def test_an_events_kind_must_be_the_one_its_key_names():
    """The right to publish on event/fault must not be the right to publish a split."""
    ok = encode(event_msg(1, "drop", "drop robot 1", robot=1))
    assert decode(ok, "event", keys.event("swarm", "fault"))["kind"] == "drop"
    for key, kind in ((keys.event("swarm", "fault"), "split-rule"),
                      (keys.event("swarm", "stop"), "start")):
        with pytest.raises(WireError, match="does not match"):
            decode(encode(event_msg(1, kind, "x")), "event", key)


# --- against a real hub ------------------------------------------------------------------------

def test_clients_without_the_swarms_certificate_are_refused_at_once_saying_why(
        secure_hub, keydir, other_keys):
    foreign = other_keys.identity("agent", 3)
    # a certificate of another CA, with this swarm's CA to check the hub: the hub refuses it
    forged = dataclasses.replace(foreign, ca=keydir.identity("agent", 3).ca)
    cases = [
        (None, secure_hub, "requires a client certificate"),
        (forged, secure_hub, "the hub refused this process's certificate"),
        (foreign, secure_hub, "the hub's certificate is not signed by this swarm's CA"),
        (None, secure_hub.replace("tls/", "tcp/"), r"is a secure hub \(TLS\)"),
    ]
    for identity, ep, why in cases:
        t0 = time.monotonic()
        with pytest.raises(HubRefused, match=why) as err:
            Bus(connect=[ep], identity=identity).open()
        assert time.monotonic() - t0 < 6.0  # a short first try, then our own handshake
        assert "\n" not in str(err.value)
    # the same from the command line: one line, exit status 2, no traceback
    t0 = time.monotonic()
    r = subprocess.run(swarm_cmd("observer", "paper-4-robots", "--connect", secure_hub,
                                 "--secure", str(other_keys.path)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "not signed by this swarm's CA" in r.stderr
    assert "Traceback" not in r.stderr and time.monotonic() - t0 < 15


def test_a_robot_speaks_only_for_itself_and_the_supervisor_sets_goals(secure_hub, keydir):
    got: list[str] = []
    tokens: list[str] = []
    lock = threading.Lock()
    watcher = Bus(connect=[secure_hub], identity=keydir.identity("recorder")).open()
    robot3 = Bus(connect=[secure_hub], identity=keydir.identity("agent", 3)).open()
    sup = Bus(connect=[secure_hub], identity=keydir.identity("supervisor")).open()
    try:
        watcher.subscribe_raw(keys.everything("swarm"),
                              lambda k, d, t: (lock.acquire(), got.append(k), lock.release()))
        watcher.watch_alive("agent", lambda ident, up: tokens.append(ident) if up else None)
        forbidden = [keys.robot_state("swarm", 4, (0, 0)), keys.goal("swarm", 0),
                     keys.abstract("swarm", 0), keys.members("swarm", 0)]
        own = keys.robot_state("swarm", 3, (0, 0))
        robot3.declare_alive("agent", 4)  # another robot's token
        robot3.declare_alive("agent", 3)  # its own

        def one_round() -> None:
            for key in forbidden:
                robot3.put_bytes(key, b"spoofed")
            robot3.put_bytes(own, b"mine")

        # until its own state arrives (the watcher's subscription is in place), then once
        # more: what robot 3 sent before that last own state would have arrived before it
        assert wait_until(lambda: (one_round(), own in got)[1], 10.0, 0.1)
        with lock:
            got.clear()
        one_round()
        assert wait_until(lambda: own in got, 5.0)
        assert wait_until(lambda: "3" in tokens, 5.0)
        with lock:
            leaked = [k for k in got if k in forbidden]
        assert leaked == []
        assert "4" not in tokens and "4" not in watcher.alive_now("agent")
        # the supervisor's identity may publish goals: they arrive
        goal = keys.goal("swarm", 0)
        msg = goal_msg(0, 1, 1, [0, 0, 0, 1, 0.5], [1] * 5, 0, True)
        assert wait_until(lambda: (sup.put(goal, msg), goal in got)[1], 5.0, 0.1)
    finally:
        for b in (robot3, sup, watcher):
            b.close()


# --- Zenoh's own settings and log -------------------------------------------------------------

def test_a_users_zenoh_settings_are_checked_and_merged(tmp_path):
    from swarm.net.zenoh_bus import load_zenoh_config, zenoh_config

    good = tmp_path / "z.json5"
    good.write_text("// a comment, as JSON5 allows\n{transport: {link: {tx: {lease: 3456}}}}\n")
    conf = zenoh_config(overrides=load_zenoh_config(good))
    assert conf.get_json("transport/link/tx/lease") == "3456"  # the user's value wins
    bad = tmp_path / "bad.json5"
    bad.write_text("{transport: {link: {tx: {leese: 1}}}}")
    reserved = tmp_path / "mode.json5"
    reserved.write_text('{mode: "peer"}')
    for f, why in ((bad, "transport/link/tx/leese"), (reserved, "set by the command line")):
        r = subprocess.run(swarm_cmd("agent", "paper-4-robots", "--id", "0",
                                     "--zenoh-config", str(f)),
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and why in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_zenohs_log_follows_rust_log(tmp_path):
    def hub_output(env_extra: dict) -> str:
        port = free_port()
        env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"} | env_extra
        proc = subprocess.Popen(swarm_cmd("hub", "--port", str(port)), env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            assert wait_for_port("127.0.0.1", port, 15.0)
        finally:
            end_process(proc)
        return proc.stdout.read().decode()

    quiet = hub_output({})
    loud = hub_output({"RUST_LOG": "info"})
    assert "zenoh" not in quiet.replace("hub ", "").lower()
    assert "zenoh" in loud.lower() and len(loud.splitlines()) > len(quiet.splitlines())


def test_endpoints_and_identities_that_do_not_fit_are_refused_before_anything_starts(
        keydir, tmp_path, capsys):
    few = create_key_dir(tmp_path / "few", robots=3)
    cases = [
        (["agent", "paper-4-robots", "--id", "0", "--connect", "tls/127.0.0.1:1"],
         "needs --secure"),
        (["agent", "paper-4-robots", "--id", "0", "--secure", str(keydir.path), "--connect",
          "tcp/127.0.0.1:1"], "give tls/HOST:PORT"),
        (["agent", "paper-4-robots", "--id", "0", "--connect", "quic/127.0.0.1:1"],
         "--connect must look like"),
        (["launch", "paper-4-robots", "--secure", str(few.path), "--no-record"],
         "no identity for robot 3"),
        (["hub", "--secure", str(keydir.path), "--connect", "tcp/127.0.0.1:1"],
         "must look like tls/HOST:PORT"),
    ]
    for argv, why in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1, (argv, err)


def _an_instance(expr: str) -> str:
    """A key the expression matches (its wildcards filled in)."""
    return "/".join("cell/1/2" if c == "**" else "3" if c == "*" else c
                    for c in expr.split("/"))


@pytest.mark.parametrize("estimator", ["observer", "consensus"])
@pytest.mark.parametrize("scope", ["cells", "all"])
def test_every_node_may_read_what_it_subscribes_to(estimator, scope):
    # a secure hub refuses a subscription its rights do not cover: in consensus mode the
    # robots read each other's estimates (in their cells) and the supervisor the states
    from swarm.mission.scenario import load_scenario
    from swarm.nodes.from_scenario import observer_node, robot_configs, supervisor_node
    from swarm.nodes.robot import RobotNode

    p = "swarm"
    sc = dataclasses.replace(load_scenario(EXAMPLES / "paper-20-robots.toml"),
                             estimator=estimator)

    def readable(role: str, ident: int, subs) -> None:
        rights = role_rights(p, role, ident).read
        for s in subs:
            key = _an_instance(s.key_expr)
            assert any(key_matches(r, key) for r in rights), (role, s.key_expr)

    for cfg in robot_configs(sc, scope=scope, prefix=p)[:3]:
        readable("agent", cfg.rid, RobotNode(cfg).subscriptions())
    readable("supervisor", 0, supervisor_node(sc, p).subscriptions())
    readable("observer", 0, observer_node(sc, p).subscriptions())
