"""A trajectory followed by robot processes over Zenoh (docs/math.md section 12): each
robot evaluates x_d(t) at its own tick on the swarm's clock, in both estimator modes,
with a skewed robot clock and lossy states.  Loopback only; a free port per run."""

from __future__ import annotations

import json
import subprocess
import tomllib

import pytest
from helpers_proc import EXAMPLES, end_process, swarm_cmd

from swarm.net.ports import free_port

pytestmark = pytest.mark.slow

KNOTS = [(0.0, [0.0, 0.0, 0.0, 1.0, 0.5]), (10.0, [1.5, 0.5, 0.6, 1.2, 0.6]),
         (20.0, [2.5, 1.5, 1.2, 1.0, 0.6])]


def _scenario(tmp_path) -> str:
    raw = tomllib.loads((EXAMPLES / "trajectory-circle.toml").read_text())
    lines = [
        'name = "trajectory-line-8"', "seed = 3", "duration_s = 60.0",
        "[robots]", "count = 8", "start_region = [-1.2, -1.2, 1.2, 1.2]",
        *(f"{k} = {json.dumps(v)}" for k, v in raw["robots"].items()
          if k not in ("count", "start_region")),
        "[trajectory]",
        "knots = [" + ", ".join(f"{{t = {t}, x = {json.dumps(x)}}}" for t, x in KNOTS) + "]",
    ]
    path = tmp_path / "trajectory-line-8.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _launch(tmp_path, *extra: str) -> tuple[int, dict]:
    out = tmp_path / "s.json"
    proc = subprocess.Popen(
        swarm_cmd("launch", _scenario(tmp_path), "--headless", "--json", str(out),
                  "--no-record", "--port", str(free_port()), *extra),
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        rc = proc.wait(240)
    finally:
        end_process(proc)
    assert out.exists(), f"no summary (rc {proc.returncode})"
    return rc, json.loads(out.read_text())


@pytest.mark.parametrize("mode,extra", [
    ("observer", ()),
    ("consensus", ("--clock-skew", "2:80", "--loss", "0.05")),
], ids=["observer", "consensus-skew-loss"])
def test_robot_processes_follow_the_trajectory_to_its_end(tmp_path, mode, extra):
    rc, s = _launch(tmp_path, "--estimator", mode, *extra)
    assert s["converged"] and rc == 0, s
    err = s["tracking_error"]
    assert err is not None
    # bounds that hold on a loaded machine too: the figures (p95 <= 0.10) are
    # measured by bench/bench_trajectory.py; in consensus mode the robots' estimates
    # disagree more when their ticks come late (p95 0.116 m^2 in s1 with two busy loops
    # beside the test, against 0.02-0.07 on a quiet machine)
    b = 0.1 if mode == "observer" else 0.3
    for k in ("mu1", "mu2", "theta", "s1", "s2"):
        assert err[k]["p95"] <= b, (k, err[k])
    # it arrives when the trajectory ends, not long after: lead-in + 20 s + the hold
    assert s["time_to_converge_s"] < 45.0
    assert s["collisions"] == 0
