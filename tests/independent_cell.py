"""A second, simpler simulator of a F/T cell, written from the equations alone.

It shares no code with :mod:`ftbridge.sim_devices` (nor with the effect library it tests):
only the dataset container of :mod:`ftbridge.estimator.dataset` to hand the result over.
Held-out sessions from it check that ``analyze`` finds the physics, not the project's own
simulator. Frames: P is the pose frame (tracker or robot base, gravity along -Z), S the
sensor; the pose stream gives the sensor frame directly.

The physics, on a fine time grid of ``dt``::

    R(t)  = Rz(az sin(2 pi fz t)) Ry(ay sin(2 pi fy t + 1)) Rx(ax sin(2 pi fx t))
    p(t)  = p0 + A sin(2 pi f t)                       (per axis)
    w_S   = vee(R^T dR/dt),  alpha_S = d w_S / dt,  a_S = R^T d2p/dt2   (finite differences)
    F     = m R^T g - m (a_S + alpha x c + w x (w x c))
    M     = c x F - J alpha - w x (J w)
    cable : F_P = K (anchor - (p + R r)),  F_S = R^T F_P,  M_S = r x F_S
    load  = (F, M) + cable + push (sensor frame)
    creep : tau_c dlp/dt = load - lp,  crept = load - f (load - lp),  lp(0) = settled load
            of the pose held before the session (``prior_rpy_deg``)
    gain  : C crept,   C = diag(1 + g)
    noise : + white sensor noise
    filter: tau_f dy/dt = x - y,  y(0) = x(0)
    read  = y + offsets + noise of the read-out

and each sampled at its stream's rate (F/T rows and poses are samples of the fine grid,
poses stamped ``time_offset_s`` late).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable

FloatArray = NDArray[np.float64]
GRAVITY = 9.80665


def _rx(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(-1, 3, 3)


def _ry(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(-1, 3, 3)


def _rz(a: FloatArray) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(-1, 3, 3)


def rotation(rpy_rad: FloatArray) -> FloatArray:
    """``Rz(c) Ry(b) Rx(a)`` of rows ``(a, b, c)``, shape (N, 3, 3)."""
    return _rz(rpy_rad[:, 2]) @ _ry(rpy_rad[:, 1]) @ _rx(rpy_rad[:, 0])


def quaternion_wxyz(R: FloatArray) -> FloatArray:
    """Unit quaternions (scalar first) of rotation matrices."""
    q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
    return np.asarray(q[:, [3, 0, 1, 2]], dtype=np.float64)


@dataclass(frozen=True)
class Motion:
    """Amplitudes (deg, m) and frequencies (Hz) of the program."""

    rpy_amp_deg: tuple[float, float, float] = (100.0, 40.0, 60.0)
    rpy_hz: tuple[float, float, float] = (0.031, 0.047, 0.019)
    xyz_amp_m: tuple[float, float, float] = (0.02, 0.02, 0.01)
    xyz_hz: tuple[float, float, float] = (0.023, 0.037, 0.029)
    p0_m: tuple[float, float, float] = (1.2, 0.3, 0.8)
    phase_s: float = 0.0


@dataclass(frozen=True)
class Physics:
    """The cell: payload, sensor chain, and the loads beside the payload."""

    weight_N: float = 12.0
    cog_m: tuple[float, float, float] = (0.004, -0.006, 0.05)
    inertia_kgm2: tuple[float, float, float] = (0.004, 0.004, 0.002)
    offsets: tuple[float, ...] = (1.5, -0.8, 2.0, 0.05, 0.03, -0.02)
    noise: tuple[float, ...] = (0.05, 0.05, 0.05, 0.003, 0.003, 0.003)
    gain: tuple[float, ...] = (0.0,) * 6
    creep_fraction: float = 0.0
    creep_tau_s: float = 10.0
    prior_rpy_deg: tuple[float, float, float] | None = None
    filter_tau_s: float = 0.0
    cable_K_N_per_m: tuple[tuple[float, float, float], ...] | None = None
    cable_anchor_m: tuple[float, float, float] = (1.2, 0.3, 1.6)
    cable_attach_m: tuple[float, float, float] = (0.0, 0.03, 0.08)
    push: tuple[float, float, tuple[float, ...]] | None = None
    periodic: tuple[float, tuple[float, ...]] | None = None
    time_offset_s: float = 0.0


@dataclass(frozen=True)
class Session:
    """A generated session and its truth."""

    dataset: Dataset
    ft_t: FloatArray
    push: FloatArray = field(repr=False)
    noise_floor_N: float = 0.0


def _vee(S: FloatArray) -> FloatArray:
    return np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)


def _first_order(x: FloatArray, tau: float, dt: float, y0: FloatArray) -> FloatArray:
    """Exact discretisation of ``tau dy/dt = x - y`` for ``x`` held over each step."""
    beta = np.exp(-dt / tau)
    y = np.empty_like(x)
    state = y0.astype(np.float64).copy()
    # a loop over the grid, vectorised over channels: this simulator is meant to be plain
    for k in range(x.shape[0]):
        state = beta * state + (1.0 - beta) * x[k]
        y[k] = state
    return y


def simulate(
    physics: Physics,
    motion: Motion,
    duration_s: float,
    *,
    ft_hz: float,
    pose_hz: float,
    pose_source: str = "tracker",
    seed: int = 0,
    dt: float = 0.005,
) -> Session:
    """One session of ``duration_s`` sampled at ``ft_hz`` and ``pose_hz``."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s + 1e-9, dt)
    ts = t + motion.phase_s
    amp = np.radians(motion.rpy_amp_deg)
    hz = np.asarray(motion.rpy_hz)
    rpy = np.stack(
        [
            amp[0] * np.sin(2 * np.pi * hz[0] * ts),
            amp[1] * np.sin(2 * np.pi * hz[1] * ts + 1.0),
            amp[2] * np.sin(2 * np.pi * hz[2] * ts),
        ],
        axis=1,
    )
    R = rotation(rpy)
    p = np.asarray(motion.p0_m) + np.asarray(motion.xyz_amp_m) * np.sin(
        2 * np.pi * np.asarray(motion.xyz_hz) * ts[:, None]
    )
    Rt = np.swapaxes(R, 1, 2)
    W = Rt @ np.gradient(R, dt, axis=0)
    w = _vee(0.5 * (W - np.swapaxes(W, 1, 2)))
    alpha = np.gradient(w, dt, axis=0)
    a = np.einsum("nji,nj->ni", R, np.gradient(np.gradient(p, dt, axis=0), dt, axis=0))
    m = physics.weight_N / GRAVITY
    c = np.asarray(physics.cog_m)
    J = np.diag(physics.inertia_kgm2)
    g_P = np.array([0.0, 0.0, -GRAVITY])

    def payload(R_: FloatArray, w_: FloatArray, al: FloatArray, a_: FloatArray) -> FloatArray:
        F = m * np.einsum("nji,j->ni", R_, g_P) - m * (
            a_ + np.cross(al, c) + np.cross(w_, np.cross(w_, c))
        )
        M = np.cross(c, F) - al @ J.T - np.cross(w_, w_ @ J.T)
        return np.concatenate([F, M], axis=1)

    load = payload(R, w, alpha, a)
    if physics.cable_K_N_per_m is not None:
        K = np.asarray(physics.cable_K_N_per_m)
        r = np.asarray(physics.cable_attach_m)
        attach = p + np.einsum("nij,j->ni", R, r)
        F_P = (np.asarray(physics.cable_anchor_m) - attach) @ K.T
        F_S = np.einsum("nji,nj->ni", R, F_P)
        load += np.concatenate([F_S, np.cross(r, F_S)], axis=1)
    push = np.zeros_like(load)
    if physics.push is not None:
        start, end, wrench = physics.push
        inside = (t >= start) & (t < end)
        push[inside] = np.asarray(wrench)
        load = load + push
    if physics.periodic is not None:
        f, wrench = physics.periodic
        load = load + np.sin(2 * np.pi * f * t)[:, None] * np.asarray(wrench)
    reading = load
    if physics.creep_fraction > 0.0:
        if physics.prior_rpy_deg is None:
            lp0 = load[0]
        else:
            R0 = rotation(np.radians(np.asarray([physics.prior_rpy_deg])))
            z = np.zeros((1, 3))
            lp0 = payload(R0, z, z, z)[0]
        lp = _first_order(load, physics.creep_tau_s, dt, lp0)
        reading = load - physics.creep_fraction * (load - lp)
    reading = reading * (1.0 + np.asarray(physics.gain))
    noise = np.asarray(physics.noise)
    reading = reading + rng.standard_normal(reading.shape) * noise * np.sqrt(ft_hz * dt)
    if physics.filter_tau_s > 0.0:
        reading = _first_order(reading, physics.filter_tau_s, dt, reading[0])
    reading = reading + np.asarray(physics.offsets)

    ft_index = np.arange(0, t.size, max(1, round(1.0 / (ft_hz * dt))))
    pose_index = np.arange(0, t.size, max(1, round(1.0 / (pose_hz * dt))))
    ft_t = t[ft_index]
    wrench = reading[ft_index] + rng.standard_normal((ft_index.size, 6)) * 0.2 * noise
    ft = ForceTorqueTable(ft_t, wrench)
    # A pose taken at t is stamped t + offset (late).
    poses = PoseTable(
        t[pose_index] + physics.time_offset_s, p[pose_index], quaternion_wxyz(R[pose_index])
    )
    if pose_source == "tracker":
        dataset = Dataset(ft, tracker=poses)
    else:
        dataset = Dataset(ft, robot=poses, meta=Meta(flange_to_sensor=np.eye(4)))
    # Window means of the white sensor noise: 50 ms of ft_hz rows, or one row.
    per_window = max(1.0, 0.05 * ft_hz)
    floor = float(np.sqrt(np.sum(np.square(noise[:3]) / per_window)))
    return Session(dataset, ft_t, push[ft_index], floor)


