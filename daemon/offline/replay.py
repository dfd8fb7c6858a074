"""``ftbridge replay REC.mcap``: the daemon's pipeline run again on recorded inputs.

The inputs of a recording (``input/ft``, ``input/tracker``, ``input/robot``) are read in
log-time order (their ``host_ns``), a pose sample before an F/T sample of the same time as
the daemon's loop takes queued poses first, and turned back into the drivers'
:class:`~ftbridge.drivers.base.Stamped` samples: the inverses of
:func:`~ftbridge.daemon.wire.messages.force_torque_input`, ``tracker_input`` and ``robot_input``.
Poses are rebuilt from the recorded position and quaternion exactly as the drivers build
them (the tracker's with :func:`~ftbridge.estimator.frames.pose_from_xyz_quat_floats`, the
robot's with :func:`~ftbridge.estimator.frames.pose_from_xyz_quat`), so ``A_LT_T`` and
``A_B_F`` come back bit for bit. They go through
:class:`~ftbridge.daemon.runtime.pipeline.Pipeline`'s
offline methods with the configuration's settings and the calibration given, as fast as
they can, and every output goes to a sink (zenoh) and/or a new MCAP file holding the
inputs as recorded and every output, with log time = the output's ``t_ns``.

Determinism: the same recording, configuration and calibration give a byte-identical
output file. Nothing in it comes from a clock: ``utc_ns = t_ns + offset`` with the offset
the recording's own outputs show (``utc_ns - t_ns`` of its first wrench sample; 0 for a
recording without outputs, e.g. an imported dataset), publish time = log time, the
metadata names the input files but not when the replay ran, and the file is written by
:class:`~ftbridge.daemon.offline.interchange.RecordingWriter` (chunks closed by size only). The
``status`` topic is not replayed: its content is the live daemon's wall-clock health.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config
from ftbridge.daemon.offline.interchange import INPUT_TOPICS, RecordingWriter
from ftbridge.daemon.offline.recording_reader import RecordedSample, Recording, RecordingError
from ftbridge.daemon.runtime.pipeline import OutputSink, Pipeline, PipelineCounters
from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS
from ftbridge.daemon.runtime.run_command import pipeline_settings
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.wire.messages import (
    ForceTorqueInput,
    Message,
    RobotInput,
    SensorPose,
    TrackerInput,
    TrackerPoseStatus,
    WrenchSample,
    device_time_ns,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_FT,
    TOPIC_INPUT_ROBOT,
    TOPIC_INPUT_TRACKER,
    TOPIC_WRENCH_RAW,
)
from ftbridge.drivers.base import DriverBase, Stamped
from ftbridge.drivers.canopen_ft import canopen_saturated
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.egm_codec import CartesianPose, EgmRobotMessage
from ftbridge.drivers.emscon import PoseStatus, TrackerSample
from ftbridge.drivers.emscon_codec import ProbeMeasValue
from ftbridge.drivers.netft import rdt_saturated
from ftbridge.drivers.netft_can import can_saturated
from ftbridge.estimator.frames import pose_from_xyz_quat, pose_from_xyz_quat_floats

FloatArray = NDArray[np.float64]

#: Progress is reported each time this fraction of the recorded time has been replayed.
PROGRESS_STEP = 0.1


# --- input records back into driver samples --------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class RecordedReading:
    """An F/T sample rebuilt from its record: a :class:`~ftbridge.drivers.base.FtReading`.

    Attributes
    ----------
    record : ForceTorqueInput
    wrench : ndarray, shape (6,)
        ``[fx, fy, fz, tx, ty, tz]``, N and N*m, as the driver scaled it.
    saturated : bool
        The driver's saturation flag, from the status word as the transport reads it.
    """

    record: ForceTorqueInput
    wrench: FloatArray
    saturated: bool

    @property
    def counts(self) -> tuple[int, ...]:
        """The raw counts as recorded (empty when the device sent none)."""
        return tuple(self.record.counts)

    @property
    def status(self) -> int:
        """The status word as recorded."""
        return self.record.status

    @property
    def healthy(self) -> bool:
        """True when the status word is 0."""
        return self.record.status == 0

    @property
    def temp_c(self) -> float | None:
        """The sensor temperature as recorded."""
        record = self.record
        return record.temp_c if record.HasField("temp_c") else None


#: How each transport's driver reads saturation from the status word. A recorded Net F/T
#: CAN status is read as long data's (the daemon polls long data).
_SATURATED: dict[str, Callable[[int], bool]] = {
    "netft": rdt_saturated,
    "netft_can": can_saturated,
    "canopen": canopen_saturated,
}


def stamped_force_torque(record: ForceTorqueInput, transport: str) -> Stamped[RecordedReading]:
    """The F/T sample a record was made from (inverse of ``force_torque_input``).

    Parameters
    ----------
    record : ForceTorqueInput
    transport : {"netft", "netft_can", "canopen"}
        ``[sensor] transport``: what the status word means.
    """
    saturated = _SATURATED[transport](record.status)
    reading = RecordedReading(record, np.array(record.wrench, dtype=np.float64), saturated)
    return Stamped(record.host_ns, record.sequence, device_time_ns(record), reading)


def stamped_tracker(record: TrackerInput) -> Stamped[TrackerSample]:
    """The tracker sample a record was made from (inverse of ``tracker_input``).

    ``A_LT_T = [R(q) p; 0 1]`` is rebuilt as the driver built it (only for
    ``PoseStatus.OK``). Of the emScon record only what the recording keeps is set: status,
    rotation status, position (in metres, so as if the length unit were metres) and the
    quaternion as received; its time stamp, deviations and angles are zero.
    """
    position = np.array(record.position, dtype=np.float64) if record.position else None
    pose = raw = None
    if len(record.position) == 3 and len(record.quaternion_wxyz) == 4:
        x, y, z = record.position
        w, qx, qy, qz = record.quaternion_wxyz
        if record.status == TrackerPoseStatus.OK:
            pose = pose_from_xyz_quat_floats((x, y, z), (w, qx, qy, qz))
        zero3 = (0.0, 0.0, 0.0)
        raw = ProbeMeasValue(
            status=record.measurement_status,
            trigger_status=0,
            rotation_status=record.rotation_status,
            time_s=0,
            time_us=0,
            position=(x, y, z),
            position_std_dev=zero3,
            position_std_dev_total=0.0,
            position_covariance=zero3,
            quaternion_wxyz=(w, qx, qy, qz),
            rotation_angles=zero3,
            rotation_angle_std_dev=zero3,
            rotation_angle_std_dev_total=0.0,
            rotation_angle_covariance=zero3,
        )
    status = PoseStatus[TrackerPoseStatus(record.status).name]
    sample = TrackerSample(status, pose, position, raw)
    return Stamped(record.host_ns, record.sequence, device_time_ns(record), sample)


def stamped_robot(record: RobotInput) -> Stamped[EgmSample]:
    """The EGM sample a record was made from (inverse of ``robot_input``).

    ``A_B_F`` is rebuilt from position and quaternion as the driver builds it; of the
    datagram only what the record keeps is set (seqno, tm, the flange pose, joints).
    """
    x, y, z = record.position
    w, qx, qy, qz = record.quaternion_wxyz
    message = EgmRobotMessage(
        seqno=record.sequence,
        tm_ms=record.tm_ms,
        flange_pose=CartesianPose((x, y, z), (w, qx, qy, qz)),
        joints_deg=tuple(record.joints_deg),
    )
    A_B_F = pose_from_xyz_quat((x, y, z), (w, qx, qy, qz))
    sample = EgmSample(message, A_B_F, record.session)
    return Stamped(record.host_ns, record.sequence, device_time_ns(record), sample)


# --- the replay ------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplaySummary:
    """What a replay did.

    Attributes
    ----------
    inputs : dict of str to int
        Input samples fed to the pipeline, per topic.
    ignored : dict of str to int
        Input samples of pose streams the configuration disables, per topic.
    outputs : dict of str to int
        Outputs published, per topic.
    recorded_s : float
        Time between the first and the last input (host clock).
    wall_s : float
        Wall-clock time the replay took.
    utc_offset_ns : int
        ``utc_ns - t_ns`` given to every output.
    utc_offset_recorded : bool
        True if the offset came from the recording's outputs, False if it is 0 for want
        of any.
    calibration_id : str
        Empty when replayed uncalibrated.
    counters : PipelineCounters
        The pipeline's own counts (stale poses, robot poses, uncalibrated samples, ...).
    out_mcap : Path or None
    """

    inputs: dict[str, int]
    ignored: dict[str, int]
    outputs: dict[str, int]
    recorded_s: float
    wall_s: float
    utc_offset_ns: int
    utc_offset_recorded: bool
    calibration_id: str
    counters: PipelineCounters
    out_mcap: Path | None

    @property
    def speed_up(self) -> float:
        """Recorded time over replay time (``inf`` for an instant replay)."""
        return self.recorded_s / self.wall_s if self.wall_s > 0 else float("inf")

    def describe(self) -> str:
        """A few lines for the terminal."""

        def counts(by_topic: dict[str, int]) -> str:
            return ", ".join(f"{topic} {n}" for topic, n in by_topic.items()) or "none"

        offset = "from the recording" if self.utc_offset_recorded else "0 (none recorded)"
        lines = [
            f"inputs: {sum(self.inputs.values())} ({counts(self.inputs)})",
            f"outputs: {sum(self.outputs.values())} ({counts(self.outputs)})",
            f"{self.recorded_s:.3f} s recorded replayed in {self.wall_s:.3f} s "
            f"({self.speed_up:.1f}x real time)",
            f"calibration: {self.calibration_id or 'none'}; utc offset {offset}; "
            f"stale poses {self.counters.stale_pose}, robot poses {self.counters.robot_pose}",
        ]
        if self.ignored:
            lines.append(f"ignored (stream disabled in the config): {counts(self.ignored)}")
        if self.out_mcap is not None:
            lines.append(f"written: {self.out_mcap}")
        return "\n".join(lines)


_RECORDED_TOPICS = frozenset(channel.topic for channel in DAEMON_CHANNELS)


class _ReplayOutputs:
    """The pipeline's sink during a replay: re-stamps UTC, counts, writes and forwards."""

    def __init__(
        self, utc_offset_ns: int, writer: RecordingWriter | None, sink: OutputSink | None
    ) -> None:
        self._utc_offset_ns = utc_offset_ns
        self._writer = writer
        self._sink = sink
        self.counts: dict[str, int] = {}

    def wants(self, topic: str) -> bool:
        # The output recording holds every recorded topic; the outputs for control (never
        # recorded) only go to a sink that asks for them.
        return topic in _RECORDED_TOPICS or (self._sink is not None and self._sink.wants(topic))

    def publish(self, topic: str, sample: Message) -> None:
        if isinstance(sample, WrenchSample | SensorPose):
            # utc_ns = t_ns + the recording's offset (the pipeline's own comes from the clock)
            restamped = sample.__deepcopy__()  # the pipeline's message is left as it is
            restamped.utc_ns = sample.t_ns + self._utc_offset_ns
            sample = restamped
        if self._writer is not None and topic in _RECORDED_TOPICS:
            self._writer.write(topic, sample)  # log time = the output's t_ns
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._sink is not None:
            self._sink.publish(topic, sample)


