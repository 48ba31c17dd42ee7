"""Printing summaries and progress with rich."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from rich.console import Console
from rich.table import Table

from swarm.mission.scenario import Scenario

__all__ = ["print_summary", "progress_printer", "format_value"]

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


def progress_printer(sc: Scenario) -> Callable[[float, dict], None]:
    """A one-line progress report on stderr, at most a few times a second."""
    console = Console(file=sys.stderr)
    last = [0.0]

    def show(t: float, status: dict) -> None:
        now = time.monotonic()
        if now - last[0] < 0.25:
            return
        last[0] = now
        err = status.get("error")
        txt = "waiting for the abstract state" if err is None else \
            "  ".join(f"{n}={e:+.3f}" for n, e in zip(_ERR_NAMES, err, strict=True))
        console.print(f"[dim]t={t:6.1f}/{sc.duration_s:.0f} s[/]  {txt}", highlight=False)

    return show
