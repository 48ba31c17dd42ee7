"""One summary, whoever computes it: ``swarm analyze`` of a log agrees with the run that
wrote it, for the twin on every example scenario and for the emulator with a split, a
merge and faults (swarm/log/summary.py fed by the twin, the launcher and the analysis)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from helpers_proc import ROOT, end_process

from swarm.log.analysis import analyze
from swarm.log.mcaplog import McapRecorder, run_metadata
from swarm.mission.faults import parse_fault_args
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.net.ports import free_port
from swarm.sim.twin import run_twin

EXAMPLES = sorted(p.stem for p in EXAMPLES_DIR.glob("*.toml"))
SAME = ("robots", "converged", "collisions", "min_separation_m", "splits", "merges",
        "groups", "faults", "dropped", "frozen", "drop_detected_s", "messages_lost",
        "final_error", "qp", "stalls", "stalled", "detours", "min_wall_clearance_m",
        "wall_contacts", "estimate_error")


def _agree(ran: dict, logged: dict) -> None:
    for k in SAME:
        assert logged[k] == ran[k], (k, logged[k], ran[k])
    if ran["converged"]:
        assert abs(logged["time_to_converge_s"] - ran["time_to_converge_s"]) <= 0.1


@pytest.mark.slow
@pytest.mark.parametrize("name", EXAMPLES)
def test_analyze_of_a_twin_log_agrees_with_sim(tmp_path, name):
    sc = load_scenario(name)
    log = tmp_path / f"{name}.mcap"
    faults = None
    if name == "paper-20-robots":  # and a run with faults of every kind the twin has
        faults = parse_fault_args(sc.robots, sc.seed, latency="20:10", loss="0.02",
                                  drops=["random:2@4"], freezes=["3@5"],
                                  kill_observer=["6:1"])
    with McapRecorder(log, metadata=run_metadata(sc, ["test"], "sim")) as rec:
        ran = run_twin(sc, sink=rec.write_message, faults=faults).summary
    logged, _ = analyze(log)
    _agree(ran, logged)


@pytest.mark.parametrize("name", ["paper-4-robots", "paper-corridor-7"])
def test_analyze_of_a_consensus_twin_log_agrees_with_sim(tmp_path, name):
    """Consensus mode: the truth from the positions, and the robots' estimates against
    it, computed alike from the log."""
    sc = load_scenario(name).with_overrides(estimator="consensus")
    log = tmp_path / f"{name}.mcap"
    with McapRecorder(log, metadata=run_metadata(sc, ["test"], "sim")) as rec:
        ran = run_twin(sc, sink=rec.write_message).summary
    logged, traces = analyze(log)
    _agree(ran, logged)
    assert ran["estimate_error"] is not None and ran["converged"]
    assert traces.estimate_errors[0].size == ran["estimate_error"]["samples"]


@pytest.mark.slow
def test_analyze_of_an_emulator_log_with_split_merge_and_faults_agrees_with_launch(tmp_path):
    log, out = tmp_path / "run.mcap", tmp_path / "run.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm", "launch", "split-auction", "--headless", "--record",
         str(log), "--json", str(out), "--port", str(free_port()), "--latency", "10:5",
         "--drop", "5@3"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(300)
    finally:
        end_process(proc)
    ran = json.loads(out.read_text())
    assert ran["splits"] == 1 and ran["merges"] == 1 and ran["dropped"] == [5]
    logged, _ = analyze(log)
    # the launcher's own counters (its bus, its children) are not in the log
    _agree(ran, logged)
    assert logged["net_latency_ms"] == ran["net_latency_ms"]
    assert logged["messages_invalid_by"]["agents"] == ran["messages_invalid_by"]["agents"]


@pytest.mark.parametrize("name", ["paper-4-robots", "paper-20-robots"])
def test_the_summary_agrees_with_the_twins_own_truth(name):
    """Not a round trip through one builder: the summary, read off the messages, against
    what the twin knows without them (its true abstract state every tick, its true
    bodies every 10 ms)."""
    from swarm.core.abstraction import abstract_error, error_within

    sc = load_scenario(name)
    res = run_twin(sc, trace=True)
    s = res.summary
    t, x = res.trace["t"], res.trace["x"]
    goal = sc.goals[-1].x
    inside = np.array([error_within(abstract_error(goal, xi), sc.tolerance) for xi in x])
    # the start of the last run of ticks within tolerance that lasted hold_s
    k = len(inside)
    while k > 0 and inside[k - 1]:
        k -= 1
    assert t[-1] - t[k] >= sc.hold_s - 0.2
    assert s["converged"]
    # the observer samples at 20 Hz and its states age on the way: within a few samples
    assert abs(s["time_to_converge_s"] - t[k]) <= 0.3
    np.testing.assert_allclose(s["final_error"], abstract_error(goal, x[-1]), atol=0.02)
    # the published states' closest approach against the true bodies'
    assert abs(s["min_separation_m"] - s["min_separation_true_m"]) <= 0.03
    assert s["collisions"] == s["collisions_true"] == 0


def test_every_key_a_run_emits_is_documented(tmp_path):
    """docs/summary.md names every key of a twin run's summary (a trajectory, consensus
    and faults included), and the keys ``swarm analyze`` adds."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "summary.md").read_text()
    sc = load_scenario("trajectory-circle").with_overrides(robots=8, duration_s=6.0,
                                                           estimator="consensus")
    faults = parse_fault_args(sc.robots, sc.seed, latency="20:10", loss="0.02",
                              drops=["3@4"], freezes=None, kill_observer=None)
    log = tmp_path / "run.mcap"
    with McapRecorder(log, metadata=run_metadata(sc, ["test"], "sim")) as rec:
        ran = run_twin(sc, sink=rec.write_message, faults=faults).summary
    logged, _ = analyze(log)
    missing = sorted(k for k in {*ran, *logged} if f"`{k}`" not in doc)
    assert not missing, f"docs/summary.md does not document {missing}"