class _Progress:
    """``replay: 30 % ...`` lines on a stream each time another tenth of the recorded time
    is done."""

    def __init__(self, out: TextIO | None, start_ns: int, end_ns: int) -> None:
        self._out = out
        self._start_ns = start_ns
        self._span_ns = max(end_ns - start_ns, 1)
        self._next = PROGRESS_STEP
        self._began = time.perf_counter()

    def update(self, log_time_ns: int) -> None:
        if self._out is None:
            return
        done = (log_time_ns - self._start_ns) / self._span_ns
        if done + 1e-9 < self._next:
            return
        while self._next <= done + 1e-9:
            self._next += PROGRESS_STEP
        wall = time.perf_counter() - self._began
        print(
            f"ftbridge replay: {min(done, 1.0):4.0%} ({done * self._span_ns / 1e9:.1f} of "
            f"{self._span_ns / 1e9:.1f} s recorded, {wall:.1f} s)",
            file=self._out,
            flush=True,
        )


def _first(samples: Iterator[RecordedSample]) -> RecordedSample | None:
    first = next(samples, None)
    if isinstance(samples, Generator):
        samples.close()  # it holds an open file; close it now rather than when collected
    return first


def recorded_utc_offset_ns(recording: Recording) -> int | None:
    """``utc_ns - t_ns`` of the recording's first ``wrench/raw`` output, or None."""
    first = _first(recording.samples(topics={TOPIC_WRENCH_RAW}))
    if first is None or not isinstance(first.sample, WrenchSample):
        return None
    return first.sample.utc_ns - first.sample.t_ns


