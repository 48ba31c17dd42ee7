"""Several machines (docs/security.md, "Several machines"): a hub per machine, linked, each
process connected to its own machine's hub, secure; on this machine's loopback, and as the
README's two-machine recipe in two network namespaces joined by a veth pair."""

from __future__ import annotations

import sys

import pytest
from helpers_hubs import netns_unavailable, run_two_hubs, two_machines

from swarm.net.security import create_key_dir

pytestmark = pytest.mark.slow


def _check(s: dict, robots: int) -> None:
    assert s["converged"], s
    assert s["collisions"] == 0
    assert s["robots_seen"] == list(range(robots))
    # every robot on the one swarm clock: the watcher on hub A, robots on A and on B
    assert s["clock"]["robots"] == robots and s["clock"]["error_ms_max"] < 5.0, s["clock"]


def test_two_linked_secure_hubs_with_robots_on_each_converge_as_one_swarm(tmp_path):
    kd = create_key_dir(tmp_path / "keys", robots=4, hubs=2)
    s = run_two_hubs(tmp_path, str(kd.path), "paper-4-robots", 4, on_b=[2, 3], timeout_s=90)
    _check(s, 4)


def test_the_two_machine_recipe_in_two_network_namespaces(tmp_path):
    why = netns_unavailable()
    if why is not None:
        print(f"skipped: {why}", file=sys.stderr)
        pytest.skip(f"network namespaces cannot be made here: {why}")
    with two_machines() as m:
        kd = create_key_dir(tmp_path / "keys", robots=4, hubs=2,
                            addresses=[m.addr_a, m.addr_b])
        # machine B's hub has a wall clock 500 ms off: it must take A's over the link
        s = run_two_hubs(tmp_path, str(kd.path), "paper-4-robots", 4, on_b=[2, 3],
                         machines=m, timeout_s=90, skew_b_ms=500.0)
    _check(s, 4)
