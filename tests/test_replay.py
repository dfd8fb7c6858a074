"""Replay: the pipeline run again on recorded inputs, on real MCAP files in tmp_path.

Sessions come from the virtual cell: either a dataset of ``World.sample_dataset`` imported
into a recording, or the drivers' own samples (Net F/T readings, emScon records, EGM
datagrams with device clocks and receive jitter) fed through a pipeline that records
with the daemon's :class:`Recorder`, as ``ftbridge run`` does.
"""

from __future__ import annotations

import dataclasses
import filecmp
import io
from pathlib import Path

import numpy as np
import pytest
from driver_streams import (
    BOOT_NS,
    ListSink,
    driver_samples,
    egm_sample,
    feed,
    offline_pipeline,
    paper_world,
    probe_value,
    truth_calibration,
)
from message_builders import make

from ftbridge.daemon.config import Config, TrackerSection
from ftbridge.daemon.offline.interchange import RecordingWriteError, RecordingWriter, import_dataset
from ftbridge.daemon.offline.recording_reader import Recording, RecordingError
from ftbridge.daemon.offline.replay import (
    run_replay,
    stamped_force_torque,
    stamped_robot,
    stamped_tracker,
)
from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS, Recorder, RecorderOptions
from ftbridge.daemon.wire.messages import (
    Flag,
    ForceTorqueInput,
    Message,
    PoseSource,
    RobotInput,
    SensorPose,
    WrenchSample,
    force_torque_input,
    robot_input,
    tracker_input,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_ROBOT,
    TOPIC_POSE_SENSOR,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.canopen_ft import CanOpenFtReading, FtSample, FtStatus
from ftbridge.drivers.emscon import BEAM_BROKEN_EVENT, PoseStatus, TrackerSample, tracker_sample
from ftbridge.drivers.emscon_codec import (
    LengthUnit,
    RotationStatus,
)
from ftbridge.drivers.netft import NetFtReading
from ftbridge.drivers.netft_codec import RdtRecord
from ftbridge.estimator.dataset import write_dataset
from ftbridge.estimator.frames import make_transform
from ftbridge.estimator.kalman import filter_characteristics
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

OUTPUT_TOPICS = (
    TOPIC_WRENCH_RAW,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_POSE_SENSOR,
)


def imported_session(tmp_path: Path, world: World, end_s: float) -> Path:
    write_dataset(world.sample_dataset(end_s=end_s), tmp_path / "session")
    import_dataset(tmp_path / "session", tmp_path / "session.mcap")
    return tmp_path / "session.mcap"


def outputs(path: Path) -> dict[str, list[Message]]:
    with Recording(path) as recording:
        found: dict[str, list[Message]] = {topic: [] for topic in OUTPUT_TOPICS}
        for recorded in recording.samples(topics=OUTPUT_TOPICS):
            found[recorded.topic].append(recorded.sample)
    return found


def wrench_samples(samples: list[Message]) -> list[WrenchSample]:
    assert all(isinstance(s, WrenchSample) for s in samples)
    return [s for s in samples if isinstance(s, WrenchSample)]


def wrenches(samples: list[Message]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (s), forces (N, 3) and torques (N*m, 3) of wrench samples."""
    ws = wrench_samples(samples)
    t = np.array([s.t_ns for s in ws]) / 1e9
    return t, np.array([s.force for s in ws]), np.array([s.torque for s in ws])


def live_session(directory: Path, world: World, end_s: float) -> ListSink:
    """Run a pipeline on the drivers' samples, recording as the daemon does; return what it
    published."""
    sink = ListSink()
    samples = driver_samples(world.sample_dataset(end_s=end_s), np.random.default_rng(4))
    with Recorder(RecorderOptions(directory), DAEMON_CHANNELS) as recorder:
        pipeline = offline_pipeline(truth_calibration(world), sink, recorder=recorder)
        feed(pipeline, samples, recorder)
        assert recorder.status().dropped == 0
    return sink


# --- record -> driver sample ------------------------------------------------------------


def test_records_turn_back_into_the_drivers_samples_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(0.0, 3.0, 3)
    q = rng.normal(0.0, 1.0, 4)
    q /= np.linalg.norm(q)
    value = probe_value(xyz, q, RotationStatus(status_6d_valid=True))
    live = Stamped(BOOT_NS, 17, 68_000_000, tracker_sample(value, length_unit=LengthUnit.METRE))
    back = stamped_tracker(tracker_input(live))
    assert live.payload.A_LT_T is not None
    assert back.payload.A_LT_T is not None
    assert back.payload.A_LT_T.tobytes() == live.payload.A_LT_T.tobytes()
    assert tracker_input(back) == tracker_input(live)
    hidden = value.__class__(**{**dataclasses.asdict(value), "rotation_status": 0b101})
    no_pose = Stamped(BOOT_NS, 18, None, tracker_sample(hidden, length_unit=LengthUnit.METRE))
    assert no_pose.payload.status is PoseStatus.NOT_ENOUGH_LEDS
    rebuilt = stamped_tracker(tracker_input(no_pose)).payload
    assert rebuilt.A_LT_T is None
    assert rebuilt.position_m is not None
    assert rebuilt.position_m.tolist() == xyz.tolist()
    assert tracker_input(stamped_tracker(tracker_input(no_pose))) == tracker_input(no_pose)
    beam: Stamped[TrackerSample] = Stamped(BOOT_NS, 19, None, BEAM_BROKEN_EVENT)
    assert stamped_tracker(tracker_input(beam)).payload.position_m is None
    assert tracker_input(stamped_tracker(tracker_input(beam))) == tracker_input(beam)

    egm = Stamped(BOOT_NS, 3, 12_000_000, egm_sample(3, xyz, q))
    again = stamped_robot(robot_input(egm))
    assert again.payload.A_B_F.tobytes() == egm.payload.A_B_F.tobytes()
    assert robot_input(again) == robot_input(egm)


def test_force_torque_records_keep_the_wrench_and_the_canopen_saturation_flag() -> None:
    wrench = np.array([1.5, -2.25, 176.0, 0.125, -0.5, 3e-7])
    netft = Stamped(BOOT_NS, 9, None, NetFtReading(RdtRecord(1, 9, 0, (1,) * 6), wrench))
    record = force_torque_input(netft)
    back = stamped_force_torque(record, "netft")
    assert back.payload.wrench.tobytes() == wrench.tobytes()
    assert (back.host_ns, back.sequence, back.device_time_ns) == (BOOT_NS, 9, None)
    assert not back.payload.saturated

    status = int(FtStatus.SENSING_RANGE_EXCEEDED)
    canopen = CanOpenFtReading(FtSample((1,) * 6, status, 9), wrench)
    saturated = force_torque_input(Stamped(BOOT_NS, 9, None, canopen))
    assert stamped_force_torque(saturated, "canopen").payload.saturated is canopen.saturated
    assert canopen.saturated
    assert not stamped_force_torque(saturated, "netft").payload.saturated


# --- replay ----------------------------------------------------------------------------


def test_replay_reproduces_what_the_live_pipeline_published(tmp_path: Path) -> None:
    world = paper_world(seed=2)
    live = live_session(tmp_path / "rec", world, end_s=1.5)

    sink = ListSink()
    summary = run_replay(
        tmp_path / "rec",
        config=Config(),
        calibration=truth_calibration(world),
        out_mcap=tmp_path / "replayed.mcap",
        sink=sink,
    )

    assert len(live.published) > 4000
    assert sink.published == live.published  # utc_ns too: the offset comes from the file
    assert summary.utc_offset_recorded
    assert summary.inputs == {"input/tracker": 375, "input/robot": 375, "input/ft": 1500}
    assert outputs(tmp_path / "replayed.mcap") == outputs(next((tmp_path / "rec").iterdir()))
    flags = {flag for _, s in live.published if isinstance(s, WrenchSample) for flag in s.flags}
    assert Flag.POSE_EXTRAPOLATED in flags  # the clock models and the sync were exercised


def test_replay_is_deterministic_and_compensates_gravity(tmp_path: Path) -> None:
    world = paper_world(seed=1)
    recording = imported_session(tmp_path, world, end_s=3.0)
    calibration = truth_calibration(world)
    progress = io.StringIO()

    first = run_replay(
        recording,
        config=Config(),
        calibration=calibration,
        out_mcap=tmp_path / "a.mcap",
        progress=progress,
    )
    run_replay(recording, config=Config(), calibration=calibration, out_mcap=tmp_path / "b.mcap")

    assert filecmp.cmp(tmp_path / "a.mcap", tmp_path / "b.mcap", shallow=False)
    assert first.inputs == {"input/tracker": 750, "input/robot": 750, "input/ft": 3000}
    assert first.outputs == {
        TOPIC_POSE_SENSOR: 300,
        TOPIC_WRENCH_COMPENSATED: 3000,
        TOPIC_WRENCH_FILTERED: 3000,
        TOPIC_WRENCH_RAW: 3000,
    }
    assert first.recorded_s == pytest.approx(2.999)
    assert not first.utc_offset_recorded
    lines = progress.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[-1].startswith("ftbridge replay: 100%")
    found = outputs(tmp_path / "a.mcap")
    t, force, torque = wrenches(found[TOPIC_WRENCH_COMPENSATED])
    settled = t >= 0.5  # the filter's settling time, then the first dwell pose
    # What the paper's filter leaves of the sensor's white noise (0.134 of 0.3 N, 0.04 N
    # per axis): the norm of the three axes stays below 5 of those, 0.2 N.
    reduction = filter_characteristics(Config().filter.kalman_params()).noise_reduction
    sigma = reduction * float(world.scenario.sensor.noise[0])
    assert np.linalg.norm(force[settled], axis=1).max() < 5.0 * sigma
    assert np.linalg.norm(torque[settled], axis=1).max() < 0.03
    _, raw_force, _ = wrenches(found[TOPIC_WRENCH_RAW])
    assert np.linalg.norm(raw_force, axis=1).min() > 150.0  # the payload's weight, removed
    compensated = wrench_samples(found[TOPIC_WRENCH_COMPENSATED])
    assert {s.pose_source for s in compensated} == {PoseSource.TRACKER}
    poses = [s for s in found[TOPIC_POSE_SENSOR] if isinstance(s, SensorPose)]
    assert all(s.utc_ns == s.t_ns for s in poses)


def test_a_replayed_file_replays_to_the_same_outputs(tmp_path: Path) -> None:
    world = paper_world(seed=1)
    recording = imported_session(tmp_path, world, end_s=1.0)
    calibration = truth_calibration(world)
    once, twice = ListSink(), ListSink()

    run_replay(
        recording, config=Config(), calibration=calibration, out_mcap=tmp_path / "a.mcap", sink=once
    )
    run_replay(
        tmp_path / "a.mcap", config=Config(), calibration=calibration, out_mcap=None, sink=twice
    )

    assert twice.published == once.published
    with Recording(tmp_path / "a.mcap") as replayed:
        metadata = replayed.files[0].metadata
    assert metadata["replay_of"] == "session.mcap"
    assert metadata["calibration_id"] == calibration.id
    assert metadata["source.source"] == "import session"


def test_replay_without_calibration_and_without_the_tracker(tmp_path: Path) -> None:
    world = paper_world(seed=1)
    recording = imported_session(tmp_path, world, end_s=1.0)
    no_tracker = dataclasses.replace(Config(), tracker=TrackerSection(enabled=False))

    uncalibrated = ListSink()
    plain = run_replay(
        recording, config=Config(), calibration=None, out_mcap=None, sink=uncalibrated
    )
    robot_only = ListSink()
    fallback = run_replay(
        recording,
        config=no_tracker,
        calibration=truth_calibration(world),
        out_mcap=None,
        sink=robot_only,
    )

    assert {topic for topic, _ in uncalibrated.published} == {
        TOPIC_WRENCH_RAW,
        TOPIC_WRENCH_FILTERED,
    }
    published = wrench_samples([s for _, s in uncalibrated.published])
    assert all(Flag.UNCALIBRATED in s.flags for s in published)
    assert plain.counters.uncalibrated == 1000
    assert fallback.ignored == {"input/tracker": 250}
    compensated = [s for topic, s in robot_only.published if topic == TOPIC_WRENCH_COMPENSATED]
    assert {s.pose_source for s in wrench_samples(compensated)} == {PoseSource.ROBOT}
    t, force, _ = wrenches(compensated)
    # The robot reports its nominal pose; the world's robot is off it by its model error.
    assert np.linalg.norm(force[t >= 0.5], axis=1).max() < 1.0


def test_a_recording_without_force_torque_inputs_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "poses.mcap"
    with RecordingWriter(path) as writer:
        writer.write(
            TOPIC_INPUT_ROBOT, make(RobotInput, 5, 0, 0, None, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0))
        )

    with pytest.raises(RecordingError, match=r"poses\.mcap: no input/ft samples"):
        run_replay(path, config=Config(), calibration=None, out_mcap=tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_replay_never_overwrites_a_file(tmp_path: Path) -> None:
    path = tmp_path / "in.mcap"
    with RecordingWriter(path) as writer:
        writer.write("input/ft", make(ForceTorqueInput, 5, 0, None, (0.0,) * 6))
    existing = tmp_path / "out.mcap"
    existing.write_bytes(b"keep me")

    with pytest.raises(RecordingWriteError, match=r"out\.mcap: cannot create"):
        run_replay(path, config=Config(), calibration=None, out_mcap=existing)
    assert existing.read_bytes() == b"keep me"


@pytest.mark.parametrize("frames_change", [False, True])
def test_a_new_payload_on_the_same_frames_keeps_the_pose_continuous(frames_change: bool) -> None:
    world = paper_world(seed=3)
    sink = ListSink()
    truth = truth_calibration(world)
    samples = driver_samples(world.sample_dataset(end_s=1.0), np.random.default_rng(5))
    pipeline = offline_pipeline(truth, sink)
    half = len(samples) // 2
    feed(pipeline, samples[:half])
    # a tare or an identify result put into use
    payload = dataclasses.replace(truth.payload, weight_N=truth.payload.weight_N + 1.0)
    changed = dataclasses.replace(truth, payload=payload)
    if frames_change:
        assert truth.A_T_S is not None
        moved = truth.A_T_S @ make_transform(np.eye(3), [0.0, 0.0, 1e-4])
        changed = dataclasses.replace(changed, A_T_S=moved)
    before = pipeline.counters.no_pose_yet
    pipeline.set_calibration(changed)
    feed(pipeline, samples[half:])
    after = pipeline.counters.no_pose_yet - before
    # New frames need a new pose history: the samples up to the next tracker pose have none.
    assert (after > 0) == frames_change
