"""Recordings to and from the docs/dataset.md layout, on real MCAP files and folders in tmp_path."""

from __future__ import annotations

import filecmp
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from message_builders import make

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.offline.interchange import (
    META_TOML_KEY,
    RecordingWriteError,
    RecordingWriter,
    export_recording,
    host_ns_from_seconds,
    import_dataset,
)
from ftbridge.daemon.offline.recording_reader import Recording, RecordingError
from ftbridge.daemon.wire.messages import (
    ForceTorqueInput,
    Message,
    MessageT,
    PoseSource,
    RobotInput,
    TrackerInput,
    TrackerPoseStatus,
    WrenchSample,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_FT,
    TOPIC_INPUT_ROBOT,
    TOPIC_INPUT_TRACKER,
    TOPIC_WRENCH_RAW,
)
from ftbridge.errors import DatasetError
from ftbridge.estimator.dataset import read_dataset, write_dataset
from ftbridge.estimator.frames import matrix_to_quat_wxyz, pose_from_xyz_quat, random_rotation
from ftbridge.estimator.payload import PayloadParams
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

LAYOUT_FILES = ("ft.csv", "tracker.csv", "robot.csv", "meta.toml")
#: 30 days of host uptime, in ns: recorded host times are large numbers.
UPTIME_NS = 30 * 86_400 * 10**9


def world_session(folder: Path, end_s: float = 2.0) -> Path:
    """A session folder sampled from the paper cell (1 kHz F/T with temperature, 250 Hz poses)."""
    world = World(load_scenario("paper"), seed=3, start_s=0.0)
    write_dataset(world.sample_dataset(end_s=end_s), folder)
    return folder


def write_recording(path: Path, messages: Sequence[tuple[str, Message]]) -> Path:
    with RecordingWriter(path) as writer:
        for topic, sample in messages:
            writer.write(topic, sample)
    return path


def unit_quaternion(rng: np.random.Generator) -> tuple[float, ...]:
    return tuple(matrix_to_quat_wxyz(random_rotation(rng)).tolist())


def synthetic_inputs(rng: np.random.Generator, n_ft: int = 40) -> list[tuple[str, Message]]:
    """Inputs as the drivers record them: device times, counts, status words, joints."""
    messages: list[tuple[str, Message]] = []
    for i in range(n_ft):
        host_ns = UPTIME_NS + i * 1_000_000 + int(rng.integers(0, 300_000))
        wrench = tuple(rng.normal(0.0, 50.0, 6).tolist())
        messages.append(
            (
                TOPIC_INPUT_FT,
                ForceTorqueInput(
                    host_ns=host_ns,
                    sequence=(7 + i) % 2**32,
                    device_time_ns=123_000_000 + i * 1_000_000,
                    wrench=wrench,
                    counts=tuple(int(v * 1000) for v in wrench),
                    status=0 if i != 5 else 0x8000_0000,
                    temp_c=22.0 + 0.01 * i,
                ),
            )
        )
        if i % 4 == 0:
            k = i // 4
            pose_status = TrackerPoseStatus.OK if k != 3 else TrackerPoseStatus.BEAM_BROKEN
            ok = pose_status == TrackerPoseStatus.OK
            messages.append(
                (
                    TOPIC_INPUT_TRACKER,
                    TrackerInput(
                        host_ns=host_ns + 100,
                        sequence=k,
                        device_time_ns=k * 4_000_000,
                        status=pose_status,
                        position=tuple(rng.normal(0.0, 2.0, 3).tolist()) if ok else (),
                        quaternion_wxyz=unit_quaternion(rng) if ok else (),
                        measurement_status=0,
                        rotation_status=1 if ok else 0,
                    ),
                )
            )
            messages.append(
                (
                    TOPIC_INPUT_ROBOT,
                    RobotInput(
                        host_ns=host_ns + 200,
                        sequence=1000 + k,
                        tm_ms=(4 * k) % 2**32,
                        device_time_ns=k * 4_000_000,
                        position=tuple(rng.normal(0.0, 1.0, 3).tolist()),
                        quaternion_wxyz=unit_quaternion(rng),
                        joints_deg=tuple(rng.uniform(-170.0, 170.0, 6).tolist()),
                        session=2,
                    ),
                )
            )
    return sorted(messages, key=lambda m: getattr(m[1], "host_ns", 0))


