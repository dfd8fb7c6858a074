"""The maths of the switchable effects and of the sensor's temperature (vectorised over time).

Each function takes the effect's parameters from :mod:`ftbridge.sim_devices.scenario` and
arrays of world times (s) or of sensor-frame quantities; whether an effect is switched on
is decided by the world, which calls these only for enabled effects.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.sim_devices.fields import Interval
from ftbridge.sim_devices.scenario import (
    BiasDrift,
    Cable,
    Contact,
    Creep,
    SignalFilter,
    TemperatureProfile,
)
from ftbridge.sim_devices.trajectory import smoothstep

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def gravity_direction(tilt_deg: ArrayLike) -> FloatArray:
    """Unit direction of gravity in a frame levelled with the error ``tilt_deg = (a, b)``.

    ``u = Rx(a) Ry(b) (0, 0, -1) = (-sin b, sin a cos b, -cos a cos b)``, the inverse of
    :func:`ftbridge.estimator.gravity.tilt_angles_deg`.

    Returns
    -------
    ndarray, shape (3,)
    """
    a, b = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    return np.array([-np.sin(b), np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b)])


def temperature_c(profile: TemperatureProfile, t: FloatArray) -> FloatArray:
    """``T(t) = end + (start - end) exp(-t / tau) + ripple sin(2 pi t / period)`` (deg C).

    Times before 0 are the temperature at 0 (the world starts at 0).
    """
    ts = np.maximum(t, 0.0)
    settle = profile.end_c + (profile.start_c - profile.end_c) * np.exp(-ts / profile.tau_s)
    return np.asarray(
        settle + profile.ripple_c * np.sin(2.0 * np.pi * ts / profile.ripple_period_s)
    )


def offset_drift(drift: BiasDrift, profile: TemperatureProfile, t: FloatArray) -> FloatArray:
    """Change of the zero offsets, ``per_K (T(t) - start_c) + per_s t``.

    Returns
    -------
    ndarray, shape (N, 6)
    """
    dT = temperature_c(profile, t) - profile.start_c
    return np.asarray(dT[:, None] * drift.per_K + np.maximum(t, 0.0)[:, None] * drift.per_s)


def in_intervals(intervals: tuple[Interval, ...], t: FloatArray) -> BoolArray:
    """Whether each time lies in one of the half-open intervals ``[start_s, end_s)``."""
    inside = np.zeros(t.shape, dtype=bool)
    for start, end in intervals:
        inside |= (t >= start) & (t < end)
    return inside


def contact_wrench(contact: Contact, t: FloatArray) -> FloatArray:
    """The external push: ``wrench`` times its envelope in ``[start_s, end_s)``.

    The envelope rises with a quintic smoothstep over ``ramp_s`` after ``start_s`` and falls
    over the ``ramp_s`` before ``end_s``; with ``ramp_s = 0`` it is a rectangle.

    Returns
    -------
    ndarray, shape (N, 6)
    """
    inside = (t >= contact.start_s) & (t < contact.end_s)
    if contact.ramp_s > 0.0:
        rise = smoothstep((t - contact.start_s) / contact.ramp_s)[0]
        fall = smoothstep((contact.end_s - t) / contact.ramp_s)[0]
        envelope = np.where(inside, np.minimum(rise, fall), 0.0)
    else:
        envelope = inside.astype(np.float64)
    return np.asarray(envelope[:, None] * contact.wrench)


def cable_wrench(cable: Cable, gravity_dir_S: FloatArray) -> FloatArray:
    """``w_cable = wrench (d_x^2 - d_y^2)``, ``d`` the unit gravity direction in the sensor.

    Parameters
    ----------
    gravity_dir_S : ndarray, shape (N, 3)

    Returns
    -------
    ndarray, shape (N, 6)
    """
    d = gravity_dir_S
    shape = d[:, 0] ** 2 - d[:, 1] ** 2
    return np.asarray(shape[:, None] * cable.wrench)


def creep_response(
    creep: Creep, step_s: float, load: FloatArray, settled: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """The creeping reading of a load sampled every ``step_s``, continuing a filter state.

    First-order viscoelastic settling, exact for a load held over each step::

        w_lp[k] = beta w_lp[k-1] + (1 - beta) w[k],     beta = exp(-step_s / tau_s)
        w_read[k] = w[k] - fraction (w[k] - w_lp[k])

    Parameters
    ----------
    load : ndarray, shape (N, 6)
        The load on the sensor at consecutive grid times.
    settled : ndarray, shape (6,), optional
        ``w_lp`` of the grid time before ``load[0]``; None starts settled (``w_lp = w[0]``).

    Returns
    -------
    reading : ndarray, shape (N, 6)
    settled : ndarray, shape (6,)
        ``w_lp`` at the last row, to continue with.
    """
    beta = float(np.exp(-step_s / creep.tau_s))
    lp = np.empty_like(load)
    state = load[0] if settled is None else settled
    # A loop: a closed form through beta^-k overflows for short tau, and scipy.signal's
    # lfilter would cost a second of import time.
    for k in range(load.shape[0]):
        state = beta * state + (1.0 - beta) * load[k]
        lp[k] = state
    return load - creep.fraction * (load - lp), lp[-1].copy()


def lowpass_response(
    signal_filter: SignalFilter, step_s: float, load: FloatArray, state: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """A first-order low pass of a load sampled every ``step_s``, continuing a state.

    ``tau dy/dt = x - y``, exact for ``x`` held over each step (the world's grid is fine
    against any ``tau`` a test uses)::

        y[k] = beta y[k-1] + (1 - beta) x[k],     beta = exp(-step_s / tau_s)

    ``state`` is ``y`` of the grid time before ``load[0]``; None starts settled.

    Returns
    -------
    reading : ndarray, shape (N, 6)
    state : ndarray, shape (6,)
    """
    beta = float(np.exp(-step_s / signal_filter.tau_s))
    out = np.empty_like(load)
    y = load[0] if state is None else state
    for k in range(load.shape[0]):  # a loop, as creep_response (no scipy import here)
        y = beta * y + (1.0 - beta) * load[k]
        out[k] = y
    return out, out[-1].copy()
