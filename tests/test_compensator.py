"""Gravity compensation: the per-sample and batch paths against each other, against the
payload model, and on a hand-computed case."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.frames import exp_so3, random_rotation
from ftbridge.estimator.payload import PayloadParams, gravity_wrench

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]


def random_payload(rng: np.random.Generator) -> PayloadParams:
    return PayloadParams(
        weight_N=rng.uniform(1.0, 200.0),
        cog_m=rng.uniform(-0.3, 0.3, size=3),
        F0_N=rng.normal(scale=5.0, size=3),
        M0_Nm=rng.normal(scale=0.5, size=3),
        gravity_dir=np.array([0.0, 0.0, -1.0]) + rng.normal(scale=0.02, size=3),
    )


def offsets(payload: PayloadParams) -> FloatArray:
    return np.concatenate([payload.F0_N, payload.M0_Nm])


@settings(derandomize=True, deadline=None, max_examples=50)
@given(seed=st.integers(min_value=0, max_value=2**32 - 1))
def test_per_sample_path_equals_batch_path(seed: int) -> None:
    rng = np.random.default_rng(seed)
    compensator = GravityCompensator(random_payload(rng))
    R = random_rotation(rng, 64)
    W = rng.normal(scale=50.0, size=(64, 6))
    batch = compensator.compensate_batch(W, R)
    single = np.array([compensator.compensate(W[k], R[k]) for k in range(64)])
    np.testing.assert_allclose(single, batch, rtol=0.0, atol=1e-12)


def test_batch_equals_measurement_minus_payload_model() -> None:
    rng = np.random.default_rng(1)
    payload = random_payload(rng)
    R = random_rotation(rng, 200)
    W = rng.normal(scale=50.0, size=(200, 6))
    expected = W - offsets(payload) - gravity_wrench(payload, R)
    np.testing.assert_allclose(
        GravityCompensator(payload).compensate_batch(W, R), expected, rtol=0.0, atol=1e-12
    )


def test_known_external_wrench_is_recovered() -> None:
    rng = np.random.default_rng(2)
    payload = random_payload(rng)
    compensator = GravityCompensator(payload)
    R = random_rotation(rng, 100)
    external = rng.normal(scale=20.0, size=(100, 6))
    measured = gravity_wrench(payload, R) + offsets(payload) + external
    np.testing.assert_allclose(
        compensator.compensate_batch(measured, R), external, rtol=0.0, atol=1e-12
    )
    for k in range(100):
        np.testing.assert_allclose(
            compensator.compensate(measured[k], R[k]), external[k], rtol=0.0, atol=1e-12
        )


def test_hand_computed_gravity_load() -> None:
    # 10 N payload, centre of gravity 0.1 m along the sensor's x axis, gravity -z.
    payload = PayloadParams(weight_N=10.0, cog_m=np.array([0.1, 0.0, 0.0]))
    compensator = GravityCompensator(payload)
    # Sensor aligned with the pose frame: F_G = (0, 0, -10), M_G = x_cog x F_G = (0, 1, 0).
    np.testing.assert_allclose(
        compensator.compensate([0.0, 0.0, -10.0, 0.0, 1.0, 0.0], np.eye(3)), np.zeros(6)
    )
    # Sensor rotated +90 deg about the pose frame's x axis: in the sensor frame gravity
    # points along -y, so F_G = (0, -10, 0) and M_G = (0.1, 0, 0) x (0, -10, 0) = (0, 0, -1).
    R_P_S = exp_so3([np.pi / 2.0, 0.0, 0.0])
    np.testing.assert_allclose(
        compensator.compensate(np.zeros(6), R_P_S), [0.0, 10.0, 0.0, 0.0, 0.0, 1.0], atol=1e-12
    )


def test_offsets_are_removed() -> None:
    payload = PayloadParams(
        weight_N=5.0,
        cog_m=np.zeros(3),
        F0_N=np.array([1.0, 2.0, 3.0]),
        M0_Nm=np.array([0.1, 0.2, 0.3]),
    )
    measured = np.array([1.0, 2.0, 3.0 - 5.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(
        GravityCompensator(payload).compensate(measured, np.eye(3)), np.zeros(6), atol=1e-15
    )


@pytest.mark.parametrize(("wrench_shape", "rotation_shape"), [((5,), (3, 3)), ((6,), (3,))])
def test_compensate_rejects_wrong_shapes(
    wrench_shape: tuple[int, ...], rotation_shape: tuple[int, ...]
) -> None:
    compensator = GravityCompensator(PayloadParams(weight_N=1.0, cog_m=np.zeros(3)))
    with pytest.raises(ValueError, match="expected"):
        compensator.compensate(np.zeros(wrench_shape), np.zeros(rotation_shape))


@pytest.mark.parametrize(
    ("wrench_shape", "rotation_shape"),
    [((4, 6), (5, 3, 3)), ((4, 5), (4, 3, 3)), ((6,), (1, 3, 3)), ((4, 6), (3, 3))],
)
def test_compensate_batch_rejects_wrong_shapes(
    wrench_shape: tuple[int, ...], rotation_shape: tuple[int, ...]
) -> None:
    compensator = GravityCompensator(PayloadParams(weight_N=1.0, cog_m=np.zeros(3)))
    with pytest.raises(ValueError, match="expected"):
        compensator.compensate_batch(np.zeros(wrench_shape), np.zeros(rotation_shape))
