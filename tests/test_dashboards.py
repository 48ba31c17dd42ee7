"""The dashboards say what they show: the replay's groups are states, the launch's are
errors; a robot a fault stopped reads the same in both (launch/report.py robot_status)."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from swarm.launch.cli import main
from swarm.launch.logs_cli import ReplayView
from swarm.launch.report import SILENT_S, robot_status
from swarm.log.mcaplog import read_messages
from swarm.mission.scenario import EXAMPLES_DIR


def _text(renderable) -> str:
    out = io.StringIO()
    Console(file=out, width=200, color_system=None).print(renderable)
    return out.getvalue()


def test_robot_status():
    m = {"t_ns": 10_000_000_000, "mode": "watchdog"}
    assert robot_status(m, m["t_ns"]) == "watchdog"
    assert robot_status(m, m["t_ns"] + int(SILENT_S * 1e9) + 1) == "silent"
    assert robot_status(m, m["t_ns"], "dropped") == "dropped"


@pytest.fixture(scope="module")
def drop_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("dash") / "run.mcap"
    rc = main(["sim", str(EXAMPLES_DIR / "paper-corridor-7.toml"), "--drop", "1@2",
               "--freeze", "2@2.5", "--duration", "5", "--record", str(log), "-q"])
    assert rc in (0, 1)
    return log


def test_replay_view_marks_dropped_and_frozen_robots(drop_log):
    view = ReplayView()
    for _key, kind, m, _lt, _pt in read_messages(drop_log, kinds=ReplayView.KINDS):
        view.feed(kind, m)
    assert view.gone == {1: "dropped", 2: "frozen"}
    text = _text(view.render(5.0, 123))
    assert "groups: state x" in text and "mu1 m" in text and "s1 m2" in text
    cells = [[c.strip() for c in line.strip().strip("│").split("│")]
             for line in text.splitlines() if line.startswith("│")]
    rows = {c[0]: c for c in cells if len(c) == 7}
    assert rows["1"][5] == "dropped" and rows["1"][3] == "-"  # no speed for a body
    assert rows["2"][5] == "frozen"
    assert rows["0"][5] in ("run", "detour") and rows["0"][3] != "-"


def test_launch_dashboard_columns_are_errors():
    from swarm.launch.launcher import _dashboard, _Monitor
    from swarm.mission.scenario import load_scenario

    sc = load_scenario("paper-4-robots")
    mon = _Monitor(sc)
    mon.groups[0] = {"x": [0.0, 0.0, 0.1, 1.0, 0.5], "n": 4}
    mon.goals[0] = [1.0, 0.0, 0.1, 1.0, 0.5]
    text = _text(_dashboard(mon, sc, 3.0))
    assert "error x_des - x" in text and "err mu1 m" in text
    assert "+1.000" in text  # mu1's error, goal minus state
