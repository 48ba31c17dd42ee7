"""Analysis time of a 10-minute, 20-robot log (README, "Benchmarks": <= 10 s).

Makes the log once with the lockstep twin (paper-20-robots, not stopped at
convergence, every message through McapRecorder.write_message) and caches it
under /tmp; then times ``swarm.log.analysis.analyze`` and splits the time into its
stages: the bulk read, decoding and validating (swarm.wire.decode), and the
SummaryBuilder feed, which this script measures alone on pre-decoded messages.

Usage: python bench/bench_analyze.py [--duration 600] [--robots 20] [--plots DIR]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import msgpack

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from swarm.log.analysis import FEED_KINDS, analyze, run_parameters  # noqa: E402
from swarm.log.figures import draw_figures  # noqa: E402
from swarm.log.mcaplog import LogMessages, McapRecorder, read_raw, run_metadata  # noqa: E402
from swarm.log.summary import SummaryBuilder  # noqa: E402
from swarm.mission.scenario import load_scenario  # noqa: E402
from swarm.sim.twin import run_twin  # noqa: E402

CACHE = Path(os.environ.get("SWARM_BENCH_CACHE", "/tmp/swarm-bench"))


def make_log(duration: float, robots: int, seed: int) -> Path:
    sc = load_scenario("paper-20-robots").with_overrides(robots=robots, duration_s=duration,
                                                         seed=seed)
    path = CACHE / f"{sc.name}-n{robots}-s{seed}-{int(duration)}s.mcap"
    if path.exists():
        return path
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial")
    print(f"making {path} with the twin ({duration:g} s of {robots} robots; this takes "
          "a while, once)...", flush=True)
    t0 = time.perf_counter()
    rec = McapRecorder(tmp, metadata=run_metadata(sc, sys.argv, "sim"))
    try:
        res = run_twin(sc, sink=rec.write_message, stop_when_converged=False)
    finally:
        rec.close()
    tmp.rename(path)
    print(f"  twin: {res.summary['robot_ticks']} robot ticks in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    return path


def python_speed() -> float:
    """ns per iteration of a trivial Python loop: how fast this machine is right now."""
    t0 = time.perf_counter()
    x = 0
    for i in range(1_000_000):
        x += i
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plots", metavar="DIR", help="also time draw_figures into DIR")
    ap.add_argument("--repeat", type=int, default=3, help="analyze() runs (best is reported)")
    args = ap.parse_args()
    path = make_log(args.duration, args.robots, args.seed)
    print(f"bench_analyze: {path.name}, {path.stat().st_size / 1e6:.1f} MB, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
          f"python loop {python_speed():.0f} ns/iteration (about 30 on a desktop)")

    results = {}
    for label, workers in (("with a validating helper process", None), ("in one process", 0)):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            summary, traces = analyze(path, workers=workers)
            times.append(time.perf_counter() - t0)
            del traces
        results[label] = min(times)
        print(f"analyze() {label}: best {min(times):.2f} s, median "
              f"{sorted(times)[len(times) // 2]:.2f} s ({', '.join(f'{t:.2f}' for t in times)}) "
              f"for {summary['messages']} messages  target <= 10 s: "
              f"{'OK' if min(times) <= 10 else 'MISSED'}")
    print(f"  converged {summary['converged']}, collisions {summary['collisions']}, "
          f"robots {summary['robots']}, qp ticks {summary['qp']['ticks']}")

    # the stages, measured apart, in one process
    gc.disable()  # as analyze() does
    t0 = time.perf_counter()
    raw = read_raw(path)
    t_read = time.perf_counter() - t0
    order = raw.order(raw.kind_mask(FEED_KINDS)).tolist()
    t0 = time.perf_counter()
    for i in order:
        msgpack.unpackb(raw.data[i], raw=False, strict_map_key=False)
    t_unpack = time.perf_counter() - t0
    t0 = time.perf_counter()
    msgs = [(kind, m) for _k, kind, m, _lt, _pt in LogMessages(raw, FEED_KINDS, workers=0)]
    t_decode = time.perf_counter() - t0
    rho, tol, hold = run_parameters(raw.info)
    builder = SummaryBuilder(rho, tol, hold, 0)
    t0 = time.perf_counter()
    for kind, m in msgs:
        builder.feed(kind, m)
    t_feed = time.perf_counter() - t0
    gc.enable()
    builder.summary()
    n = len(msgs)
    total = results["in one process"]
    print("stages (one process):")
    print(f"  bulk read (file order)       {t_read:6.2f} s  {t_read / n * 1e6:5.1f} us/msg")
    print(f"  msgpack decoding alone       {t_unpack:6.2f} s  {t_unpack / n * 1e6:5.1f} us/msg")
    print(f"  sort + decode + validate     {t_decode:6.2f} s  {t_decode / n * 1e6:5.1f} us/msg "
          "(swarm.wire.decode)")
    print(f"  SummaryBuilder.feed          {t_feed:6.2f} s  {t_feed / n * 1e6:5.1f} us/msg "
          f"({t_feed / total:.0%} of analyze in one process, "
          f"{t_feed / results['with a validating helper process']:.0%} with the helper)")
    summary, traces = analyze(path) if args.plots else (summary, None)
    if args.plots:
        t0 = time.perf_counter()
        n_robots = len(traces.robots)  # the figures' arrays, built on first use
        print(f"traces for the figures: {time.perf_counter() - t0:.2f} s ({n_robots} robots)")
        t0 = time.perf_counter()
        files = draw_figures(traces, args.plots)
        print(f"draw_figures(): {time.perf_counter() - t0:.2f} s, {len(files)} PNG files in "
              f"{args.plots}")


if __name__ == "__main__":
    main()
