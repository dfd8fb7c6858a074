"""``srv/identify`` without the network: the input history, the request, the result.

The history is filled as the pipeline fills it (``(t_ns, value)`` per sample) from the
synthetic paper cell, so what is checked is the conversion to a dataset on the UTC clock,
the identification on it, and the calibration it makes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from paper_case import PaperCell, identification_poses, paper_cell, sample_streams

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.config import ServicesSection
from ftbridge.daemon.runtime.history import HistorySnapshot, SampleHistory, history_dataset
from ftbridge.daemon.runtime.identify_service import (
    IdentifyRequest,
    IdentifyRequestError,
    run_identify_request,
)
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.services import ServiceRefusedError, Services
from ftbridge.daemon.wire.messages import Message
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Meta
from ftbridge.estimator.frames import transform_error
from ftbridge.estimator.payload import PayloadParams

MONOTONIC_ORIGIN_NS = 5_000_000_000_000  # the host's monotonic clock when the data starts
UTC_OFFSET_NS = 1_797_000_000_000_000_000 - MONOTONIC_ORIGIN_NS  # UTC = monotonic + offset


def fill_history(cell: PaperCell, seed: int, *, robot: bool = True) -> SampleHistory:
    rng = np.random.default_rng(seed)
    streams = sample_streams(cell, identification_poses(cell, rng, n_tilted=6), rng)
    history = SampleHistory(seconds=120.0, ft_rate_hz=1000.0)
    for t, w in zip(streams.ft_t, streams.wrench, strict=True):
        history.add_ft(MONOTONIC_ORIGIN_NS + round(t * 1e9), w)
    for t, A in zip(streams.tracker_t, streams.A_LT_T, strict=True):
        history.add_tracker(MONOTONIC_ORIGIN_NS + round(t * 1e9), A)
    if robot:
        for t, A in zip(streams.robot_t, streams.A_B_F, strict=True):
            history.add_robot(MONOTONIC_ORIGIN_NS + round(t * 1e9), A)
    return history


def wrong_payload() -> PayloadParams:
    return PayloadParams(150.0, np.zeros(3), np.zeros(3), np.zeros(3))


@pytest.mark.offline
def test_the_history_keeps_only_the_last_seconds_of_each_stream() -> None:
    history = SampleHistory(seconds=0.01, ft_rate_hz=1000.0)
    for k in range(25):
        history.add_ft(k * 1_000_000, np.full(6, float(k)))
        history.add_tracker(k * 1_000_000, np.eye(4))
    kept = history.snapshot()
    assert [t for t, _ in kept.ft] == [k * 1_000_000 for k in range(15, 25)]
    assert len(kept.tracker) == 10  # 0.01 s at the 1000 Hz pose rate the rings allow


@pytest.mark.offline
def test_history_dataset_is_on_the_utc_clock_and_counts_what_it_leaves_out() -> None:
    pairs = [(t, np.arange(6.0) + t) for t in (0, 1_000_000, 2_000_000, 2_000_000, 3_000_000)]
    poses = [(t, np.eye(4)) for t in (0, 1_500_000, 3_000_000)]
    snapshot = HistorySnapshot(ft=pairs, tracker=poses, robot=[])
    made = history_dataset(snapshot, utc_offset_ns=10**18, meta=Meta())
    assert made.out_of_order == {"ft": 1, "tracker": 0, "robot": 0}
    np.testing.assert_allclose(made.dataset.ft.t - 1e9, [0.0, 0.001, 0.002, 0.003], atol=1e-6)
    assert made.dataset.robot is None
    last = history_dataset(snapshot, utc_offset_ns=10**18, meta=Meta(), last_s=0.0015)
    assert len(last.dataset.ft) == 2  # 2 ms and 3 ms; the repeated stamp is counted


@pytest.mark.offline
@pytest.mark.parametrize(
    ("snapshot", "message"),
    [
        (HistorySnapshot([], [], []), "no F/T samples"),
        (HistorySnapshot([(0, np.zeros(6)), (1, np.zeros(6))], [], []), "no tracker or robot"),
    ],
)
def test_history_dataset_says_what_is_missing(snapshot: HistorySnapshot, message: str) -> None:
    with pytest.raises(EstimationError, match=message):
        history_dataset(snapshot, utc_offset_ns=0, meta=Meta())


@pytest.mark.offline
@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"last": 5}, "unknown request keys"),
        ({"last_s": "5"}, "last_s"),
        ({"last_s": -1}, "last_s"),
        ({"last_s": True}, "last_s"),
        ({"windows_utc": [1, 2]}, "windows_utc"),
        ({"windows_utc": []}, "windows_utc"),
        ({"windows_utc": [["a", 2]]}, "windows_utc"),
        ({"apply": "yes"}, "apply"),
    ],
)
def test_a_bad_request_is_refused_naming_its_key(doc: dict[str, Any], key: str) -> None:
    with pytest.raises(IdentifyRequestError, match=key):
        IdentifyRequest.from_json(doc)


@pytest.mark.offline
def test_identify_on_the_history_recovers_the_payload_and_the_frames() -> None:
    cell = paper_cell()
    history = fill_history(cell, seed=3)
    current = Calibration(wrong_payload(), None, None, cell.A_T_S, version=4)
    report, made = run_identify_request(
        IdentifyRequest(), history.snapshot(), UTC_OFFSET_NS, current
    )
    assert report["pose_source"] == "tracker"
    assert report["static_poses"]["count"] == 8
    assert abs(made.payload.weight_N - cell.payload.weight_N) < 0.02
    assert np.linalg.norm(made.payload.cog_m - cell.payload.cog_m) < 0.2e-3
    np.testing.assert_allclose(made.payload.F0_N, cell.payload.F0_N, atol=0.05)
    assert made.A_F_S is not None
    assert made.A_LT_B is not None
    angle, distance = transform_error(made.A_F_S, cell.A_F_S)
    assert float(np.degrees(angle)) < 0.02
    assert float(distance) < 0.3e-3
    np.testing.assert_array_equal(made.A_T_S, cell.A_T_S)
    assert made.source == "srv/identify"
    assert made.version == 4
    start, _end = report["history"]["span_utc_s"]
    assert start == pytest.approx((MONOTONIC_ORIGIN_NS + UTC_OFFSET_NS) * 1e-9)
    assert report["history"]["out_of_order"] == {"ft": 0, "tracker": 0, "robot": 0}


@pytest.mark.offline
def test_the_reported_windows_repeat_the_identification_exactly() -> None:
    cell = paper_cell()
    snapshot = fill_history(cell, seed=5).snapshot()
    current = Calibration(wrong_payload(), None, None, cell.A_T_S)
    first, made = run_identify_request(IdentifyRequest(), snapshot, UTC_OFFSET_NS, current)
    windows = np.array(first["static_poses"]["windows_s"])
    again, remade = run_identify_request(
        IdentifyRequest(windows_utc=windows), snapshot, UTC_OFFSET_NS, current
    )
    assert again["payload"] == first["payload"]
    np.testing.assert_array_equal(remade.A_F_S, made.A_F_S)
    fewer, _ = run_identify_request(
        IdentifyRequest(windows_utc=windows[:5]), snapshot, UTC_OFFSET_NS, current
    )
    assert fewer["static_poses"]["count"] == 5


@pytest.mark.offline
def test_windows_outside_the_history_are_refused_with_what_was_found() -> None:
    cell = paper_cell()
    snapshot = fill_history(cell, seed=6).snapshot()
    far = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])  # 1970, not in the history
    with pytest.raises(EstimationError, match="0 of the 3 given windows"):
        run_identify_request(IdentifyRequest(windows_utc=far), snapshot, UTC_OFFSET_NS, None)
    with pytest.raises(IdentifyRequestError, match="start < end"):
        run_identify_request(
            IdentifyRequest(windows_utc=far[:, ::-1]), snapshot, UTC_OFFSET_NS, None
        )


@pytest.mark.offline
def test_robot_only_identification_keeps_the_known_flange_to_sensor() -> None:
    cell = paper_cell()
    history = fill_history(cell, seed=7)
    snapshot = history.snapshot()
    robot_only = HistorySnapshot(snapshot.ft, [], snapshot.robot)
    current = Calibration(wrong_payload(), cell.A_F_S, cell.A_LT_B, cell.A_T_S, version=1)
    report, made = run_identify_request(IdentifyRequest(), robot_only, UTC_OFFSET_NS, current)
    assert report["pose_source"] == "robot"
    np.testing.assert_array_equal(made.A_F_S, cell.A_F_S)
    np.testing.assert_array_equal(made.A_LT_B, cell.A_LT_B)  # not solved: kept
    assert abs(made.payload.weight_N - cell.payload.weight_N) < 0.05
    # Gravity's direction in the base frame carries the base's installation tilt.
    np.testing.assert_allclose(made.payload.gravity_dir, cell.base_tilt_gravity_dir, atol=2e-4)


@pytest.mark.offline
def test_without_a_calibration_the_assumed_frames_are_stored_with_the_payload() -> None:
    cell = paper_cell()
    snapshot = fill_history(cell, seed=8, robot=False).snapshot()
    report, made = run_identify_request(IdentifyRequest(), snapshot, UTC_OFFSET_NS, None)
    assert any("tmac_to_sensor" in a for a in report["assumptions"])
    # The T-Mac frame stood in for the sensor frame: stored so, consistent with the payload;
    # without robot data nothing about the flange is claimed.
    np.testing.assert_array_equal(made.A_T_S, np.eye(4))
    assert made.version == 0
    assert made.A_LT_B is None
    assert made.A_F_S is None


class NoSink:
    def wants(self, topic: str) -> bool:
        return False

    def publish(self, topic: str, sample: Message) -> None:
        pass


def services(tmp_path: Path, history: SampleHistory | None, **allowed: bool) -> Services:
    """The services over a pipeline whose (never started) driver points at loopback."""
    driver = NetFtDriver(NetFtConfig(host="127.0.0.1"))
    pipeline = Pipeline(
        ft=driver, tracker=None, robot=None, calibration=None, sink=NoSink(), history=history
    )
    return Services(pipeline, CalibrationStore(tmp_path), ServicesSection(**allowed))


@pytest.mark.offline
def test_identify_is_refused_unless_the_configuration_allows_it(tmp_path: Path) -> None:
    history = SampleHistory(10.0, 1000.0)
    with pytest.raises(ServiceRefusedError, match=r"\[services\] allow_identify = true"):
        services(tmp_path, history).identify(b"", "")
    with pytest.raises(ServiceRefusedError, match="no F/T samples received yet"):
        services(tmp_path, history, allow_identify=True).identify(b"", "")
    with pytest.raises(ServiceRefusedError, match="keeps no input history"):
        services(tmp_path, None, allow_identify=True).identify(b"", "")
    with pytest.raises(IdentifyRequestError, match="apply"):
        services(tmp_path, history, allow_identify=True).identify(b'{"apply": 1}', "")
    assert not (tmp_path / "calibration.json").exists()