def recorded(path: Path, topic: str, kind: type[MessageT]) -> list[MessageT]:
    """The messages on one topic of a recording, in log-time order."""
    with Recording(path) as recording:
        samples = [r.sample for r in recording.samples(topics={topic})]
    return [s for s in samples if isinstance(s, kind)]


def of_type(messages: Sequence[tuple[str, Message]], kind: type[MessageT]) -> list[MessageT]:
    return [m for _, m in messages if isinstance(m, kind)]


# --- export(import(D)) -----------------------------------------------------------------


def test_export_of_an_imported_folder_gives_the_folder_back_byte_for_byte(tmp_path: Path) -> None:
    folder = world_session(tmp_path / "D")
    (folder / "meta.toml").write_text(
        "# hand-written\n[frames]\ngravity_in_tracker = [0.0, 0.001, -1.0]\n", encoding="utf-8"
    )
    imported = import_dataset(folder, tmp_path / "rec.mcap")
    exported = export_recording(tmp_path / "rec.mcap", tmp_path / "E")

    for name in LAYOUT_FILES:
        assert filecmp.cmp(folder / name, tmp_path / "E" / name, shallow=False), name
    dataset = read_dataset(folder)
    assert imported.messages == {
        TOPIC_INPUT_FT: len(dataset.ft),
        TOPIC_INPUT_TRACKER: len(dataset.tracker or ()),
        TOPIC_INPUT_ROBOT: len(dataset.robot or ()),
    }
    assert imported.t_rounded == {}
    assert exported.rows == {"ft.csv": 2000, "tracker.csv": 500, "robot.csv": 500}
    assert exported.skipped == {}
    assert exported.values_left_out == {}


def test_import_writes_the_daemon_input_records_in_time_order(tmp_path: Path) -> None:
    folder = world_session(tmp_path / "D", end_s=0.1)
    import_dataset(folder, tmp_path / "rec.mcap")
    dataset = read_dataset(folder)

    with Recording(tmp_path / "rec.mcap") as recording:
        samples = list(recording.samples())
        assert recording.files[0].metadata[META_TOML_KEY] == (folder / "meta.toml").read_text()
    order = [(s.log_time_ns, s.topic) for s in samples]
    assert [s.log_time_ns for s in samples] == sorted(s.log_time_ns for s in samples)
    # At t = 0 all three streams have a row: the poses come first.
    assert order[:3] == [(0, TOPIC_INPUT_TRACKER), (0, TOPIC_INPUT_ROBOT), (0, TOPIC_INPUT_FT)]
    ft = [s.sample for s in samples if isinstance(s.sample, ForceTorqueInput)]
    assert [r.sequence for r in ft] == list(range(len(dataset.ft)))
    assert all(not r.HasField("device_time_ns") and not r.counts and r.status == 0 for r in ft)
    assert ft[7].wrench == dataset.ft.wrench[7].tolist()
    assert dataset.ft.temp_c is not None
    assert ft[7].temp_c == dataset.ft.temp_c[7]
    assert ft[7].host_ns == 7_000_000
    tracker = [s.sample for s in samples if isinstance(s.sample, TrackerInput)]
    assert all(r.status == TrackerPoseStatus.OK for r in tracker)
    robot = [s.sample for s in samples if isinstance(s.sample, RobotInput)]
    assert robot[3].tm_ms == 12
    assert not robot[3].joints_deg
    assert robot[3].session == 0


