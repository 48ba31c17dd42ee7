"""How the launcher tells crashed children from ones it stopped (launch/launcher.py)."""

from __future__ import annotations

import subprocess
import sys

from helpers_proc import end_process

from swarm.launch.launcher import Child, Launcher, LaunchOptions, exit_report
from swarm.mission.scenario import load_scenario

CODE = {
    "exits-3": "import sys; sys.exit(3)",
    # ignores SIGTERM: the launcher must kill it at the end and say so
    "deaf": "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(60)",
    "polite": "import time; print('ready', flush=True); time.sleep(60)",
    "killed-by-fault": "import time; print('ready', flush=True); time.sleep(60)",
}


def test_crashes_stop_timeouts_and_clean_stops_are_told_apart():
    launcher = Launcher(LaunchOptions(scenario=load_scenario("paper-4-robots"), scenario_args=[]))
    try:
        for name, code in CODE.items():
            proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                                    stderr=subprocess.DEVNULL)
            launcher.children.append(Child("agent", name, [], proc))
        for c in launcher.children:
            if c.ident == "exits-3":
                c.proc.wait(30)
            else:  # handlers installed before any signal is sent
                assert c.proc.stdout.readline().strip() == b"ready"
        fault = launcher.children[-1]
        fault.killed_on_purpose = True  # as a drop fault marks it
        fault.proc.kill()
        fault.proc.wait(30)
        launcher.stop_all(grace_s=1.0)
        report = exit_report(launcher.children)
        assert report["crashed"] == ["agent-exits-3"]
        assert report["exit_codes"] == {"agent-exits-3": 3}
        assert report["killed_at_stop"] == ["agent-deaf"]
        assert all(c.proc.poll() is not None for c in launcher.children)
    finally:
        for c in launcher.children:
            end_process(c.proc)
