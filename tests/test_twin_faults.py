"""Faults in the lockstep twin: the options of ``swarm launch`` with the same meaning, on
the in-memory bus, deterministic for a seed (swarm/sim/twin.py, swarm/net/memory.py)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from swarm.launch.cli import main
from swarm.mission.faults import FaultError, parse_fault_args
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario
from swarm.sim.twin import run_twin

PAPER20 = EXAMPLES_DIR / "paper-20-robots.toml"


def _plan(sc, **kw):
    return parse_fault_args(sc.robots, sc.seed, **kw)


def _poses(res) -> str:
    return hashlib.sha256(np.ascontiguousarray(res.final_poses).tobytes()).hexdigest()


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k != "wall_time_s"} == \
        {k: v for k, v in b.items() if k != "wall_time_s"}


FAULTS = dict(latency="50:20", loss="0.05", drops=["random:2@3"], freezes=["5@4"],
              kill_observer=["6:1"])


@pytest.mark.slow
def test_a_run_with_faults_is_the_same_run_twice_and_not_the_same_as_without():
    sc = load_scenario(PAPER20).with_overrides(duration_s=10.0)
    a = run_twin(sc, faults=_plan(sc, **FAULTS), stop_when_converged=False)
    b = run_twin(sc, faults=_plan(sc, **FAULTS), stop_when_converged=False)
    assert _same(a.summary, b.summary)
    assert _poses(a) == _poses(b)
    plain = run_twin(sc, stop_when_converged=False)
    assert _poses(plain) != _poses(a)
    other = run_twin(sc, faults=_plan(sc, **{**FAULTS, "loss": "0.06"}),
                     stop_when_converged=False)
    assert _poses(other) != _poses(a)  # the loss draws change what the robots hear


@pytest.mark.slow
def test_the_summary_says_what_was_injected_and_what_it_did():
    sc = load_scenario(PAPER20).with_overrides(duration_s=10.0)
    plan = _plan(sc, **FAULTS)
    s = run_twin(sc, faults=plan, stop_when_converged=False).summary
    dropped = plan.dropped_ids
    assert s["dropped"] == dropped and len(dropped) == 2 and s["frozen"] == [5]
    assert s["faults"] == plan.describe()
    # a killed robot leaves the observer's next abstract state (50 ms), a frozen one once
    # its token lapses with the 2 s lease (a late robot is never counted gone): at 6 s,
    # while the observer is down (6 to 7 s), so its first state after the restart is the
    # first without robot 5
    detected = s["drop_detected_s"]
    assert set(detected) == {str(r) for r in dropped} | {"5"}
    assert all(0 < detected[str(r)] <= 0.051 for r in dropped)
    assert 3.0 <= detected["5"] <= 3.0 + 0.1
    # 5 % of the states of the robots that kept publishing were lost, and counted
    ticks = s["robot_ticks"]
    assert 0.03 * ticks < s["messages_lost"] < 0.07 * ticks
    # a neighbour's state is 50 +- 20 ms older when it is read at the receiver's tick
    # than without the fault (where it is only the wait for that tick)
    plain = run_twin(sc, stop_when_converged=False).summary
    rr, rr0 = (x["net_latency_ms"]["robot_to_robot"]["median"] for x in (s, plain))
    assert 40 <= rr - rr0 <= 60
    # the observer was gone for a second: the robots stopped on the watchdog, and safe
    assert s["qp"]["watchdog_stops"] > 0
    assert s["collisions"] == 0 and s["collisions_true"] == 0


def test_a_hub_fault_has_no_meaning_in_the_twin(capsys):
    sc = load_scenario(EXAMPLES_DIR / "paper-4-robots.toml")
    with pytest.raises(FaultError, match="no hub"):
        run_twin(sc, faults=_plan(sc, kill_hub=["2:1"]))
    assert main(["sim", "paper-4-robots", "-q", "--kill-hub", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --kill-hub has no meaning in the twin: it has no hub"]


def test_sim_takes_the_fault_options_of_launch(tmp_path):
    out = tmp_path / "s.json"
    rc = main(["sim", "paper-4-robots", "-q", "--duration", "6", "--drop", "3@2",
               "--fault", "1:latency=30,loss=0.1", "--json", str(out)])
    s = json.loads(out.read_text())
    assert rc in (0, 1)
    assert s["dropped"] == [3]
    assert s["faults"] == ["robot 1: latency 30+-0 ms, loss 10%", "drop robot 3 at 2 s"]
    assert s["messages_lost"] > 0
