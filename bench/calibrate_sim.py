"""A full ``ftbridge calibrate all`` run against the virtual cell, live (a measurement).

The default ``[calibrate]`` settings (10 tilted poses, the zero point and the flip, 2 s
dwells, 30 deg/s) but a 2 s stream timeout, the in-process virtual cell of the paper's
scenario with the robot starting from a seeded arbitrary pose, every device over loopback
sockets in real time.
Prints, per seed, the simulated motion time (moves, settling, dwells) and the errors
against the scenario's truth next to the plan's predicted standard errors.

Usage: ``python bench/calibrate_sim.py [--seeds N] [--json PATH]``
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
from pathlib import Path

from ftbridge.daemon.calibrate.command import CalibrateOptions, run_calibrate
from ftbridge.daemon.config import parse_config
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import load_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = []
    for seed in range(args.seeds):
        with tempfile.TemporaryDirectory() as state:
            # a stream timeout of 2 s: the emulators share this process, and a loaded
            # machine starves them for longer than the default 0.5 s at times
            config = parse_config(
                f'[state]\ndir = "{state}"\n[calibrate]\nstream_timeout_s = 2.0\n'
            )
            scenario = commanded_scenario(load_scenario("paper"), seed)
            options = CalibrateOptions("all", execute=True, sim=scenario, sim_seed=seed, plot=False)
            report = run_calibrate(config, options, io.StringIO())
        row = {
            "seed": seed,
            "motion_s": report["motion_s"],
            "truth_errors": report["truth_errors"],
            "predicted_std": report["plan"]["predicted_std"],
        }
        results.append(row)
        errors = ", ".join(f"{k} {v:.4g}" for k, v in row["truth_errors"].items())
        print(f"seed {seed}: {row['motion_s']:.1f} s of motion; errors: {errors}", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
