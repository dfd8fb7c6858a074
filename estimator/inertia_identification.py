"""The payload's inertia from the moves of an identification session.

The static identification (:mod:`ftbridge.estimator.gravity`) gives the weight, the centre
of gravity and the zero offsets from the dwell windows; between them the robot moves, and
what gravity compensation leaves in then is the payload's inertial wrench
(:mod:`ftbridge.estimator.inertial`), linear in the inertia. This fits it on the moving
samples, with the sensor's motion from the offline, centred pose derivatives of
:class:`~ftbridge.estimator.effects_model.MotionSignals` (the ``analyze`` effect library's)::

    r = (F_m, M_m) - (F0, M0) - [I; S(c)] R^T g      at each F/T sample while moving
    r_M - c x F_in = -(I_c alpha + w x (I_c w)),     F_in = -(G / g0) a_c

The mass is the weight over standard gravity: the force's own inertial term is known then,
and the torque carries the six inertia parameters.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import MotionSignals, pose_stream
from ftbridge.estimator.inertial import InertiaFit, fit_inertia
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Standard gravity (m/s^2): the mass is the weight over it.
G0 = 9.80665
#: A sample is moving when its angular rate or acceleration exceeds these (rad/s, rad/s^2).
MIN_RATE = 0.05
MIN_ANGULAR_ACCELERATION = 0.2
#: Fewest moving samples the fit takes.
MIN_MOVING_SAMPLES = 200


def identify_inertia(
    dataset: Dataset, payload: PayloadParams, A_F_S: FloatArray | None = None
) -> InertiaFit:
    """The inertia about the centre of gravity (sensor axes) from a session's moves.

    Parameters
    ----------
    dataset : Dataset
        The session (its tracker stream, else its robot stream, gives the pose).
    payload : PayloadParams
        The static identification's result.
    A_F_S : ndarray, shape (4, 4), optional
        Flange -> sensor for a robot pose stream (see ``pose_stream``).

    Raises
    ------
    EstimationError
        When the session moves too little, or about too few axes, for the inertia.
    """
    stream = pose_stream(dataset, A_F_S)
    t = dataset.ft.t
    inside = (t >= stream.t[0]) & (t <= stream.t[-1])
    if np.count_nonzero(inside) < MIN_MOVING_SAMPLES:
        raise EstimationError("the pose stream does not cover the F/T samples")
    t = t[inside]
    motion = MotionSignals(stream).at(t)
    moving = (np.linalg.norm(motion.w, axis=1) > MIN_RATE) | (
        np.linalg.norm(motion.alpha, axis=1) > MIN_ANGULAR_ACCELERATION
    )
    if np.count_nonzero(moving) < MIN_MOVING_SAMPLES:
        raise EstimationError(
            f"{np.count_nonzero(moving)} F/T samples while the sensor turns (need "
            f"{MIN_MOVING_SAMPLES}): record moves between the static poses"
        )
    wrench = dataset.ft.wrench[inside][moving]
    residual = GravityCompensator(payload).compensate_batch(wrench, motion.R[moving])
    try:
        return fit_inertia(
            residual,
            payload.weight_N / G0,
            payload.cog_m,
            motion.w[moving],
            motion.alpha[moving],
            motion.a[moving],
        )
    except ValueError as err:
        raise EstimationError(f"{err}: record moves about several axes") from err


def inertial_effect(payload: PayloadParams, fit: InertiaFit) -> dict[str, object]:
    """The calibration's ``effects.inertial`` entry (docs/dataset.md) of a fit."""
    return {
        "mass_kg": payload.weight_N / G0,
        "inertia_kgm2": fit.inertia_kgm2.tolist(),
    }
