"""`swarm sim`: the summary JSON and bad input (one line on stderr, exit status 2)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from swarm.launch.cli import main
from swarm.mission.scenario import EXAMPLES_DIR

PAPER4 = str(EXAMPLES_DIR / "paper-4-robots.toml")
SWARM = Path(sys.executable).with_name("swarm")

QP_KEYS = {"ticks", "solved", "hard_infeasible", "convergence_active", "safety_active"}
TOP_KEYS = {"robots", "converged", "time_to_converge_s", "final_error", "min_separation_m",
            "collisions", "qp", "duration_s"}


def _check_summary(path: Path) -> dict:
    s = json.loads(path.read_text())
    assert TOP_KEYS <= set(s)
    assert QP_KEYS <= set(s["qp"])
    assert s["robots"] == 4 and s["converged"] is True and s["collisions"] == 0
    assert isinstance(s["time_to_converge_s"], float) and s["time_to_converge_s"] > 0
    err = s["final_error"]
    assert isinstance(err, list) and len(err) == 5
    assert all(isinstance(e, float) and math.isfinite(e) for e in err)
    assert s["min_separation_m"] >= 0.5
    assert s["qp"]["ticks"] > 0 and s["qp"]["solved"] <= s["qp"]["ticks"]
    assert 0 < s["duration_s"] <= 60.0
    return s


def test_sim_in_process_writes_the_summary(tmp_path, capsys):
    out = tmp_path / "summary.json"
    assert main(["sim", PAPER4, "--json", str(out), "-q"]) == 0
    s = _check_summary(out)
    assert "swarm sim" in capsys.readouterr().out
    # the overrides reach the run
    out2 = tmp_path / "s2.json"
    rc = main(["sim", PAPER4, "--json", str(out2), "-q", "--seed", "3",
               "--goal", "1,1,0,0.3,0.1"])
    assert rc == 0
    s2 = json.loads(out2.read_text())
    assert s2["final_error"] != s["final_error"]


@pytest.mark.skipif(not SWARM.exists(), reason="console script not installed next to python")
def test_sim_console_script(tmp_path):
    out = tmp_path / "summary.json"
    proc = subprocess.run([str(SWARM), "sim", PAPER4, "--json", str(out), "-q"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    _check_summary(out)
    assert "Traceback" not in proc.stderr


def _bad_file(tmp_path: Path) -> str:
    path = tmp_path / "unknown-key.toml"
    path.write_text(Path(PAPER4).read_text().replace("[robots]", "[robots]\nwheels = 3"))
    return str(path)


BAD_ARGS = [
    ["sim", "no-such-scenario.toml"],
    ["sim", PAPER4, "-n", "2"],
    ["sim", PAPER4, "--goal", "1,2,3,4"],
    ["sim", PAPER4, "--goal", "1,2,0.5,1.0,0"],
    ["sim", PAPER4, "--goal", "1,2,0.5,one,1"],
    ["sim", PAPER4, "--rate", "15:8"],
    ["sim", PAPER4, "--duration", "-1"],
    ["sim", PAPER4, "--frobnicate"],
    ["sim", "BADFILE"],
]


@pytest.mark.parametrize("argv", BAD_ARGS)
def test_bad_input_in_process(argv, tmp_path, capsys):
    argv = [_bad_file(tmp_path) if a == "BADFILE" else a for a in argv]
    assert main(argv + ["-q"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.skipif(not SWARM.exists(), reason="console script not installed next to python")
@pytest.mark.parametrize("argv", [BAD_ARGS[0], BAD_ARGS[1], BAD_ARGS[3], BAD_ARGS[-1]])
def test_bad_input_console_script(argv, tmp_path):
    argv = [_bad_file(tmp_path) if a == "BADFILE" else a for a in argv]
    proc = subprocess.run([str(SWARM), *argv, "-q"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_negative_seed_is_a_usage_error(capsys):
    rc = main(["sim", PAPER4, "--seed", "-1", "-q", "--duration", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
