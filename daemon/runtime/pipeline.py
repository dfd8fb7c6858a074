"""The daemon's hot path: F/T samples in; raw, filtered and compensated wrenches out.

One thread runs :meth:`Pipeline.run`. Each turn it takes the pose samples the tracker and
robot drivers have queued into the synchroniser, then every queued F/T sample through::

    t_acq     = clock(device time, receipt)           per-stream clock model
    pose      = sync.pose_at(t_acq + offset)          SLERP; robot fallback; stale flagged
    raw       = the sample's wrench                   -> wrench/raw
    filtered  = KF_raw(raw)                           -> wrench/filtered
    external  = raw - (F0, M0) - gravity(pose)        the compensator, on the raw sample
                - inertial(motion)                    with the calibration's inertia
    compensated = KF_ext(external)                    -> wrench/compensated
    external, compensated about the TCP; the pose     -> wrench/compensated_unfiltered,
                                                         wrench/tcp*, pose/sensor_full

``offset`` and the effect terms of ``external`` (drift, gain, creep, inertia) are the calibration's
``effects`` (``ftbridge analyze``, :mod:`ftbridge.estimator.effect_compensator`); without
them it is the paper's model on the fast path. ``inertial`` is the payload's Newton-Euler
wrench at the sensor's motion, estimated causally from the poses
(:mod:`ftbridge.estimator.inertial`, ``[inertial]``); samples carry ``motion_settling``
while that estimate fills its fits.
them it is the paper's model on the fast path. The outputs for control and the calibration's
bound on the compensation are :mod:`ftbridge.daemon.runtime.control_outputs`.

The external wrench is computed per raw sample, at that sample's own pose, and filtered
afterwards: the filter's delay (hundreds of ms with the paper's settings) then never meets
the pose, so a fast re-orientation does not leave a lagging gravity term behind -- which
filtering first and subtracting the gravity of the current pose would. Outputs go to an
injected :class:`OutputSink` (zenoh in the daemon, a list in tests); inputs and outputs go
to the recorder when one is configured.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ftbridge import sample_core
from ftbridge.daemon.calibration import Calibration, payload_unusable
from ftbridge.daemon.runtime.clock import ClockConfig, stream_clock
from ftbridge.daemon.runtime.control_outputs import POSE_FLAGS, ControlOutputs, ControlSettings
from ftbridge.daemon.runtime.history import HistorySnapshot, SampleHistory
from ftbridge.daemon.runtime.input_wait import InputWait
from ftbridge.daemon.runtime.sync import PoseSynchroniser, SyncConfig, SyncedPose, SyncFrames
from ftbridge.daemon.wire.messages import (
    Flag,
    Message,
    PipelineCounts,
    PoseSource,
    RecorderStatus,
    SensorPose,
    Status,
    WrenchSample,
    force_torque_input,
    require_finite,
    robot_input,
    stream_status,
    tracker_input,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_FT,
    TOPIC_INPUT_ROBOT,
    TOPIC_INPUT_TRACKER,
    TOPIC_POSE_SENSOR,
    TOPIC_STATUS,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)
from ftbridge.drivers.base import DriverBase, DriverHealth, FtReading, Stamped
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.emscon import TrackerSample
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.effect_compensator import EffectCompensator, EffectParams
from ftbridge.estimator.inertial import InertialCompensator
from ftbridge.estimator.kalman import (
    PERIOD_TOLERANCE,
    FilterParams,
    KalmanParams,
    WrenchKalmanFilter,
    filter_characteristics,
)
from ftbridge.estimator.motion import MotionSpans
from ftbridge.estimator.rest import RestDetector


class OutputSink(Protocol):
    """Where the pipeline's outputs go (zenoh publishers in the daemon)."""

    def publish(self, topic: str, sample: Message) -> None:
        """Send ``sample`` on ``topic`` (relative to the cell's key prefix)."""
        ...

    def wants(self, topic: str) -> bool:
        """Whether a sample on ``topic`` would go anywhere now (a subscriber matches); the
        pipeline builds the message only then, or when it records."""
        ...


@runtime_checkable
class ProtobufSink(Protocol):
    """A sink that also takes a sample's protobuf bytes (the zenoh outputs), which the
    compiled core (:mod:`ftbridge.sample_core`) writes without building the message."""

    @property
    def protobuf(self) -> bool:
        """Whether :meth:`put_protobuf` may be used (the sink's encoding is protobuf)."""
        ...

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        """Send a sample of ``message_type`` given as its protobuf bytes.

        A sink may also give ``publisher_puts``, a dict from each topic it has declared to
        the callable that sends that topic's bytes: the compiled step then puts through it
        (after asking ``wants``) and counts a put that raises in the sink's
        ``publish_errors`` (the zenoh outputs: their publishers' ``put``).
        """
        ...


class SampleRecorder(Protocol):
    """The part of :class:`~ftbridge.daemon.runtime.recorder.Recorder` the pipeline uses."""

    def record(self, topic: str, sample: Message, *, log_time_ns: int | None = None) -> bool:
        """Queue ``sample`` for the file; False when it had to be dropped."""
        ...

    def status(self) -> RecorderStatus:
        """The recorder's state and counters."""
        ...