def _in_feeding_order(samples: Iterator[RecordedSample]) -> Iterator[RecordedSample]:
    """Inputs in log-time order, those of one log time in ``INPUT_TOPICS`` order (poses
    first), each topic's in recorded order."""
    group: list[RecordedSample] = []
    for recorded in samples:
        if group and recorded.log_time_ns != group[0].log_time_ns:
            yield from sorted(group, key=lambda r: INPUT_TOPICS.index(r.topic))
            group.clear()
        group.append(recorded)
    yield from sorted(group, key=lambda r: INPUT_TOPICS.index(r.topic))


def _unstarted_drivers(
    config: Config,
) -> tuple[
    DriverBase[Any, Any], DriverBase[Any, TrackerSample] | None, DriverBase[Any, EgmSample] | None
]:
    """The daemon's drivers for ``config``, built and never started.

    ``Pipeline`` takes driver objects: the pose drivers' presence decides which pose
    streams it uses, and the F/T driver's health goes into ``status()``; the offline
    methods replay calls touch none of them. Building a driver opens nothing.
    """
    tracker, robot = build_pose_drivers(config)
    return build_ft_driver(config), tracker, robot


class _Feed:
    """Feeds recorded inputs to the pipeline (and copies them to the output file)."""

    def __init__(
        self,
        pipeline: Pipeline,
        writer: RecordingWriter | None,
        transport: str,
        use_tracker: bool,
        use_robot: bool,
    ) -> None:
        self._pipeline = pipeline
        self._writer = writer
        self._transport = transport
        self._skip = {
            topic
            for topic, used in ((TOPIC_INPUT_TRACKER, use_tracker), (TOPIC_INPUT_ROBOT, use_robot))
            if not used
        }
        self.inputs = dict.fromkeys(INPUT_TOPICS, 0)
        self.ignored = dict.fromkeys(INPUT_TOPICS, 0)
        self.first_ns: int | None = None
        self.last_ns = 0

    def __call__(self, recorded: RecordedSample) -> None:
        sample, topic = recorded.sample, recorded.topic
        if topic in self._skip:
            self.ignored[topic] += 1
            return
        if self._writer is not None:
            self._writer.write(
                topic,
                sample,
                log_time_ns=recorded.log_time_ns,
                publish_time_ns=recorded.publish_time_ns,
                sequence=recorded.sequence,
            )
        if isinstance(sample, ForceTorqueInput):
            self._pipeline.process_ft_sample(stamped_force_torque(sample, self._transport))
        elif isinstance(sample, TrackerInput):
            self._pipeline.add_tracker_sample(stamped_tracker(sample))
        elif isinstance(sample, RobotInput):
            self._pipeline.add_robot_sample(stamped_robot(sample))
        else:
            raise RecordingError(f"{topic} holds {type(sample).__name__}, not an input record")
        self.inputs[topic] += 1
        if self.first_ns is None:
            self.first_ns = recorded.log_time_ns
        self.last_ns = recorded.log_time_ns


