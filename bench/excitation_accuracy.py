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
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from excitation_case import measure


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
