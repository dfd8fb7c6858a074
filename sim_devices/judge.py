"""Judge every published compensated wrench against the virtual cell's truth.

The virtual cell knows, for each F/T record it sends, when the sensor sampled it and what
loaded the sensor then (:meth:`~ftbridge.sim_devices.world.World.load_truth`). A perfect
gravity compensation leaves the load that is not the payload's weight::

    expected(t) = inertial(t) + external(t)     (external(t) alone when the daemon
                                                 removes the inertial wrench online)

A published compensated sample ``c`` (joined to its record by ``sensor_seq``, the Net F/T
``ft_sequence``: ``t = power_up + ft_sequence / 7000 Hz``) is *within its error* when::

    |c_F - expected_F(t)|  <=  noise_N  + lag_N(t)  + m g w(t) (pose_age + clock_tolerance)
    |c_T - expected_T(t)|  <=  noise_Nm + lag_Nm(t) + m g |x| w(t) (pose_age + clock_tolerance)

- ``noise_N``: what the filtered sensor noise and the quantisation may leave;
- ``lag_N(t)``: the compensated output is Kalman-filtered, so it may still hold what the
  expected load was over the filter's memory: the largest ``|expected_F|`` in the
  ``lag_window_s`` before ``t`` (the inertial load, unless the calibration has the
  payload's inertia and the daemon removes it online);
- the last term: a pose ``pose_age`` away from a measurement, or timed ``clock_tolerance``
  off, turns the gravity vector (``|m g|``) by at most ``w (age + tolerance)`` rad at the
  angular speed ``w``; its moment about the sensor, ``x x F_G`` with ``x`` the centre of
  gravity, by at most ``|x|`` times that.

The torque is judged as the force is, about the sensor origin; a sample outside either
bound is outside its error.

A sample that carries a flag saying it may be wrong (:data:`WARNING_FLAGS`) is *flagged*
and not held to the bound; ``pose_stale`` ones are *held* (the pipeline holds its last
estimate). The invariant of the stress harness (README: Faults) is that no unflagged sample
lies outside its error. Records the daemon never published count as *dropped*.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.wire.messages import Flag, WrenchSample
from ftbridge.drivers.netft_codec import SEQUENCE_MODULUS
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]

#: Flags that say a sample may be outside its usual error (the others -- extrapolated,
#: input_gap -- describe a sample whose error the budget covers).
WARNING_FLAGS = frozenset(
    {
        Flag.POSE_STALE,
        Flag.TIME_UNCERTAIN,
        Flag.MOTION_SETTLING,
        Flag.FILTER_SETTLING,
        Flag.UNCALIBRATED,
        Flag.SENSOR_FAULT,
        Flag.SENSOR_SATURATED,
    }
)


@dataclass(frozen=True)
class ErrorBudget:
    """The error a compensated sample may have without a flag (see the module docstring).

    Parameters
    ----------
    noise_N, noise_Nm : float
        Filtered sensor noise, quantisation and calibration rounding, force and torque.
    lag_window_s : float
        How far back the filter may still hold the expected load.
    clock_tolerance_s : float
        How far a settled clock model may time a pose off.
    window_s, window_limit_N, window_limit_Nm : float
        The coarse check beside the per-sample one: windows of ``window_s`` in which an
        unflagged sample lies more than ``window_limit_N`` (force) or ``window_limit_Nm``
        (torque) from the truth; ten times the noise each.
    """

    noise_N: float = 0.3
    noise_Nm: float = 0.03
    lag_window_s: float = 1.0
    clock_tolerance_s: float = 0.002
    window_s: float = 0.05
    window_limit_N: float = 3.0
    window_limit_Nm: float = 0.3


@dataclass(frozen=True)
class Verdict:
    """How the published samples of one run compare with the truth.

    Attributes
    ----------
    expected : int
        Records the sensor produced at the published rate between the first and the last
        published sample.
    unflagged, flagged, held, dropped : int
        Published without a warning flag; with one (``held`` included); held at the last
        estimate (``pose_stale``); never published.
    outside : int
        Unflagged samples outside their error: the invariant says 0.
    bad_windows : int
        Windows of ``ErrorBudget.window_s`` holding an unflagged sample more than
        ``window_limit_N`` or ``window_limit_Nm`` from the truth.
    worst_excess_N : float
        Largest ``|error| - budget`` over the unflagged samples (negative: all within).
    worst_error_N : float
        Largest ``|error|`` over the unflagged samples.
    worst_excess_Nm, worst_error_Nm : float
        The same for the torque (N*m).
    flagged_by : dict of str to int
        Samples carrying each warning flag (a sample with two counts under both): why the
        flagged ones were flagged.
    """

    expected: int
    unflagged: int
    flagged: int
    held: int
    dropped: int
    outside: int
    bad_windows: int
    worst_excess_N: float
    worst_error_N: float
    worst_excess_Nm: float = -np.inf
    worst_error_Nm: float = 0.0
    flagged_by: dict[str, int] = field(default_factory=dict)

    def shares(self) -> dict[str, float]:
        """Unflagged, flagged, held and dropped as fractions of the expected records."""
        n = max(self.expected, 1)
        return {
            "unflagged": self.unflagged / n,
            "flagged": self.flagged / n,
            "held": self.held / n,
            "dropped": self.dropped / n,
        }

    def describe(self) -> str:
        """One line: the counts, the shares and the worst case."""
        shares = ", ".join(f"{k} {v:.1%}" for k, v in self.shares().items())
        reasons = ", ".join(f"{name} {n}" for name, n in sorted(self.flagged_by.items()))
        return (
            f"{self.expected} records: {shares}"
            + (f" (flagged by {reasons})" if reasons else "")
            + f"; {self.outside} unflagged outside their error "
            f"(worst error {self.worst_error_N:.3f} N / {self.worst_error_Nm:.4f} N*m, worst "
            f"excess {self.worst_excess_N:+.3f} N / {self.worst_excess_Nm:+.4f} N*m), "
            f"{self.bad_windows} windows with an unflagged sample off by more than the limit"
        )


def judge(
    world: World,
    power_up_s: float,
    samples: Sequence[WrenchSample],
    *,
    internal_rate_hz: float = 7000.0,
    budget: ErrorBudget | None = None,
    inertia_removed: bool = False,
) -> Verdict:
    """Compare compensated samples with the world's truth at their records' sample times.

    Parameters
    ----------
    world : World
        The virtual cell the sim serves (the same scenario, seed and clock origin).
    power_up_s : float
        Host monotonic time of the Net F/T's ``ft_sequence`` 0 (``ftbridge sim`` prints it).
    samples : sequence of WrenchSample
        The compensated samples a subscriber received, in any order.
    internal_rate_hz : float
        Rate at which ``ft_sequence`` advances.
    budget : ErrorBudget, optional
    inertia_removed : bool
        The calibration had the payload's inertia and the daemon removed its inertial
        wrench online: the expected wrench is then the external one alone.

    Returns
    -------
    Verdict
    """
    b = ErrorBudget() if budget is None else budget
    if not samples:
        return Verdict(0, 0, 0, 0, 0, 0, 0, -np.inf, 0.0)
    ordered = sorted(samples, key=lambda s: s.seq)
    unwrapped = _unwrapped_sequence(ordered)
    t_world = power_up_s + unwrapped / internal_rate_hz - world.start_s
    truth = world.load_truth(t_world)
    expected = truth.external if inertia_removed else truth.inertial + truth.external
    measured = np.array([[*s.force, *s.torque] for s in ordered], dtype=np.float64)
    error_F = np.linalg.norm(measured[:, :3] - expected[:, :3], axis=1)
    error_T = np.linalg.norm(measured[:, 3:] - expected[:, 3:], axis=1)
    flags = [s.flags for s in ordered]
    warned = np.array([not WARNING_FLAGS.isdisjoint(f) for f in flags])
    held = np.array([Flag.POSE_STALE in f for f in flags])
    age_s = np.array([(s.pose_age_ns or 0) * 1e-9 for s in ordered])

    # lag(t) = max |expected| over [t - lag_window, t]
    lag_F = _trailing_max(t_world, np.linalg.norm(expected[:, :3], axis=1), b.lag_window_s)
    lag_T = _trailing_max(t_world, np.linalg.norm(expected[:, 3:], axis=1), b.lag_window_s)
    payload = world.truth.payload
    turned_rad = truth.angular_speed_rad_s * (age_s + b.clock_tolerance_s)
    excess_F = error_F - (b.noise_N + lag_F + payload.weight_N * turned_rad)
    lever_m = float(np.linalg.norm(payload.cog_m))
    excess_T = error_T - (b.noise_Nm + lag_T + payload.weight_N * lever_m * turned_rad)
    plain = ~warned
    windows = np.floor(t_world / b.window_s).astype(np.int64)
    bad = plain & ((error_F > b.window_limit_N) | (error_T > b.window_limit_Nm))
    steps = np.diff(unwrapped)
    stride = int(np.min(steps[steps > 0])) if np.any(steps > 0) else 1
    expected_count = int((unwrapped[-1] - unwrapped[0]) // stride) + 1
    any_plain = bool(np.any(plain))
    flagged_by = Counter(
        Flag(flag).name.lower() for f in flags for flag in WARNING_FLAGS.intersection(f)
    )
    return Verdict(
        expected=expected_count,
        unflagged=int(np.sum(plain)),
        flagged=int(np.sum(warned)),
        held=int(np.sum(held)),
        dropped=max(0, expected_count - len(ordered)),
        outside=int(np.sum(plain & ((excess_F > 0.0) | (excess_T > 0.0)))),
        bad_windows=len(np.unique(windows[bad])),
        worst_excess_N=float(np.max(excess_F[plain])) if any_plain else -np.inf,
        worst_error_N=float(np.max(error_F[plain])) if any_plain else 0.0,
        worst_excess_Nm=float(np.max(excess_T[plain])) if any_plain else -np.inf,
        worst_error_Nm=float(np.max(error_T[plain])) if any_plain else 0.0,
        flagged_by=dict(sorted(flagged_by.items())),
    )


@dataclass(frozen=True)
class WindowMeans:
    """The compensated error averaged over fixed windows of the unflagged samples.

    Attributes
    ----------
    window_s : float
        Window length (s); windows are aligned to the world's clock.
    windows : int
        Windows holding at least one unflagged sample.
    max_force_N, max_torque_Nm : float
        Largest ``|mean(c - expected)|`` of a window, force and torque.
    over_force, over_torque : int
        Windows whose mean error exceeds the limits asked for.
    """

    window_s: float
    windows: int
    max_force_N: float
    max_torque_Nm: float
    over_force: int
    over_torque: int


def window_means(
    world: World,
    power_up_s: float,
    samples: Sequence[WrenchSample],
    *,
    limits: tuple[float, float],
    window_s: float = 0.05,
    internal_rate_hz: float = 7000.0,
    inertia_removed: bool = False,
) -> WindowMeans:
    """The error of the unflagged compensated samples against the truth, in window means.

    In window ``k`` (``floor(t / window_s) = k``) of the unflagged samples::

        e_k = |(1/n_k) sum_i (c_i - expected(t_i))|      (force and torque separately)

    with ``expected`` as in :func:`judge`, the torque about the sensor origin likewise.
    What a consumer averaging over ``window_s`` sees; the sensor's noise averages down in it
    as ``sigma / sqrt(samples in the filter's memory)``, a bias does not.

    Parameters
    ----------
    world, power_up_s, samples, internal_rate_hz, inertia_removed
        As for :func:`judge`.
    limits : tuple of float
        Force (N) and torque (N*m) limits a window's mean error is counted against.
    window_s : float
        Window length (s).

    Returns
    -------
    WindowMeans
    """
    plain = [s for s in samples if WARNING_FLAGS.isdisjoint(s.flags)]
    if not plain:
        return WindowMeans(window_s, 0, 0.0, 0.0, 0, 0)
    ordered = sorted(plain, key=lambda s: s.seq)
    t_world = power_up_s + _unwrapped_sequence(ordered) / internal_rate_hz - world.start_s
    truth = world.load_truth(t_world)
    expected = truth.external if inertia_removed else truth.inertial + truth.external
    measured = np.array([[*s.force, *s.torque] for s in ordered], dtype=np.float64)
    error = measured - expected
    _, index = np.unique(np.floor(t_world / window_s).astype(np.int64), return_inverse=True)
    counts = np.bincount(index)
    sums = np.stack([np.bincount(index, error[:, k]) for k in range(6)], axis=1)
    means = sums / counts[:, None]
    force = np.linalg.norm(means[:, :3], axis=1)
    torque = np.linalg.norm(means[:, 3:], axis=1)
    return WindowMeans(
        window_s=window_s,
        windows=int(counts.size),
        max_force_N=float(force.max()),
        max_torque_Nm=float(torque.max()),
        over_force=int(np.count_nonzero(force > limits[0])),
        over_torque=int(np.count_nonzero(torque > limits[1])),
    )


def _unwrapped_sequence(ordered: Sequence[WrenchSample]) -> NDArray[np.int64]:
    """``ft_sequence`` unwrapped along the published order (steps are positive and small)."""
    sequences = np.array([s.sensor_seq for s in ordered], dtype=np.int64)
    steps = np.concatenate([[0], np.cumsum(np.diff(sequences) % SEQUENCE_MODULUS)])
    return np.asarray(sequences[0] + steps, dtype=np.int64)


def _trailing_max(t: FloatArray, values: FloatArray, window_s: float) -> FloatArray:
    """``max(values[j] for t[i] - window_s <= t[j] <= t[i])`` for every ``i`` (``t`` sorted)."""
    order = np.argsort(t, kind="stable")
    ts, vs = t[order], values[order]
    start = np.searchsorted(ts, ts - window_s, side="left")
    out = np.empty_like(vs)
    # A monotonic deque over the sorted samples: O(N).
    queue: list[int] = []
    head = 0
    for i in range(len(ts)):
        while len(queue) > head and vs[queue[-1]] <= vs[i]:
            queue.pop()
        queue.append(i)
        while queue[head] < start[i]:
            head += 1
        out[i] = vs[queue[head]]
    result = np.empty_like(out)
    result[order] = out
    return result
