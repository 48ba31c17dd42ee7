"""Thread priorities (swarm/net/sched.py): a nice value changes one thread, not its process."""

from __future__ import annotations

import sys
import threading

import pytest

from swarm.net.sched import lower_priority, nice_at_least, nice_of, thread_names

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="per-thread nice values are Linux's")


def test_lowering_a_thread_leaves_the_others_alone():
    main = threading.get_native_id()
    before = nice_of(main)
    seen: dict[str, int] = {}

    def worker() -> None:
        tid = threading.get_native_id()
        seen["before"] = nice_of(tid)
        seen["done"] = lower_priority(3)
        seen["after"] = nice_of(tid)
        seen["again"] = lower_priority(0)  # nothing to do
        seen["tid"] = tid

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["done"] and not seen["again"]
    assert seen["after"] == min(19, seen["before"] + 3)
    assert nice_of(main) == before


def test_a_lowered_thread_can_lower_another_by_its_id():
    ready, release = threading.Event(), threading.Event()
    tid: list[int] = []

    def idle() -> None:
        tid.append(threading.get_native_id())
        ready.set()
        release.wait(10)

    t = threading.Thread(target=idle, name="idle")
    t.start()
    try:
        assert ready.wait(10)
        before = nice_of(tid[0])
        assert tid[0] in thread_names()
        assert lower_priority(2, tid[0])
        assert nice_of(tid[0]) == min(19, before + 2)
    finally:
        release.set()
        t.join()


def test_nice_at_least_is_idempotent():
    out: dict[str, object] = {}

    def worker() -> None:
        tid = threading.get_native_id()
        base = nice_of(tid)
        out["first"] = nice_at_least(base + 2, tid)
        out["second"] = nice_at_least(base + 2, tid)  # already there: left alone
        out["lower"] = nice_at_least(base, tid)  # never raises the priority back
        out["nice"], out["want"] = nice_of(tid), min(19, base + 2)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert out["first"] and not out["second"] and not out["lower"]
    assert out["nice"] == out["want"]
