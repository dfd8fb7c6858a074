"""The inertia from ``calibrate``'s excitation on the virtual paper cell, over many seeds,
against the truth (a measurement, not a test).

Each seed builds the commanded cell ``calibrate --sim paper`` drives (its seeded start,
sensor noise 0.3 N / 0.03 N*m per sample, tracker 10 um + 5 um/m and 0.002 deg), lets the
robot settle, then streams the excitation of the default ``[calibrate]`` limits
(:func:`~ftbridge.estimator.calibration_plan.plan_excitation`) about the sensor axes at its
start pose as the executor does (a setpoint every 10 ms, ``A_B_F0 A_F_S exp(S(theta))
A_F_S^-1``), samples F/T and tracker at 1000 Hz on the world clock, and identifies the
inertia (:func:`~ftbridge.estimator.inertia_identification.identify_inertia` with the
static errors fitted beside it) from a payload whose centre of gravity is off by
``--cog-error-mm`` on every axis (a static fit's error). Prints per seed the largest
error, the errors in their standard errors, and the fraction within two of them.

Usage: ``python bench/excitation_accuracy.py [--seeds N] [--cog-error-mm E] [--json PATH]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.config import CalibrateSection
from ftbridge.estimator.calibration_plan import Excitation, plan_excitation
from ftbridge.estimator.frames import exp_so3, invert, make_transform
from ftbridge.estimator.inertia_identification import identify_inertia
from ftbridge.estimator.inertial import InertiaFit
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
#: Rest before the swings start (the commanded robot stands at its start).
REST_S = 1.0
#: The executor's setpoint period (s).
COMMAND_PERIOD_S = 0.01
SIX = ([0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2])


def excite(world: World, excitation: Excitation, t0: float) -> float:
    """Command the swings from ``t0`` (world s); returns their end."""
    truth = world.truth
    A0 = world.true_flange_pose(0.0)
    X, X_inv = truth.A_F_S, invert(truth.A_F_S)
    n = math.ceil(excitation.duration_s / COMMAND_PERIOD_S) + 1
    for k in range(n):
        tau = k * COMMAND_PERIOD_S
        turn = make_transform(exp_so3(excitation.rotation_vector(tau)), np.zeros(3))
        world.command_pose(A0 @ X @ turn @ X_inv, t0 + tau)
    world.command_pose(A0, t0 + n * COMMAND_PERIOD_S)
    return t0 + n * COMMAND_PERIOD_S


def measure(seed: int, cog_error_m: float) -> tuple[InertiaFit, FloatArray]:
    """The fit of one seed, and its six errors against the truth."""
    scenario = commanded_scenario(load_scenario("paper"), seed)
    world = World(scenario, seed, start_s=0.0)
    c = CalibrateSection()
    excitation = plan_excitation(c.limits(), c.angular_speed_deg_s, c.angular_accel_deg_s2)
    end = excite(world, excitation, REST_S)
    data = world.sample_dataset(end_s=end + 1.0, start_s=0.0, tracker_rate_hz=1000.0)
    payload = dataclasses.replace(
        world.truth.payload, cog_m=world.truth.payload.cog_m + cog_error_m
    )
    fit = identify_inertia(data, payload, None, fit_payload_errors=True)
    J = np.asarray(scenario.payload.inertia_kgm2)
    return fit, (fit.inertia_kgm2 - J)[SIX]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--cog-error-mm", type=float, default=0.05)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    for seed in range(args.seeds):
        fit, error = measure(seed, args.cog_error_mm / 1e3)
        z = error / fit.std_errors
        rows.append(
            {
                "seed": seed,
                "error_kgm2": error.tolist(),
                "std_kgm2": fit.std_errors.tolist(),
                "z": z.tolist(),
                "tau_samples": fit.autocorrelation_time.tolist(),
            }
        )
        print(
            f"seed {seed}: largest error {np.max(np.abs(error)):.4f} kg*m^2, std "
            f"{np.max(fit.std_errors):.4f}, |z| max {np.max(np.abs(z)):.1f}, tau "
            + " ".join(f"{v:.0f}" for v in fit.autocorrelation_time),
            flush=True,
        )
    z_all = np.array([r["z"] for r in rows])
    summary = {
        "seeds": args.seeds,
        "cog_error_mm": args.cog_error_mm,
        "within_2_sigma": float(np.mean(np.abs(z_all) < 2.0)),
        "z_std_per_parameter": z_all.std(axis=0).tolist(),
        "largest_error_kgm2": float(np.max(np.abs([r["error_kgm2"] for r in rows]))),
        "mean_error_kgm2": np.mean([r["error_kgm2"] for r in rows], axis=0).tolist(),
    }
    print(json.dumps(summary, indent=2))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"summary": summary, "seeds": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
