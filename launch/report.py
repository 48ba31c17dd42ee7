"""Printing summaries and progress with rich."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from rich.console import Console
from rich.table import Table

from swarm.mission.scenario import Scenario

__all__ = ["print_summary", "print_load_verdict", "progress_printer", "format_value"]

_ERR_NAMES = ("mu1", "mu2", "theta", "s1", "s2")


def format_value(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list) and len(v) == 5 and all(isinstance(e, float) for e in v):
        return "  ".join(f"{n}={e:+.3f}" for n, e in zip(_ERR_NAMES, v, strict=True))
    if isinstance(v, dict):
        return ", ".join(f"{k}={format_value(e)}" for k, e in v.items() if e not in (None, 0)) \
            or "-"
    return str(v)


def print_summary(summary: dict, title: str, console: Console | None = None) -> None:
    """The end-of-run table (stdout)."""
    console = console or Console(file=sys.stdout, soft_wrap=True)
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column("key", style="bold")
    table.add_column("value")
    for k, v in summary.items():
        if k in ("collision_pairs", "groups") and not v:
            continue
        table.add_row(k, format_value(v))
    console.print(table)


def print_load_verdict(load: dict | None, console: Console | None = None) -> None:
    """The load's verdict under the summary table (stdout): in bold red when the machine
    did not hold the rate asked (launch/load.py), plain otherwise."""
    if not isinstance(load, dict) or not load.get("verdict") or load.get("overloaded") is None:
        return  # (too little measured to judge)
    console = console or Console(file=sys.stdout, soft_wrap=True)
    console.print(load["verdict"], style="bold red" if load.get("overloaded") else None,
                  highlight=False)


class ProgressLine:
    """One progress line on stderr: on a terminal, one line updated in place (a few times
    a second); written to a file or a pipe, plain lines (one a second) with no control
    characters."""

    def __init__(self, stream=None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = 0.25 if self.tty else 1.0
        self._last = -1e9
        self._width = 0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self) -> None:
        """End the updated line (on a terminal), so that what follows starts afresh."""
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


_UNITS = ("m", "m", "rad", "m2", "m2")


def error_text(err) -> str:
    """An error x_des - x in words: ``error mu1 +0.123 m  mu2 ...``."""
    return "error " + "  ".join(f"{n} {e:+.3f} {u}"
                                for n, e, u in zip(_ERR_NAMES, err, _UNITS, strict=True))


def progress_printer(sc: Scenario, line: ProgressLine | None = None
                     ) -> Callable[[float, dict], None]:
    """The twin's progress: simulated time and the main group's error x_des - x."""
    line = line or ProgressLine()

    def show(t: float, status: dict) -> None:
        err = status.get("error")
        txt = "waiting for the abstract state" if err is None else error_text(err)
        line.show(f"t={t:6.1f}/{sc.duration_s:.0f} s  {txt}")

    show.done = line.done  # type: ignore[attr-defined]
    return show


#: How long a robot may be quiet before a dashboard calls it silent.
SILENT_S = 1.0


def fault_status(kind: str) -> str:
    """The dashboards' word for a robot a fault event stopped ("drop", "freeze", or
    "stall-robot": for a while, until its "resume-robot")."""
    return {"drop": "dropped", "stall-robot": "stalled"}.get(kind, "frozen")


def robot_status(m: dict, now_ns: int, fault: str | None = None) -> str:
    """What a dashboard shows for a robot, from its last state ``m``: the fault that
    stopped it ("dropped", "frozen", "stalled"), "silent" if that state is older than SILENT_S at
    ``now_ns`` (the same clock as its t_ns), else its mode (run, watchdog, detour, ...).
    The launch and the replay dashboards both use it, so a robot reads the same in
    each."""
    if fault:
        return fault
    if (now_ns - m["t_ns"]) * 1e-9 > SILENT_S:
        return "silent"
    return str(m["mode"])