def static_poses(physics: Physics, n: int, *, seed: int = 0) -> Dataset:
    """A static-pose table: ``n`` random orientations held still, one averaged row each,
    ``t`` the recording order (0, 1, 2, ...)."""
    rng = np.random.default_rng(seed)
    rpy = np.column_stack(
        [
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-0.45 * np.pi, 0.45 * np.pi, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    R = rotation(rpy)
    m = physics.weight_N / GRAVITY
    c = np.asarray(physics.cog_m)
    F = m * np.einsum("nji,j->ni", R, np.array([0.0, 0.0, -GRAVITY]))
    load = np.concatenate([F, np.cross(c, F)], axis=1)
    reading = load * (1.0 + np.asarray(physics.gain)) + np.asarray(physics.offsets)
    # an averaged row: the noise of one row over a hundred samples
    reading += rng.standard_normal(reading.shape) * np.asarray(physics.noise) * 0.1
    t = np.arange(n, dtype=np.float64)
    poses = PoseTable(t, np.tile([1.0, 0.2, 0.7], (n, 1)), quaternion_wxyz(R))
    return Dataset(ForceTorqueTable(t, reading), tracker=poses)


@dataclass(frozen=True)
class Hold:
    """A static hold: one pose for hours, the zero drifting with time and temperature.

    ``temp(t) = T0 + warm (1 - exp(-t / warm_tau_s)) + cycle sin(2 pi t / cycle_s)``
    ``read(t) = offsets + gravity load + time_rate t/3600 + temp_rate (temp - temp(0))
    + step [t >= step_s] + wander + white``, the wander a first-order Gauss-Markov process
    (``tau_w dw/dt = -w + noise``, stationary from its start) -- drift residuals are not
    white. ``temp_c`` is sampled with its own white noise, and left out of ``ft.csv`` with
    ``record_temperature=False`` (a sensor that reports none: the drift stays).
    """

    duration_s: float = 7200.0
    ft_hz: float = 1.0
    T0_c: float = 24.0
    warm_K: float = 4.0
    warm_tau_s: float = 1500.0
    cycle_K: float = 0.8
    cycle_s: float = 1800.0
    time_rate_per_h: tuple[float, ...] = (0.06, -0.03, 0.10, 0.002, -0.001, 0.003)
    temp_rate_per_K: tuple[float, ...] = (0.02, 0.01, -0.04, 0.001, 0.0005, -0.001)
    noise: tuple[float, ...] = (0.02, 0.02, 0.02, 0.002, 0.002, 0.002)
    wander: tuple[float, ...] = (0.01, 0.01, 0.01, 0.001, 0.001, 0.001)
    wander_tau_s: float = 60.0
    temp_noise_K: float = 0.01
    record_temperature: bool = True
    step_s: float | None = None
    step: tuple[float, ...] = (0.0,) * 6


@dataclass(frozen=True)
class HoldSession:
    """A generated hold and its truth."""

    dataset: Dataset
    drift: FloatArray = field(repr=False)
    wander: FloatArray = field(repr=False)
    white: FloatArray = field(repr=False)


def static_hold(physics: Physics, hold: Hold, *, seed: int = 0) -> HoldSession:
    """A static hold of ``physics``' payload at one tilted pose, poses at 0.1 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, hold.duration_s + 1e-9, 1.0 / hold.ft_hz)
    temp = (
        hold.T0_c
        + hold.warm_K * (1.0 - np.exp(-t / hold.warm_tau_s))
        + hold.cycle_K * np.sin(2.0 * np.pi * t / hold.cycle_s)
    )
    R = rotation(np.radians(np.array([[10.0, -20.0, 30.0]])))
    m = physics.weight_N / GRAVITY
    F = m * (R[0].T @ np.array([0.0, 0.0, -GRAVITY]))
    load = np.concatenate([F, np.cross(np.asarray(physics.cog_m), F)])
    drift = np.outer(t / 3600.0, hold.time_rate_per_h)
    drift += np.outer(temp - temp[0], hold.temp_rate_per_K)
    if hold.step_s is not None:
        drift += np.outer(t >= hold.step_s, hold.step)
    # Gauss-Markov wander: exact discretisation, started stationary
    beta = np.exp(-1.0 / (hold.ft_hz * hold.wander_tau_s))
    kick = rng.standard_normal((t.size, 6)) * np.asarray(hold.wander) * np.sqrt(1 - beta**2)
    wander = np.empty_like(kick)
    state = rng.standard_normal(6) * np.asarray(hold.wander)
    for k in range(t.size):
        state = beta * state + kick[k]
        wander[k] = state
    white = rng.standard_normal((t.size, 6)) * np.asarray(hold.noise)
    reading = np.asarray(physics.offsets) + load + drift + wander + white
    temp_read = temp + rng.standard_normal(t.size) * hold.temp_noise_K
    ft = ForceTorqueTable(t, reading, temp_read if hold.record_temperature else None)
    pose_t = np.arange(0.0, hold.duration_s + 1e-9, 10.0)
    poses = PoseTable(
        pose_t,
        np.tile([1.0, 0.2, 1.0], (pose_t.size, 1)),
        np.tile(quaternion_wxyz(R), (pose_t.size, 1)),
    )
    dataset = Dataset(ft, robot=poses, meta=Meta(flange_to_sensor=np.eye(4)))
    return HoldSession(dataset, drift, wander, white)
