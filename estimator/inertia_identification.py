"""The payload's inertia from the moves of an identification session.

The static identification (:mod:`ftbridge.estimator.gravity`) gives the weight, the centre
of gravity and the zero offsets from the dwell windows; between them the robot moves, and
what gravity compensation leaves in then is the payload's inertial wrench
(:mod:`ftbridge.estimator.inertial`), linear in the inertia. This fits it on the moving
samples, with the sensor's motion from the offline, centred pose derivatives of
:class:`~ftbridge.estimator.effects_model.MotionSignals` (the ``analyze`` effect library's)::

    r = (F_m, M_m) - (F0, M0) - [I; S(c)] R^T g      at each F/T sample while moving
    r_M - c x F_in = -(I_c alpha + w x (I_c w)),     F_in = -(G / g0) a_c

Both sides are averaged onto the motion's grid and smoothed alike (see
:func:`identify_inertia`). The mass is the weight over standard gravity: the force's own
inertial term is known then, and the torque carries the six inertia parameters.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from ftbridge.errors import EstimationError
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import MotionSignals, pose_stream
from ftbridge.estimator.inertial import INERTIA_PARAMETERS, InertiaFit, fit_inertia
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Standard gravity (m/s^2): the mass is the weight over it.
G0 = 9.80665
#: A sample is moving when its angular rate or acceleration exceeds these (rad/s, rad/s^2).
MIN_RATE = 0.05
MIN_ANGULAR_ACCELERATION = 0.2
#: Fewest F/T samples in the pose stream's span, and fewest moving grid times (2 s at the
#: motion's 10 ms grid) the fit takes.
MIN_MOVING_SAMPLES = 200
MIN_MOVING_GRID_POINTS = 200


def identify_inertia(
    dataset: Dataset,
    payload: PayloadParams,
    A_F_S: FloatArray | None = None,
    *,
    fit_payload_errors: bool = False,
) -> InertiaFit:
    """The inertia about the centre of gravity (sensor axes) from a session's moves.

    The gravity-compensated wrench of every F/T sample is averaged onto the motion's grid
    and smoothed with the kernel the angular acceleration estimate has undergone
    (:meth:`MotionSignals.acceleration_kernel`), so that both sides of the fit see the same
    smoothing; grid times whose kernel reaches a step without F/T rows, or the ends, are
    left out. The average weighs each row by the hat of half-width one step (linear
    interpolation's weights), as the estimate weighs the true acceleration: a second
    difference of poses sampled at the grid times is ``(x(t+h) - 2 x(t) + x(t-h)) / h^2 =
    integral x''(t+s) (h - |s|) / h^2 ds``. Without the kernel the fit's torque holds the
    acceleration at its full bandwidth and the regressor a smoothed one, which biased the
    inertia high (by 1.5 % on the paper program's moves, by 5 % on a robot that follows
    EGM setpoints with bang-bang accelerations, whose fast part the smoothing halves); with
    a plain mean of the rows within half a step instead of the hat, the bang-bang
    accelerations biased it low, by 0.0059-0.0065 kg*m^2 (2-3 %) on ``calibrate``'s
    excitation of the virtual cell, 0.0056 without any noise (0.0001 with the hat).

    Parameters
    ----------
    dataset : Dataset
        The session (its tracker stream, else its robot stream, gives the pose).
    payload : PayloadParams
        The static identification's result.
    A_F_S : ndarray, shape (4, 4), optional
        Flange -> sensor for a robot pose stream (see ``pose_stream``).
    fit_payload_errors : bool
        Fit the static identification's errors of the centre of gravity and the torque
        offsets beside the inertia (``gravity_force_N`` of
        :func:`~ftbridge.estimator.inertial.fit_inertia`): for swings whose angular
        acceleration follows their orientation (``calibrate``'s excitation).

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
    signals = MotionSignals(stream)
    R = signals.at(t).R
    residual = GravityCompensator(payload).compensate_batch(dataset.ft.wrench[inside], R)
    # F_G = R^T g: the gravity load at each sample, sensor axes
    F_G = np.einsum("nji,j->ni", R, payload.gravity_vector)
    grid = signals.grid
    smoothed, usable = _onto_grid(t, np.concatenate([residual, F_G], axis=1), grid, signals)
    motion = signals.at(grid)
    # the linear acceleration smoothed as the angular one is (its moment c x F_in is in
    # the torque, smoothed with the same kernel): the rotation's span on the positions
    a_P = savgol_filter(
        signals.position(grid),
        signals.acceleration_kernel().size + 2,
        3,
        deriv=2,
        delta=float(grid[1] - grid[0]),
        axis=0,
    )
    a_S = np.einsum("nji,nj->ni", motion.R, a_P)
    moving = usable & (
        (np.linalg.norm(motion.w, axis=1) > MIN_RATE)
        | (np.linalg.norm(motion.alpha, axis=1) > MIN_ANGULAR_ACCELERATION)
    )
    if np.count_nonzero(moving) < MIN_MOVING_GRID_POINTS:
        raise EstimationError(
            f"{np.count_nonzero(moving) * (grid[1] - grid[0]):.1f} s of F/T samples while the "
            f"sensor turns (need {MIN_MOVING_GRID_POINTS * (grid[1] - grid[0]):.1f} s): record "
            "moves between the static poses"
        )
    try:
        return fit_inertia(
            smoothed[moving, :6],
            payload.weight_N / G0,
            payload.cog_m,
            motion.w[moving],
            motion.alpha[moving],
            a_S[moving],
            gravity_force_N=smoothed[moving, 6:] if fit_payload_errors else None,
        )
    except ValueError as err:
        raise EstimationError(f"{err}: record moves about several axes") from err


def lost_fraction(t: FloatArray) -> float:
    """The share of a stream's samples missing between its first and last, from its times
    ``t`` (ascending): the span over the typical period (the median step) is how many it
    should hold. Bursts of loss leave the median step the period."""
    if t.size < 2:
        return 0.0
    period = float(np.median(np.diff(t)))
    if not period > 0.0:
        return 0.0
    expected = round(float(t[-1] - t[0]) / period) + 1
    return max(0.0, 1.0 - t.size / expected)


def _smoothed(x: FloatArray, g: FloatArray) -> FloatArray:
    """``x`` (N, ...) convolved with the kernel ``g`` along its first axis."""
    flat = x.reshape(x.shape[0], -1)
    out = np.stack([np.convolve(flat[:, k], g, mode="same") for k in range(flat.shape[1])], 1)
    return out.reshape(x.shape)


def _onto_grid(
    t: FloatArray, values: FloatArray, grid: FloatArray, signals: MotionSignals
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``values`` at times ``t`` averaged onto the grid with hat weights (see
    :func:`identify_inertia`) and smoothed with the acceleration kernel; and which grid
    times have every step of their kernel filled."""
    step = float(grid[1] - grid[0])
    # each row shares itself between the two grid times around it, by linear
    # interpolation's weights: the hat of half-width one step
    x = (t - grid[0]) / step
    low = np.floor(x).astype(np.int64)
    frac = x - low
    index = np.concatenate([low, low + 1])
    weight = np.concatenate([1.0 - frac, frac])
    rows = np.concatenate([values, values])
    keep = (index >= 0) & (index < grid.size)
    index, weight, rows = index[keep], weight[keep], rows[keep]
    counts = np.bincount(index, weight, minlength=grid.size)
    sums = np.stack(
        [
            np.bincount(index, weight * rows[:, k], minlength=grid.size)
            for k in range(rows.shape[1])
        ],
        axis=1,
    )
    # a grid time whose hat lacks rows weighs the rest unevenly (its mean is shifted): only
    # full hats are used, by the weight a full one holds (the median over the grid)
    full = float(np.median(counts[counts > 0])) if np.any(counts > 0) else 0.0
    filled = counts > 0.95 * full
    means = np.where(filled[:, None], sums / np.where(filled, counts, 1.0)[:, None], 0.0)
    g = signals.acceleration_kernel()
    smoothed = _smoothed(means, g)
    # a grid time is usable when its whole kernel lies on filled steps inside the grid
    empty = np.convolve((~filled).astype(np.float64), np.ones(g.size), mode="same")
    usable = empty < 0.5
    half = g.size // 2
    usable[:half] = False
    usable[grid.size - half :] = False
    return smoothed, usable


def inertial_effect(payload: PayloadParams, fit: InertiaFit) -> dict[str, object]:
    """The calibration's ``effects.inertial`` entry (docs/dataset.md) of a fit, with the
    one-sigma errors of its six parameters (``std_errors_kgm2``)."""
    return {
        "mass_kg": payload.weight_N / G0,
        "inertia_kgm2": fit.inertia_kgm2.tolist(),
        "std_errors_kgm2": dict(zip(INERTIA_PARAMETERS, fit.std_errors.tolist(), strict=True)),
    }
