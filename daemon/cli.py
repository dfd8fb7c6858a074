"""The ``ftbridge`` command line: argument parsing only; each command is a plain function.

A command's modules are imported when it runs, not before: the analysis and the demo pull in
scipy.signal, scipy.stats and matplotlib, which ``ftbridge run`` and ``ftbridge sim`` do not
need, and each of those starts seconds sooner without them (the tests start dozens).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from ftbridge import __version__, sample_core
from ftbridge.daemon.lifeline import die_with_parent
from ftbridge.errors import ConfigError, FtBridgeError

if TYPE_CHECKING:
    from ftbridge.daemon.calibration import Calibration
    from ftbridge.daemon.config import Config
    from ftbridge.daemon.demo.sim_command import SimOptions


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every ``ftbridge`` sub-command."""
    parser = argparse.ArgumentParser(
        prog="ftbridge",
        description="A force/torque bridge for a robot cell: the daemon (run), the virtual "
        "cell (sim), the demo, and the tools for recordings, datasets and calibration.",
    )
    parser.add_argument("--version", action="version", version=f"ftbridge {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    identify = sub.add_parser(
        "identify",
        help="identify payload and frames from a dataset folder (ft.csv, tracker.csv and/or "
        "robot.csv, meta.toml)",
    )
    identify.add_argument("directory", type=Path, help="the session folder (ft.csv, ...)")
    identify.add_argument("--json", type=Path, help="write the report to this JSON file")
    identify.add_argument(
        "--lenient", action="store_true", help="skip and count bad rows instead of stopping"
    )
    _add_analyze(sub)
    filt = sub.add_parser(
        "filter-info",
        help="what a Kalman filter setting trades: noise reduction against delay",
        description="Print the steady-state gain, noise reduction, step-response rise and "
        "settling times, overshoot and bandwidth of the F/T Kalman filter, for the [filter] "
        "section of a configuration file and/or the values given here.",
    )
    filt.add_argument("--config", type=Path, help="read [filter] from this file first")
    filt.add_argument("--rate-hz", type=float)
    filt.add_argument("--model", choices=("per_sample", "continuous"))
    for name, unit in (("variance", "per sample"), ("density", "spectral density")):
        filt.add_argument(
            f"--process-{name}", type=float, nargs=2, metavar=("VALUE", "RATE"), help=unit
        )
        filt.add_argument(
            f"--torque-process-{name}", type=float, nargs=2, metavar=("VALUE", "RATE")
        )
        filt.add_argument(f"--measurement-{name}", type=float, metavar="R")
    # Deprecated: standard deviations, read as the variances they meant (squared).
    filt.add_argument("--process-noise", type=float, nargs=2, help=argparse.SUPPRESS)
    filt.add_argument("--measurement-noise", type=float, help=argparse.SUPPRESS)
    sim = sub.add_parser(
        "sim",
        help="run the virtual cell: every device emulator serving one world",
        description="Serve a scenario's virtual cell over the real device protocols. Every "
        "port is a flag (0: the OS chooses); the emulators listen on loopback by default.",
    )
    sim.add_argument("--scenario", default="paper", help="a packaged scenario name or a path")
    sim.add_argument("--netft", default="127.0.0.1:0", metavar="HOST:PORT", help="RDT UDP")
    sim.add_argument("--netft-rate", type=int, default=1000, metavar="HZ")
    sim.add_argument("--http-port", type=int, default=0, help="Net F/T calibration pages")
    sim.add_argument("--tcp-port", type=int, default=0, help="Net F/T TCP command port")
    sim.add_argument("--can", metavar="socketcand:HOST:PORT", help="serve CAN via socketcand")
    sim.add_argument("--emscon", default="127.0.0.1:0", metavar="HOST:PORT", help="tracker")
    sim.add_argument("--egm-to", metavar="HOST:PORT", help="where the robot sends EgmRobot")
    sim.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument(
        "--start-at", type=float, default=0.0, metavar="S", help="begin S seconds into the scenario"
    )
    sim.add_argument(
        "--effect",
        action="append",
        default=[],
        metavar="NAME",
        help="switch on a scenario effect with the file's parameters (repeatable)",
    )
    sim.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="STREAM:KIND=P,...",
        help="inject datagram faults below the device, e.g. netft:loss=0.01,duplicate=0.005 "
        "(STREAM netft or egm; KIND loss, duplicate, reorder, corrupt, truncate; repeatable)",
    )
    sim.add_argument(
        "--send-log", type=Path, metavar="PATH", help="write each RDT record's send time (.npz)"
    )
    sim.add_argument(
        "--truth-log",
        type=Path,
        metavar="PATH",
        help="write the true load (gravity, inertial, external) at each RDT record (.npz)",
    )
    sim.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="P",
        help="run the devices under SCHED_FIFO at P (1-99; 0: the normal scheduler), so "
        "that the host's load does not starve them",
    )
    sim.add_argument(
        "--commanded",
        action="store_true",
        help="the robot follows EGM guidance from a seeded start (the cell of calibrate --sim)",
    )
    run = sub.add_parser("run", help="run the bridge daemon")
    run.add_argument("--config", type=Path, required=True, help="the TOML configuration")
    run.add_argument("--listen", help="zenoh listen endpoint (default tcp/127.0.0.1:7447)")
    rep = sub.add_parser("replay", help="run the pipeline on a recording's inputs")
    rep.add_argument("recording", type=Path, nargs="+", help="MCAP file(s) of one session")
    rep.add_argument("--config", type=Path, help="configuration (default: built-in defaults)")
    rep.add_argument("--calibration", type=Path, help="calibration JSON (default: the store's)")
    rep.add_argument("--out", type=Path, help="write inputs and outputs to this new MCAP")
    rep.add_argument("--publish", action="store_true", help="publish the outputs on zenoh")
    rep.add_argument("--listen", help="zenoh listen endpoint with --publish")
    exp = sub.add_parser("export", help="a recording -> a dataset folder (ft.csv, ...)")
    exp.add_argument("recording", type=Path)
    exp.add_argument("directory", type=Path)
    exp.add_argument("--calibration", type=Path, help="write meta.toml from this calibration")
    imp = sub.add_parser(
        "import", help="a dataset folder (ft.csv, ...) -> a recording of its inputs"
    )
    imp.add_argument("directory", type=Path)
    imp.add_argument("recording", type=Path)
    imp.add_argument("--lenient", action="store_true", help="skip and count bad rows")
    mon = sub.add_parser("monitor", help="live terminal view of the cells' daemons, from zenoh")
    mon.add_argument("--cell", default="*", help="the cell to watch ('*': every cell)")
    mon.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (default: the daemon's default listen endpoint "
        "on this host); repeatable",
    )
    mon.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    mon.add_argument("--once", action="store_true", help="listen briefly, print one frame, exit")
    mon.add_argument("--plain", action="store_true", help="a full frame per second, no ANSI")
    demo = sub.add_parser(
        "demo",
        help="the paper's experiment on the virtual cell: identify the payload, then compensate",
    )
    demo.add_argument("--headless", action="store_true", help="plain lines, no live redraw")
    demo.add_argument("--duration", type=float, metavar="S", help="stop the scenario after S")
    demo.add_argument("--start-at", type=float, default=0.0, metavar="S")
    demo.add_argument("--listen", metavar="tcp/HOST:PORT", help="default: a free port")
    demo.add_argument("--encoding", choices=("protobuf", "json"), default="protobuf")
    demo.add_argument("--record", type=Path, metavar="DIR", help="where the daemon records")
    demo.add_argument("--out", type=Path, metavar="DIR", help="default: demo-out")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument(
        "--egm-port", type=int, default=0, metavar="P", help="UDP port the daemon's EGM binds"
    )
    demo.add_argument(
        "--ros2-domain", type=int, metavar="D", help="also publish to ROS 2 (rmw_zenoh) domain D"
    )
    demo.add_argument(
        "--foxglove-port", type=int, metavar="P", help="serve Foxglove on ws://127.0.0.1:P"
    )
    demo.add_argument(
        "--no-realtime",
        action="store_true",
        help="run the sim and the daemon under the normal scheduler (default: SCHED_FIFO "
        "where allowed, the devices above the daemon)",
    )
    bench = sub.add_parser(
        "bench", help="run the benchmarks (from the repository root): bench/results.json"
    )
    bench.add_argument("--duration", type=float, metavar="S", help="seconds per e2e mode")
    bench.add_argument("--full", action="store_true", help="60 s per e2e mode")
    bench.add_argument("--repository", type=Path, default=Path(), help="the checkout")
    _add_calibrate(sub)
    return parser


