"""``ftbridge demo``: the paper's experiment on the virtual cell, from identification to use.

What runs, all on loopback, each in its own process:

- ``ftbridge sim --scenario paper``: the virtual cell; every port chosen by the OS and read
  back from what it prints, with the scenario clock's origin;
- ``ftbridge run`` on a configuration built in code (:func:`demo_config`) and written to a
  temporary state folder: Net F/T and tracker at the sim's ports, the robot's EGM stream
  into a UDP port the daemon binds (``--egm-port``, else a free one chosen first and given
  to the sim as ``--egm-to``; the tracker gives the pose, as in the paper),
  ``srv/calibration`` set allowed, recording on;
- this process: a zenoh subscriber to ``wrench/raw``, ``wrench/compensated`` and
  ``pose/sensor``, and the story told from them.

The daemon is a child process, not a thread here: together, daemon and subscriber need
most of one core, and in one interpreter the zenoh callbacks would take the lock the
daemon's receive threads wait for -- late tracker samples are stale poses. Both children
get a session of their own, so a Ctrl-C reaches the demo alone and it stops them in order
(daemon, then sim); the sim's ``--duration`` ends it should the demo be killed.

The story, on the scenario's clock (seconds into its program):

1. identification (0-94 s): the zero point at sensor Z-down, the flip, 16 tilted poses.
   The daemon starts with the scenario's mounts as frames and a placeholder payload, so
   it serves the sensor pose (``pose/sensor``, from the tracker) while the payload is still
   unknown. The demo reports the dwell windows of that pose stream as they pass, and after
   the last one identifies the payload from the raw wrench and poses it received -- the
   joint least squares of :func:`~ftbridge.estimator.identification.identify_dataset`, the
   paper's own procedure beside it -- prints it next to the scenario's truth, and puts it
   into use with ``srv/calibration``.
2. free rotation (94-154 s, the paper's Fig. 7): one line a second -- the raw force, its
   swing so far, the largest compensated force and torque of that second, and for scale
   the payload's inertial load then (scenario truth: what gravity compensation alone leaves
   in; the identification's inertia, from the moves between the static poses, removes it).
3. the summary over the rotation between its ramps in and out (raw swing; compensated
   RMS and maximum, over all samples and without the stale-pose episodes a busy machine
   causes), ``summary.json``, the recording and a PNG of raw against compensated wrench,
   in the output folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

import numpy as np
import zenoh

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.children import (
    LISTENING,
    ChildProcess,
    free_udp_port,
    parse_sim_lines,
    sim_arguments,
)
from ftbridge.daemon.config import Config
from ftbridge.daemon.console import Console
from ftbridge.daemon.demo.figures import (
    DwellReporter,
    RawSwing,
    after_stale,
    compensated_figures,
    fit_lines,
    identify_received,
    inertial_load_max,
    stale_episodes,
    vector_text,
)
from ftbridge.daemon.demo.plan import (
    CELL,
    DAEMON_PRIORITY,
    LOOPBACK,
    SCENARIO,
    DemoError,
    DemoOptions,
    DemoPlan,
    config_toml,
    demo_config,
    initial_calibration,
    plan_demo,
)
from ftbridge.daemon.demo.plot import WrenchTrace, plot_raw_vs_compensated
from ftbridge.daemon.demo.streams import Series, Subscriptions, put_calibration, query_json
from ftbridge.daemon.files import write_json_atomically
from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.daemon.wire.topics import SERVICE_STATUS, service_key
from ftbridge.errors import PlotError
from ftbridge.estimator.identification import Identification
from ftbridge.estimator.kalman import filter_characteristics
from ftbridge.estimator.uncertainty import fit_covariance
from ftbridge.sim_devices.judge import Verdict, WindowMeans, judge, window_means
from ftbridge.sim_devices.world import World

CONFIG_FILE = "ftbridge-demo.toml"
PLOT_FILE = "raw-vs-compensated.png"
SUMMARY_FILE = "summary.json"
#: Stale-pose episodes at least this long are told apart in the summary (s).
STALE_EPISODE_MIN_S = 0.03
FIRST_DATA_TIMEOUT_S = 10.0
#: The demo looks at what arrived this often; lines are printed once a second.
LIVE_INTERVAL_S = 0.2
INTERRUPTED = "ftbridge demo: interrupted; stopping the daemon and the sim"
LINE_INTERVAL_S = 1.0
#: The free rotation's goal (README, Accuracy): the unflagged samples' 50 ms window means
#: within 0.15 N and 0.02 N*m of the truth, the payload's inertial wrench removed online.
GOAL_WINDOW_N, GOAL_WINDOW_NM = 0.15, 0.02


# --- the run -------------------------------------------------------------------------------


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` while inside (main thread only; restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class _Story:
    """The phases of one run, told from what the subscriber receives."""

    def __init__(
        self,
        options: DemoOptions,
        plan: DemoPlan,
        console: Console,
        session: zenoh.Session,
        streams: Subscriptions,
        origin_s: float,
        netft_power_up_s: float,
        realtime: bool,
    ) -> None:
        self.options = options
        self.netft_power_up_s = netft_power_up_s
        #: The sim and the daemon run under SCHED_FIFO (the devices above the daemon).
        self.realtime = realtime
        self.plan = plan
        self.console = console
        self.session = session
        self.streams = streams
        self.origin_s = origin_s
        self.identification: Identification | None = None
        self.calibration: Calibration | None = None
        self.calibrated_ns: int | None = None
        self.status: dict[str, Any] | None = None
        self.settle_s = filter_characteristics(Config().filter.kalman_params()).settling_time_s
        self._dwells = DwellReporter(console, origin_s)
        self._swing = RawSwing()
        self._raw_cursor = 0
        self._comp_cursor = 0
        self._next_line_s = 0.0

    def now_s(self) -> float:
        """The scenario's time now."""
        return time.monotonic() - self.origin_s

    def tick(self) -> None:
        """One look at what arrived: identify, report dwells, or print the rotation's line.

        Called every :data:`LIVE_INTERVAL_S`; what prints lines does so once a second.
        """
        now = self.now_s()
        if self.identification is not None:
            if now >= self._next_line_s:
                self._next_line_s = now + LINE_INTERVAL_S
                self._rotation_line(now)
            return
        pose = self.streams.pose.latest()
        if pose is not None and pose[0] * 1e-9 - self.origin_s >= self.plan.identify_at_s:
            self._identify(self.streams.pose.snapshot())
            return
        if now >= self._next_line_s:
            self._next_line_s = now + LINE_INTERVAL_S
            self._dwells.update(self.streams.raw, self.streams.pose.snapshot())
        raw = self.streams.raw.latest()
        force = (
            "no wrench yet" if raw is None else f"raw F = ({vector_text(raw[1][:3], fmt='7.1f')}) N"
        )
        self.console.status(
            f"  t = {now:6.1f} s  identification motion until "
            f"{self.plan.rotation_start_s:g} s   {force}"
        )

    def _identify(self, poses: Series) -> None:
        result = identify_received(self.streams.raw.snapshot(), poses, self.origin_s)
        truth = self.plan.truth.payload
        self.console.clear_status()
        self.console.line(
            f"identification from the {len(result.poses)} static poses received "
            "(pose/sensor and wrench/raw):"
        )
        for text in fit_lines("joint least squares", result.joint, truth):
            self.console.line(text)
        if result.paper is not None:
            for text in fit_lines("the paper's procedure (flip + Eq. 19)", result.paper, truth):
                self.console.line(text)
        else:
            self.console.line(
                f"  the paper's procedure: not with these poses: {result.paper_unavailable}"
            )
        if result.inertia is not None:
            inertia = result.inertia
            self.console.line(
                f"  inertia from the moves ({inertia.samples} samples): diagonal "
                f"{vector_text(np.diag(inertia.inertia_kgm2), fmt='.3f')} kg*m^2, truth "
                f"{vector_text(np.diag(self.plan.world.scenario.payload.inertia_kgm2), fmt='.3f')}"
                + (f"; not used: {inertia.implausible}" if inertia.implausible else "")
            )
        else:
            self.console.line(f"  inertia: not identified: {result.inertia_unavailable}")
        self.console.line(
            "  frames: tmac_to_sensor and flange_to_sensor are the scenario's mounts "
            "(identifying them through the robot, hand-eye, is for a later version)"
        )
        calibration = Calibration(
            result.joint.payload,
            payload_covariance=fit_covariance(result.joint),
            A_F_S=self.plan.truth.A_F_S,
            A_T_S=self.plan.truth.A_T_S,
            effects=result.calibration_effects(),
            source=f"ftbridge demo: joint identification from {result.joint.n_poses} poses",
        )
        stored = put_calibration(self.session, CELL, calibration)
        self.calibrated_ns = time.monotonic_ns()
        self.identification, self.calibration = result, stored
        status = query_json(self.session, service_key(CELL, SERVICE_STATUS), None) or {}
        if status.get("calibration_warning"):
            # the daemon refused the payload (too uncertain to compensate with): say why
            raise DemoError(
                f"the daemon does not use the identified payload: {status['calibration_warning']}"
            )
        self.console.line(
            f"calibration {stored.id} (version {stored.version}) in use through "
            f"srv/calibration at {self.now_s():.1f} s"
        )
        self.console.line(
            f"phase 2: free rotation from {self.plan.rotation_start_s:g} s, like the paper's "
            "Fig. 7: the raw force swings with the payload's weight, the compensated stays "
            "near zero"
        )
        self._raw_cursor = len(self.streams.raw)
        self._comp_cursor = len(self.streams.compensated)
        self._next_line_s = self.now_s() + LINE_INTERVAL_S

    def _rotation_line(self, now: float) -> None:
        raw = self.streams.raw.snapshot(self._raw_cursor)
        comp = self.streams.compensated.snapshot(self._comp_cursor)
        self._raw_cursor += len(raw)
        self._comp_cursor += len(comp)
        self._swing.add(raw.values[raw.t_s(self.origin_s) >= self.plan.rotation_start_s, :3])
        if not len(raw) or not len(comp):
            self.console.line(f"  t = {now:6.1f} s  no samples in the last second")
            return
        F = np.linalg.norm(comp.values[:, :3], axis=1)
        T = np.linalg.norm(comp.values[:, 3:], axis=1)
        stale = int(np.count_nonzero(comp.stale))
        t = comp.t_s(self.origin_s)
        inertial_N, _ = inertial_load_max(self.plan.world, float(t[0]), float(t[-1]))
        self.console.line(
            f"  t = {now:6.1f} s  raw F = ({vector_text(raw.values[-1, :3], fmt='7.1f')}) N, "
            f"swing so far {self._swing.largest:5.1f} N   compensated |F| max "
            f"{float(F.max()):.3f} N, |T| max {float(T.max()):.4f} N*m   "
            f"(inertial load {inertial_N:.3f} N)"
            + (f"   {stale} samples with a stale pose" if stale else "")
        )

    def fetch_status(self) -> None:
        """Keep the daemon's status (streams and counters) for the summary."""
        try:
            self.status = query_json(self.session, service_key(CELL, SERVICE_STATUS), None)
        except DemoError as err:
            self.console.line(f"no status from the daemon: {err}")

    def summary(self) -> dict[str, Any]:
        """The end of the run: figures printed, and returned for ``summary.json``."""
        if self.identification is None or self.calibrated_ns is None:
            raise DemoError(
                "the run ended before the identification: no sensor pose reached "
                f"{self.plan.identify_at_s:g} s into the scenario"
            )
        raw = self.streams.raw.snapshot()
        comp = self.streams.compensated.snapshot()
        rotation_start = self.plan.rotation_start_s
        t_raw = raw.t_s(self.origin_s)
        swing = np.ptp(raw.values[t_raw >= rotation_start, :3], axis=0)
        settled_s = self.calibrated_ns * 1e-9 - self.origin_s + self.settle_s
        start_s = max(self.plan.steady_rotation_s[0], settled_s)
        end_s = self.plan.steady_rotation_s[1]
        t_comp = comp.t_s(self.origin_s)
        steady = comp.where((t_comp >= start_s) & (t_comp <= end_s))
        if len(steady) == 0:
            raise DemoError("no compensated samples of the free rotation arrived")
        t = steady.t_s(self.origin_s)
        all_figures = compensated_figures(steady)
        affected = after_stale(t, steady.stale, hold_s=self.settle_s, min_s=STALE_EPISODE_MIN_S)
        fresh = steady.where(~affected)
        fresh_figures = compensated_figures(fresh) if len(fresh) else None
        inertial_N, inertial_Nm = inertial_load_max(self.plan.world, float(t[0]), float(t[-1]))
        truth = self.plan.truth.payload
        self.console.line(
            f"free rotation {t[0]:.1f}-{t[-1]:.1f} s: between the motion's ramps in and out, "
            f"and from {self.settle_s:.1f} s (the filter's settling time) after the calibration:"
        )
        self.console.line(
            f"  raw force swing (max - min)  Fx {swing[0]:6.1f}  Fy {swing[1]:6.1f}  "
            f"Fz {swing[2]:6.1f} N   (payload weight {truth.weight_N:.3f} N)"
        )
        self.console.line(_figures_line("compensated, all samples  ", all_figures))
        if int(np.count_nonzero(affected)):
            episodes = stale_episodes(t, steady.stale)
            long = int(np.count_nonzero(np.diff(episodes, axis=1) >= STALE_EPISODE_MIN_S))
            self.console.line(
                f"  {int(np.count_nonzero(steady.stale))} samples had a stale pose (flagged "
                f"pose_stale: tracker gaps beyond the sync's limit), {long} episodes of "
                f"{STALE_EPISODE_MIN_S * 1e3:.0f} ms or more; without them and the "
                f"{self.settle_s:.1f} s after each:"
            )
            if fresh_figures is not None:
                self.console.line(_figures_line("compensated, fresh poses  ", fresh_figures))
        self.console.line(
            "  for scale: the payload's inertial load in this motion (scenario truth; "
            + (
                "removed online with the identified inertia"
                if self._inertia_removed()
                else "gravity compensation leaves it in"
            )
            + f") reaches {inertial_N:.3f} N and {inertial_Nm:.4f} N*m"
        )
        verdict, means = self._judged(start_s, end_s)
        self.console.line(f"  judged against the virtual cell's truth: {verdict.describe()}")
        self.console.line(
            f"  in {means.window_s * 1e3:.0f} ms window means of the unflagged samples: "
            f"largest error {means.max_force_N:.3f} N and {means.max_torque_Nm:.4f} N*m; "
            f"{means.over_force} of {means.windows} windows over {GOAL_WINDOW_N:g} N, "
            f"{means.over_torque} over {GOAL_WINDOW_NM:g} N*m"
        )
        self._stream_lines()
        identification = self.identification
        return {
            "scenario": SCENARIO,
            "seed": self.options.seed,
            "start_at_s": self.options.start_at_s,
            "identification": {
                "static_poses": len(identification.poses),
                "windows_s": np.stack(
                    [identification.poses.t_start, identification.poses.t_end], axis=1
                ).tolist(),
                "joint": identification.joint.to_dict(),
                "paper": identification.paper.to_dict() if identification.paper else None,
                "truth": truth.to_dict(),
            },
            "calibration_id": self.calibration.id if self.calibration else None,
            "realtime": self.realtime,
            "rotation": {
                "window_s": [float(t[0]), float(t[-1])],
                "samples": len(steady),
                "raw_force_swing_N": swing.tolist(),
                **all_figures,
                "stale_pose_samples": int(np.count_nonzero(steady.stale)),
                "fresh": (
                    {"samples": len(fresh), **fresh_figures} if fresh_figures is not None else None
                ),
                "inertial_load_max_N": inertial_N,
                "inertial_load_max_Nm": inertial_Nm,
                "judged": {
                    "records": verdict.expected,
                    **verdict.shares(),
                    "flagged_by": verdict.flagged_by,
                    "unflagged_outside_error": verdict.outside,
                    "bad_windows": verdict.bad_windows,
                    "worst_unflagged_error_N": verdict.worst_error_N,
                },
                "window_means": dataclasses.asdict(means),
                "inertia_removed": self._inertia_removed(),
            },
            "received": {
                "raw": len(raw),
                "compensated": len(comp),
                "pose": len(self.streams.pose),
                "decode_errors": self.streams.decode_errors,
            },
            "daemon_status": self.status,
        }

    def _inertia_removed(self) -> bool:
        return self.calibration is not None and "inertial" in self.calibration.effects

    def _judged(self, start_s: float, end_s: float) -> tuple[Verdict, WindowMeans]:
        """Every compensated sample of the scenario's ``[start_s, end_s]`` judged against the
        truth of the world the sim serves (:func:`~ftbridge.sim_devices.judge.judge`), and
        the unflagged ones' window means against the goal's limits."""
        samples = [
            w
            for w in list(self.streams.compensated_samples)
            if start_s <= w.t_ns * 1e-9 - self.origin_s <= end_s
        ]
        # the plan's world on the sim's clock (the same scenario and seed)
        plan = self.plan.world
        world = World(plan.scenario, seed=plan.seed, start_s=self.origin_s)
        removed = self._inertia_removed()
        power_up_s = self.netft_power_up_s
        verdict = judge(world, power_up_s, samples, inertia_removed=removed)
        means = window_means(
            world,
            power_up_s,
            samples,
            limits=(GOAL_WINDOW_N, GOAL_WINDOW_NM),
            inertia_removed=removed,
        )
        return verdict, means

    def _stream_lines(self) -> None:
        streams = (self.status or {}).get("streams", [])
        parts = [
            f"{s['name']} {s['received']} received, {s['gaps']} gaps, {s['reconnects']} reconnects"
            for s in streams
            if s.get("name") != "pipeline"
        ]
        if parts:
            self.console.line("  daemon inputs: " + "; ".join(parts))

    def plot(self, path: Path) -> Path:
        """Raw against compensated wrench of the whole run (compensated once calibrated)."""
        assert self.calibrated_ns is not None
        assert self.identification is not None
        raw = self.streams.raw.snapshot()
        comp = self.streams.compensated.snapshot()
        comp = comp.where(comp.t_ns >= self.calibrated_ns)
        poses = self.identification.poses
        fit = self.identification.joint
        calibrated_s = self.calibrated_ns * 1e-9 - self.origin_s
        return plot_raw_vs_compensated(
            path,
            WrenchTrace(raw.t_s(self.origin_s), raw.values[:, :3], raw.values[:, 3:]),
            WrenchTrace(comp.t_s(self.origin_s), comp.values[:, :3], comp.values[:, 3:]),
            dwell_windows_s=list(zip(poses.t_start.tolist(), poses.t_end.tolist(), strict=True)),
            calibrated_at_s=calibrated_s,
            settled_at_s=calibrated_s + self.settle_s,
            rotation_start_s=self.plan.rotation_start_s,
            ramps_s=self.plan.ramps_s,
            title=(
                f"ftbridge demo, scenario '{SCENARIO}': {fit.payload.weight_N:.3f} N identified "
                f"from {fit.n_poses} static poses (truth {self.plan.truth.payload.weight_N:g} N), "
                "then free rotation"
            ),
        )


