"""How well the calibration's one-sigma bound on the compensated wrench holds.

1. Monte Carlo against the linearisation: a joint fit on 12 random static poses (1 s of a
   0.3 N / 0.03 N*m sensor each), 20000 parameter draws from its covariance, the
   compensation recomputed by the production compensator at 20 random orientations; the
   ratio of the draws' spread to ``sqrt(diag(J_w Sigma J_w^T))`` per channel.
2. The virtual paper cell: for each seed a session sampled from the simulator (tracker at
   250 Hz), identified on its dwell windows; at 600 instants of the session the
   compensation of the noise-free reading at the true pose against the simulator's true
   non-gravity load, in units of the bound (``z``).

Usage: ``python bench/uncertainty_check.py [--seeds N]``
"""

from __future__ import annotations

import argparse

import numpy as np

from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.frames import random_rotation
from ftbridge.estimator.gravity import identify_joint
from ftbridge.estimator.identification import identify_dataset
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.estimator.uncertainty import CompensationUncertainty
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

TRUE = PayloadParams(
    176.032,
    np.array([0.032, 0.013, 0.043]),
    np.array([3.1, -2.4, 5.6]),
    np.array([0.21, -0.35, 0.12]),
)


def monte_carlo(n_draws: int = 20000, n_orientations: int = 20) -> np.ndarray:
    """Spread / bound per orientation and channel, shape (n_orientations, 6)."""
    rng = np.random.default_rng(3)
    R = random_rotation(rng, 12)
    W = gravity_wrench(TRUE, R) + np.r_[TRUE.F0_N, TRUE.M0_Nm]
    W = W + rng.normal(0.0, 1.0, W.shape) * np.array([0.3] * 3 + [0.03] * 3) / np.sqrt(1000)
    fit = identify_joint(W, R)
    assert fit.covariance is not None
    p, cov = fit.payload, fit.covariance
    bound = CompensationUncertainty(p, cov)
    p0 = np.concatenate([p.gravity_vector, p.F0_N, p.cog_m, p.M0_Nm])
    draws = [
        PayloadParams(float(np.linalg.norm(q[0:3])), q[6:9], q[3:6], q[9:12], q[0:3])
        for q in np.random.default_rng(7).multivariate_normal(p0, cov, size=n_draws)
    ]
    w = np.array([10.0, -20.0, 150.0, 1.0, -2.0, 0.5])
    ratios = []
    for Rk in random_rotation(np.random.default_rng(11), n_orientations):
        out = np.array([GravityCompensator(d).compensate(w, Rk) for d in draws])
        ratios.append(out.std(axis=0) / bound.sigma(Rk))
    return np.array(ratios)


def virtual_cell(seeds: int) -> np.ndarray:
    """``z = error / sigma`` over the seeds' sessions, shape (seeds * 600, 6)."""
    z = []
    for seed in range(1, seeds + 1):
        world = World(load_scenario("paper"), seed=seed, start_s=0.0)
        dataset = world.sample_dataset(tracker_rate_hz=250.0, robot_rate_hz=None)
        fit = identify_dataset(dataset, windows=np.array(world.dwell_windows)).joint
        assert fit.covariance is not None
        t = np.linspace(0.0, float(world.duration_s or 0.0), 600, endpoint=False)
        R = np.array([world.true_sensor_pose(ti)[:3, :3] for ti in t])
        truth = world.load_truth(t)
        offsets = np.r_[world.truth.payload.F0_N, world.truth.payload.M0_Nm]
        clean = truth.gravity + truth.inertial + truth.external + offsets
        rest = truth.inertial + truth.external
        error = GravityCompensator(fit.payload).compensate_batch(clean, R) - rest
        bound = CompensationUncertainty(fit.payload, fit.covariance)
        z.append(error / np.array([bound.sigma(Ri) for Ri in R]))
        print(f"seed {seed}: max |z| per channel {np.round(np.max(np.abs(z[-1]), axis=0), 2)}")
    return np.concatenate(z)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seeds", type=int, default=8)
    args = parser.parse_args()
    ratios = monte_carlo()
    print(
        "Monte Carlo spread / linearised bound over 20 orientations x 6 channels: "
        f"min {ratios.min():.4f}, median {np.median(ratios):.4f}, max {ratios.max():.4f}"
    )
    z = virtual_cell(args.seeds)
    within = np.mean(np.abs(z) <= 3.0, axis=0)
    print(f"virtual cell, {args.seeds} seeds x 600 instants:")
    print(f"  share within 3 sigma per channel: {np.round(within, 4).tolist()}")
    within_1 = np.mean(np.abs(z) <= 1.0, axis=0)
    print(f"  share within 1 sigma per channel: {np.round(within_1, 4).tolist()}")
    print(f"  rms z per channel: {np.round(np.sqrt(np.mean(z**2, axis=0)), 3).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
