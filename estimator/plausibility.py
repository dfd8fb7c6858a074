"""What real hardware can produce: the plausible range of every effect of the library.

A fit outside its effect's range is not a finding: the parameters are the least-squares
answer of a model that does not fit, and the likelier cause is something else (usually a
neighbouring effect in the signal chain). :func:`judge` returns the reason and that
likelier cause; ``analyze`` then lists the effect under ``implausible`` instead of
``effects`` and leaves it out of the model.

The ranges and where they come from:

``creep``
    Strain-gauge load cells and F/T sensors creep by hundredths to tenths of a per cent of
    the load over half an hour: OIML R 60 (metrological regulation for load cells) bounds
    the 30-minute creep of accuracy-class load cells at the order of 0.1 % of the load, and
    manufacturers' datasheets of strain-gauge load cells quote 0.02-0.1 %/30 min. Range:
    ``fraction <= 1 %`` (generous: ten times the worst datasheet), ``1 s <= tau <= 3600 s``
    (creep is measured over minutes; a "creep" faster than a second is the signal chain's
    filter), and at most a third of the session (a slower decay from an unknown start
    state is a drift).
``sensor_gain``
    A calibrated six-axis sensor is accurate to 1-2 % of full scale (ATI Industrial
    Automation's F/T specifications give the measurement uncertainty at 95 % confidence as
    1-2 % of full scale per axis, cross-talk included in the calibration). Range: every
    entry of the force and of the torque block of ``C - I`` within 2 %.
``gravity_tilt``
    A tracker levelled with its circular bubble (8' per 2 mm, about 0.13 deg, for the
    tripod levels of surveying instruments) or with its electronic inclination sensor
    (arc seconds), a robot base on an industrial floor (flatness of a few mm over metres,
    well under 0.5 deg). Range: each angle within 0.5 deg.
``time_offset``
    The streams in use are time-stamped on the host when they arrive: the Net F/T's UDP
    stream and the robot's EGM stream arrive within milliseconds (EGM's cycle is 4 ms),
    the tracker's stream within a few tens of milliseconds; a logger that stamps at its own
    sample rate can be off by one sample period more. Range: ``|offset| <= 50 ms + the
    longest sample period of the two streams``.
``signal_filter``
    A first-order low pass in the sensor, its interface box or the driver: from the
    hardware's anti-alias filters (sub-millisecond) to a logger's exponential smoothing
    (seconds). Range: ``tau <= 5 s``, and positive.
``inertial``
    The mass is the payload's weight over g: the inertial fit must agree with the
    gravity fit within 20 % (the smoothed pose derivatives make it a little high, see
    ``test_analyze``); each principal moment at most ``m (0.5 m)^2`` and at least zero,
    and none above the sum of the other two (a rigid body's triangle inequalities,
    :func:`ftbridge.estimator.inertial.plausibility`).
``bias_drift``
    No datasheet bound is used: a warming sensor's zero drifts by per cents of its range.
    Range: at most 0.05 N/s and 0.005 N*m/s (3 N and 0.3 N*m a minute), or 0.5 N/K and
    0.05 N*m/K.
``bias_drift`` of a static hold (hours, :func:`judge_hold_drift`)
    An engineering bound, not a datasheet figure (no manufacturer's thermal or time drift
    figure of a six-axis sensor was found to cite): a warmed-up strain-gauge bridge's zero
    moves by hundredths to tenths of a per cent of full scale per hour, and six-axis
    sensors of a robot's wrist have full scales of 100-2500 N and 5-250 N*m; ten times
    0.1 % of 500 N / 25 N*m an hour is 5 N/h and 0.25 N*m/h. Per kelvin the short
    session's bound above (0.5 N/K, 0.05 N*m/K) holds. A faster "drift" in a hold is a
    load: a cable settling, a contact, the pose not held.
``cable``
    A cable or hose pulls with a few newtons and a stiffness of up to a few hundred N/m;
    its attachment point lies on the tool. Range: ``|pull| <= 50 N``,
    ``|K| <= 2000 N/m``, ``|r| <= 0.5 m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ftbridge.estimator.effects_model import EffectModel
from ftbridge.estimator.inertial import plausibility as inertia_plausibility

#: Standard gravity (m/s^2).
G0 = 9.80665

CREEP_MAX_FRACTION = 0.01
CREEP_TAU_RANGE_S = (1.0, 3600.0)
#: A creep is told from a drift only if it settles within the session.
CREEP_MAX_TAU_OF_SESSION = 1.0 / 3.0
GAIN_MAX_ERROR = 0.02
TILT_MAX_DEG = 0.5
TIME_OFFSET_MAX_S = 0.05
FILTER_MAX_TAU_S = 5.0
INERTIAL_MASS_TOLERANCE = 0.2
INERTIAL_MAX_RADIUS_M = 0.5
DRIFT_MAX_PER_S = (0.05, 0.005)
DRIFT_MAX_PER_K = (0.5, 0.05)
DRIFT_MAX_PER_H = (5.0, 0.25)
CABLE_MAX_PULL_N = 50.0
CABLE_MAX_STIFFNESS_N_PER_M = 2000.0
CABLE_MAX_ATTACH_M = 0.5


@dataclass(frozen=True)
class Context:
    """What a range depends on besides the parameters.

    Attributes
    ----------
    sample_period_s : float
        The longest sample period of the F/T and the pose stream.
    duration_s : float
        The fit session's length: a decay much slower than it is a drift.
    """

    sample_period_s: float
    duration_s: float = math.inf


@dataclass(frozen=True)
class Verdict:
    """Why a fit is implausible, and what is likelier."""

    why: str
    likelier: str


def judge(name: str, model: EffectModel, context: Context) -> Verdict | None:
    """Whether effect ``name`` of ``model`` lies in the range real hardware produces.

    Returns
    -------
    Verdict or None
        None when plausible.
    """
    if name == "creep":
        f = float(model.block("creep", "fraction")[0])
        tau = model.tau_s("creep")
        lo, hi = CREEP_TAU_RANGE_S
        if tau < lo:
            return Verdict(
                f"creep with tau {tau:.2f} s: strain-gauge creep settles over minutes "
                f"(OIML R 60 measures it over 30 min), not under {lo:.0f} s",
                "signal_filter: a low-pass filter in the signal chain",
            )
        if abs(f) > CREEP_MAX_FRACTION or f < 0.0:
            return Verdict(
                f"creep of {100 * f:.2f} % of every load change: strain-gauge sensors creep "
                f"by a fraction of a per cent (at most {100 * CREEP_MAX_FRACTION:.0f} % here)",
                "signal_filter or an unmodelled slow load (a cable settling, temperature)",
            )
        if tau > hi:
            return Verdict(
                f"creep with tau {tau:.0f} s, longer than an hour",
                "bias_drift: a slow zero drift",
            )
        if tau > CREEP_MAX_TAU_OF_SESSION * context.duration_s:
            return Verdict(
                f"creep with tau {tau:.0f} s in a session of {context.duration_s:.0f} s: a "
                "decay that slow, from an unknown start, cannot be told from a drift",
                "bias_drift: a slow zero drift",
            )
        return None
    if name == "sensor_gain":
        # The force and the torque block are dimensionless; the coupling blocks (m, 1/m)
        # are what the calibration's cross-talk terms are, not bounded here.
        dC = model.gain_matrix() - np.eye(6)
        error = float(max(np.max(np.abs(dC[:3, :3])), np.max(np.abs(dC[3:, 3:]))))
        if error > GAIN_MAX_ERROR:
            return Verdict(
                f"a calibration error of {100 * error:.1f} %: calibrated F/T sensors are "
                f"accurate to 1-2 % of full scale (at most {100 * GAIN_MAX_ERROR:.0f} % here)",
                "a wrong payload or pose frame, or a load the library does not model "
                "(a cable), that the gain's freedom absorbs",
            )
        return None
    if name == "gravity_tilt":
        tilt = np.asarray(model.effect_params("gravity_tilt")["deg"], dtype=np.float64)
        if float(np.max(np.abs(tilt))) > TILT_MAX_DEG:
            return Verdict(
                f"gravity tilted by {tilt[0]:+.2f} / {tilt[1]:+.2f} deg: a levelled tracker "
                f"or robot base is within {TILT_MAX_DEG} deg",
                "cable: a position- or orientation-dependent pull on the tool, or a wrong "
                "gravity_in_tracker in meta.toml",
            )
        return None
    if name == "time_offset":
        limit = TIME_OFFSET_MAX_S + context.sample_period_s
        offset = model.offset_s
        if abs(offset) > limit:
            return Verdict(
                f"a time offset of {1e3 * offset:+.0f} ms: the streams in use arrive within "
                f"{1e3 * limit:.0f} ms of each other (network, logger, one sample period)",
                "signal_filter: a low-pass filter delays slow motion by about its tau",
            )
        return None
    if name == "signal_filter":
        tau = model.tau_s("signal_filter")
        if tau > FILTER_MAX_TAU_S:
            return Verdict(
                f"a low-pass filter with tau {tau:.1f} s (a cut-off under "
                f"{1.0 / (2.0 * math.pi * FILTER_MAX_TAU_S):.2f} Hz)",
                "creep or bias_drift: a slow change of the reading",
            )
        return None
    if name == "inertial":
        return _inertial(model)
    if name == "bias_drift":
        rate = np.abs(model.block("bias_drift", "rate"))
        per_k = model.structure.drift_per == "K"
        f_max, m_max = DRIFT_MAX_PER_K if per_k else DRIFT_MAX_PER_S
        unit = "K" if per_k else "s"
        if float(rate[:3].max()) > f_max or float(rate[3:].max()) > m_max:
            return Verdict(
                f"a zero drift of {float(rate[:3].max()):.3g} N / {float(rate[3:].max()):.3g} "
                f"N*m per {unit}, beyond {f_max} N / {m_max} N*m per {unit}",
                "a slow load the library does not model, or a contact during the session",
            )
        return None
    if name == "cable":
        pull = float(np.linalg.norm(model.block("cable", "pull_N")))
        stiffness = float(np.max(np.abs(model.block("cable", "stiffness"))))
        attach = float(np.linalg.norm(model.block("cable", "attach_m")))
        if (
            pull > CABLE_MAX_PULL_N
            or stiffness > CABLE_MAX_STIFFNESS_N_PER_M
            or attach > CABLE_MAX_ATTACH_M
        ):
            return Verdict(
                f"a cable pulling {pull:.1f} N with stiffness up to {stiffness:.0f} N/m, "
                f"attached {attach:.2f} m from the sensor",
                "a contact or a fixture touching the tool",
            )
        return None
    raise ValueError(f"unknown effect {name!r}")


def judge_hold_drift(term: str, rates: ArrayLike) -> tuple[str, str] | None:
    """Whether a static hold's drift rates lie in what a strain-gauge sensor produces.

    Parameters
    ----------
    term : {"time", "temperature"}
        Rates per hour or per kelvin.
    rates : ndarray, shape (6,)
        Force channels in N, torque channels in N*m, per hour or per kelvin.

    Returns
    -------
    (why, likelier) or None
        None when plausible.
    """
    f_max, m_max = DRIFT_MAX_PER_H if term == "time" else DRIFT_MAX_PER_K
    unit = "h" if term == "time" else "K"
    rate = np.abs(np.asarray(rates, dtype=np.float64))
    f, m = float(rate[:3].max()), float(rate[3:].max())
    if f > f_max or m > m_max:
        return (
            f"a zero drift of {f:.3g} N / {m:.3g} N*m per {unit}, beyond the "
            f"{f_max} N / {m_max} N*m per {unit} a strain-gauge sensor drifts",
            "a load that changed during the hold (a cable settling, a contact, the pose not held)",
        )
    return None


def _inertial(model: EffectModel) -> Verdict | None:
    mass = float(model.block("inertial", "mass_kg")[0])
    expected = float(model.block("base", "weight_N")[0]) / G0
    if abs(mass - expected) > INERTIAL_MASS_TOLERANCE * expected:
        return Verdict(
            f"an inertial mass of {mass:.2f} kg against the {expected:.2f} kg the payload's "
            "weight gives",
            "time_offset or signal_filter: a lag between pose and force that correlates "
            "with the motion",
        )
    J = np.asarray(model.effect_params("inertial")["inertia_kgm2"], dtype=np.float64)
    moments = np.linalg.eigvalsh(J)
    limit = expected * INERTIAL_MAX_RADIUS_M**2
    tolerance = 0.05 * limit
    if moments.min() < -tolerance or moments.max() > limit:
        return Verdict(
            f"principal moments of inertia {np.round(moments, 3).tolist()} kg*m^2: a payload "
            f"of {expected:.2f} kg within {INERTIAL_MAX_RADIUS_M} m has them in "
            f"[0, {limit:.2f}]",
            "time_offset or signal_filter: a lag that correlates with the motion",
        )
    why = inertia_plausibility(J, tolerance)
    if why is not None:
        return Verdict(
            f"an inertia tensor no rigid body has: {why}",
            "time_offset or signal_filter: a lag that correlates with the motion",
        )
    return None
