"""Outputs for control: the unfiltered compensated wrench, the wrench about the tool point in
the axes asked for, the sensor pose at every sample.

The pipeline is the daemon's, fed as replay feeds it (``process_ft_sample`` with recorded
readings, tracker samples into the synchroniser) with the daemon's unstarted drivers; its
outputs go into a list. The tool-point tests build the sensor's reading from first
principles: a rigid tool of known weight and centre of gravity, a point force of known
direction at a known point, the sensor taking the sum.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from message_builders import make
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.config import ServicesSection, parse_config
from ftbridge.daemon.offline.replay import RecordedReading
from ftbridge.daemon.runtime.control_outputs import ControlSettings
from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings, _settling_samples
from ftbridge.daemon.runtime.services import Services
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.wire.messages import (
    Flag,
    ForceTorqueInput,
    Message,
    MessageDecodeError,
    PoseSource,
    SensorPose,
    WrenchSample,
    decode_json,
    decode_protobuf,
    encode_json,
    encode_protobuf,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_POSE_SENSOR,
    TOPIC_POSE_SENSOR_FULL,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_COMPENSATED_UNFILTERED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
    TOPIC_WRENCH_TCP,
    TOPIC_WRENCH_TCP_UNFILTERED,
)
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.emscon import PoseStatus, TrackerSample
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    log_so3,
    make_transform,
    pose_from_xyz_quat,
)
from ftbridge.estimator.kalman import KalmanParams
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.estimator.rest import RestSettings
from ftbridge.estimator.tool_point import ToolPoint, moment_about, transport_matrix, wrench_at_tool
from ftbridge.estimator.uncertainty import CompensationUncertainty, tared_covariance

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]
PERIOD_NS = 1_000_000  # 1000 Hz


class ListSink:
    """Every output by topic; ``wanted`` topics only (None: all)."""

    def __init__(self, wanted: set[str] | None = None) -> None:
        self.wanted = wanted
        self.by_topic: dict[str, list[Message]] = {}

    def wants(self, topic: str) -> bool:
        return self.wanted is None or topic in self.wanted

    def publish(self, topic: str, sample: Message) -> None:
        assert self.wants(topic), f"{topic} published though nobody asked"
        self.by_topic.setdefault(topic, []).append(sample)

    def wrenches(self, topic: str) -> list[WrenchSample]:
        return [s for s in self.by_topic.get(topic, []) if isinstance(s, WrenchSample)]


PAYLOAD = PayloadParams(
    weight_N=40.0,
    cog_m=np.array([0.01, -0.02, 0.08]),
    F0_N=np.array([1.5, -0.7, 2.0]),
    M0_Nm=np.array([0.05, 0.02, -0.03]),
)
A_T_S = make_transform(exp_so3(np.array([0.2, -0.1, 0.4])), np.array([0.05, 0.02, -0.1]))
A_LT_B = make_transform(exp_so3(np.array([0.0, 0.0, 0.7])), np.array([2.0, -1.0, 0.3]))


def make_pipeline(
    sink: ListSink, control: ControlSettings, calibration: Calibration | None = None
) -> Pipeline:
    config = parse_config("[robot]\nenabled = false\n")
    tracker, robot = build_pose_drivers(config)
    return Pipeline(
        ft=build_ft_driver(config),
        tracker=tracker,
        robot=robot,
        calibration=calibration or Calibration(PAYLOAD, A_T_S=A_T_S, A_LT_B=A_LT_B),
        sink=sink,
        settings=PipelineSettings(kalman=KalmanParams(rate_hz=1000.0), control=control),
    )


def feed(pipeline: Pipeline, R_LT_S: list[FloatArray], wrenches: list[FloatArray]) -> None:
    """One tracker sample and one F/T sample per step, on one clock (device time 1 ms)."""
    t0 = 10_000_000_000
    for k, (R, w) in enumerate(zip(R_LT_S, wrenches, strict=True)):
        t = t0 + k * PERIOD_NS
        A_LT_T = make_transform(R, np.array([3.0, 0.5, 1.0])) @ invert(A_T_S)
        pipeline.add_tracker_sample(
            Stamped(t, k, None, TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None))
        )
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))


def sensor_reading(R_LT_S: FloatArray, F_env_LT: FloatArray, point_S: FloatArray) -> FloatArray:
    """What the sensor reads with the tool pushed by ``F_env_LT`` (tracker axes) at
    ``point_S`` (sensor frame): weight at the centre of gravity, the push at its point, the
    offsets on top. The sensor takes the load the tool puts on it, the sum of the forces
    on the tool other than the sensor's own (statics of the tool)."""
    R_S_LT = R_LT_S.T
    F_env = R_S_LT @ F_env_LT
    weight = R_S_LT @ (PAYLOAD.weight_N * PAYLOAD.gravity_dir)
    F = weight + F_env + PAYLOAD.F0_N
    M = np.cross(PAYLOAD.cog_m, weight) + np.cross(point_S, F_env) + PAYLOAD.M0_Nm
    return np.concatenate([F, M])