def test_t_off_the_nanosecond_grid_is_rounded_and_counted(tmp_path: Path) -> None:
    folder = tmp_path / "D"
    folder.mkdir()
    (folder / "ft.csv").write_text(
        "t,fx,fy,fz,tx,ty,tz\n0.1,1,2,3,4,5,6\n0.2000000004,1,2,3,4,5,6\n0.30000000000000004,1,2,3,4,5,6\n"
    )
    (folder / "robot.csv").write_text("t,x,y,z,qw,qx,qy,qz\n0.1,0,0,0,1,0,0,0\n0.3,0,0,0,1,0,0,0\n")

    summary = import_dataset(folder, tmp_path / "rec.mcap")

    assert summary.t_rounded == {"ft.csv": 2}
    assert [
        r.host_ns for r in recorded(tmp_path / "rec.mcap", TOPIC_INPUT_FT, ForceTorqueInput)
    ] == [
        100_000_000,
        200_000_000,
        300_000_000,
    ]


@settings(derandomize=True, deadline=None, max_examples=300)
@given(st.integers(min_value=0, max_value=2**52))
def test_host_times_survive_the_trip_through_seconds(host_ns: int) -> None:
    t = np.array([host_ns / 1e9])
    back, rounded = host_ns_from_seconds(t)
    assert back.tolist() == [host_ns]
    assert rounded == 0


# --- import(export(R)) -----------------------------------------------------------------


def test_import_of_an_export_keeps_every_value_the_layout_holds(tmp_path: Path) -> None:
    messages = synthetic_inputs(np.random.default_rng(7))
    write_recording(tmp_path / "R.mcap", messages)

    summary = export_recording(tmp_path / "R.mcap", tmp_path / "D")
    import_dataset(tmp_path / "D", tmp_path / "R2.mcap")

    assert summary.skipped == {"tracker.csv": {"no pose: tracker status beam_broken": 1}}
    assert summary.retimed == {}
    ft = recorded(tmp_path / "R2.mcap", TOPIC_INPUT_FT, ForceTorqueInput)
    original_ft = of_type(messages, ForceTorqueInput)
    assert [(r.wrench, r.temp_c) for r in ft] == [(r.wrench, r.temp_c) for r in original_ft]
    # t is the acquisition time: never after the receipt, and here (receipts 0-0.3 ms after
    # the device clock's tick) within 0.3 ms before it
    lead = np.array([o.host_ns - r.host_ns for r, o in zip(ft, original_ft, strict=True)])
    assert np.all(lead >= 0)
    assert np.all(lead <= 300_000)
    tracker = recorded(tmp_path / "R2.mcap", TOPIC_INPUT_TRACKER, TrackerInput)
    with_pose = [r for r in of_type(messages, TrackerInput) if r.status == TrackerPoseStatus.OK]
    assert [(r.position, r.quaternion_wxyz) for r in tracker] == [
        (r.position, r.quaternion_wxyz) for r in with_pose
    ]
    assert all(r.host_ns <= o.host_ns for r, o in zip(tracker, with_pose, strict=True))
    robot = recorded(tmp_path / "R2.mcap", TOPIC_INPUT_ROBOT, RobotInput)
    assert [(r.position, r.quaternion_wxyz, r.joints_deg) for r in robot] == [
        (r.position, r.quaternion_wxyz, r.joints_deg) for r in of_type(messages, RobotInput)
    ]
    # What the layout has no column for is synthesised.
    assert [r.sequence for r in robot] == list(range(len(robot)))
    assert not any(r.HasField("device_time_ns") for r in ft)
    assert {(len(r.counts), r.status) for r in ft} == {(0, 0)}


