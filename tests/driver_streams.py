"""The virtual cell's streams as the daemon's drivers deliver them, and the daemon's pipeline
run over them without a device: real drivers, never started (no socket, no thread), fed
sample by sample in host-time order as the daemon's loop feeds them.

Shared by the tests that judge the pipeline offline (replay, inertial, backlog, T-Mac) and
by ``bench/inertial_compensation.py``; it is test machinery, so it lives beside the tests
rather than in the package users install.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable
from typing import Any

import numpy as np

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config
from ftbridge.daemon.runtime.pipeline import OutputSink, Pipeline
from ftbridge.daemon.runtime.recorder import Recorder
from ftbridge.daemon.runtime.run_command import pipeline_settings
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.wire.messages import (
    Message,
    WrenchSample,
    robot_input,
    tracker_input,
)
from ftbridge.daemon.wire.topics import TOPIC_INPUT_ROBOT, TOPIC_INPUT_TRACKER
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.egm_codec import CartesianPose, EgmRobotMessage
from ftbridge.drivers.emscon import BEAM_BROKEN_EVENT, tracker_sample
from ftbridge.drivers.emscon_codec import (
    LengthUnit,
    MeasurementStatus,
    ProbeMeasValue,
    RotationStatus,
    TriggerStatus,
    encode_rotation_status,
)
from ftbridge.drivers.netft import NetFtReading
from ftbridge.drivers.netft_codec import RdtRecord
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.frames import pose_from_xyz_quat
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

#: Host monotonic clock at world time 0 (a host up for 3 days).
BOOT_NS = 3 * 86_400 * 10**9
#: The streams' ranks in a list of (rank, sample): on equal host times poses go first.
TRACKER, ROBOT, FT = 0, 1, 2


class ListSink:
    """Collects what a pipeline publishes (on ``topics`` only, when given: the pipeline
    builds no message for a topic nobody wants)."""

    def __init__(self, topics: Collection[str] | None = None) -> None:
        self.published: list[tuple[str, Message]] = []
        self._topics = topics

    def wants(self, topic: str) -> bool:
        return self._topics is None or topic in self._topics

    def publish(self, topic: str, sample: Message) -> None:
        if self.wants(topic):
            self.published.append((topic, sample))

    def wrench_samples(self, topic: str) -> list[WrenchSample]:
        """What was published on ``topic``, in order."""
        return [s for t, s in self.published if t == topic and isinstance(s, WrenchSample)]


def paper_world(seed: int) -> World:
    """The paper scenario's world for ``seed``, its clock at 0."""
    return World(load_scenario("paper"), seed=seed, start_s=0.0)


def truth_calibration(world: World) -> Calibration:
    """The world's true payload and frames as a calibration."""
    truth = world.truth
    return Calibration(
        payload=truth.payload, A_F_S=truth.A_F_S, A_LT_B=truth.A_LT_B, A_T_S=truth.A_T_S
    )


def probe_value(xyz: np.ndarray, q: np.ndarray, rotation: RotationStatus) -> ProbeMeasValue:
    """An emScon probe record of position ``xyz`` (m) and quaternion ``q`` (wxyz)."""
    return ProbeMeasValue(
        status=MeasurementStatus.ALL_OK,
        trigger_status=TriggerStatus.NOT_PRESSED,
        rotation_status=encode_rotation_status(rotation),
        time_s=0,
        time_us=0,
        position=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
        position_std_dev=(1e-5, 1e-5, 1e-5),
        position_std_dev_total=1.7e-5,
        position_covariance=(0.0, 0.0, 0.0),
        quaternion_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        rotation_angles=(0.0, 0.0, 0.0),
        rotation_angle_std_dev=(1e-5, 1e-5, 1e-5),
        rotation_angle_std_dev_total=1.7e-5,
        rotation_angle_covariance=(0.0, 0.0, 0.0),
    )