def rotations(n: int) -> list[FloatArray]:
    """A slow rotation (30 deg/s about a tilted axis) from an upside-down start."""
    start = exp_so3(np.array([np.pi, 0.0, 0.0]))
    axis = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    return [exp_so3(np.radians(30.0) * k / 1000 * axis) @ start for k in range(n)]


# --- the transport, by hand ---------------------------------------------------------------


def test_moment_about_the_tool_point_by_hand() -> None:
    # 10 N along x at (0, 0, 0.1): M = r x F = (0, 1, 0) about the origin, none about r.
    w = np.array([10.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(moment_about(w, [0.0, 0.0, 0.1]), [10, 0, 0, 0, 0, 0], atol=1e-15)
    # 20 N down at the origin, seen from (0.05, 0, 0): (p - r) x F = (-0.05, 0, 0) x (0, 0, -20)
    # = (0, -1, 0).
    w = np.array([0.0, 0.0, -20.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(moment_about(w, [0.05, 0.0, 0.0]), [0, 0, -20, 0, -1, 0], atol=1e-15)


def test_wrench_at_tool_is_the_transport_matrix_and_rotates_into_the_tool_axes() -> None:
    rng = np.random.default_rng(1)
    R_S_TCP = exp_so3(rng.normal(size=3))
    tool = ToolPoint(rng.normal(size=3) * 0.1, R_S_TCP)
    w = rng.normal(size=6)
    R_X_S = exp_so3(rng.normal(size=3))
    T = transport_matrix(R_X_S, tool.position_m)
    np.testing.assert_allclose(wrench_at_tool(w, tool, R_X_S), T @ w, atol=1e-14)
    # The tool's own axes: a force along the TCP's z axis reads (0, 0, |F|).
    F = 5.0 * R_S_TCP[:, 2]
    at_tool = wrench_at_tool(np.r_[F, np.cross(tool.position_m, F)], tool, R_S_TCP.T)
    np.testing.assert_allclose(at_tool, [0, 0, 5, 0, 0, 0], atol=1e-14)


def test_a_tool_point_must_be_a_proper_rotation_and_finite() -> None:
    with pytest.raises(ValueError, match="rotation"):
        ToolPoint(np.zeros(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="finite"):
        ToolPoint(np.array([0.0, np.nan, 0.0]), np.eye(3))


# --- through the pipeline ----------------------------------------------------------------


@pytest.mark.parametrize("axes", ["tracker", "base", "tool", "sensor"])
def test_a_point_force_at_the_tcp_reads_as_that_force_and_no_moment(axes: str) -> None:
    point = np.array([0.03, -0.01, 0.25])  # the push acts at the TCP
    R_S_TCP = exp_so3(np.array([0.0, 0.4, 0.2]))
    sink = ListSink({TOPIC_WRENCH_TCP_UNFILTERED, TOPIC_WRENCH_TCP, TOPIC_WRENCH_COMPENSATED})
    control = ControlSettings(ToolPoint(point, R_S_TCP), axes)  # type: ignore[arg-type]
    pipeline = make_pipeline(sink, control)
    F_env_LT = np.array([3.0, -4.0, 12.0])
    R = rotations(400)
    feed(pipeline, R, [sensor_reading(Rk, F_env_LT, point) for Rk in R])

    out = sink.wrenches(TOPIC_WRENCH_TCP_UNFILTERED)
    assert len(out) == 400
    expected_frame = "tcp" if axes == "tool" else f"tcp@{axes}"
    assert {s.frame for s in out} == {expected_frame}
    assert pipeline.status().tcp_frame == expected_frame
    for s, Rk in zip(out, R, strict=True):
        F_S = Rk.T @ F_env_LT
        expected = {
            "tracker": F_env_LT,
            "base": A_LT_B[:3, :3].T @ F_env_LT,
            "tool": R_S_TCP.T @ F_S,
            "sensor": F_S,
        }[axes]
        np.testing.assert_allclose(s.force, expected, atol=1e-9)
        np.testing.assert_allclose(s.torque, np.zeros(3), atol=1e-9)
        assert Flag.FILTER_SETTLING not in s.flags  # not filtered
    # The filtered one is the compensated (sensor-frame, filtered) wrench moved the same way.
    filtered = sink.wrenches(TOPIC_WRENCH_TCP)
    compensated = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    assert len(filtered) == len(compensated) == 400
    for s, c, Rk in zip(filtered[::37], compensated[::37], R[::37], strict=True):
        R_X_S = {
            "tracker": Rk,
            "base": A_LT_B[:3, :3].T @ Rk,
            "tool": R_S_TCP.T,
            "sensor": np.eye(3),
        }[axes]
        moved = wrench_at_tool(np.r_[c.force, c.torque], control.tool, R_X_S)
        np.testing.assert_allclose(np.r_[s.force, s.torque], moved, atol=1e-9)


def test_the_moment_about_a_tcp_away_from_the_push_is_the_lever_arm_cross_the_force() -> None:
    push_at = np.array([0.0, 0.0, 0.3])
    tcp = np.array([0.05, 0.0, 0.1])
    sink = ListSink({TOPIC_WRENCH_TCP_UNFILTERED})
    pipeline = make_pipeline(sink, ControlSettings(ToolPoint(tcp), "sensor"))
    F_env_LT = np.array([0.0, 8.0, -2.0])
    R = rotations(50)
    feed(pipeline, R, [sensor_reading(Rk, F_env_LT, push_at) for Rk in R])
    for s, Rk in zip(sink.wrenches(TOPIC_WRENCH_TCP_UNFILTERED), R, strict=True):
        F_S = Rk.T @ F_env_LT
        np.testing.assert_allclose(s.torque, np.cross(push_at - tcp, F_S), atol=1e-9)


def test_the_unfiltered_wrench_is_each_raw_sample_compensated_without_lag() -> None:
    sink = ListSink({TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_COMPENSATED_UNFILTERED})
    pipeline = make_pipeline(sink, ControlSettings())
    R = rotations(300)
    step = [np.zeros(3) if k < 150 else np.array([0.0, 0.0, -10.0]) for k in range(300)]
    raw = [sensor_reading(Rk, F, np.zeros(3)) for Rk, F in zip(R, step, strict=True)]
    feed(pipeline, R, raw)
    unfiltered = sink.wrenches(TOPIC_WRENCH_COMPENSATED_UNFILTERED)
    filtered = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    assert len(unfiltered) == len(filtered) == 300
    compensator = GravityCompensator(PAYLOAD)
    for s, w, Rk in zip(unfiltered, raw, R, strict=True):
        assert s.frame == "sensor"
        np.testing.assert_allclose([*s.force, *s.torque], compensator.compensate(w, Rk), atol=1e-9)
    # One sample after the step the unfiltered force has it whole; the filtered lags.
    F_after = R[150].T @ step[150]
    np.testing.assert_allclose(unfiltered[150].force, F_after, atol=1e-9)
    assert np.linalg.norm(np.subtract(filtered[150].force, F_after)) > 5.0


def test_the_sensor_pose_goes_out_at_every_sample_only_while_someone_asks() -> None:
    sink = ListSink({TOPIC_POSE_SENSOR_FULL, TOPIC_POSE_SENSOR})
    pipeline = make_pipeline(sink, ControlSettings())
    R = rotations(100)
    feed(pipeline, R, [sensor_reading(Rk, np.zeros(3), np.zeros(3)) for Rk in R])
    full = [p for p in sink.by_topic[TOPIC_POSE_SENSOR_FULL] if isinstance(p, SensorPose)]
    assert [p.seq for p in full] == list(range(100))
    assert len(sink.by_topic[TOPIC_POSE_SENSOR]) == 10  # the decimated one is as before
    for p, Rk in zip(full, R, strict=True):
        w, x, y, z = p.quaternion_wxyz
        # the rotation of the quaternion, against the pose fed in
        Rq = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(Rq, Rk, atol=1e-9)
    quiet = ListSink(set())  # nobody subscribes: nothing is built (ListSink asserts it)
    feed(make_pipeline(quiet, ControlSettings()), R, [np.zeros(6)] * 100)
    assert quiet.by_topic == {}


def test_axes_the_calibration_cannot_reach_are_not_served_and_are_counted() -> None:
    sink = ListSink({TOPIC_WRENCH_TCP, TOPIC_WRENCH_TCP_UNFILTERED})
    no_base = Calibration(PAYLOAD, A_T_S=A_T_S)  # no tracker_to_base
    pipeline = make_pipeline(sink, ControlSettings(axes="base"), no_base)
    R = rotations(20)
    feed(pipeline, R, [sensor_reading(Rk, np.zeros(3), np.zeros(3)) for Rk in R])
    assert sink.wrenches(TOPIC_WRENCH_TCP) == []
    status = pipeline.status()
    assert status.tcp_frame == ""
    assert status.pipeline is not None
    assert status.pipeline.tcp_unserved == 20


def test_the_control_section_configures_the_tool_point() -> None:
    config = parse_config(
        "[control]\ntcp_position_m = [0.0, 0.0, 0.2]\n"
        'tcp_quat_wxyz = [0.0, 1.0, 0.0, 0.0]\ntcp_axes = "base"\n'
        "uncertainty_per_sample = true\n"
    )
    settings = ControlSettings.from_section(config.control)
    np.testing.assert_allclose(settings.tool.position_m, [0, 0, 0.2])
    np.testing.assert_allclose(settings.tool.R_S_TCP, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    assert settings.axes == "base"
    assert settings.uncertainty_per_sample
    with pytest.raises(Exception, match="unit quaternion"):
        parse_config("[control]\ntcp_quat_wxyz = [2.0, 0.0, 0.0, 0.0]\n")


def test_the_new_fields_survive_both_encodings() -> None:
    force, torque = (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)
    sample = make(
        WrenchSample,
        1,
        2,
        3,
        "tcp@base",
        force,
        torque,
        PoseSource.TRACKER,
        frozenset(),
        4,
        0,
        (0.01, 0.02, 0.03),
        (0.001, 0.002, 0.003),
    )
    assert decode_json(WrenchSample, encode_json(sample)) == sample
    assert decode_protobuf(WrenchSample, encode_protobuf(sample)) == sample
    short = make(
        WrenchSample, 1, 2, 3, "sensor", force, torque, PoseSource.TRACKER, sigma_force=(1.0,)
    )
    with pytest.raises(MessageDecodeError, match="sigma_force must hold 0 or 3 values"):
        decode_protobuf(WrenchSample, encode_protobuf(short))


def test_gravity_reading_helper_matches_the_payload_model() -> None:
    # The first-principles reading without a push is the paper's model with offsets.
    R = rotations(5)[3]
    np.testing.assert_allclose(
        sensor_reading(R, np.zeros(3), np.zeros(3)),
        gravity_wrench(PAYLOAD, R) + np.r_[PAYLOAD.F0_N, PAYLOAD.M0_Nm],
        atol=1e-12,
    )


# --- the calibration's bound on the outputs ------------------------------------------------

#: A parameter covariance of the size a joint fit gives (g, F0, cog, M0), with correlations.
_L = np.repeat([0.02, 0.01, 1e-4, 0.002], 3)[:, None] * np.random.default_rng(4).normal(
    size=(12, 12)
)
COVARIANCE = _L @ _L.T


@pytest.mark.parametrize("axes", ["base", "tool"])
def test_per_sample_bounds_are_the_linearised_covariance_in_each_outputs_frame(axes: str) -> None:
    tool = ToolPoint(np.array([0.0, 0.05, 0.2]), exp_so3(np.array([0.3, 0.0, 0.0])))
    topics = {TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_COMPENSATED_UNFILTERED, TOPIC_WRENCH_TCP}
    sink = ListSink(topics)
    calibration = Calibration(PAYLOAD, A_T_S=A_T_S, A_LT_B=A_LT_B, payload_covariance=COVARIANCE)
    # the bound goes out at rest only (estimator/rest.py): with a 0.6 s span (the readings
    # are exact, no filter error to wait out) from 0.6 s after each stop
    rest = RestSettings(span_s=0.6)
    control = ControlSettings(tool, axes, uncertainty_per_sample=True, rest=rest)  # type: ignore[arg-type]
    pipeline = make_pipeline(sink, control, calibration)
    # three orientations 27 deg apart, each held 0.7 s
    R = [Rk for Rk in rotations(2000)[::900] for _ in range(700)]
    feed(pipeline, R, [sensor_reading(Rk, np.zeros(3), np.zeros(3)) for Rk in R])
    bound = CompensationUncertainty(PAYLOAD, COVARIANCE)
    compensated = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    unfiltered = sink.wrenches(TOPIC_WRENCH_COMPENSATED_UNFILTERED)
    tcp = sink.wrenches(TOPIC_WRENCH_TCP)
    assert len(compensated) == len(unfiltered) == len(tcp) == len(R)
    held = [k for k, c in enumerate(compensated) if c.sigma_force]
    assert len(held) > 200
    assert {k // 700 for k in held} == {0, 1, 2}
    assert all(not tcp[k].sigma_force for k, c in enumerate(compensated) if not c.sigma_force)
    for k in held:
        c, u, s, Rk = compensated[k], unfiltered[k], tcp[k], R[k]
        np.testing.assert_allclose([*c.sigma_force, *c.sigma_torque], bound.sigma(Rk), rtol=1e-9)
        assert (u.sigma_force, u.sigma_torque) == (c.sigma_force, c.sigma_torque)
        R_X_S = A_LT_B[:3, :3].T @ Rk if axes == "base" else tool.R_S_TCP.T
        T = transport_matrix(R_X_S, tool.position_m)
        C = T @ bound.wrench_covariance(Rk) @ T.T
        np.testing.assert_allclose(
            [*s.sigma_force, *s.sigma_torque], np.sqrt(np.diag(C)), rtol=1e-9
        )
    status = pipeline.status()
    np.testing.assert_allclose([*status.sigma_force, *status.sigma_torque], bound.sigma(R[-1]))


def test_without_per_sample_bounds_only_the_status_has_one_and_without_covariance_none() -> None:
    sink = ListSink({TOPIC_WRENCH_COMPENSATED})
    calibration = Calibration(PAYLOAD, A_T_S=A_T_S, payload_covariance=COVARIANCE)
    pipeline = make_pipeline(sink, ControlSettings(), calibration)
    R = rotations(10)
    feed(pipeline, R, [np.zeros(6)] * 10)
    assert not any(s.sigma_force for s in sink.wrenches(TOPIC_WRENCH_COMPENSATED))
    assert len(pipeline.status().sigma_force) == 3
    bare = make_pipeline(ListSink(set()), ControlSettings(uncertainty_per_sample=True))
    feed(bare, R, [np.zeros(6)] * 10)
    assert not bare.status().sigma_force


def test_a_tare_hands_the_offsets_the_errors_of_weight_and_cog(tmp_path: Path) -> None:
    calibration = Calibration(PAYLOAD, A_T_S=A_T_S, payload_covariance=COVARIANCE)
    pipeline = make_pipeline(ListSink(set()), ControlSettings(), calibration)
    R0 = rotations(1)[0]
    feed(pipeline, [R0] * 50, [sensor_reading(R0, np.zeros(3), np.zeros(3))] * 50)
    services = Services(pipeline, CalibrationStore(tmp_path), ServicesSection(allow_tare=True))
    services.tare(b"", "")
    stored = pipeline.calibration
    assert stored is not None
    assert stored.source == "srv/tare"
    assert stored.payload_covariance is not None
    np.testing.assert_allclose(
        stored.payload_covariance, tared_covariance(PAYLOAD, COVARIANCE, R0), atol=1e-18
    )
    # At the tare pose the calibration leaves no error (the offsets absorb it).
    sigma = CompensationUncertainty(stored.payload, stored.payload_covariance).sigma(R0)
    before = CompensationUncertainty(PAYLOAD, COVARIANCE).sigma(R0)
    assert np.all(sigma < 1e-5 * before)  # zero to rounding


def test_while_the_pose_is_stale_the_unfiltered_wrench_is_held_and_flagged() -> None:
    sink = ListSink({TOPIC_WRENCH_COMPENSATED_UNFILTERED, TOPIC_WRENCH_TCP_UNFILTERED})
    pipeline = make_pipeline(sink, ControlSettings(axes="tracker"))
    R = rotations(200)
    raw = [sensor_reading(Rk, np.array([0.0, 0.0, 5.0]), np.zeros(3)) for Rk in R]
    feed(pipeline, R[:100], raw[:100])
    t0 = 10_000_000_000
    for k in range(100, 200):  # the tracker falls silent; F/T samples go on
        t = t0 + k * PERIOD_NS
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(raw[k].tolist()), (), 0, None)
        reading = RecordedReading(record, raw[k], False)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, reading))
    out = sink.wrenches(TOPIC_WRENCH_COMPENSATED_UNFILTERED)
    assert len(out) == 200
    stale = [s for s in out if Flag.POSE_STALE in s.flags]
    assert len(stale) > 50
    first = out.index(stale[0])
    assert all(Flag.POSE_STALE in s.flags for s in out[first:])
    held = out[first - 1]
    assert all((s.force, s.torque) == (held.force, held.torque) for s in stale)
    tcp = sink.wrenches(TOPIC_WRENCH_TCP_UNFILTERED)
    assert all(Flag.POSE_STALE in s.flags for s in tcp[first:])


def test_a_filter_started_in_a_stale_episode_is_flagged_for_its_settling_time() -> None:
    # The tracker falls silent; a calibration arrives meanwhile (the filter starts again):
    # there is no estimate to hold, so the first stale sample's wrench starts the new filter
    # (the ones after it are held). The output is flagged filter_settling from the start
    # for the filter's settling time, through the hold and the poses' return, and no longer.
    sink = ListSink({TOPIC_WRENCH_COMPENSATED})
    pipeline = make_pipeline(sink, ControlSettings())
    n, silent, reset, back = 6000, 4000, 4100, 4300  # the F/T clock settled by 4000
    R = rotations(n)
    t0 = 10_000_000_000
    for k in range(n):
        t = t0 + k * PERIOD_NS
        if k == reset:
            pipeline.set_calibration(Calibration(PAYLOAD, A_T_S=A_T_S, A_LT_B=A_LT_B))
        if not silent <= k < back:  # no device clock: no clock model to settle again
            pipeline.add_tracker_sample(tracker_stamped(t, k, R[k], device=False))
        w = sensor_reading(R[k], np.zeros(3), np.zeros(3))
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    out = {s.seq: set(s.flags) for s in sink.wrenches(TOPIC_WRENCH_COMPENSATED)}
    settle = _settling_samples(KalmanParams(rate_hz=1000.0))
    assert back - reset < settle  # the hold and its recovery end within it
    assert {Flag.POSE_STALE, Flag.FILTER_SETTLING} <= out[reset]
    assert all(Flag.FILTER_SETTLING in out[k] for k in range(reset, reset + settle + 1))
    assert all(Flag.POSE_STALE not in out[k] for k in range(back, n))
    assert not out[reset + settle + 1] - {Flag.POSE_EXTRAPOLATED}
    # before the silence: settled, unflagged
    assert all(not out[k] - {Flag.POSE_EXTRAPOLATED} for k in range(3500, silent))


@pytest.mark.parametrize(
    ("ft_device_clock", "ft_lost"), [(True, False), (True, True), (False, False)]
)
def test_the_recovery_after_a_hold_is_flagged_as_long_as_the_hold_or_the_settling_time(
    ft_device_clock: bool, ft_lost: bool
) -> None:
    # The tracker falls silent for 100 ms: the compensated output is held, then the filter
    # resumes. Predicted over the gap (the F/T stream has a device clock), it is flagged
    # filter_settling for as many periods as the hold lasted, the F/T records lost in it
    # (every other one) counted; stepped one period (no device clock), for its whole
    # settling time.
    sink = ListSink({TOPIC_WRENCH_COMPENSATED})
    pipeline = make_pipeline(sink, ControlSettings())
    n, silent, back = 6000, 4000, 4100  # the F/T clock settled by 4000
    R = rotations(n)
    t0 = 10_000_000_000
    for k in range(n):
        t = t0 + k * PERIOD_NS
        if not silent <= k < back:
            pipeline.add_tracker_sample(tracker_stamped(t, k, R[k], device=False))
        if ft_lost and silent <= k < back and k % 2:
            continue
        w = sensor_reading(R[k], np.zeros(3), np.zeros(3))
        device = k * PERIOD_NS if ft_device_clock else None
        record = make(ForceTorqueInput, t, k, device, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, device, RecordedReading(record, w, False)))
    # the pipeline numbers what it processed: by sensor_seq, the F/T record's own number
    out = {s.sensor_seq: set(s.flags) for s in sink.wrenches(TOPIC_WRENCH_COMPENSATED)}
    held = sorted(k for k, flags in out.items() if Flag.POSE_STALE in flags)
    assert 50 < held[-1] - held[0] < back - silent
    assert len(held) == (held[-1] - held[0]) // (2 if ft_lost else 1) + 1  # one run
    first_fed = min(k for k in out if k > held[-1])
    settle = _settling_samples(KalmanParams(rate_hz=1000.0))
    recovery = first_fed - held[0] if ft_device_clock else settle  # periods held
    flagged = [k for k in sorted(out) if k >= first_fed and Flag.FILTER_SETTLING in out[k]]
    assert flagged == list(range(first_fed, first_fed + recovery + 1))
    assert all(not out[k] - {Flag.POSE_EXTRAPOLATED} for k in range(3500, silent))


def test_a_settling_pose_clock_flags_the_compensated_wrench_not_the_raw_or_filtered() -> None:
    # The F/T clock has settled (3 s of records); then the tracker starts, its clock model
    # settling over its first 2 s. The pose's timing touches only what uses the pose: raw
    # and filtered wrenches carry the F/T clock's uncertainty alone (a ROS 2 subscriber
    # would otherwise lose them while a pose clock settles), the compensated ones the pose's.
    topics = {TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_COMPENSATED}
    sink = ListSink(topics)
    pipeline = make_pipeline(sink, ControlSettings())
    R = rotations(1)[0]
    A_LT_T = make_transform(R, np.array([3.0, 0.5, 1.0])) @ invert(A_T_S)
    w = sensor_reading(R, np.zeros(3), np.zeros(3))
    t0, start = 10_000_000_000, 3000
    for k in range(start + 1000):
        t = t0 + k * PERIOD_NS
        if k >= start:
            pipeline.add_tracker_sample(
                Stamped(
                    t,
                    k,
                    (k - start) * PERIOD_NS,
                    TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None),
                )
            )
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    compensated = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    assert compensated
    assert all(Flag.TIME_UNCERTAIN in s.flags for s in compensated)  # the pose clock's
    for topic in (TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED):
        late = sink.wrenches(topic)[start:]
        assert not any(Flag.TIME_UNCERTAIN in s.flags for s in late), topic


def test_a_pose_timed_before_its_clock_settled_is_flagged_and_the_others_are_true() -> None:
    # The F/T clock has settled (3 s of records) when the tracker starts turning the sensor
    # at 30 deg/s, its first 0.4 s of records held up and received in one burst (a backlog
    # at start); then they come paced. Until the tracker's clock model has settled it maps a
    # burst onto its receipt, so a pose may be taken for the wrong time: pose/sensor says so
    # (time_uncertain), and every pose it does not flag is the true one.
    sink = ListSink({TOPIC_POSE_SENSOR})
    pipeline = make_pipeline(sink, ControlSettings())
    start, burst, end = 3000, 400, 7000
    R = rotations(end - start)
    t0 = 10_000_000_000
    for k in range(end):
        t = t0 + k * PERIOD_NS
        if k == start + burst:
            for j in range(burst):
                pipeline.add_tracker_sample(tracker_stamped(t, j, R[j]))
        elif k > start + burst:
            pipeline.add_tracker_sample(tracker_stamped(t, k - start, R[k - start]))
        w = sensor_reading(R[max(k - start, 0)], np.zeros(3), np.zeros(3))
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    poses = [p for p in sink.by_topic[TOPIC_POSE_SENSOR] if isinstance(p, SensorPose)]
    flagged = [p for p in poses if Flag.TIME_UNCERTAIN in p.flags]
    # the tracker's clock settles 2 s (of device time) after its first record
    assert {p.seq // 1000 for p in flagged} == {3, 4, 5}
    trusted = [p for p in poses if not {Flag.TIME_UNCERTAIN, Flag.POSE_STALE} & set(p.flags)]
    assert len(trusted) > 100
    for p in trusted:
        truth = R[p.seq - start]
        measured = pose_from_xyz_quat(p.position, p.quaternion_wxyz)[:3, :3]
        turned = np.degrees(np.linalg.norm(log_so3(truth.T @ measured)))
        assert turned < 0.3, (p.seq, turned)  # 30 deg/s: 10 ms off would be 0.3 deg


def tracker_stamped(
    host_ns: int, j: int, R_LT_S: FloatArray, *, device: bool = True
) -> Stamped[TrackerSample]:
    """Tracker record ``j`` (device time ``j`` ms, or none) of the sensor at ``R_LT_S``,
    received at ``host_ns``."""
    A_LT_T = make_transform(R_LT_S, np.array([3.0, 0.5, 1.0])) @ invert(A_T_S)
    sample = TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None)
    return Stamped(host_ns, j, j * PERIOD_NS if device else None, sample)


def test_every_sample_flagged_time_uncertain_is_counted_also_uncalibrated() -> None:
    # Without a calibration the raw and filtered wrenches still go out, flagged
    # time_uncertain while the F/T clock settles: the status counts each such sample,
    # whichever path it took through the pipeline.
    config = parse_config("[robot]\nenabled = false\n")
    tracker, robot = build_pose_drivers(config)
    sink = ListSink({TOPIC_WRENCH_RAW})
    pipeline = Pipeline(
        ft=build_ft_driver(config),
        tracker=tracker,
        robot=robot,
        calibration=None,
        sink=sink,
        settings=PipelineSettings(kalman=KalmanParams(rate_hz=1000.0)),
    )
    w = np.zeros(6)
    t0 = 10_000_000_000
    for k in range(3000):
        t = t0 + k * PERIOD_NS
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    raw = sink.wrenches(TOPIC_WRENCH_RAW)
    flagged = sum(Flag.TIME_UNCERTAIN in s.flags for s in raw)
    assert 0 < flagged < len(raw)
    counts = pipeline.status().pipeline
    assert counts is not None
    assert counts.uncalibrated == len(raw)
    assert counts.time_uncertain == flagged


def _pipeline_stream(pipeline: Pipeline) -> Any:
    return next(s for s in pipeline.status().streams if s.name == "pipeline")


@pytest.mark.parametrize("axes", ["base", "tool"])
def test_a_bound_that_is_not_finite_is_dropped_and_counted_never_published(axes: str) -> None:
    # A stored covariance is checked finite and symmetric with non-negative variances, and
    # its blocks small enough to compensate with (daemon/calibration.py), but one with a
    # cross term of 1e307 (not positive semi-definite) overflows in the bound
    # (sigma_torque comes out NaN): no sample may carry it as a number; the bound is left
    # out, and every sample it was left out of is counted in the pipeline stream's
    # ``malformed`` (the status's own bound is left out too).
    topics = {TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_TCP, TOPIC_WRENCH_COMPENSATED_UNFILTERED}
    sink = ListSink(topics)
    overflowing = 1e-6 * np.eye(12)
    overflowing[6:9, 9:12] = overflowing[9:12, 6:9] = 1e307 * np.eye(3)
    huge = Calibration(PAYLOAD, A_T_S=A_T_S, A_LT_B=A_LT_B, payload_covariance=overflowing)
    control = ControlSettings(axes=axes, uncertainty_per_sample=True)  # type: ignore[arg-type]
    pipeline = make_pipeline(sink, control, huge)
    R = rotations(1) * 2500  # held still: at rest from 1.93 s on (estimator/rest.py)
    feed(pipeline, R, [sensor_reading(R[0], np.zeros(3), np.zeros(3))] * len(R))
    published = [s for topic in topics for s in sink.wrenches(topic)]
    assert published
    for s in published:
        assert all(np.isfinite(s.sigma_force))
        assert all(np.isfinite(s.sigma_torque))
    assert not any(s.sigma_force for s in published)
    assert not pipeline.status().sigma_force
    assert _pipeline_stream(pipeline).malformed >= 500  # the samples at rest


def test_a_pose_that_is_not_finite_is_not_published_and_is_counted() -> None:
    # Tracker records at +-1.5e308 m (finite, the rotation fine): the interpolation between
    # two of them overflows to a position of inf or NaN. pose/sensor and pose/sensor_full
    # must not carry it; each pose left out is counted (``malformed``). (A NaN in a record
    # spreads into the rotation, A_LT_S = A_LT_T A_T_S, and is served as no pose at all.)
    topics = {TOPIC_POSE_SENSOR, TOPIC_POSE_SENSOR_FULL}
    sink = ListSink(topics)
    pipeline = make_pipeline(sink, ControlSettings())
    R = rotations(1)[0]
    good = make_transform(R, np.array([3.0, 0.5, 1.0])) @ invert(A_T_S)
    w = sensor_reading(R, np.zeros(3), np.zeros(3))
    t0 = 10_000_000_000
    for k in range(400):
        t = t0 + k * PERIOD_NS
        A_LT_T = good.copy()
        if 100 <= k < 200:
            A_LT_T[0, 3] = (-1) ** k * 1.5e308
        pipeline.add_tracker_sample(
            Stamped(t, k, None, TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None))
        )
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    poses = [s for topic in topics for s in sink.by_topic.get(topic, [])]
    assert poses
    for p in poses:
        assert isinstance(p, SensorPose)
        assert np.all(np.isfinite(p.position))
        assert np.all(np.isfinite(p.quaternion_wxyz))
    assert _pipeline_stream(pipeline).malformed >= 50  # the poses left out


def test_a_held_pose_is_no_rest_and_the_bound_comes_back_a_span_after_the_pose() -> None:
    # At rest for 2.5 s, then the tracker goes silent for 0.3 s (the pose is held, flagged
    # pose_stale: not measured, so not known to be still), then it is back. No held sample
    # may carry the bound (they did: the held pose looked perfectly still), and it comes
    # back only once measured poses have been still for the span again.
    sink = ListSink({TOPIC_WRENCH_COMPENSATED})
    calibration = Calibration(PAYLOAD, A_T_S=A_T_S, A_LT_B=A_LT_B, payload_covariance=COVARIANCE)
    pipeline = make_pipeline(sink, ControlSettings(uncertainty_per_sample=True), calibration)
    R = rotations(1)[0]
    A_LT_T = make_transform(R, np.array([3.0, 0.5, 1.0])) @ invert(A_T_S)
    w = sensor_reading(R, np.zeros(3), np.zeros(3))
    t0, silent = 10_000_000_000, range(2500, 2800)
    for k in range(5500):
        t = t0 + k * PERIOD_NS
        if k not in silent:
            pipeline.add_tracker_sample(
                Stamped(t, k, None, TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None))
            )
        record = make(ForceTorqueInput, t, k, k * PERIOD_NS, tuple(w.tolist()), (), 0, None)
        pipeline.process_ft_sample(Stamped(t, k, k * PERIOD_NS, RecordedReading(record, w, False)))
    compensated = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    bounded = np.array([bool(s.sigma_force) for s in compensated])
    stale = np.array([Flag.POSE_STALE in s.flags for s in compensated])
    assert stale.sum() > 200
    assert bounded[2000:2500].all()  # at rest before the silence
    assert not bounded[stale].any()
    back = int(np.flatnonzero(stale)[-1]) + 1  # the first sample at a measured pose again
    span_ms = 1927  # the paper filter's settling time within 0.1 % (estimator/rest.py)
    assert not bounded[back : back + span_ms - 10].any()
    assert bounded[back + span_ms + 20 :].all()
