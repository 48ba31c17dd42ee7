"""Consensus mode in the emulator: robot processes that steer by their own estimates
(docs/consensus.md), with the observer a monitor only, and with the observer killed for
good."""

from __future__ import annotations

import pytest
from helpers_proc import EXAMPLES, launch_summary

pytestmark = pytest.mark.slow


def _launch(tmp_path, name: str, *extra: str) -> tuple[int, dict]:
    return launch_summary(tmp_path, str(EXAMPLES / f"{name}.toml"), "--no-record",
                          "--estimator", "consensus", *extra)


def _ok(rc: int, s: dict) -> None:
    assert s["converged"], s["final_error"]
    assert rc == 0 and s["collisions"] == 0 and s["crashed"] == []
    assert s["qp"]["watchdog_stops"] == 0  # nobody waited for an observer
    e = s["estimate_error"]
    assert e is not None and e["samples"] > 100
    assert e["median"]["mu1"] < 0.1 and e["median"]["s1"] < 0.1


def test_four_robot_processes_converge_by_consensus(tmp_path):
    rc, s = _launch(tmp_path, "paper-4-robots", "--duration", "60")
    _ok(rc, s)
    assert s["processes"] == 4


def test_the_observer_killed_for_good_changes_nothing(tmp_path):
    rc, s = _launch(tmp_path, "paper-4-robots", "--duration", "60", "--kill-observer", "2")
    _ok(rc, s)
    assert any("kill observer" in f or "observer" in f for f in s["faults"])


def test_a_split_by_auction_and_a_merge_by_consensus(tmp_path):
    # after the split each subgroup's robots estimate their own subgroup, after the merge
    # the merged group (docs/consensus.md section 5): both get to their goals
    rc, s = _launch(tmp_path, "split-auction")
    _ok(rc, s)
    assert s["splits"] == 1 and s["merges"] == 1
