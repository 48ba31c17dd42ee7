"""What the figures of ``swarm analyze --plots`` draw (swarm/log/figures.py), from twin logs:
every robot at every instant (the last included), obstacles, bodies where they stopped,
retired groups gone, the closest approach without an end jump, theta's error unwrapped,
and the file formats."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from swarm.launch.cli import main
from swarm.log.analysis import Traces, analyze
from swarm.log.figures import (
    DPI,
    FIGURES,
    draw_figures,
    error_series,
    fault_marks,
    latency_series,
    trajectory_frames,
)
from swarm.mission.scenario import EXAMPLES_DIR, load_scenario


def _sim_log(tmp_path_factory, name: str, *extra: str) -> Traces:
    d = tmp_path_factory.mktemp(name)
    log = d / "run.mcap"
    rc = main(["sim", str(EXAMPLES_DIR / f"{name}.toml"), "--record", str(log), "-q", *extra])
    assert rc in (0, 1)  # (a run cut short does not converge; the log is whole)
    return analyze(log)[1]


@pytest.fixture(scope="module")
def paper4(tmp_path_factory) -> Traces:
    return _sim_log(tmp_path_factory, "paper-4-robots")


@pytest.fixture(scope="module")
def dropped(tmp_path_factory) -> Traces:
    """Seven robots in the corridor of obstacles; robot 1 dropped at 3 s, 2 frozen at 4 s."""
    return _sim_log(tmp_path_factory, "paper-corridor-7", "--drop", "1@3", "--freeze", "2@4",
                    "--duration", "8")


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Traces:
    return _sim_log(tmp_path_factory, "split-auction")


def test_the_last_instant_draws_every_robot(paper4):
    frames = trajectory_frames(paper4, 4)
    last = frames[-1]
    assert last.t == pytest.approx(paper4.t_end)
    # robots tick at their own rates: all but one ended before the log's last message
    ends = sorted(tr.t[-1] for tr in paper4.robots.values())
    assert ends[0] < last.t - 1e-6
    for f in frames:
        assert sorted(f.robots) == sorted(paper4.robots)
    for rid, (x, y, status, group) in last.robots.items():
        tr = paper4.robots[rid]
        assert (x, y) == pytest.approx(tuple(tr.p[-1]))  # where it last was
        assert status == "live" and group == 0
    assert sorted(last.ellipses) == [0]


def test_bodies_are_marked_where_and_when_they_stopped(dropped):
    assert dropped.robot_faults[1][0] == "drop" and dropped.robot_faults[2][0] == "freeze"
    assert dropped.robot_faults[1][1] == pytest.approx(3.0, abs=0.1)
    frames = trajectory_frames(dropped, 6)
    for f in frames:
        assert len(f.robots) == 7
        want1 = "dropped" if f.t >= dropped.robot_faults[1][1] else "live"
        want2 = "frozen" if f.t >= dropped.robot_faults[2][1] else "live"
        assert f.robots[1][2] == want1 and f.robots[2][2] == want2
    stop = dropped.robots[1].p[-1]
    assert frames[-1].robots[1][:2] == pytest.approx(tuple(stop))
    assert fault_marks(dropped) == [(pytest.approx(3.0, abs=0.1), "dropped r1"),
                                    (pytest.approx(4.0, abs=0.1), "frozen r2")]


def test_closest_approach_holds_the_last_positions(dropped):
    t, d = dropped.closest_approach()
    last = np.array([tr.p[-1] for tr in dropped.robots.values()])
    i, j = np.triu_indices(len(last), 1)
    final = float(np.min(np.hypot(*(last[i] - last[j]).T)))
    assert t[-1] == pytest.approx(dropped.t_end)
    assert d[-1] == pytest.approx(final, abs=1e-9)
    # no jump at the end: the last step is like the others
    steps = np.abs(np.diff(d[np.isfinite(d)]))
    assert steps[-1] <= max(0.05, 3 * np.percentile(steps, 99))


def test_obstacles_come_from_the_log(dropped):
    sc = load_scenario("paper-corridor-7")
    assert len(dropped.obstacles) == len(sc.obstacles) > 0
    for got, want in zip(dropped.obstacles, sc.obstacles, strict=True):
        assert np.allclose(got, want)


def test_retired_groups_leave_the_figure(split):
    assert set(split.retired) >= {0}  # the parent retires at the split
    t_split = split.retired[0]
    frames = trajectory_frames(split, 12)
    before = [f for f in frames if f.t < t_split]
    after = [f for f in frames if f.t >= t_split]
    assert before and after
    assert all(sorted(f.ellipses) == [0] for f in before)
    for f in after:
        assert 0 not in f.ellipses and f.ellipses
        assert all(not (g in split.retired and f.t >= split.retired[g]) for g in f.ellipses)
    assert [label for _, label in fault_marks(split)][:1] == ["split"]


def test_the_error_figure_has_every_group_over_its_own_life(split, tmp_path, monkeypatch):
    """The parent before the split, both subgroups between the split and the merge, the
    merged group after it: each group's error from its first goal to its retirement."""
    series = error_series(split)
    t_split, merged = split.retired[0], max(series)
    assert {0, merged} < set(series) and len(series) == 4  # 0, two subgroups, the union
    e0 = series[0]["t"]
    assert e0[0] < 1.0 and e0[-1] <= t_split + 0.1  # from the start up to the split
    subs = [g for g in series if g not in (0, merged)]
    for g in subs:  # each subgroup from the split to the merge
        assert series[g]["t"][0] >= t_split - 0.1
        assert series[g]["t"][-1] <= split.retired[g] + 0.1
    assert series[merged]["t"][0] >= max(split.retired[g] for g in subs) - 0.1
    # drawn in the trajectory figure's colour of each group, from t = 0
    from swarm.log.figures import _fig_error

    captured = {}

    def save(fig, out):
        captured["fig"] = fig
        return out

    monkeypatch.setattr("swarm.log.figures._save", save)
    _fig_error(split, tmp_path / "e.png")
    ax = captured["fig"].axes[0]
    colours = {line.get_label(): line.get_color() for line in ax.get_lines()
               if line.get_label().startswith("group")}
    assert colours == {f"group {g}": f"C{g % 10}" for g in series}
    assert ax.get_xlim()[0] == 0.0