@dataclass(frozen=True)
class PipelineSettings:
    """Tuning of the pipeline (from the daemon's configuration:
    :func:`ftbridge.daemon.runtime.run_command.pipeline_settings`)."""

    kalman: FilterParams = field(default_factory=KalmanParams)
    steady_state: bool = True
    sync: SyncConfig = field(default_factory=SyncConfig)
    #: Pose streams' latency against the force stream (the ``time_offset`` effect), ns.
    pose_latency_ns: int = 0
    #: Longest an F/T sample waits for a late pose stream before it is served anyway, ns.
    max_pose_wait_ns: int = 50_000_000
    #: Publish ``pose/sensor`` for every n-th F/T sample.
    pose_decimation: int = 10
    status_period_s: float = 1.0
    #: After a turn whose F/T datagrams came less than this apart, the loop sleeps this
    #: long (:meth:`Pipeline.turn`), ns; 0: never (``[output] batch_window_ms``).
    batch_window_ns: int = 0
    #: Remove the payload's inertial wrench when the calibration has its inertia
    #: (``[inertial]``), with the motion estimated over these spans.
    inertial: bool = True
    motion: MotionSpans = field(default_factory=MotionSpans)
    #: The control outputs' tool point and bound (``[control]``).
    control: ControlSettings = field(default_factory=ControlSettings)


@dataclass
class PipelineCounters:
    """What the pipeline did, for the status
    (:class:`~ftbridge.daemon.wire.messages.PipelineCounts`).

    Every F/T sample is counted once in ``processed`` and then once in ``published`` (a
    compensated wrench went out), ``uncalibrated`` (no calibration) or ``no_pose_yet`` (no
    pose has arrived since start): the status also shows ``processed`` as the pipeline
    stream's ``received``, ``published`` as ``accepted`` and the other two as ``dropped``.
    """

    processed: int = 0
    published: int = 0
    stale_pose: int = 0
    robot_pose: int = 0
    uncalibrated: int = 0
    no_pose_yet: int = 0
    saturated: int = 0
    sensor_fault: int = 0
    clock_steps: int = 0
    input_gaps: int = 0
    time_uncertain: int = 0
    tracker_samples: int = 0
    robot_samples: int = 0
    #: Poses not published for a NaN or infinity (the status's ``malformed``, beside the
    #: control outputs' bounds and poses left out for the same).
    nonfinite: int = 0


#: A change of UTC minus the monotonic clock beyond this between two looks is a step of the
#: host's wall clock (ns); smaller changes are NTP slewing. Both are followed.
_CLOCK_STEP_NS = 1_000_000

#: How often the loop looks again while F/T samples wait for a late pose stream, s.
_PENDING_POLL_S = 0.002

# A sample's flags as the bits of an int while it is processed (bit n: Flag n), and each
# combination's frozenset, built the first time it occurs: the published flags are a
# lookup, not a set built per sample.
_STALE = 1 << Flag.POSE_STALE
_EXTRAPOLATED = 1 << Flag.POSE_EXTRAPOLATED
_SATURATED = 1 << Flag.SENSOR_SATURATED
_FAULT = 1 << Flag.SENSOR_FAULT
_SETTLING = 1 << Flag.FILTER_SETTLING
_UNCALIBRATED = 1 << Flag.UNCALIBRATED
_GAP = 1 << Flag.INPUT_GAP
_TIME_UNCERTAIN = 1 << Flag.TIME_UNCERTAIN
_MOTION_SETTLING = 1 << Flag.MOTION_SETTLING
_POSE_FLAGS = sum(1 << flag for flag in POSE_FLAGS)  # what pose/sensor carries


class _FlagSets(dict[int, frozenset[Flag]]):
    """The flags of each combination of bits, each set built when first asked for (a full
    table would grow as 2^flags)."""

    def __missing__(self, bits: int) -> frozenset[Flag]:
        flags = self[bits] = frozenset(f for f in Flag if bits >> f & 1)
        return flags


_FLAG_SETS = _FlagSets()

#: The synchroniser's source names as the messages' enum.
_POSE_SOURCES = {"tracker": PoseSource.TRACKER, "robot": PoseSource.ROBOT, "none": PoseSource.NONE}


def _settling_samples(params: FilterParams) -> int:
    """Samples after (re)start, or after a suspect input, during which the filter output is
    flagged as settling: the filter's settling time (to 2 % of a step), its slower channel."""
    settling_s = max(filter_characteristics(params, c).settling_time_s for c in (0, 3))
    return math.ceil(params.rate_hz * settling_s)


