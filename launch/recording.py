"""Where ``swarm launch`` records, and how it starts and waits for its recorder."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from swarm.launch.common import UsageError

__all__ = ["launch_record_path", "recorder_args", "wait_for_recorder"]


def launch_record_path(record: str | None, no_record: bool, scenario_name: str) -> str | None:
    """The file ``swarm launch`` records into (None: --no-record), created empty now:
    the recorder's first write (header and metadata, after its subscriber is declared)
    is what the launcher waits for.  The default name is
    ``runs/<scenario>-<YYYYmmdd-HHMMSS>.mcap`` (``-2``, ``-3``... if taken)."""
    if no_record:
        if record:
            raise UsageError("give --record FILE or --no-record, not both")
        return None
    try:
        if record:
            p = Path(record)
            if p.is_dir():
                raise UsageError(f"cannot write {record}: is a directory")
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(p, "wb"):
                pass
            return str(p)
        Path("runs").mkdir(exist_ok=True)
        stem = f"runs/{scenario_name}-{time.strftime('%Y%m%d-%H%M%S')}"
        for k in range(1, 1000):
            name = f"{stem}.mcap" if k == 1 else f"{stem}-{k}.mcap"
            try:
                with open(name, "xb"):  # exclusive: two launches never share a file
                    return name
            except FileExistsError:
                continue
        raise UsageError(f"cannot find a free file name like {stem}.mcap")
    except OSError as exc:
        raise UsageError(f"cannot write {record or 'runs/'}: {exc.strerror}") from None


def recorder_args(path: str, scenario, prefix: str, net: list[str]) -> list[str]:
    """Arguments of ``swarm record`` for the launcher (``net``: --connect/--prefix)."""
    from swarm.log.mcaplog import run_metadata

    md = run_metadata(scenario, sys.argv, "launch", prefix=prefix)
    return ["record", path, *net, "--quiet", "--metadata", json.dumps(md)]


def wait_for_recorder(proc: subprocess.Popen, path: str, deadline_s: float = 15.0) -> bool:
    """Wait until the recorder has written its header (its subscriber is declared by
    then); False at the deadline.  Raises RuntimeError if the recorder exits."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the recorder exited with status {proc.returncode} "
                               f"before recording to {path}")
        try:
            if Path(path).stat().st_size > 0:
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False