def test_theta_error_is_unwrapped():
    t = np.arange(0, 2.0, 0.1)
    theta = np.linspace(-1.2, -2.0, t.size)  # passes -pi/2
    wrapped = np.mod(theta + math.pi / 2, math.pi) - math.pi / 2
    e = [(int(s * 1e9), [0.0, 0.0, w, 0.0, 0.0]) for s, w in zip(t, wrapped, strict=True)]
    traces = Traces(path="x", t0_ns=0, rho=0.25, tolerance=(0.05,) * 3, error_traces={0: e})
    assert np.max(np.abs(np.diff(wrapped))) > 3.0  # the jump the summary's wrap makes
    got = error_series(traces)[0]["e"][:, 2]
    assert np.allclose(got, theta)


def test_latency_legends_are_words(paper4):
    for name in latency_series(paper4):
        assert "_ms" not in name and "lat_" not in name


@pytest.mark.parametrize("fmt", ["png", "svg", "pdf"])
def test_formats_and_resolution(paper4, tmp_path, fmt):
    files = draw_figures(paper4, tmp_path, fmt=fmt)
    assert sorted(p.name for p in files) == sorted(f"{s}.{fmt}" for s in FIGURES)
    head = files[0].read_bytes()[:64]
    if fmt == "png":
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        w, h = struct.unpack(">II", head[16:24])
        assert w >= 8 * DPI - 2 and DPI >= 150  # 8 in wide at 150 dpi
    elif fmt == "svg":
        assert b"<svg" in files[0].read_bytes()[:2000]
    else:
        assert head.startswith(b"%PDF")


def test_cli_format_option(paper4, tmp_path, capsys):
    assert main(["analyze", paper4.path, "--plots", str(tmp_path), "--format", "svg",
                 "--robot", "2", "-q"]) == 0
    assert (tmp_path / "trajectories.svg").exists()
    assert "robot 2:" in (tmp_path / "v_omega.svg").read_text()


def test_the_estimate_error_figure_of_a_consensus_run(tmp_path_factory, paper4, tmp_path):
    from swarm.log.figures import CONSENSUS_FIGURES, estimate_error_series

    cons = _sim_log(tmp_path_factory, "paper-4-robots", "--estimator", "consensus")
    s = estimate_error_series(cons)
    assert s["t"].size > 5 and s["median"].shape == (s["t"].size, 5)
    assert np.all(s["max"] >= s["median"])
    assert np.median(s["median"][-5:]) < 0.05  # settled by the end
    files = draw_figures(cons, tmp_path / "c")
    assert {p.stem for p in files} == set(FIGURES) | set(CONSENSUS_FIGURES)
    assert estimate_error_series(paper4)["t"].size == 0  # observer mode: no such figure