def egm_sample(seqno: int, xyz: np.ndarray, q: np.ndarray) -> EgmSample:
    """The EGM driver's sample of flange pose ``xyz`` (m), ``q`` (wxyz), number ``seqno``."""
    message = EgmRobotMessage(
        seqno=seqno,
        tm_ms=4 * seqno,
        flange_pose=CartesianPose(
            (float(xyz[0]), float(xyz[1]), float(xyz[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        ),
        joints_deg=(10.0, -20.0, 30.0, 0.0, 45.0, 90.0),
    )
    return EgmSample(message, pose_from_xyz_quat(xyz, q), session=0)


def driver_samples(data: Dataset, rng: np.random.Generator) -> list[tuple[int, Stamped[Any]]]:
    """(stream rank, sample) of every stream in host-time order, poses first on a tie.

    Host stamps are the acquisition times plus receive jitter; device clocks count samples.
    The tracker loses the beam once.
    """
    events: list[tuple[int, int, int, Stamped[Any]]] = []
    assert data.tracker is not None
    assert data.robot is not None
    valid = RotationStatus(status_6d_valid=True)
    for i, (t, xyz, q) in enumerate(
        zip(data.tracker.t, data.tracker.xyz, data.tracker.q_wxyz, strict=True)
    ):
        host = BOOT_NS + round(t * 1e9) + int(rng.integers(100_000, 900_000))
        sample = (
            BEAM_BROKEN_EVENT
            if i == 40
            else tracker_sample(probe_value(xyz, q, valid), length_unit=LengthUnit.METRE)
        )
        events.append((host, TRACKER, i, Stamped(host, i, i * 4_000_000, sample)))
    for i, (t, xyz, q) in enumerate(
        zip(data.robot.t, data.robot.xyz, data.robot.q_wxyz, strict=True)
    ):
        host = BOOT_NS + round(t * 1e9) + int(rng.integers(200_000, 1_500_000))
        events.append((host, ROBOT, i, Stamped(host, i, i * 4_000_000, egm_sample(i, xyz, q))))
    for i, (t, wrench) in enumerate(zip(data.ft.t, data.ft.wrench, strict=True)):
        host = BOOT_NS + round(t * 1e9) + int(rng.integers(50_000, 400_000))
        counts = tuple(round(v * 1000.0) for v in wrench.tolist())
        record = RdtRecord(i + 1, 5000 + i, 0, counts)
        reading = NetFtReading(record, wrench.copy())
        events.append((host, FT, i, Stamped(host, 5000 + i, (5000 + i) * 1_000_000, reading)))
    return [(rank, stamped) for _, rank, _, stamped in sorted(events, key=lambda e: e[:3])]


def offline_pipeline(
    calibration: Calibration | None,
    sink: OutputSink,
    config: Config | None = None,
    recorder: Recorder | None = None,
) -> Pipeline:
    """The daemon's pipeline for ``config`` (default: the defaults) with its real drivers,
    never started."""
    config = config or Config()
    tracker, robot = build_pose_drivers(config)
    return Pipeline(
        ft=build_ft_driver(config),
        tracker=tracker,
        robot=robot,
        calibration=calibration,
        sink=sink,
        recorder=recorder,
        settings=pipeline_settings(config),
    )


def feed(
    pipeline: Pipeline,
    samples: Iterable[tuple[int, Stamped[Any]]],
    recorder: Recorder | None = None,
) -> None:
    """Give the pipeline each (rank, sample) in turn, as the daemon's loop does: pose inputs
    are recorded (into ``recorder``, when given) when taken, F/T ones by the pipeline."""
    for rank, stamped in samples:
        if rank == TRACKER:
            if recorder is not None:
                recorder.record(TOPIC_INPUT_TRACKER, tracker_input(stamped))
            pipeline.add_tracker_sample(stamped)
        elif rank == ROBOT:
            if recorder is not None:
                recorder.record(TOPIC_INPUT_ROBOT, robot_input(stamped))
            pipeline.add_robot_sample(stamped)
        else:
            pipeline.process_ft_sample(stamped)


def run_pipeline(
    samples: Iterable[tuple[int, Stamped[Any]]],
    calibration: Calibration | None,
    config: Config | None = None,
    topics: Collection[str] | None = None,
) -> tuple[Pipeline, ListSink]:
    """The pipeline (:func:`offline_pipeline`) after all of ``samples``, and what it
    published (on ``topics``, when given)."""
    sink = ListSink(topics)
    pipeline = offline_pipeline(calibration, sink, config)
    feed(pipeline, samples)
    return pipeline, sink


def compensate_world(
    world: World,
    calibration: Calibration,
    start_s: float,
    end_s: float,
    config: Config | None = None,
    then: Calibration | None = None,
) -> Any:
    """The pipeline (real drivers, never started) over the world's streams from ``start_s``
    to ``end_s``: what it published (wrenches, by topic), and its status at the end (after
    switching to ``then``, if given)."""
    data = world.sample_dataset(end_s=end_s, start_s=start_s)
    samples = driver_samples(data, np.random.default_rng(5))
    pipeline, sink = run_pipeline(samples, calibration, config)
    if then is not None:
        pipeline.set_calibration(then)
    published: dict[str, list[WrenchSample]] = {}
    for topic, sample in sink.published:
        if isinstance(sample, WrenchSample):
            published.setdefault(topic, []).append(sample)
    return published, pipeline.status()
