"""A hub subprocess for the benchmarks that need only Zenoh (``swarm hub``)."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def running_hub(name: str, deadline_s: float = 30.0, secure: str | None = None,
                prefix: str = "swarm") -> Iterator[int]:
    """Start ``swarm hub`` on a free loopback port, yield the port, end the hub by its
    PID.  Exits with a one-line message if it does not listen within ``deadline_s``.
    ``secure``: a key directory (``swarm keys init``): the hub on TLS with access control
    for ``prefix``."""
    from swarm.net.ports import free_port, wait_for_port

    port = free_port()
    sec = [] if secure is None else ["--secure", secure, "--prefix", prefix]
    hub = subprocess.Popen([sys.executable, "-m", "swarm", "hub", "--port", str(port), *sec],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not wait_for_port("127.0.0.1", port, deadline_s):
            sys.exit(f"{name}: the hub did not start")
        yield port
    finally:
        hub.terminate()
        try:
            hub.wait(10)
        except subprocess.TimeoutExpired:
            hub.kill()
            hub.wait(5)
