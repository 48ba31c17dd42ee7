"""TCP ports and endpoints, by plain sockets: a free port, whether one is taken, whether
something listens at an endpoint (so that a command that needs a hub says so at once, not
after Zenoh's connect timeout).  Nothing here speaks Zenoh."""

from __future__ import annotations

import socket
import time

__all__ = ["free_port", "port_free", "reachable", "wait_for_port", "parse_endpoint",
           "port_open"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (tests and launches pick their own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """True if nothing listens on ``host:port`` (this process can bind it now)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def reachable(endpoints: list[str], deadline_s: float = 2.0) -> bool:
    """True if a TCP connection to one of ``endpoints`` (``tcp/HOST:PORT``, ``tls/...``)
    succeeds within the deadline: something listens there (a command that needs a hub
    now says so at once instead of waiting for Zenoh's connect timeout)."""
    end = time.monotonic() + deadline_s
    hosts = []
    for e in endpoints:
        proto, _, addr = e.partition("/")
        host, _, port = addr.rpartition(":")
        if proto != "tcp":
            return True  # (a TLS listener holds back its next connection after a bare probe)
        if port.isdigit():
            hosts.append((host.strip("[]"), int(port)))
    if not hosts:
        return True  # not a TCP address: let Zenoh tell
    while True:
        for host, port in hosts:
            try:
                with socket.create_connection((host, port), timeout=0.2):
                    return True
            except OSError:
                pass
        if time.monotonic() >= end:
            return False
        time.sleep(0.05)


def wait_for_port(host: str, port: int, deadline_s: float) -> bool:
    """Poll a TCP connect until the hub listens or the deadline passes (startup only)."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def parse_endpoint(ep: str) -> tuple[str, str, int]:
    """``tcp/HOST:PORT`` -> (proto, host, port); ValueError if it is not one.  IPv6 hosts
    in brackets (``tls/[::1]:7447``)."""
    proto, sep, rest = ep.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, colon, port = rest.rpartition(":")
    if not sep or not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"not an endpoint: {ep!r}")
    return proto, host.strip("[]"), int(port)


def port_open(host: str, port: int, timeout_s: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False
