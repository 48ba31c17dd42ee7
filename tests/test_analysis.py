"""``swarm analyze``: the summary and figures of a run from its MCAP log alone."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from swarm.launch.cli import main
from swarm.log.analysis import analyze, run_parameters
from swarm.log.figures import FIGURES, draw_figures
from swarm.log.mcaplog import LogError, read_raw
from swarm.mission.scenario import EXAMPLES_DIR

SCENARIO = str(EXAMPLES_DIR / "paper-4-robots.toml")


@pytest.fixture(scope="module")
def twin_log(tmp_path_factory):
    """A recorded lockstep run of the paper's first trial and the summary sim printed."""
    d = tmp_path_factory.mktemp("twin")
    log, js = d / "run.mcap", d / "run.json"
    rc = main(["sim", SCENARIO, "--record", str(log), "--json", str(js), "-q"])
    assert rc == 0
    return log, json.loads(js.read_text())


def test_analyze_agrees_with_the_sim_summary(twin_log):
    log, sim = twin_log
    assert sim["record"] == str(log)
    summary, traces = analyze(log)
    for k in ("converged", "collisions", "robots", "qp", "collision_pairs", "final_error"):
        assert summary[k] == sim[k], k
    assert summary["converged"] and summary["robots"] == 4
    assert summary["time_to_converge_s"] == pytest.approx(sim["time_to_converge_s"], abs=1e-3)
    assert summary["min_separation_m"] == pytest.approx(sim["min_separation_m"], abs=1e-4)
    assert summary["messages"] == len(read_raw(log))
    assert summary["messages_invalid"] == 0
    assert summary["scenario"] == "paper-4-robots" and summary["seed"] == sim["seed"]
    # every robot tick of the twin is in the log, once
    assert sum(tr.t.size for tr in traces.robots.values()) == sim["robot_ticks"]
    for tr in traces.robots.values():
        assert np.array_equal(tr.seq, np.arange(1, tr.seq.size + 1))
        assert np.all(np.diff(tr.t) > 0)
    # rho and the tolerances came from the metadata record
    assert traces.rho == pytest.approx(0.25)
    assert run_parameters(read_raw(log).info) == (0.25, (0.05, 0.05, 0.05), 1.0)
    e = traces.error[0]["e"]
    assert np.all(np.abs(e[-1]) <= 0.05)  # the error trace ends inside the tolerance
    t, d = traces.closest_approach()
    assert t.size > 10 and np.nanmin(d) > 2 * traces.rho


def test_defaults_without_metadata():
    assert run_parameters({}) == (0.25, (0.05, 0.05, 0.05), 1.0)
    assert run_parameters({"rho_m": "nan", "tolerance": "[1]"})[0:2] == (0.25, (0.05,) * 3)


def test_cli_analyze_json_and_plots(twin_log, tmp_path, capsys):
    log, sim = twin_log
    out, plots = tmp_path / "a.json", tmp_path / "plots"
    assert main(["analyze", str(log), "--json", str(out), "--plots", str(plots), "-q"]) == 0
    got = json.loads(out.read_text())
    assert got["converged"] == sim["converged"] and got["qp"] == sim["qp"]
    written = sorted(p.name for p in plots.iterdir())
    assert written == sorted(f"{stem}.png" for stem in FIGURES)
    for name in written:
        head = (plots / name).read_bytes()[:8]
        assert head == b"\x89PNG\r\n\x1a\n"
        assert (plots / name).stat().st_size > 5000
    assert "swarm analyze" in capsys.readouterr().out


def test_draw_figures_on_an_empty_trace(tmp_path):
    from swarm.log.analysis import Traces

    assert draw_figures(Traces(path="x", t0_ns=0, rho=0.25, tolerance=(0.05,) * 3),
                        tmp_path) == []


@pytest.mark.parametrize("damage", ["random", "empty", "truncated", "missing"])
def test_cli_bad_log_is_one_line_and_exit_2(twin_log, tmp_path, capsys, damage):
    log, _ = twin_log
    bad = tmp_path / "bad.mcap"
    if damage == "random":
        bad.write_bytes(os.urandom(2000))
    elif damage == "empty":
        bad.write_bytes(b"")
    elif damage == "truncated":
        shutil.copyfile(log, bad)
        with open(bad, "r+b") as f:
            f.truncate(os.path.getsize(log) // 2)
    capsys.readouterr()
    assert main(["analyze", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and str(bad) in err
    if damage == "truncated":
        assert "swarm recover" in err
        with pytest.raises(LogError):
            analyze(bad)


def test_cli_recover_and_export(twin_log, tmp_path, capsys):
    log, sim = twin_log
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(log, cut)
    with open(cut, "r+b") as f:
        f.truncate(os.path.getsize(log) - 100)  # the summary is lost, every chunk intact
    capsys.readouterr()
    assert main(["recover", str(cut)]) == 0
    assert "recovered" in capsys.readouterr().out
    fixed = tmp_path / "cut.recovered.mcap"
    summary, _ = analyze(fixed)
    assert summary["qp"] == sim["qp"] and summary["converged"]
    assert main(["export", str(log), str(tmp_path / "j.mcap")]) == 0
    assert main(["export", str(tmp_path / "nope.mcap"), str(tmp_path / "k.mcap")]) == 2


def test_a_state_sent_twice_is_counted_once_however_far_apart_its_copies_come(twin_log):
    """A robot that moves to another cell sends that tick's state to its old cell too;
    a summary that hears every cell gets both copies, maybe with others between."""
    from swarm.log.mcaplog import read_messages
    from swarm.log.summary import SummaryBuilder

    log, _ = twin_log
    states, seen = [], set()
    for _, _, m, _, _ in read_messages(log, kinds=("robot_state",)):
        if (m["id"], m["seq"]) not in seen:  # the log holds the twin's own copies too
            seen.add((m["id"], m["seq"]))
            states.append(m)
    once = SummaryBuilder(0.15, (0.05, 0.05, 0.05), 1.0, states[0]["t_ns"])
    twice = SummaryBuilder(0.15, (0.05, 0.05, 0.05), 1.0, states[0]["t_ns"])
    for m in states:
        assert once.robot_state(m)
    fed = [twice.robot_state(m) for m in states[:40]]
    fed += [twice.robot_state(m) for m in states[20:]]  # 20 copies, 20 messages late
    assert fed.count(False) == 20 and all(fed[:40])
    assert twice.ticks == once.ticks and twice.qp == once.qp
    assert twice.timed_ticks == once.timed_ticks and twice.on_time == once.on_time


def test_recent_seqs_tell_copies_apart_in_any_order_and_per_robot():
    from swarm.log.summary import RecentSeqs

    r = RecentSeqs(keep=8)
    assert [r.first(1, s) for s in (5, 6, 4, 6, 5)] == [True, True, True, False, False]
    assert r.first(2, 5)  # another robot's seq 5
    for s in range(7, 40):
        assert r.first(1, s)
    assert not r.first(1, 39) and not r.first(1, 32)  # among the newest kept