class Pipeline:
    """Filter and compensate one cell's F/T stream with the pose streams.

    Parameters
    ----------
    ft : DriverBase
        The F/T driver (Net F/T RDT, CAN or CANopen); its payloads are
        :class:`~ftbridge.drivers.base.FtReading`.
    tracker, robot : DriverBase or None
        emScon and EGM drivers.
    calibration : Calibration or None
        Without one the raw and filtered wrenches are published and the compensated one
        is not (every sample counted in ``uncalibrated``).
    sink : OutputSink
    recorder : SampleRecorder or None
    settings : PipelineSettings
    on_turn : callable, optional
        Called once per turn of the loop (the systemd watchdog's kick).
    history : SampleHistory, optional
        Where the raw inputs are kept for the ``identify`` service.
    utc_clock_ns : callable
        The host's wall clock (:func:`time.time_ns`). Everything is timed on the monotonic
        clock; only ``utc_ns`` comes from this one, its offset looked at once per status.
    """

    def __init__(
        self,
        *,
        ft: DriverBase[Any, Any],
        tracker: DriverBase[Any, TrackerSample] | None,
        robot: DriverBase[Any, EgmSample] | None,
        calibration: Calibration | None,
        sink: OutputSink,
        recorder: SampleRecorder | None = None,
        settings: PipelineSettings | None = None,
        on_turn: Callable[[], object] | None = None,
        history: SampleHistory | None = None,
        utc_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._ft = ft
        self._history = history
        self._utc_clock_ns = utc_clock_ns
        self._tracker = tracker
        self._robot = robot
        self._sink = sink
        self._recorder = recorder
        self._settings = settings or PipelineSettings()
        self._on_turn = on_turn
        self._lock = threading.Lock()
        self.counters = PipelineCounters()
        self._ft_clock = stream_clock(ClockConfig())
        pose_clock = ClockConfig(latency_ns=self._settings.pose_latency_ns)
        self._tracker_clock = stream_clock(pose_clock)
        self._robot_clock = stream_clock(pose_clock)
        # Whether the pose streams' clocks had settled at their newest sample (True for a
        # stream without a device clock: its host times are all there is).
        self._tracker_clock_settled = self._robot_clock_settled = True
        self._filter_raw = WrenchKalmanFilter(
            self._settings.kalman, steady_state=self._settings.steady_state
        )
        self._filter_ext = WrenchKalmanFilter(
            self._settings.kalman, steady_state=self._settings.steady_state
        )
        self._settle = _settling_samples(self._settings.kalman)
        #: The compensated output is flagged settling through this sample (its filter was
        #: reset, or fed a suspect input, less than a settling time ago).
        self._ext_suspect_until = -1
        #: Samples the compensated output has been held for, in a row (0: fed last), and
        #: the device time of the first of them (None: no device clock).
        self._held = 0
        self._held_since_ns: int | None = None
        self._seq = 0
        #: The device counter of the sample being processed, published as ``sensor_seq``.
        self._sensor_seq = 0
        self._last_pose: SyncedPose | None = None
        self._last_raw = np.zeros(6)
        self._last_ft_device_ns: int | None = None
        self._ft_period_ns: int | None = None
        self._last_compensated = np.zeros(6)
        self._pending: collections.deque[Stamped[Any]] = collections.deque()
        self._newest_pose_host_ns = 0
        self._pose_lead_ns = int(self._settings.sync.max_extrapolation_s * 1e9 / 2)
        self._utc_offset_ns = utc_clock_ns() - time.monotonic_ns()
        self._next_status_ns = 0
        if self._settings.batch_window_ns < 0:
            raise ValueError(f"batch_window_ns must be >= 0, got {self._settings.batch_window_ns}")
        #: The host stamp of the newest F/T sample a turn received (for batch_holds).
        self._newest_ft_host_ns = 0
        #: Turns after which the loop slept the batch window (how it ran, not what it
        #: published: not in the status).
        self.batches_held = 0
        self._calibration: Calibration | None = None
        self._unusable = ""  # why the payload is not compensated with (payload_unusable)
        self._compensator: GravityCompensator | None = None
        # The calibration's effects (analyze), when it has any; the pose lookup's delay.
        self._effects: EffectCompensator | None = None
        # The inertial wrench when the calibration's only effect is the inertia.
        self._inertial: InertialCompensator | None = None
        self._pose_offset_ns = 0
        #: The pose source the motion estimate's fits hold poses of.
        self._motion_source = PoseSource.NONE
        self._rest = RestDetector(self._settings.control.rest, self._settings.kalman)
        self._sync: PoseSynchroniser | None = None
        self._use_tracker = self._use_robot = False
        self._input_wait = _input_wait(ft, tracker, robot)
        #: The drivers the last wait named for reading (with :class:`InputWait`).
        self._to_read: tuple[DriverBase[Any, Any], ...] = ()
        #: The pose drivers drained on every turn: those the wait does not read.
        self._drained_every_turn = tuple(
            d
            for d in (tracker, robot)
            if d is not None and (self._input_wait is None or not d.pulled)
        )
        self._control = ControlOutputs(sink, self._settings.control)
        self._bound_per_sample = self._settings.control.uncertainty_per_sample
        self._pose_decimation = self._settings.pose_decimation
        core = sample_core.compiled()
        # The compiled encoder of the wrench samples when the sink takes bytes, else None.
        use_bytes = core is not None and isinstance(sink, ProtobufSink) and sink.protobuf
        self._encoded_sink = sink if use_bytes and isinstance(sink, ProtobufSink) else None
        self._encode_wrench = core.encode_wrench_sample if use_bytes and core is not None else None
        #: The compiled twin of _process where it covers the configuration (set_calibration).
        self._step: Callable[[Pipeline, Stamped[Any]], bool] | None = None
        self.set_calibration(calibration)

    # --- calibration -------------------------------------------------------------------

    @property
    def calibration(self) -> Calibration | None:
        """The calibration in use."""
        return self._calibration

    def set_calibration(self, calibration: Calibration | None) -> None:
        """Use ``calibration`` from the next sample on (thread-safe).

        The pose streams the calibration can turn into a sensor pose are used: the tracker
        with ``A_T_S``, the robot with ``A_F_S`` (and ``A_LT_B`` beside the tracker). Without
        a calibration no pose is served and nothing is compensated. When only the payload
        changes (``tare``, ``identify`` on known frames) the synchroniser and its pose
        history are kept, so the pose stays continuous. A payload marked invalid or too
        uncertain to use (:func:`~ftbridge.daemon.calibration.payload_unusable`) is not
        compensated with, and the status says why.
        """
        unusable = payload_unusable(calibration) if calibration is not None else ""
        frames: SyncFrames | None = None
        has_tracker = has_robot = False
        if calibration is not None:
            has_tracker = self._tracker is not None and calibration.A_T_S is not None
            has_robot = self._robot is not None and calibration.A_F_S is not None
            if has_tracker and has_robot and calibration.A_LT_B is None:
                has_robot = False  # without A_LT_B the robot cannot stand in for the tracker
            if has_tracker or has_robot:
                frames = SyncFrames(
                    A_T_S=calibration.A_T_S if has_tracker else None,
                    A_F_S=calibration.A_F_S if has_robot else None,
                    A_LT_B=calibration.A_LT_B if has_tracker and has_robot else None,
                )
        effects = EffectParams.from_effects(calibration.effects if calibration else {})
        if not self._settings.inertial:
            effects = replace(effects, mass_kg=0.0)
        others = replace(effects, mass_kg=0.0)
        with self._lock:
            if frames is None:
                self._sync = None
            elif self._sync is None or not _same_frames(self._sync.frames, frames):
                self._sync = PoseSynchroniser(frames, self._settings.sync)
            self._calibration = calibration
            self._unusable = unusable
            # a payload not to be used (payload_unusable): as uncalibrated
            self._compensator = (
                GravityCompensator(calibration.payload)
                if calibration is not None and not unusable
                else None
            )
            if self._compensator is None:
                self._last_pose = None  # nothing is compensated: no pose source, no tare pose
            self._effects = (
                None
                if calibration is None or others.empty
                else EffectCompensator(calibration.payload, effects, self._settings.motion)
            )
            self._inertial = (
                InertialCompensator(
                    effects.mass_kg,
                    calibration.payload.cog_m,
                    effects.inertia_kgm2,
                    self._settings.motion,
                )
                if calibration is not None and others.empty and effects.mass_kg != 0.0
                else None
            )
            self._pose_offset_ns = round(effects.offset_s * 1e9)
            self._use_tracker, self._use_robot = has_tracker, has_robot
            self._tool = calibration.tool if calibration else ""
            self._pose_warning = _pose_warning(self._tracker is not None, calibration)
            self._control.set_calibration(
                calibration, frames.frame if frames else None, payload_used=not unusable
            )
            self._filter_ext.reset()
            self._ext_suspect_until = self._seq + self._settle
            self._held = 0
            self._step = self._compiled_step()

    def _compiled_step(self) -> Callable[[Pipeline, Stamped[Any]], bool] | None:
        """The compiled twin of :meth:`_process` (``FtStep``, ``common/_ft_step.c``) for
        the configuration it covers, else None: calibrated, with a synchroniser, the
        compiled encoder's bytes to the sink, and nothing it leaves to the Python path (a
        recorder, the identify service's history, effect or inertial compensation, the
        per-sample bound). It reads and writes this pipeline's state where
        :meth:`_process` keeps it, so the two may take turns."""
        core = sample_core.compiled()
        if (
            core is None
            or type(self) is not Pipeline  # the twin calls this class's methods, not overrides
            or self._encode_wrench is None
            or self._encoded_sink is None
            or self._recorder is not None
            or self._history is not None
            or self._sync is None
            or self._compensator is None
            or self._effects is not None
            or self._inertial is not None
            or self._bound_per_sample
        ):
            return None
        step: Callable[[Pipeline, Stamped[Any]], bool] = core.FtStep(
            self._ft_clock,
            self._sync.pose_at,
            self._filter_raw,
            self._filter_ext,
            PERIOD_TOLERANCE,
            self._compensator,
            self._encode_wrench,
            self._encoded_sink,
            WrenchSample,
            Pipeline._publish,
            Pipeline._publish_sensor_pose,
            Pipeline._restart_motion,
            self._sink.wants,
            self._control,
            _FLAG_SETS,
            _POSE_SOURCES,
            (PoseSource.NONE, PoseSource.TRACKER, PoseSource.ROBOT),
            (_STALE, _EXTRAPOLATED, _SATURATED, _FAULT, _SETTLING, _GAP, _TIME_UNCERTAIN),
            (TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_COMPENSATED, TOPIC_POSE_SENSOR),
            self._settle,
            self._pose_offset_ns,
            self._pose_decimation,
            self._tool,
        ).step
        return step

    def _restart_motion(self) -> None:
        self._rest.reset()
        if self._inertial is not None:
            self._inertial.reset()
        if self._effects is not None:
            self._effects.restart_motion()

    def current_wrench_and_pose(self) -> tuple[np.ndarray, SyncedPose | None]:
        """The latest filtered raw wrench and the pose it was taken at (for ``tare``)."""
        with self._lock:
            state = self._filter_raw.state
            wrench = state[:, 0].copy() if state is not None else self._last_raw.copy()
            return wrench, self._last_pose

    def history_snapshot(self) -> tuple[HistorySnapshot, int] | None:
        """The kept raw inputs and UTC minus the monotonic clock (ns); None without history."""
        if self._history is None:
            return None
        with self._lock:
            return self._history.snapshot(), self._utc_offset_ns

    # --- the loop ----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Process samples until ``stop`` is set."""
        while not stop.is_set():
            self.turn(timeout_s=0.05)

    def turn(self, timeout_s: float) -> int:
        """One turn: poses into the synchroniser, then the queued F/T samples.

        Waits up to ``timeout_s`` for the first F/T sample; returns how many were done.
        When the F/T datagrams come closer together than the batch window
        (``batch_window_ns``, :func:`batch_holds`), the turn then sleeps the window, so
        that the next turn takes what arrived meanwhile together: at 7000 Hz each wake-up
        of this thread, and each wake-up of zenoh's transmission thread by a put, costs
        more than the sample's processing (``bench/e2e_bench.py``). A sample that arrived
        during the turn's processing or the sleep waits at most the two; the samples keep
        their host stamps, so the clock models and the pose lookup see the same times.
        """
        if self._on_turn is not None:
            self._on_turn()
        arrived = self._receive_ft(min(timeout_s, _PENDING_POLL_S) if self._pending else timeout_s)
        with self._lock:
            self._take_poses()
            self._pending.extend(arrived)
            done = self._process_ready(time.monotonic_ns())
        now_ns = time.monotonic_ns()
        if now_ns >= self._next_status_ns:
            self._next_status_ns = now_ns + int(self._settings.status_period_s * 1e9)
            self._follow_wall_clock()
            status = self.status()
            self._sink.publish(TOPIC_STATUS, status)
            if self._recorder is not None:
                self._recorder.record(TOPIC_STATUS, status, log_time_ns=status.t_ns)
        if arrived:
            self._hold_for_a_batch(arrived)
        return done

    def _hold_for_a_batch(self, arrived: list[Stamped[Any]]) -> None:
        """Sleep the batch window when :func:`batch_holds` says so and no sample waits for
        a pose (see :meth:`turn`)."""
        window_ns = self._settings.batch_window_ns
        newest_ns = arrived[-1].host_ns
        previous_ns, self._newest_ft_host_ns = self._newest_ft_host_ns, newest_ns
        if not window_ns or self._pending:
            return
        one_datagram = len(arrived) > 1 and arrived[-2].host_ns == newest_ns
        if batch_holds(previous_ns, newest_ns, len(arrived), one_datagram, window_ns):
            # the whole window from now: sleeping only its rest after the newest arrival
            # took 49-52 % of a core at 7000 Hz against 36-41 % (bench/RESULTS.md)
            self.batches_held += 1
            time.sleep(window_ns / 1e9)

    def _receive_ft(self, wait_s: float) -> list[Stamped[Any]]:
        """The F/T samples that arrived, waiting up to ``wait_s`` for input.

        When this thread reads every input itself (:class:`InputWait`), it wakes for a
        pose as for an F/T sample, and the poses are taken after this returns; only the
        drivers the wait names are read.
        """
        if self._input_wait is not None:
            self._to_read = self._input_wait.wait(wait_s)
            return self._ft.drain() if self._ft in self._to_read else []
        first = self._ft.recv(wait_s)
        return [] if first is None else [first, *self._ft.drain()]

    def _follow_wall_clock(self) -> None:
        """Take up a change of the wall clock (a step is counted) for ``utc_ns``."""
        offset_ns = self._utc_clock_ns() - time.monotonic_ns()
        with self._lock:
            if abs(offset_ns - self._utc_offset_ns) > _CLOCK_STEP_NS:
                self.counters.clock_steps += 1
            self._utc_offset_ns = offset_ns

    def _process_ready(self, now_ns: int) -> int:
        """Process the pending F/T samples the pose streams have caught up with.

        A sample waits while the newest pose sample was received more than half the
        extrapolation allowance before it (the pose stream is late: the machine or the
        tracker stalled), but never longer than ``max_pose_wait_ns``: then it is served
        with whatever pose there is -- stale and flagged if need be. Normally the pose
        stream is current and nothing waits.
        """
        done = 0
        lead_ns = self._pose_lead_ns
        twin = self._step  # set_calibration changes it under the same lock only
        while self._pending:
            stamped = self._pending[0]
            waiting = (
                self._sync is not None
                and self._newest_pose_host_ns < stamped.host_ns - lead_ns
                and now_ns - stamped.host_ns < self._settings.max_pose_wait_ns
            )
            if waiting:
                break
            stamped = self._pending.popleft()
            if twin is None or not twin(self, stamped):  # False: no device clock
                self._process(stamped)
            done += 1
        return done

    def _take_poses(self) -> None:
        """Drain the pose drivers due this turn: those the wait named, and those it does
        not read."""
        tracker, robot = self._tracker, self._robot
        named, every_turn = self._to_read, self._drained_every_turn
        if tracker is not None and (tracker in named or tracker in every_turn):
            for s in tracker.drain():
                self.counters.tracker_samples += 1
                if self._recorder is not None:
                    self._recorder.record(TOPIC_INPUT_TRACKER, tracker_input(s))
                self.add_tracker_sample(s)
        if robot is not None and (robot in named or robot in every_turn):
            for r in robot.drain():
                self.counters.robot_samples += 1
                if self._recorder is not None:
                    self._recorder.record(TOPIC_INPUT_ROBOT, robot_input(r))
                self.add_robot_sample(r)

    def add_tracker_sample(self, s: Stamped[TrackerSample]) -> None:
        """Feed one tracker sample to the synchroniser (also used by replay)."""
        if s.device_time_ns is None:
            t = s.host_ns
        else:
            t = self._tracker_clock.update(s.device_time_ns, s.host_ns)
            self._tracker_clock_settled = self._tracker_clock.settled
        if self._history is not None and s.payload.A_LT_T is not None:
            self._history.add_tracker(t, s.payload.A_LT_T)
        if self._sync is not None and self._use_tracker:
            self._sync.add_tracker(t, s.payload.A_LT_T)
            self._newest_pose_host_ns = max(self._newest_pose_host_ns, s.host_ns)

    def add_robot_sample(self, r: Stamped[EgmSample]) -> None:
        """Feed one robot sample to the synchroniser (also used by replay)."""
        if r.device_time_ns is None:
            t = r.host_ns
        else:
            t = self._robot_clock.update(r.device_time_ns, r.host_ns)
            self._robot_clock_settled = self._robot_clock.settled
        if self._history is not None:
            self._history.add_robot(t, r.payload.A_B_F)
        if self._sync is not None and self._use_robot:
            self._sync.add_robot(t, r.payload.A_B_F)
            self._newest_pose_host_ns = max(self._newest_pose_host_ns, r.host_ns)

    def process_ft_sample(self, stamped: Stamped[Any]) -> None:
        """Process one F/T sample (the loop does this; replay calls it directly)."""
        with self._lock:
            twin = self._step
            if twin is None or not twin(self, stamped):
                self._process(stamped)

    def _process(self, stamped: Stamped[Any]) -> None:
        """Process one F/T sample in Python: the reference of the compiled twin
        (``self._step``), which the callers try first."""
        # the flags are bits (_STALE ...) until published, their set one lookup (_FLAG_SETS)
        recorder = self._recorder
        if recorder is not None:
            recorder.record(TOPIC_INPUT_FT, force_torque_input(stamped))
        device = stamped.device_time_ns
        clock = self._ft_clock
        t_ns = stamped.host_ns if device is None else clock.update(device, stamped.host_ns)
        utc_ns = t_ns + self._utc_offset_ns
        reading: FtReading = stamped.payload
        raw = reading.wrench
        self._last_raw = raw
        self._sensor_seq = stamped.sequence
        if self._history is not None:
            self._history.add_ft(t_ns, raw)
        seq = self._seq
        self._seq = seq + 1
        counters = self.counters
        counters.processed += 1

        bits = 0
        if not reading.healthy:  # a non-zero status word
            bits = _FAULT
            counters.sensor_fault += 1
        if reading.saturated:  # asked apart: no reading's contract may hide it
            bits |= _SATURATED
            counters.saturated += 1
        ft_time_uncertain = False
        if device is not None:
            # Samples lost before this one: the period is the shortest step of the device
            # clock seen (it counts samples, so steps are whole periods), and a step beyond
            # 1.5 periods (2 step > 3 period) lost some. A step back (the device restarted
            # its counter) starts the estimate again.
            last, period = self._last_ft_device_ns, self._ft_period_ns
            self._last_ft_device_ns = device
            if last is not None:
                step = device - last
                if step <= 0:
                    self._ft_period_ns = None
                elif period is None:
                    self._ft_period_ns = step
                else:
                    if step < period:
                        self._ft_period_ns = step
                    if 2 * step > 3 * period:
                        bits |= _GAP
                        counters.input_gaps += 1
            ft_time_uncertain = not clock.settled
        if seq < self._settle:
            bits |= _SETTLING
        if ft_time_uncertain:
            bits |= _TIME_UNCERTAIN
        filtered = self._filter_raw.step(raw, device)  # lost samples: predicted over
        wants = self._sink.wants

        sync = self._sync
        if sync is None or self._compensator is None:
            counters.uncalibrated += 1
            if ft_time_uncertain:  # flagged: counted on this path too
                counters.time_uncertain += 1
            frozen = _FLAG_SETS[bits | _UNCALIBRATED]
            none = PoseSource.NONE
            if recorder is not None or wants(TOPIC_WRENCH_RAW):
                self._publish(TOPIC_WRENCH_RAW, seq, t_ns, utc_ns, raw, none, frozen, None)
            if recorder is not None or wants(TOPIC_WRENCH_FILTERED):
                self._publish(
                    TOPIC_WRENCH_FILTERED, seq, t_ns, utc_ns, filtered, none, frozen, None
                )
            return
        pose = sync.pose_at(t_ns + self._pose_offset_ns)  # time_offset: stamps late
        self._last_pose = pose
        source = _POSE_SOURCES[pose.source]
        if source is not PoseSource.NONE and source is not self._motion_source:
            # one fit over two sources' poses takes their disagreement for motion: start
            # the motion estimate again (flagged motion_settling until it has refilled). A
            # stale pose (no source) is held, not another source's: no restart for it.
            if self._motion_source is not PoseSource.NONE:
                self._restart_motion()
            self._motion_source = source
        stale = pose.stale
        if stale:
            bits |= _STALE
            counters.stale_pose += 1
        if pose.extrapolated:
            bits |= _EXTRAPOLATED
        if source is PoseSource.ROBOT:
            counters.robot_pose += 1
            if not self._robot_clock_settled:
                bits |= _TIME_UNCERTAIN
        elif source is PoseSource.TRACKER and not self._tracker_clock_settled:
            bits |= _TIME_UNCERTAIN
        if bits & _TIME_UNCERTAIN:
            counters.time_uncertain += 1
        age = pose.age_ns
        # raw and filtered do not use the pose: only the F/T clock's uncertainty is theirs
        own = _FLAG_SETS[bits if ft_time_uncertain else bits & ~_TIME_UNCERTAIN]
        if recorder is not None or wants(TOPIC_WRENCH_RAW):
            self._publish(TOPIC_WRENCH_RAW, seq, t_ns, utc_ns, raw, source, own, age)
        if recorder is not None or wants(TOPIC_WRENCH_FILTERED):
            self._publish(TOPIC_WRENCH_FILTERED, seq, t_ns, utc_ns, filtered, source, own, age)

        R_P_S = pose.R_P_S
        served = not math.isnan(R_P_S[0, 0])  # NaN until the first pose has been served
        if not served:
            counters.no_pose_yet += 1
        else:
            external: np.ndarray | None = None  # None: held (the control outputs hold too)
            if stale and self._filter_ext.initialised:
                # The pose is not this sample's: hold the last estimate (flagged) rather
                # than feed the filter a wrench compensated with the wrong gravity, which
                # would stay in its state for seconds after the pose is back.
                compensated = self._last_compensated
                if not self._held:
                    self._held_since_ns = device
                self._held += 1
            else:
                if bits & (_STALE | _TIME_UNCERTAIN):
                    # The filter is fed a suspect input (a stale pose's wrench before there
                    # is an estimate to hold, a pose that may be timed off) and carries it
                    # for its settling time: flag its output as long.
                    self._ext_suspect_until = seq + self._settle
                if self._held:
                    # Nothing entered the filter during the hold, but it resumes from a state
                    # that old: predicted over the gap (a device clock), its gain is high and
                    # its output noisier than the filtered noise until it has settled again,
                    # which takes about as long as the gap (in periods of the device clock:
                    # F/T records lost meanwhile count), at most its settling time; stepped
                    # one period (no device clock, or one that went back), it lags whatever
                    # changed in the gap for its whole settling time.
                    recovery = self._settle
                    since, period = self._held_since_ns, self._ft_period_ns
                    if device is not None and since is not None and period and device > since:
                        recovery = min(recovery, -(-(device - since) // period))  # ceil
                    self._ext_suspect_until = max(self._ext_suspect_until, seq + recovery)
                    self._held = 0
                motion_valid = True
                if self._effects is not None:
                    external = self._effects.compensate(
                        raw, R_P_S, t_ns * 1e-9, reading.temp_c, pose.position_m
                    )
                    motion_valid = self._effects.motion_valid
                else:
                    external = self._compensator.compensate(raw, R_P_S)
                    if self._inertial is not None:
                        # the payload's inertial wrench (estimator/inertial.py), causal
                        external -= self._inertial.wrench(t_ns * 1e-9, R_P_S, pose.position_m)
                        motion_valid = self._inertial.valid
                if not motion_valid:
                    bits |= _MOTION_SETTLING
                    # the filter keeps this input's error for its settling time, as it does
                    # a suspect pose's: its output is flagged as long
                    self._ext_suspect_until = seq + self._settle
                compensated = self._filter_ext.step(external, device)
                self._last_compensated = compensated
            if seq <= self._ext_suspect_until:
                bits |= _SETTLING
            frozen = _FLAG_SETS[bits]
            sigma = None
            if self._bound_per_sample:
                # the bound covers the gravity calibration's error: published at rest only;
                # a held pose is not measured, and the F/T residual sees a move start at once
                residual = None if stale or external is None else external - compensated
                at_rest = self._rest.update(t_ns * 1e-9, R_P_S, pose.position_m, residual)
                sigma = self._control.sample_sigma(pose, at_rest)
            if recorder is not None or wants(TOPIC_WRENCH_COMPENSATED):
                self._publish(
                    TOPIC_WRENCH_COMPENSATED,
                    seq,
                    t_ns,
                    utc_ns,
                    compensated,
                    source,
                    frozen,
                    age,
                    sigma,
                    self._tool,
                )
            control = self._control
            if control.wanted():
                control.publish(
                    seq,
                    t_ns,
                    utc_ns,
                    self._sensor_seq,
                    pose,
                    source,
                    frozen,
                    age,
                    external,
                    compensated,
                    sigma,
                )
            elif external is not None:  # all publish would do
                control.last_external = external
            counters.published += 1
        if (
            served
            and seq % self._pose_decimation == 0
            and (recorder is not None or wants(TOPIC_POSE_SENSOR))
        ):
            self._publish_sensor_pose(seq, t_ns, utc_ns, pose, source, bits)

    def _publish_sensor_pose(
        self, seq: int, t_ns: int, utc_ns: int, pose: SyncedPose, source: PoseSource, bits: int
    ) -> None:
        """Send ``pose/sensor`` for sample ``seq`` with the pose flags of ``bits`` (the
        caller asked whether anyone wants it)."""
        sample = SensorPose(
            seq=seq,
            t_ns=t_ns,
            utc_ns=utc_ns,
            frame=pose.frame,
            position=tuple(pose.position_m.tolist()),
            quaternion_wxyz=tuple(pose.quat_wxyz),
            source=source,
            flags=sorted(_FLAG_SETS[bits & _POSE_FLAGS]),
        )
        if not math.isfinite(sum(sample.position) + sum(sample.quaternion_wxyz)):
            self.counters.nonfinite += 1  # a pose stream's NaN: not sent as a number
            return
        self._sink.publish(TOPIC_POSE_SENSOR, sample)
        if self._recorder is not None:
            self._recorder.record(TOPIC_POSE_SENSOR, sample, log_time_ns=sample.t_ns)

    def _publish(
        self,
        topic: str,
        seq: int,
        t_ns: int,
        utc_ns: int,
        wrench: np.ndarray,
        source: PoseSource,
        flags: frozenset[Flag],
        pose_age_ns: int | None,
        sigma: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
        tool: str = "",
    ) -> None:
        """Send one wrench sample: the caller asked whether anyone wants ``topic`` (or a
        recorder takes it)."""
        if self._encode_wrench is not None and self._recorder is None:
            # the compiled core writes the message's bytes; None: a number the message
            # below refuses (NaN, out of range), which it then raises for
            data: bytes | None = self._encode_wrench(
                seq,
                t_ns,
                utc_ns,
                "sensor",
                wrench,
                source,
                flags,
                self._sensor_seq,
                pose_age_ns,
                () if sigma is None else sigma[0],
                () if sigma is None else sigma[1],
                tool,
            )
            if data is not None and self._encoded_sink is not None:
                self._encoded_sink.put_protobuf(topic, WrenchSample, data)
                return
        fx, fy, fz, tx, ty, tz = wrench.tolist()
        if not math.isfinite(fx + fy + fz + tx + ty + tz):  # protobuf would carry NaN
            require_finite(topic, (fx, fy, fz, tx, ty, tz))
        sigma_f, sigma_t = sigma if sigma is not None else ((), ())
        sample = WrenchSample(
            seq=seq,
            t_ns=t_ns,
            utc_ns=utc_ns,
            frame="sensor",
            force=(fx, fy, fz),
            torque=(tx, ty, tz),
            pose_source=source,
            flags=sorted(flags),  # in the schema's order, so equal samples encode alike
            sensor_seq=self._sensor_seq,
            pose_age_ns=pose_age_ns,
            sigma_force=sigma_f,
            sigma_torque=sigma_t,
            tool=tool,
        )
        self._sink.publish(topic, sample)
        if self._recorder is not None:
            self._recorder.record(topic, sample, log_time_ns=t_ns)

    # --- status ------------------------------------------------------------------------

    def drivers(self) -> Sequence[DriverBase[Any, Any]]:
        """The drivers the pipeline reads, F/T first."""
        return [d for d in (self._ft, self._tracker, self._robot) if d is not None]

    def status(self) -> Status:
        """The status message: every stream's health and the pipeline's own counts."""
        now = time.monotonic_ns()
        with self._lock:  # one consistent snapshot of the counters
            c = replace(self.counters)
        streams = [stream_status(d.health()) for d in self.drivers()]
        streams.append(
            stream_status(
                DriverHealth(
                    name="pipeline",
                    state="running",
                    rate_hz=self._ft.health().rate_hz,
                    last_sample_age_s=None,
                    received=c.processed,
                    accepted=c.published,
                    gaps=c.stale_pose,
                    duplicates=0,
                    reordered=0,
                    resyncs=0,
                    malformed=c.nonfinite + self._control.nonfinite,
                    dropped=c.uncalibrated + c.no_pose_yet,
                    queued=0,
                    reconnects=0,
                    last_error=None,
                )
            )
        )
        pose = self._last_pose
        sigma_force, sigma_torque = self._control.status_sigma(pose)
        return Status(
            t_ns=now,
            utc_ns=now + self._utc_offset_ns,
            state="running",
            pose_source=PoseSource[pose.source.upper()] if pose is not None else PoseSource.NONE,
            calibration_id=self._calibration.id if self._calibration else "",
            filter_id=_filter_id(self._settings),
            streams=streams,
            recorder=self._recorder.status() if self._recorder is not None else None,
            pipeline=PipelineCounts(
                processed=c.processed,
                published=c.published,
                uncalibrated=c.uncalibrated,
                no_pose_yet=c.no_pose_yet,
                pose_stale=c.stale_pose,
                robot_pose=c.robot_pose,
                sensor_saturated=c.saturated,
                sensor_fault=c.sensor_fault,
                clock_steps=c.clock_steps,
                input_gaps=c.input_gaps,
                time_uncertain=c.time_uncertain,
                tcp_unserved=self._control.tcp_unserved,
            ),
            sigma_force=sigma_force,
            sigma_torque=sigma_torque,
            tcp_frame=self._control.tcp_frame,
            tool=self._tool,
            pose_warning=self._pose_warning,
            calibration_warning=self._unusable,
        )


def batch_holds(
    previous_ns: int, newest_ns: int, count: int, one_datagram: bool, window_ns: int
) -> bool:
    """Whether the loop sleeps for a batch after a turn (:meth:`Pipeline.turn`).

    Parameters
    ----------
    previous_ns : int
        The host stamp of the newest F/T sample of the turn before.
    newest_ns : int
        The host stamp of this turn's newest F/T sample.
    count : int
        This turn's F/T samples.
    one_datagram : bool
        Whether this turn's two newest samples came in one datagram (equal stamps).
    window_ns : int
        The batch window; 0 holds never.

    Returns
    -------
    bool
        True when this turn's samples came less than the window apart on average since
        the turn before, ``(newest_ns - previous_ns) / count < window_ns``, the two newest
        in different datagrams: then a window gathers more than one datagram. Not for a
        slower stream, where it would gather nothing; not for a backlog read at once
        (samples stamped when read, as the CAN drivers stamp them, come microseconds
        apart, but no faster on average than the stream); not for the records of one
        datagram (the Net F/T's buffered mode), whose stamps do not show the datagrams'
        spacing.
    """
    return not one_datagram and 0 < newest_ns - previous_ns < window_ns * count


def _input_wait(ft: DriverBase[Any, Any], *poses: DriverBase[Any, Any] | None) -> InputWait | None:
    """One wait for every driver this thread reads, when the F/T stream is one of them and
    all of them can be polled; None: the F/T driver's own ``recv`` waits (and pose drivers
    read here, if any, are drained once a turn)."""
    pulled = [d for d in (ft, *poses) if d is not None and d.pulled]
    if not ft.pulled or not all(d.pollable for d in pulled):
        return None
    return InputWait(pulled)


def _pose_warning(has_tracker: bool, calibration: Calibration | None) -> str:
    """What the status says while the tracker runs but its poses cannot be used: an
    absent ``A_T_S`` is never taken as the identity (a wrong gravity direction unflagged)."""
    if not has_tracker or calibration is None or calibration.A_T_S is not None:
        return ""
    return (
        "tracker poses unused: the calibration has no tmac_to_sensor "
        "(measure it with ftbridge calibrate tmac-sensor)"
    )


def _same_frames(a: SyncFrames, b: SyncFrames) -> bool:
    """True when both hold the same transforms (None where the other has None)."""
    pairs = ((a.A_T_S, b.A_T_S), (a.A_F_S, b.A_F_S), (a.A_LT_B, b.A_LT_B))
    return all(
        (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
        for x, y in pairs
    )


def _filter_id(settings: PipelineSettings) -> str:
    mode = "ss" if settings.steady_state else "full"
    return f"kf-{mode}-{settings.kalman.label()}"