def test_rows_the_layout_cannot_hold_are_skipped_and_counted(tmp_path: Path) -> None:
    q = (1.0, 0.0, 0.0, 0.0)
    far = (1.01, 0.0, 0.0, 0.0)
    slightly = (1.0 + 1e-6, 0.0, 0.0, 0.0)
    messages: list[tuple[str, Message]] = [
        (TOPIC_INPUT_FT, make(ForceTorqueInput, 10, 0, None, (1.0,) * 6, temp_c=21.0)),
        (TOPIC_INPUT_FT, make(ForceTorqueInput, 10, 1, None, (2.0,) * 6)),  # same host time
        (TOPIC_INPUT_FT, make(ForceTorqueInput, 20, 2, None, (3.0,) * 6)),  # no temperature
        (TOPIC_INPUT_ROBOT, make(RobotInput, 10, 0, 0, None, (0.0,) * 3, q, (1.0,) * 6)),
        (TOPIC_INPUT_ROBOT, make(RobotInput, 15, 1, 0, None, (0.0,) * 3, far)),
        (TOPIC_INPUT_ROBOT, make(RobotInput, 20, 2, 0, None, (0.0,) * 3, slightly, (1.0,) * 7)),
    ]
    write_recording(tmp_path / "R.mcap", messages)

    summary = export_recording(tmp_path / "R.mcap", tmp_path / "D")

    assert summary.rows == {"ft.csv": 3, "robot.csv": 2}
    assert summary.skipped == {"robot.csv": {"quaternion norm off 1 by more than 1e-3": 1}}
    assert summary.retimed == {"ft.csv": 1}
    assert summary.values_left_out == {"ft.csv temp_c": 1, "robot.csv j1..j6": 2}
    assert summary.normalised == {"robot.csv": 1}
    assert "ft.csv: 3 rows, 1 moved 1 ns to ascend" in summary.describe()
    dataset = read_dataset(tmp_path / "D")
    assert dataset.ft.temp_c is None
    assert dataset.robot is not None
    assert dataset.robot.joints_deg is None
    assert dataset.ft.t.tolist() == [1e-8, 1.1e-8, 2e-8]
    assert dataset.robot.q_wxyz[1].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_records_read_together_keep_their_own_times(tmp_path: Path) -> None:
    """Tracker records that arrived in one TCP read (one receipt time for all of them) are
    all exported, each at the time the tracker's clock gives it."""
    messages: list[tuple[str, Message]] = []
    q = (1.0, 0.0, 0.0, 0.0)
    for i in range(400):
        device_ns = 5_000_000_000 + 4_000_000 * i
        # reads of 4 records from record 100 on; one record per read before
        host_ns = UPTIME_NS + device_ns + 200_000 + (12_000_000 - 4_000_000 * (i % 4)) * (i >= 100)
        messages.append((TOPIC_INPUT_FT, make(ForceTorqueInput, host_ns, i, device_ns, (0.0,) * 6)))
        record = make(
            TrackerInput, host_ns, i, device_ns, TrackerPoseStatus.OK, (0.0, 0.0, 0.001 * i), q
        )
        messages.append((TOPIC_INPUT_TRACKER, record))
    write_recording(tmp_path / "R.mcap", messages)

    summary = export_recording(tmp_path / "R.mcap", tmp_path / "D")

    assert summary.rows == {"ft.csv": 400, "tracker.csv": 400}
    assert (summary.skipped, summary.retimed) == ({}, {})
    tracker = read_dataset(tmp_path / "D").tracker
    assert tracker is not None
    # every record 4 ms after the one before, as the tracker measured them
    np.testing.assert_allclose(np.diff(tracker.t), 0.004, rtol=0.0, atol=1e-9)


