"""The subcommands that run a swarm: ``sim`` (the twin), ``launch`` (the emulator), each
role alone, and ``plan``.

Each role can run alone (``swarm hub``, ``swarm agent --id I``, ``swarm
observer``, ``swarm supervisor``) with ``--connect tcp/HOST:PORT`` and
``--prefix``, so one swarm can span several machines; ``swarm launch`` starts
them all on this one.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from swarm.launch.common import (
    EXIT_FAIL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    LOG_LEVEL_ENV,
    UsageError,
    check_prefix,
    connect_endpoints,
    fault_options,
    fault_plan,
    identity_of,
    int_at_least,
    key_dir,
    net_fault_options,
    net_options,
    positive_float,
    resolve_scenario,
    run_ok,
    scenario_passthrough,
    scope_option,
    secure_options,
    setup_logging,
    start_warnings,
    write_json,
    zenoh_overrides,
)
from swarm.launch.viewing import foxglove_options
from swarm.mission.faults import parse_fault_args
from swarm.net import DEFAULT_PORT
from swarm.nodes.supervisor import START_TIMEOUT_S


def cmd_sim(args: argparse.Namespace) -> int:
    from swarm.launch.report import print_summary, progress_printer
    from swarm.sim.twin import run_twin

    sc = resolve_scenario(args)
    plan = fault_plan(args, sc)
    start_warnings(sc, plan)
    sink = None
    recorder = viewer = None
    if getattr(args, "record", None):
        from swarm.launch.viewing import viewer_metadata
        from swarm.log.mcaplog import McapRecorder, run_metadata
        from swarm.log.viewer import SceneInfo, ViewerFeed, ViewerFile, viewer_path_for

        md = run_metadata(sc, sys.argv, "sim", extra=viewer_metadata(sc))
        try:
            recorder = McapRecorder(args.record, metadata=md)
            if not args.no_viewer:
                viewer = ViewerFile(viewer_path_for(args.record),
                                    metadata={**md, "raw_log": str(args.record)})
        except OSError as exc:
            if recorder is not None:
                recorder.close()
            raise UsageError(f"cannot write {args.record}: {exc.strerror or exc}") from None
        sink = recorder.write_message
        if viewer is not None:
            feed = ViewerFeed(SceneInfo.from_metadata(md), [viewer])

            def sink(key: str, msg: dict, recv_ns: int) -> None:
                recorder.write_message(key, msg, recv_ns)
                feed.write_message(key, msg, recv_ns)
    progress = None if args.quiet else progress_printer(sc)
    try:
        result = run_twin(sc, sink=sink, progress=progress, faults=plan, scope=args.scope)
    finally:
        for f in (recorder, viewer):
            if f is not None:
                f.close()
        if progress is not None:
            progress.done()
    summary = result.summary
    if recorder is not None:
        summary["record"] = str(args.record)
    if viewer is not None:
        summary["viewer"] = str(viewer.path)
    write_json(args.json, summary)
    print_summary(summary, title=f"swarm sim: {sc.name} ({sc.robots} robots, seed {sc.seed})")
    return EXIT_OK if run_ok(summary) else EXIT_FAIL


# --- roles -----------------------------------------------------------------------------

def cmd_hub(args: argparse.Namespace) -> int:
    from swarm.net.ports import free_port, parse_endpoint
    from swarm.net.security import acl_config
    from swarm.net.signals import stop_on_signals
    from swarm.net.zenoh_bus import run_hub

    if not 0 <= args.port < 65536:
        raise UsageError(f"--port must be in 0..65535, 0 for a free one (got {args.port})")
    port = args.port or free_port(args.host)
    check_prefix(args.prefix)
    kd = key_dir(args)
    identity = acl = None
    proto = "tcp"
    if kd is not None:
        identity = kd.identity("hub", args.hub_id)
        acl = acl_config(args.prefix, kd.robots, kd.hubs)
        proto = "tls"
    for e in args.connect or []:
        try:
            other, _, _ = parse_endpoint(e)
        except ValueError:
            other = ""
        if other != proto:
            raise UsageError(f"--connect of a {'secure' if kd else 'plain'} hub must look like "
                             f"{proto}/HOST:PORT (got {e!r})")
    overrides = zenoh_overrides(args)
    stop = stop_on_signals()

    def ready(zid: str) -> None:
        what = f" as hub-{args.hub_id} (mutual TLS, access control for prefix " \
               f"{args.prefix})" if kd else ""
        print(f"hub {zid} listening on {proto}/{args.host}:{port}{what}",
              file=sys.stderr, flush=True)

    run_hub(port, args.host, stop, connect=args.connect, identity=identity, acl=acl,
            overrides=overrides, on_ready=ready, skew_ns=round(args.clock_skew * 1e6))
    return EXIT_OK


def cmd_agent(args: argparse.Namespace) -> int:
    import dataclasses

    from swarm.agents.agent import run_agent
    from swarm.nodes.from_scenario import robot_config

    sc = resolve_scenario(args)
    connect = connect_endpoints(args)
    if not 0 <= args.id < sc.robots:
        raise UsageError(f"--id must be in 0..{sc.robots - 1} for {sc.robots} robots "
                         f"(got {args.id})")
    net = parse_fault_args(sc.robots, sc.seed, latency=args.latency, loss=args.loss).default_net
    cfg = robot_config(sc, args.id, scope=args.scope, cell_m=args.cell, prefix=args.prefix)
    cfg = dataclasses.replace(cfg, latency_probe=args.latency_probe)
    stats = run_agent(cfg, connect, net, io_nice=args.io_nice, duration_s=args.duration,
                      identity=identity_of(args, "agent", args.id),
                      overrides=zenoh_overrides(args), skew_ms=args.clock_skew)
    write_json(args.json, stats)
    return EXIT_OK


def cmd_observer(args: argparse.Namespace) -> int:
    from swarm.nodes.from_scenario import observer_clearance
    from swarm.observer.observer import run_observer

    sc = resolve_scenario(args)
    stats = run_observer(args.prefix, connect_endpoints(args),
                         rate_hz=args.rate_hz or sc.observer_rate_hz,
                         noise_m=sc.observer_noise_m, seed=sc.seed, duration_s=args.duration,
                         identity=identity_of(args, "observer"),
                         overrides=zenoh_overrides(args), clearance=observer_clearance(sc))
    write_json(args.json, stats)
    return EXIT_OK


def cmd_supervisor(args: argparse.Namespace) -> int:
    from swarm.observer.supervisor import run_supervisor

    sc = resolve_scenario(args)
    stats = run_supervisor(sc, args.prefix, connect_endpoints(args),
                           start_timeout_s=args.start_timeout, duration_s=args.duration,
                           identity=identity_of(args, "supervisor"),
                           overrides=zenoh_overrides(args))
    write_json(args.json, stats)
    return EXIT_OK


def cmd_launch(args: argparse.Namespace) -> int:
    from swarm.launch.launcher import LaunchOptions, launch_failed, run_launch
    from swarm.launch.report import print_load_verdict, print_summary

    sc = resolve_scenario(args)
    check_prefix(args.prefix)
    if args.port is not None and not 0 <= args.port < 65536:
        raise UsageError(f"--port must be in 0..65535, 0 for a free one (got {args.port})")
    if args.port:
        from swarm.net.ports import port_free

        if not port_free(args.port):
            raise UsageError(f"port {args.port} on 127.0.0.1 is in use (another program, or "
                             f"another hub, listens there): choose another with --port, or "
                             f"leave it out for a free one")
    scope = args.scope
    plan = fault_plan(args, sc)
    start_warnings(sc, plan)
    os.environ[LOG_LEVEL_ENV] = setup_logging(args)  # the children log as this one does
    from swarm.launch.recording import launch_record_path, run_folder
    from swarm.launch.viewing import check_view_port, live_address

    kd = key_dir(args)
    if kd is not None:  # every identity of the launch must be there, before anything starts
        for role, ident in [("hub", 0), ("launcher", 0), ("observer", 0), ("supervisor", 0),
                            *([("recorder", 0)] if not args.no_record else []),
                            *(("agent", i) for i in range(sc.robots))]:
            kd.identity(role, ident)
    zenoh_overrides(args)  # checked here: one line, before any process starts
    live = live_address(args)
    if live is not None:
        if live[1] == 0:
            from swarm.net.ports import free_port

            live = (live[0], free_port())
        check_view_port(*live)
    record = launch_record_path(args.record, args.no_record, sc.name)
    log_dir = Path(args.logs) if args.logs is not None else run_folder(record, sc.name)
    opts = LaunchOptions(scenario=sc, scenario_args=scenario_passthrough(args), port=args.port,
                         prefix=args.prefix, headless=args.headless, faults=plan,
                         log_dir=log_dir, record=record, viewer=not args.no_viewer, live=live,
                         extra_agent_args=["--scope", scope], probe_every=args.probe_every,
                         secure=None if kd is None else str(kd.path),
                         zenoh_config=args.zenoh_config)
    summary = run_launch(opts)
    summary["scope"] = scope
    write_json(args.json, summary)
    shown = {k: v for k, v in summary.items() if k != "crash_output"}
    if isinstance(shown.get("load"), dict):  # (its verdict: a line of its own, below)
        shown["load"] = {k: v for k, v in shown["load"].items() if k != "verdict"}
    print_summary(shown, title=f"swarm launch: {sc.name} ({sc.robots} robots, seed {sc.seed})")
    print_load_verdict(summary.get("load"))
    _print_crash_output(summary.get("crash_output", {}))
    if summary.get("stopped_because") == "interrupted":
        return EXIT_INTERRUPTED
    if launch_failed(summary):
        return EXIT_FAIL
    return EXIT_OK if run_ok(summary) and not summary.get("crashed") else EXIT_FAIL


def _print_crash_output(tails: dict) -> None:
    """Each crashed process's last lines and where its whole output is (stderr)."""
    for name, t in tails.items():
        print(f"{name} crashed; its last lines (all of its output: {t['output']}):",
              file=sys.stderr)
        for line in t["last_lines"] or ["(no output)"]:
            print(f"  | {line}", file=sys.stderr)


