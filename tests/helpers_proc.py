"""Process helpers for multi-process tests: wait on conditions, clean up by PID."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def swarm_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm", *args]


def wait_until(cond: Callable[[], bool], deadline_s: float, step_s: float = 0.05) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


def children_of(pid: int) -> list[int]:
    """Direct children of a process (Linux /proc)."""
    out: list[int] = []
    task_dir = Path(f"/proc/{pid}/task")
    try:
        for t in task_dir.iterdir():
            try:
                out += [int(c) for c in (t / "children").read_text().split()]
            except OSError:
                pass
    except OSError:
        pass
    return out


def pid_running(pid: int) -> bool:
    """True if the process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def end_process(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL a process we started, and its children."""
    kids = children_of(proc.pid)
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    kill_all([k for k in kids if pid_running(k)])


def launch_summary(tmp_path: Path, *args: str, timeout: float = 240.0) -> tuple[int, dict]:
    """Run ``swarm launch ARGS --headless`` on a free port; its exit status and summary."""
    import json

    from swarm.net.ports import free_port

    out = tmp_path / f"launch-{time.monotonic_ns()}.json"
    proc = subprocess.Popen(
        swarm_cmd("launch", *args, "--headless", "--json", str(out), "--port", str(free_port())),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        cwd=tmp_path)  # the run folder of the processes' output (runs/...) goes there
    try:
        rc = proc.wait(timeout)
    finally:
        end_process(proc)
    return rc, json.loads(out.read_text())