def _add_analyze(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    analyze = sub.add_parser(
        "analyze",
        help="find effects beyond the paper's model in a session and report before/after",
        description="Fit the paper's model to a session (dataset folder or MCAP recording), "
        "trace what is left to effects of the library (time_offset, bias_drift, inertial, "
        "gravity_tilt, sensor_gain, creep), refit, and report the error before and after.",
    )
    analyze.add_argument("fit", type=Path, help="the session to fit: dataset folder or MCAP")
    analyze.add_argument(
        "--apply", type=Path, metavar="CHECK", help="a later session to evaluate on"
    )
    analyze.add_argument("--report", type=Path, required=True, help="the JSON report to write")
    analyze.add_argument(
        "--compensated", type=Path, metavar="OUT.csv", help="write the final compensated wrench"
    )
    analyze.add_argument("--plots", type=Path, metavar="DIR", help="write PNG plots here")
    analyze.add_argument(
        "--markdown", type=Path, metavar="REPORT.md", help="default: the report's name with .md"
    )
    analyze.add_argument(
        "--calibration",
        type=Path,
        metavar="CAL.json",
        help="write a calibration file (payload, frames, effects) for ftbridge run / replay",
    )
    analyze.add_argument("--lenient", action="store_true", help="skip and count bad rows")


def _add_calibrate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cal = sub.add_parser(
        "calibrate",
        help="plan and drive a calibration run through the robot: hand-eye and/or payload; "
        "or measure the T-Mac -> sensor transform on the housing (tmac-sensor)",
        description="Plan poses around the current pose within [calibrate]'s limits, print "
        "them with the expected standard errors, and with --execute move the robot through "
        "them over EGM, solve, and write the calibration file.",
    )
    cal.add_argument("mode", choices=("handeye", "payload", "all", "tmac-sensor"))
    cal.add_argument("--config", type=Path, help="the TOML configuration (default: built-in)")
    what = cal.add_mutually_exclusive_group()
    what.add_argument("--plan-only", action="store_true", help="plan and print (the default)")
    what.add_argument("--execute", action="store_true", help="move the robot through the plan")
    cal.add_argument(
        "--sim", metavar="SCENARIO", help="a virtual cell, run as a child process (ftbridge sim)"
    )
    cal.add_argument("--seed", type=int, default=0, help="the virtual cell's seed (--sim)")
    cal.add_argument("--from", dest="source", type=Path, metavar="REC.mcap|DIR")
    cal.add_argument("--json", type=Path, help="write the report to this JSON file")
    cal.add_argument("--state", type=Path, help="state directory (overrides [state] dir)")
    cal.add_argument("--no-plot", action="store_true", help="skip the residual plot")
    cal.add_argument(
        "--tool", default="", metavar="NAME", help="store the solved payload as this named tool"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ftbridge`` console script; returns the process exit code."""
    die_with_parent()  # when another ftbridge command started this one
    args = build_parser().parse_args(argv)
    try:
        sample_core.check_environment()
        return _dispatch(args)
    except FtBridgeError as err:
        print(f"ftbridge {args.command}: error: {err}", file=sys.stderr)
        return 1


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "identify":
        from ftbridge.daemon.offline.identify_command import run_identify

        run_identify(args.directory, args.json, lenient=args.lenient)
        return 0
    if args.command == "analyze":
        from ftbridge.daemon.offline.analyze_command import run_analyze

        run_analyze(
            args.fit,
            args.report,
            apply_path=args.apply,
            compensated_path=args.compensated,
            plots_dir=args.plots,
            markdown_path=args.markdown,
            calibration_path=args.calibration,
            lenient=args.lenient,
        )
        return 0
    if args.command == "filter-info":
        print(_filter_info(args))
        return 0
    if args.command == "run":
        from ftbridge.daemon.config import load_config
        from ftbridge.daemon.runtime.run_command import run_daemon
        from ftbridge.daemon.runtime.sd_notify import SdNotifier, Watchdog

        config = load_config(args.config)
        stop = _stop_on_signals()
        notifier = SdNotifier.from_environment()
        watchdog = Watchdog.from_environment(notifier)
        try:
            run_daemon(
                config,
                stop,
                listen=args.listen,
                on_ready=lambda locators: notifier.ready(f"serving on {', '.join(locators)}"),
                on_turn=watchdog.kick,
            )
        finally:
            notifier.stopping()
        return 0
    if args.command == "replay":
        return _replay(args)
    if args.command == "export":
        from ftbridge.daemon.offline.interchange import export_recording

        summary = export_recording(
            args.recording, args.directory, calibration=_calibration_file(args.calibration)
        )
        print(summary.describe())
        return 0
    if args.command == "import":
        from ftbridge.daemon.offline.interchange import import_dataset

        summary_in = import_dataset(
            args.directory, args.recording, on_bad_row="skip" if args.lenient else "raise"
        )
        print(summary_in.describe())
        return 0
    if args.command == "monitor":
        from ftbridge.daemon.offline.monitor import DEFAULT_CONNECT, run_monitor

        return run_monitor(
            cell=args.cell,
            connect=args.connect or [DEFAULT_CONNECT],
            duration_s=args.duration,
            plain=args.plain or not sys.stdout.isatty(),
            out=sys.stdout,
            once=args.once,
        )
    if args.command == "sim":
        from ftbridge.daemon.demo.sim_command import run_sim

        run_sim(_sim_options(args))
        return 0
    if args.command == "demo":
        from ftbridge.daemon.demo.command import run_demo
        from ftbridge.daemon.demo.plan import DEFAULT_LISTEN, DEFAULT_OUT_DIR, DemoOptions

        options = DemoOptions(
            headless=args.headless or not sys.stdout.isatty(),
            duration_s=args.duration,
            start_at_s=args.start_at,
            listen=args.listen or DEFAULT_LISTEN,
            encoding=args.encoding,
            out_dir=args.out or DEFAULT_OUT_DIR,
            record_dir=args.record,
            seed=args.seed,
            egm_port=args.egm_port,
            ros2_domain=args.ros2_domain,
            foxglove_port=args.foxglove_port,
            realtime=not args.no_realtime,
        )
        return run_demo(options, out=sys.stdout)
    if args.command == "bench":
        from ftbridge.daemon.demo.bench_command import BenchOptions, run_bench

        return run_bench(BenchOptions(args.repository, args.duration, args.full))
    if args.command == "calibrate":
        return _calibrate(args)
    raise AssertionError(f"unhandled command {args.command!r}")


def _calibrate(args: argparse.Namespace) -> int:
    from ftbridge.daemon.calibrate.command import CalibrateOptions, run_calibrate
    from ftbridge.daemon.config import Config, load_config

    config = load_config(args.config) if args.config else Config()
    if args.state is not None:
        config = dataclasses.replace(
            config, state=dataclasses.replace(config.state, dir=args.state)
        )
    elif args.sim and not args.config:
        config = dataclasses.replace(
            config, state=dataclasses.replace(config.state, dir=Path("calibrate-sim"))
        )
    if args.source is not None and (args.sim or args.execute):
        raise ConfigError("--from solves recorded data: it goes without --sim and --execute")
    if args.mode == "tmac-sensor":
        return _calibrate_tmac(args, config)
    options = CalibrateOptions(
        mode=args.mode,
        execute=args.execute,
        sim_source=args.sim,
        sim_seed=args.seed,
        source=args.source,
        json_path=args.json,
        plot=not args.no_plot,
        tool=args.tool,
    )
    if args.tool and args.mode == "handeye":
        raise ConfigError("--tool names a solved payload: calibrate payload or all")
    run_calibrate(config, options, sys.stdout)
    return 0


def _calibrate_tmac(args: argparse.Namespace, config: Config) -> int:
    """``calibrate tmac-sensor``: A_T_S from the housing's reference points."""
    from ftbridge.daemon.calibrate.tmac import run_tmac_calibration
    from ftbridge.daemon.files import write_json_atomically
    from ftbridge.sim_devices.commanded import commanded_scenario
    from ftbridge.sim_devices.scenario import load_scenario
    from ftbridge.sim_devices.world import World

    if args.source is not None or args.execute:
        raise ConfigError("tmac-sensor measures with the robot holding: no --from, no --execute")
    world = None
    if args.sim:
        try:
            scenario = commanded_scenario(load_scenario(args.sim), args.seed)
        except (OSError, ValueError) as err:
            raise ConfigError(f"--sim {args.sim}: {err}") from err
        world = World(scenario, args.seed)
    report = run_tmac_calibration(config, sys.stdout, sim_world=world)
    if args.json is not None:
        write_json_atomically(args.json, report)
    return 0


def _filter_info(args: argparse.Namespace) -> str:
    from ftbridge.daemon.config import Config, load_config
    from ftbridge.estimator.kalman import filter_characteristics

    settings = (load_config(args.config) if args.config else Config()).filter
    for old, new in (
        ("process_noise", "process_variance"),
        ("measurement_noise", "measurement_variance"),
    ):
        value = getattr(args, old)
        if value is not None and getattr(args, new) is None:
            squared = [v * v for v in value] if isinstance(value, list) else value * value
            shown = " ".join(
                f"{v:g}" for v in (squared if isinstance(squared, list) else [squared])
            )
            print(
                f"ftbridge filter-info: --{old.replace('_', '-')} is deprecated (standard "
                f"deviations): read as --{new.replace('_', '-')} {shown}",
                file=sys.stderr,
            )
            setattr(args, new, squared)
    keys = (
        "rate_hz",
        "model",
        "process_variance",
        "torque_process_variance",
        "measurement_variance",
        "process_density",
        "torque_process_density",
        "measurement_density",
    )
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k) is not None}
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    try:
        settings = dataclasses.replace(settings, **overrides)
    except ValueError as err:
        raise ConfigError(f"filter: {err}") from err
    params = settings.kalman_params()
    force, torque = (filter_characteristics(params, channel=j) for j in (0, 3))
    if (force.value_gain, force.rate_gain) == (torque.value_gain, torque.rate_gain):
        return force.describe()
    return f"force channels (Fx, Fy, Fz):\n{force}\ntorque channels (Tx, Ty, Tz):\n{torque}"