def cmd_plan(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from swarm.core.abstraction import abstract_state, body_coordinates
    from swarm.core.drive import reference_point
    from swarm.core.trajectory import reach_sigmas
    from swarm.mission.groups import planned_goals
    from swarm.mission.planning import plot_plan
    from swarm.mission.scenario import initial_poses, load_scenario
    from swarm.mission.timing import plan_timing

    sc = load_scenario(args.scenario)
    if sc.plan is None:
        raise UsageError(f"{args.scenario}: the scenario has no [plan] table")
    if args.r0 is not None:
        sc = dataclasses.replace(sc, plan=dataclasses.replace(sc.plan, r0=args.r0))
    poses = initial_poses(sc, np.random.default_rng(sc.seed))
    pts = reference_point(poses, sc.robot.offset_m)
    x0 = abstract_state(pts)
    try:
        goals, res = planned_goals(sc, x0)
    except ValueError as exc:
        print(f"swarm plan: {exc}", file=sys.stderr)
        return EXIT_FAIL
    timing = plan_timing(sc, x0, goals, reach_sigmas(body_coordinates(pts, x0), x0))
    console = Console()
    table = Table(title=f"plan for {sc.name}: {len(res.waypoints)} waypoints, cost "
                        f"{res.cost:.3f}, {res.nodes_expanded} nodes expanded, search "
                        f"{res.search_time_s:.3f} s (+ {res.setup_time_s:.3f} s setup)",
                  title_justify="left")
    for col in ("#", "mu1", "mu2", "theta", "s1", "s2"):
        table.add_column(col, justify="right")
    for k, w in enumerate(res.waypoints):
        table.add_row(str(k), *(f"{v:.3f}" for v in w))
    console.print(table)
    if "duration_s" in timing:
        console.print(f"timing min-time: {timing['duration_s']:.1f} s along a "
                      f"{timing['path_m']:.2f} m centroid path (its limit at v_max "
                      f"{timing['limit_s']:.1f} s: {timing['ratio']:.2f}x; every chord at "
                      f"the robots' pace, shape changes and turns included: "
                      f"{timing['chords_s']:.1f} s), {len(timing['knots'])} knots")
    else:
        console.print(f"timing waypoints: one set point after another, a {timing['path_m']:.2f}"
                      f" m centroid path (its limit at v_max {timing['limit_s']:.1f} s)")
    out = {"scenario": sc.name, "r0": sc.plan.r0, "found": res.found, "cost": res.cost,
           "nodes_expanded": res.nodes_expanded, "nodes_admissible": res.nodes_admissible,
           "search_time_s": res.search_time_s, "setup_time_s": res.setup_time_s,
           "waypoints": res.waypoints.tolist(), "timing": timing}
    write_json(args.json, out)
    if args.plot:
        bounds = sc.plan.planner_bounds
        try:
            plot_plan(res, list(sc.obstacles), args.plot, sc.plan.k_sigma, sc.robot.rho, bounds)
        except OSError as exc:
            raise UsageError(f"cannot write {args.plot}: {exc.strerror}") from None
        console.print(f"plot written to {args.plot}")
    return EXIT_OK


def add_subcommands(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Register the subcommands on the ``swarm`` parser, one function each."""
    for add in (_add_sim, _add_launch, _add_plan, _add_hub, _add_agent, _add_observer,
                _add_supervisor):
        add(sub, common)


def _add_sim(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("sim", parents=[common], help="run a scenario in the lockstep twin",
                       description="Run every node of a run (robots, observer, supervisor) "
                                   "in one process on a simulated clock: the same objects as "
                                   "the processes of swarm launch, on an in-memory bus, "
                                   "deterministic for a seed, faults included.")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record every message to FILE.mcap, and the viewer file (Foxglove, "
                        "Lichtblick) to FILE.foxglove.mcap")
    p.add_argument("--no-viewer", action="store_true",
                   help="with --record: the raw log alone, without the viewer file")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    scope_option(p)
    fault_options(p, hub=False)
    p.set_defaults(func=cmd_sim)


def _add_launch(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("launch", parents=[common],
                       help="run a scenario as N agent processes over Zenoh",
                       description="Start a hub (Zenoh router on loopback), the observer, the "
                                   "supervisor and one process per robot; show a live dashboard; "
                                   "stop when converged (after a hold), at --duration or on "
                                   "Ctrl-C; print and write the summary.")
    p.add_argument("--port", type=int, help="hub port (default: a free port)")
    p.add_argument("--prefix", default="swarm", help="key-expression prefix (default: swarm)")
    p.add_argument("--headless", action="store_true", help="no dashboard, a progress line")
    p.add_argument("--logs", metavar="DIR",
                   help="write each child's output to DIR (default: the run folder, the "
                        "log's path without .mcap: runs/<scenario>-<YYYYmmdd-HHMMSS>/)")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record every message to FILE.mcap, and the viewer file to "
                        "FILE.foxglove.mcap (default: runs/<scenario>-<YYYYmmdd-HHMMSS>.mcap)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--no-viewer", action="store_true",
                   help="record the raw log alone, without the viewer file")
    foxglove_options(p)
    scope_option(p)
    secure_options(p)
    p.add_argument("--probe-every", type=int_at_least(1), default=5, metavar="K",
                   help="robots 0, K, 2K, ... time the arrival of each abstract state, for "
                        "net_latency_ms.observer_to_robot (default 5; 1: every robot). A "
                        "probe runs Python for each message as it arrives; the others "
                        "read the abstract state at their tick")
    fault_options(p)
    p.set_defaults(func=cmd_launch)


def _add_plan(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("plan", help="plan the ensemble's motion through obstacles",
                       description="Minimum-energy path in the abstract space (docs/math.md "
                                   "section 9) for a scenario with a [plan] table.")
    p.add_argument("scenario", help="scenario TOML file or example name")
    p.add_argument("--r0", type=positive_float, help="radius of zero energy (overrides)")
    p.add_argument("--plot", metavar="FILE.png", help="draw the plan over the obstacles")
    p.add_argument("--json", metavar="PATH", help="write the plan as JSON")
    p.set_defaults(func=cmd_plan)


def _add_hub(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("hub", help="run the Zenoh router that every process connects to")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"port to listen on (default {DEFAULT_PORT}; 0: a free one, printed)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for other machines)")
    p.add_argument("--connect", action="append", metavar="tcp/HOST:PORT",
                   help="another hub to link to (tls/HOST:PORT with --secure; repeatable). "
                        "This hub then takes its clock from it (docs/security.md)")
    p.add_argument("--prefix", default="swarm",
                   help="the prefix whose keys the access control covers (--secure; "
                        "default: swarm)")
    p.add_argument("--hub-id", type=int_at_least(0), default=0, metavar="K",
                   help="with --secure: this hub's identity, hub-K (default 0)")
    p.add_argument("--clock-skew", type=float, default=0.0, metavar="MS",
                   help="fault injection: this hub's wall clock is MS ms off (a hub linked "
                        "to another must undo it; default 0)")
    secure_options(p)
    p.set_defaults(func=cmd_hub)


def _add_agent(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("agent", parents=[common], help="run one robot process")
    p.add_argument("--id", type=int_at_least(0), required=True, help="robot id (0..N-1)")
    p.add_argument("--scope", choices=("cells", "all"), default="cells",
                   help="receive only the states of the 3 x 3 cells around (default), or "
                        "every robot's state")
    p.add_argument("--cell", type=positive_float, default=1.0, metavar="M",
                   help="cell size in metres for --scope cells (default 1; at least the "
                        "activation reach, about 0.85 m with the paper's robots)")
    p.add_argument("--latency-probe", action="store_true",
                   help="receive the abstract state through a callback and report its "
                        "one-way latency (lat_abstract_ms in the state messages)")
    p.add_argument("--io-nice", type=int_at_least(0), default=5, metavar="N",
                   help="run Zenoh's threads N nice levels below the control loop (Linux; "
                        "default 5, 0: same level)")
    p.add_argument("--clock-skew", type=float, default=0.0, metavar="MS",
                   help="fault injection: this robot's wall clock is MS ms off (the swarm's "
                        "clock must undo it; default 0)")
    net_options(p)
    net_fault_options(p)
    p.set_defaults(func=cmd_agent)


def _add_observer(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("observer", parents=[common],
                       help="run the observer (computes and publishes abstract states)")
    p.add_argument("--rate-hz", type=positive_float, help="observer rate (default: scenario)")
    net_options(p)
    p.set_defaults(func=cmd_observer)


def _add_supervisor(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("supervisor", parents=[common],
                       help="run the supervisor (publishes goals)")
    p.add_argument("--start-timeout", type=positive_float, default=START_TIMEOUT_S,
                   help="start even if not every robot is alive after this many seconds")
    net_options(p)
    p.set_defaults(func=cmd_supervisor)