def _figures_line(label: str, figures: dict[str, float]) -> str:
    return (
        f"  {label} |F| rms {figures['force_rms_N']:.3f} N, max {figures['force_max_N']:.3f} N;"
        f"  |T| rms {figures['torque_rms_Nm']:.4f} N*m, max {figures['torque_max_Nm']:.4f} N*m"
    )


def _recordings(directory: Path) -> set[Path]:
    return set(directory.glob("*.mcap")) if directory.is_dir() else set()


def run_demo(options: DemoOptions, *, out: TextIO) -> int:
    """Run the virtual cell and the daemon together and tell the paper's story.

    Parameters
    ----------
    options : DemoOptions
    out : TextIO
        Where the demo's lines go (a terminal gets a live status line unless headless).

    Returns
    -------
    int
        0 when the run completed, 130 when SIGINT or SIGTERM stopped it.

    Raises
    ------
    ConfigError
        For options the run cannot honour (checked before anything starts).
    DemoError, EstimationError
        When a part fails to start or stops, or the data do not allow the identification.
    """
    plan = plan_demo(options)
    console = Console(out, live=not options.headless and out.isatty())
    stop = threading.Event()
    record_dir = options.recording_dir
    recordings_before = _recordings(record_dir)
    console.line(
        f"ftbridge demo: the cell of Xue et al. 2024, simulated (scenario '{SCENARIO}', seed "
        f"{options.seed}), from {options.start_at_s:g} s to {plan.stop_at_s:g} s of its program"
    )
    with (
        _stop_on_signals(stop),
        tempfile.TemporaryDirectory(prefix="ftbridge-demo-") as tmp,
        contextlib.ExitStack() as stack,
    ):
        started = _start_children(options, plan, Path(tmp), console, stack, stop)
        if started is None:
            console.line(INTERRUPTED)
            return 130
        children, origin_s, power_up_s, endpoint, realtime = started
        session = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
        stack.callback(session.close)
        streams = Subscriptions(session, CELL, options.encoding)
        stack.callback(streams.close)
        story = _Story(options, plan, console, session, streams, origin_s, power_up_s, realtime)
        if not _wait_for_data(streams, children, stop):
            console.line(INTERRUPTED)
            return 130
        console.line(
            f"phase 1: identification motion until {plan.rotation_start_s:g} s -- the zero point "
            "at Z-down, the flip, tilted poses; the daemon compensates a placeholder payload "
            "until the identification"
        )
        while not stop.is_set() and story.now_s() < plan.stop_at_s:
            _check_running(children)
            story.tick()
            stop.wait(LIVE_INTERVAL_S)
        console.clear_status()
        if stop.is_set():
            console.line(INTERRUPTED)
            return 130
        story.fetch_status()
        stack.close()  # subscriber, daemon (which finishes the recording), sim
        summary = story.summary()
    recordings = sorted(_recordings(record_dir) - recordings_before)
    summary["recording"] = [str(p) for p in recordings]
    for path in recordings:
        console.line(f"recording: {path} ({path.stat().st_size / 1e6:.1f} MB)")
    try:
        plot = story.plot(options.out_dir / PLOT_FILE)
        summary["plot"] = str(plot)
        console.line(f"plot: {plot}")
    except PlotError as err:
        console.line(f"no plot: {err}")
    summary_path = options.out_dir / SUMMARY_FILE
    write_json_atomically(summary_path, summary)
    console.line(f"summary: {summary_path}")
    return 0