def _sim_options(args: argparse.Namespace) -> SimOptions:
    from ftbridge.daemon.demo.sim_command import SimOptions, parse_address, parse_can
    from ftbridge.sim_devices.cell import CellAddresses

    netft_host, netft_port = parse_address(args.netft, "--netft")
    emscon_host, emscon_port = parse_address(args.emscon, "--emscon")
    if emscon_host != netft_host:
        raise ConfigError("--netft and --emscon must use the same host")
    can = parse_can(args.can) if args.can else None
    if can is not None and can[0] != netft_host:
        raise ConfigError("--can must use the same host as --netft")
    addresses = CellAddresses(
        host=netft_host,
        netft_rdt_port=netft_port,
        netft_http_port=args.http_port,
        netft_tcp_port=args.tcp_port,
        netft_rate_hz=args.netft_rate,
        emscon_port=emscon_port,
        egm_to=parse_address(args.egm_to, "--egm-to") if args.egm_to else None,
        socketcand_port=can[1] if can is not None else None,
    )
    return SimOptions(
        scenario=args.scenario,
        seed=args.seed,
        duration_s=args.duration,
        start_at_s=args.start_at,
        effects=tuple(args.effect),
        faults=tuple(args.fault),
        addresses=addresses,
        send_log=args.send_log,
        truth_log=args.truth_log,
        realtime_priority=args.realtime_priority,
        commanded=args.commanded,
    )


def _stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set (for commands that run until stopped)."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def _calibration_file(path: Path | None) -> Calibration | None:
    from ftbridge.daemon.calibration import Calibration

    if path is None:
        return None
    try:
        return Calibration.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"--calibration {path}: {err}") from err


def _replay(args: argparse.Namespace) -> int:
    from ftbridge.daemon.calibration import CalibrationStore
    from ftbridge.daemon.config import Config, load_config
    from ftbridge.daemon.offline.replay import run_replay
    from ftbridge.daemon.runtime.outputs import ZenohOutputs
    from ftbridge.daemon.runtime.zenoh_session import open_session

    config = load_config(args.config) if args.config else Config()
    calibration = _calibration_file(args.calibration)
    if calibration is None:
        calibration = CalibrationStore(config.state.dir).load()
    session = open_session(config.zenoh, args.listen) if args.publish else None
    outputs = ZenohOutputs(session, config.cell.name, config.output.encoding) if session else None
    try:
        summary = run_replay(
            args.recording,
            config=config,
            calibration=calibration,
            out_mcap=args.out,
            sink=outputs,
            progress=sys.stderr,
        )
    finally:
        if outputs is not None:
            outputs.close()
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
    print(summary.describe())
    return 0
