"""What ``ftbridge analyze`` finds on the virtual cell, effect by effect.

For each case a world with one effect switched on (or two, or none) is sampled into a fit
session and a later check session (``tests/analyze_case.py``); the analysis runs without
being told the effect. Printed per case: the effects found, the recovered parameter, and
the baseline's and the final model's force / torque RMS on the check session as multiples
of the noise-only floor (the sensor noise alone in 50 ms windows).

    python bench/analyze_accuracy.py [--seed N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from analyze_case import analysis_scenario, sessions, warming, with_effects

from ftbridge.estimator.analysis import analyze
from ftbridge.sim_devices.scenario import Scenario

DRIFT_PER_S = [0.01, -0.008, 0.012, 0.001, -0.0008, 0.0005]
DRIFT_PER_K = [0.05, -0.04, 0.08, 0.004, -0.003, 0.002]


def cases() -> dict[str, tuple[Scenario, float]]:
    """``name: (scenario, program speed)``."""
    base = analysis_scenario()
    return {
        "none (speed 1)": (base, 1.0),
        "time_offset 10 ms": (with_effects(base, {"time_offset": {"tracker_s": 0.01}}), 1.0),
        "bias_drift per s": (with_effects(base, {"bias_drift": {"per_s": DRIFT_PER_S}}), 1.0),
        "bias_drift per K": (
            warming(with_effects(base, {"bias_drift": {"per_K": DRIFT_PER_K}})),
            1.0,
        ),
        "gravity_tilt 0.1/-0.06 deg": (
            with_effects(base, {"gravity_tilt": {"deg": [0.1, -0.06]}}),
            1.0,
        ),
        "sensor_gain (paper.toml)": (with_effects(base, {"sensor_gain": {}}), 1.0),
        "creep 8 s / 0.4 %": (
            with_effects(base, {"creep": {"tau_s": 8.0, "fraction": 0.004}}),
            1.0,
        ),
        "inertial (speed 1.5, J 0.3)": (analysis_scenario(speed=1.5, inertia_kgm2=0.3), 1.5),
        "time_offset + bias_drift": (
            with_effects(
                base, {"time_offset": {"tracker_s": 0.01}, "bias_drift": {"per_s": DRIFT_PER_S}}
            ),
            1.0,
        ),
        "cable (not in the library)": (with_effects(base, {"cable": {}}), 1.0),
    }


def _short(params: dict[str, Any]) -> str:
    keep = {k: v for k, v in params.items() if k not in ("matrix", "inertia_kgm2", "dK")}
    return json.dumps(keep, default=float)[:90]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows: list[dict[str, object]] = []
    for name, (scenario, speed) in cases().items():
        began = time.perf_counter()
        s = sessions(scenario, speed, args.seed)
        analysis = analyze(s.fit, s.check)
        b, f, fl = analysis.baseline.metric, analysis.final.metric, s.floor
        found = [e.name for e in analysis.effects]
        base_x = [b.force_rms / fl.force_rms, b.torque_rms / fl.torque_rms]
        final_x = [f.force_rms / fl.force_rms, f.torque_rms / fl.torque_rms]
        params = {e.name: _short(e.params) for e in analysis.effects}
        unexplained = [u.correlates_with for u in analysis.unexplained]
        rows.append(
            {
                "case": name,
                "found": found,
                "params": params,
                "unexplained": unexplained,
                "baseline_x_floor": base_x,
                "final_x_floor": final_x,
                "seconds": time.perf_counter() - began,
            }
        )
        print(
            f"{name:28s} found {', '.join(found) or '-':32s} baseline "
            f"{base_x[0]:5.2f}/{base_x[1]:5.2f}  final {final_x[0]:5.2f}/{final_x[1]:5.2f}"
            "  x floor (F/T)"
        )
        for effect, text in params.items():
            print(f"    {effect}: {text}")
        for u in unexplained:
            print(f"    unexplained: {u}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
