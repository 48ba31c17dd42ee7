"""Where ``swarm launch`` records and writes its processes' output, and how it starts and
waits for its recorder.

A run's files share one stem: ``runs/<scenario>-<YYYYmmdd-HHMMSS>.mcap`` is the raw log,
``….foxglove.mcap`` beside it the viewer file, and the folder ``runs/<scenario>-…/``
holds every child process's output (``agent-3.log``, ``observer-0.log``, ...), so that a
crashed process's traceback is kept without ``--logs``.  ``--record FILE.mcap`` moves all
three (``FILE.foxglove.mcap``, ``FILE/``); ``--logs DIR`` moves the output alone.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from swarm.launch.common import UsageError

__all__ = ["launch_record_path", "run_folder", "recorder_args", "wait_for_recorder",
           "tail_lines"]

T = TypeVar("T")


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
        def create(stem: str) -> str:
            with open(f"{stem}.mcap", "xb"):  # exclusive: two launches never share a file
                return f"{stem}.mcap"

        return _first_free(scenario_name, create, ".mcap")
    except OSError as exc:
        raise UsageError(f"cannot write {record or 'runs/'}: {exc.strerror}") from None


def _first_free(scenario_name: str, create: Callable[[str], T], like: str) -> T:
    """``create(stem)`` for the first stem ``runs/<scenario>-<time>[-k]`` it does not
    find taken (it raises FileExistsError for a taken one)."""
    Path("runs").mkdir(exist_ok=True)
    stem = f"runs/{scenario_name}-{time.strftime('%Y%m%d-%H%M%S')}"
    for k in range(1, 1000):
        try:
            return create(stem if k == 1 else f"{stem}-{k}")
        except FileExistsError:
            continue
    raise UsageError(f"cannot find a free name like {stem}{like}")


def run_folder(record: str | None, scenario_name: str) -> Path:
    """The folder of a run's process output: the raw log's path without ``.mcap``, or
    with --no-record a new ``runs/<scenario>-<YYYYmmdd-HHMMSS>/``."""
    try:
        if record:
            folder = Path(record[:-5] if record.endswith(".mcap") else record + ".out")
            folder.mkdir(parents=True, exist_ok=True)
            return folder
        def create(stem: str) -> Path:
            Path(stem).mkdir()
            return Path(stem)

        return _first_free(scenario_name, create, "/")
    except OSError as exc:
        raise UsageError(f"cannot write {record or 'runs/'}: {exc.strerror}") from None


def recorder_args(path: str | None, scenario, prefix: str, net: list[str],
                  viewer: bool = True, live: tuple[str, int] | None = None) -> list[str]:
    """Arguments of ``swarm record`` for the launcher (``net``: --connect/--prefix)."""
    from swarm.launch.viewing import viewer_metadata
    from swarm.log.mcaplog import run_metadata

    md = run_metadata(scenario, sys.argv, "launch", prefix=prefix,
                      extra=viewer_metadata(scenario))
    args = ["record", *([path] if path else []), *net, "--quiet", "--metadata", json.dumps(md)]
    if not viewer:
        args.append("--no-viewer")
    if live is not None:
        args += ["--foxglove", str(live[1]), "--host", live[0]]
    return args


def tail_lines(path: str | Path, n: int = 12, max_bytes: int = 64 << 10) -> list[str]:
    """The last ``n`` lines of a process's output file (empty if it has none)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            data = f.read()
    except OSError:
        return []
    lines = data.decode("utf-8", "replace").splitlines()
    return [ln.rstrip() for ln in lines if ln.strip()][-n:]


def wait_for_recorder(proc: subprocess.Popen, path: str | None, deadline_s: float = 15.0,
                      live: tuple[str, int] | None = None) -> bool:
    """Wait until the recorder has written its header (its subscriber is declared by
    then), or, recording nothing, until its live view listens; False at the deadline.
    Raises RuntimeError if the recorder exits."""
    from swarm.net.ports import wait_for_port

    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the recorder exited with status {proc.returncode} "
                               f"before recording to {path or 'its live view'}")
        if path is None:
            if live is None or wait_for_port(live[0] if live[0] != "0.0.0.0" else "127.0.0.1",
                                             live[1], 0.1):
                return True
            continue
        try:
            if Path(path).stat().st_size > 0:
                return True
        except OSError:
            pass
        time.sleep(0.05)
    return False
