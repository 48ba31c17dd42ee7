"""SIGINT and SIGTERM as an Event that a process's loops wait on (a handler that only
sets a flag while the main thread blocks in Zenoh hangs the process: docs/architecture.md,
"Zenoh, as measured")."""

from __future__ import annotations

import threading
from collections.abc import Callable

__all__ = ["install_stop_handlers", "stop_on_signals"]


def install_stop_handlers(stop: threading.Event) -> Callable[[], None]:
    """Let SIGINT and SIGTERM set ``stop``; returns a function restoring the old handlers.

    A handler that only sets a flag while the main thread blocks in Zenoh hangs the
    process (docs/architecture.md, "Zenoh, as measured"): loops wait on the Event
    instead.  Handlers can only be installed from the main thread; elsewhere (tests)
    nothing is installed.
    """
    import signal

    prev: dict = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            prev[sig] = signal.signal(sig, lambda *_: stop.set())

    def restore() -> None:
        for sig, handler in prev.items():
            signal.signal(sig, handler)

    return restore


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """The Event a process's main loop waits on, set by SIGINT and SIGTERM (for process
    entry points, which never give the handlers back)."""
    stop = stop or threading.Event()
    install_stop_handlers(stop)
    return stop