def _start_children(
    options: DemoOptions,
    plan: DemoPlan,
    folder: Path,
    console: Console,
    stack: contextlib.ExitStack,
    stop: threading.Event,
) -> tuple[tuple[ChildProcess, ChildProcess], float, float, str, bool] | None:
    """Start the sim, then the daemon on its devices; both are closed by ``stack``.

    Returns
    -------
    tuple or None
        The children, the scenario clock's origin, the Net F/T's power-up (its records'
        sample times), the daemon's zenoh endpoint and whether both run under their
        realtime priorities; None when ``stop`` was set meanwhile.
    """
    egm_port = options.egm_port or free_udp_port()
    sim = ChildProcess(
        "ftbridge sim",
        sim_arguments(options, plan.stop_at_s - options.start_at_s, egm_port),
        watch="stdout",
        ready=lambda line: line == "ready",
        log_path=folder / "sim.log",
    )
    stack.callback(sim.close)
    announced = sim.wait_ready(stop)
    if announced is None:
        return None
    where = parse_sim_lines(announced)
    console.line(
        f"  ftbridge sim (pid {sim.process.pid}): netft udp://{where.netft.host}:"
        f"{where.netft.rdt_port}, tracker tcp://{where.tracker.host}:{where.tracker.port}"
    )
    if where.realtime_refused is not None:
        console.line(
            f"  the virtual devices run under the normal scheduler ({where.realtime_refused}),"
            " and so does the daemon (ahead of the devices it would starve them): on a busy "
            "machine their senders fall behind, the tracker loses records, and the daemon "
            "flags the samples without a pose"
        )
    # the daemon's priority only with the devices' above it
    realtime = options.realtime and where.realtime_refused is None
    state_dir = folder / "state"
    CalibrationStore(state_dir).replace(initial_calibration(plan.truth), expected_version=0)
    config = demo_config(
        netft=where.netft,
        tracker=where.tracker,
        state_dir=state_dir,
        record_dir=options.recording_dir.resolve(),
        encoding=options.encoding,
        egm_port=egm_port,
        ros2_domain=options.ros2_domain,
        foxglove_port=options.foxglove_port,
        realtime_priority=DAEMON_PRIORITY if realtime else 0,
    )
    config_path = state_dir / CONFIG_FILE
    config_path.write_text(config_toml(config), encoding="utf-8")
    daemon = ChildProcess(
        "ftbridge run",
        ["run", "--config", str(config_path), "--listen", options.listen],
        watch="stderr",
        ready=lambda line: LISTENING.search(line) is not None,
        log_path=folder / "run.log",
        on_line=lambda line: console.line(f"  {line}"),
    )
    stack.callback(daemon.close)
    lines = daemon.wait_ready(stop)
    if lines is None:
        return None
    for line in lines:
        console.line(f"  {line}")
    listening = LISTENING.search(lines[-1])
    assert listening is not None
    console.line(
        f"  ftbridge run (pid {daemon.process.pid}) on a configuration built in code: robot "
        f"(EGM) into udp://{LOOPBACK}:{egm_port}, the tracker gives the pose; "
        f"{options.encoding} payloads; recording to "
        f"{options.recording_dir}"
    )
    return (sim, daemon), where.origin_s, where.netft_power_up_s, listening.group(1), realtime


def _check_running(children: tuple[ChildProcess, ...]) -> None:
    for child in children:
        code = child.exit_code()
        if code is not None:
            raise DemoError(f"{child.name} exited with code {code}: {child.error_text()}")


def _wait_for_data(
    streams: Subscriptions, children: tuple[ChildProcess, ...], stop: threading.Event
) -> bool:
    """Wait for the first wrench and pose; False when stopped first."""
    deadline = time.monotonic() + FIRST_DATA_TIMEOUT_S
    while not (len(streams.raw) and len(streams.pose)):
        _check_running(children)
        if time.monotonic() > deadline:
            raise DemoError(
                f"no wrench and pose from the daemon within {FIRST_DATA_TIMEOUT_S:g} s "
                f"(received {len(streams.raw)} wrenches, {len(streams.pose)} poses)"
            )
        if stop.wait(0.05):
            return False
    return True
