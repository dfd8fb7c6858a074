"""Hypothesis strategies for every message published or recorded, over each field's whole
range, every optional field absent or present (the *_UNSPECIFIED zeros are what an unset
field reads as, so never drawn as a value)."""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

from ftbridge.daemon.wire.messages import (
    Flag,
    ForceTorqueInput,
    PipelineCounts,
    PoseSource,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    StreamStatus,
    TrackerInput,
    TrackerPoseStatus,
    WrenchSample,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
times = st.integers(-(2**63), 2**63 - 1)
uint64 = st.integers(0, 2**64 - 1)
uint32 = st.integers(0, 2**32 - 1)
int32 = st.integers(-(2**31), 2**31 - 1)
text = st.text(max_size=12)
flags = st.lists(st.sampled_from([f for f in Flag if f != Flag.UNSPECIFIED]), unique=True).map(
    sorted
)
sources = st.sampled_from(PoseSource)


def vectors(*lengths: int) -> st.SearchStrategy[list[float]]:
    return st.one_of(*(st.lists(finite, min_size=n, max_size=n) for n in lengths))


def maybe(strategy: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.none() | strategy


wrench_samples = st.builds(
    WrenchSample,
    seq=uint64,
    t_ns=times,
    utc_ns=times,
    frame=text,
    force=vectors(3),
    torque=vectors(3),
    pose_source=sources,
    flags=flags,
    sensor_seq=uint64,
    pose_age_ns=maybe(times),
    sigma_force=vectors(0, 3),
    sigma_torque=vectors(0, 3),
    tool=text,
)
sensor_poses = st.builds(
    SensorPose,
    seq=uint64,
    t_ns=times,
    utc_ns=times,
    frame=text,
    position=vectors(3),
    quaternion_wxyz=vectors(4),
    source=sources,
    flags=flags,
)
stream_statuses = st.builds(
    StreamStatus,
    name=text,
    state=text,
    rate_hz=finite,
    age_s=maybe(finite),
    received=uint64,
    accepted=uint64,
    gaps=uint64,
    duplicates=uint64,
    reordered=uint64,
    resyncs=uint64,
    malformed=uint64,
    dropped=uint64,
    queued=uint64,
    reconnects=uint64,
    last_error=maybe(text),
    kernel_dropped=uint64,
)
recorder_statuses = st.builds(
    RecorderStatus,
    state=text,
    file=maybe(text),
    files=uint64,
    written=uint64,
    dropped=uint64,
    bytes_written=uint64,
    error=maybe(text),
)
pipeline_counts = st.builds(
    PipelineCounts, **{f.name: uint64 for f in PipelineCounts.DESCRIPTOR.fields}
)
statuses = st.builds(
    Status,
    t_ns=times,
    utc_ns=times,
    state=text,
    pose_source=sources,
    calibration_id=text,
    filter_id=text,
    streams=st.lists(stream_statuses, max_size=3),
    recorder=maybe(recorder_statuses),
    pipeline=maybe(pipeline_counts),
    sigma_force=vectors(0, 3),
    sigma_torque=vectors(0, 3),
    tcp_frame=text,
    tool=text,
    pose_warning=text,
)
force_torque_inputs = st.builds(
    ForceTorqueInput,
    host_ns=times,
    sequence=uint64,
    device_time_ns=maybe(times),
    wrench=vectors(6),
    counts=st.just([]) | st.lists(int32, min_size=6, max_size=6),
    status=uint32,
    temp_c=maybe(finite),
)
tracker_inputs = st.builds(
    TrackerInput,
    host_ns=times,
    sequence=uint64,
    device_time_ns=maybe(times),
    status=st.just(TrackerPoseStatus.OK),
    position=vectors(3),
    quaternion_wxyz=vectors(4),
    measurement_status=int32,
    rotation_status=int32,
) | st.builds(
    TrackerInput,
    host_ns=times,
    sequence=uint64,
    device_time_ns=maybe(times),
    status=st.sampled_from(list(TrackerPoseStatus)[2:]),  # not UNSPECIFIED, not OK
    position=vectors(0, 3),
    quaternion_wxyz=vectors(0, 4),
)
robot_inputs = st.builds(
    RobotInput,
    host_ns=times,
    sequence=uint64,
    tm_ms=uint32,
    device_time_ns=maybe(times),
    position=vectors(3),
    quaternion_wxyz=vectors(4),
    joints_deg=st.lists(finite, max_size=7),
    session=uint32,
)
any_message = st.one_of(
    wrench_samples, sensor_poses, statuses, force_torque_inputs, tracker_inputs, robot_inputs
)