def _metadata(
    recording: Recording, config: Config, calibration: Calibration | None, utc_offset_ns: int
) -> dict[str, str]:
    metadata = {
        "cell": config.cell.name,
        "replay_of": ",".join(file.path.name for file in recording.files),
        "calibration_id": calibration.id if calibration is not None else "",
        "utc_offset_ns": str(utc_offset_ns),
    }
    for file in recording.files[:1]:
        metadata |= {f"source.{key}": value for key, value in file.metadata.items()}
    return metadata


def run_replay(
    recording: Path | Sequence[Path],
    *,
    config: Config,
    calibration: Calibration | None,
    out_mcap: Path | None,
    sink: OutputSink | None = None,
    progress: TextIO | None = None,
) -> ReplaySummary:
    """Run the pipeline on a recording's inputs.

    Parameters
    ----------
    recording : Path or sequence of Path
        An MCAP file, a folder of them or a list (rotated files of one session).
    config : Config
        Gives the filter and sync settings (``pipeline_settings``), the F/T transport (what
        its status word means) and which pose streams are enabled.
    calibration : Calibration or None
        None replays uncalibrated: raw and filtered outputs only.
    out_mcap : Path or None
        The MCAP file to write (must not exist): the inputs as recorded, then every output.
    sink : OutputSink, optional
        Also gets every output (e.g. :class:`~ftbridge.daemon.runtime.outputs.ZenohOutputs`).
    progress : TextIO, optional
        Where a progress line goes after each tenth of the recorded time (e.g. stderr).

    Returns
    -------
    ReplaySummary

    Raises
    ------
    RecordingError
        If the recording cannot be read or holds no ``input/ft`` samples.
    RecordingWriteError
        If ``out_mcap`` exists or cannot be written (a partial file is removed).
    """
    began = time.perf_counter()
    with Recording(recording) as opened, contextlib.ExitStack() as stack:
        first_ft = _first(opened.samples(topics={TOPIC_INPUT_FT}))
        if first_ft is None:
            names = ", ".join(str(file.path) for file in opened.files)
            raise RecordingError(
                f"{names}: no {TOPIC_INPUT_FT} samples: replay needs the recorded F/T inputs "
                "(a recording of 'ftbridge run' with [record] dir set, or 'ftbridge import')"
            )
        recorded_offset = recorded_utc_offset_ns(opened)
        utc_offset_ns = 0 if recorded_offset is None else recorded_offset
        writer = None
        if out_mcap is not None:
            metadata = _metadata(opened, config, calibration, utc_offset_ns)
            writer = stack.enter_context(RecordingWriter(out_mcap, metadata=metadata))
        ft, tracker, robot = _unstarted_drivers(config)
        outputs = _ReplayOutputs(utc_offset_ns, writer, sink)
        pipeline = Pipeline(
            ft=ft,
            tracker=tracker,
            robot=robot,
            calibration=calibration,
            sink=outputs,
            settings=pipeline_settings(config),
        )
        feed = _Feed(
            pipeline, writer, config.sensor.transport, tracker is not None, robot is not None
        )
        starts = [f.start_ns for f in opened.files if f.start_ns is not None]
        ends = [f.end_ns for f in opened.files if f.end_ns is not None]
        ticker = _Progress(progress, min(starts), max(ends))
        for recorded in _in_feeding_order(opened.samples(topics=INPUT_TOPICS)):
            feed(recorded)
            ticker.update(recorded.log_time_ns)
    return ReplaySummary(
        inputs={topic: n for topic, n in feed.inputs.items() if n},
        ignored={topic: n for topic, n in feed.ignored.items() if n},
        outputs=dict(sorted(outputs.counts.items())),
        recorded_s=(feed.last_ns - feed.first_ns) / 1e9 if feed.first_ns is not None else 0.0,
        wall_s=time.perf_counter() - began,
        utc_offset_ns=utc_offset_ns,
        utc_offset_recorded=recorded_offset is not None,
        calibration_id=calibration.id if calibration is not None else "",
        counters=dataclasses.replace(pipeline.counters),
        out_mcap=out_mcap,
    )