def test_export_writes_meta_from_a_calibration(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    write_recording(tmp_path / "R.mcap", synthetic_inputs(rng, n_ft=8))
    A_T_S = pose_from_xyz_quat([0.1, 0.2, 0.3], unit_quaternion(rng))
    A_F_S = pose_from_xyz_quat([0.0, 0.0, 0.05], unit_quaternion(rng))
    payload = PayloadParams(50.0, np.zeros(3), gravity_dir=np.array([0.01, 0.0, -1.0]))
    calibration = Calibration(payload=payload, A_F_S=A_F_S, A_T_S=A_T_S)

    export_recording(tmp_path / "R.mcap", tmp_path / "D", calibration=calibration)

    meta = read_dataset(tmp_path / "D").meta
    assert meta.tmac_to_sensor is not None
    assert meta.flange_to_sensor is not None
    np.testing.assert_allclose(meta.tmac_to_sensor, A_T_S, atol=1e-15)
    np.testing.assert_allclose(meta.flange_to_sensor, A_F_S, atol=1e-15)
    np.testing.assert_allclose(meta.gravity_in_tracker, payload.gravity_dir, atol=1e-16)


# --- bad input -------------------------------------------------------------------------


def test_export_needs_force_torque_inputs(tmp_path: Path) -> None:
    output = make(WrenchSample, 0, 5, 5, "sensor", (0.0,) * 3, (0.0,) * 3, PoseSource.NONE)
    robot = make(RobotInput, 5, 0, 0, None, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0))
    write_recording(tmp_path / "R.mcap", [(TOPIC_INPUT_ROBOT, robot), (TOPIC_WRENCH_RAW, output)])

    with pytest.raises(RecordingError, match="no input/ft samples"):
        export_recording(tmp_path / "R.mcap", tmp_path / "D")
    assert not (tmp_path / "D").exists()


def test_export_needs_a_pose_stream(tmp_path: Path) -> None:
    ft = make(ForceTorqueInput, 5, 0, None, (0.0,) * 6)
    write_recording(tmp_path / "R.mcap", [(TOPIC_INPUT_FT, ft)])

    with pytest.raises(DatasetError, match="tracker or a robot pose stream"):
        export_recording(tmp_path / "R.mcap", tmp_path / "D")


def test_import_refuses_a_bad_folder_and_an_existing_file(tmp_path: Path) -> None:
    folder = tmp_path / "D"
    folder.mkdir()
    (folder / "ft.csv").write_text("t,fx,fy,fz,tx,ty,tz\n0,1,2,3,4,5,6\n1,1,2,nan,4,5,6\n")
    (folder / "robot.csv").write_text("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n")
    with pytest.raises(DatasetError, match=r"ft\.csv: line 3 \(data row 2\), column 'fz'"):
        import_dataset(folder, tmp_path / "rec.mcap")
    assert not (tmp_path / "rec.mcap").exists()

    summary = import_dataset(folder, tmp_path / "rec.mcap", on_bad_row="skip")
    assert summary.messages[TOPIC_INPUT_FT] == 1
    assert len(summary.skipped) == 1
    with pytest.raises(RecordingWriteError, match="cannot create"):
        import_dataset(folder, tmp_path / "rec.mcap", on_bad_row="skip")


# --- the writer ------------------------------------------------------------------------


def test_the_writer_gives_equal_bytes_for_equal_calls(tmp_path: Path) -> None:
    messages = synthetic_inputs(np.random.default_rng(5))
    write_recording(tmp_path / "a.mcap", messages)
    write_recording(tmp_path / "b.mcap", messages)
    write_recording(tmp_path / "c.mcap", messages[:-1])

    assert filecmp.cmp(tmp_path / "a.mcap", tmp_path / "b.mcap", shallow=False)
    assert not filecmp.cmp(tmp_path / "a.mcap", tmp_path / "c.mcap", shallow=False)
    with Recording(tmp_path / "a.mcap") as recording:
        back = [(r.topic, r.sample) for r in recording.samples()]
        sequences = [r.sequence for r in recording.samples(topics={TOPIC_INPUT_FT})]
    assert back == messages
    assert sequences == list(range(40))


def test_the_writer_checks_topics_and_leaves_nothing_behind_on_failure(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    ft = make(ForceTorqueInput, 5, 0, None, (0.0,) * 6)
    wrong = [(TOPIC_INPUT_FT, ft), (TOPIC_INPUT_ROBOT, ft)]
    with pytest.raises(ValueError, match="input/robot holds RobotInput, got ForceTorqueInput"):
        write_recording(path, wrong)
    assert not path.exists()
    with pytest.raises(ValueError, match="'input/camera' is not a channel"):
        write_recording(path, [("input/camera", ft)])
    assert not path.exists()
