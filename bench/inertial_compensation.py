"""The paper cell's free rotation through the pipeline, with and without the payload's
inertial wrench removed online, judged against the virtual cell's truth.

The paper scenario's world (``--seed``) is sampled as the devices would (F/T and tracker at
1000 Hz, robot at 250 Hz, ``World.sample_dataset``). The identification program (0-94 s)
is identified as ``srv/identify`` does it (``identify_dataset``: the payload from the dwells,
the inertia from the moves); the free rotation between its ramps (98-152 s) is then fed to
a :class:`~ftbridge.daemon.runtime.pipeline.Pipeline` with the default configuration and the
scenario's frames, sample by sample with their device clocks, three times: gravity only
(the identified payload), with the identified inertia, and with the scenario's true
inertia. Each compensated sample is compared with the true external wrench at its record
(zero: nothing touches the tool), from 1.5 s in (the clocks, the filter and the motion
fits settle); reported per 50 ms window: the largest window mean and the largest single
sample, of ``|F|`` and ``|T|``.

Two more runs with the true payload and inertia tell the filter's noise from the
compensation's residual: ``noise_free_sensor`` (the same rotation, the sensor's noise
switched off: what the compensation leaves) and ``static_hold`` (the same seed, the
rotation replaced by a rest at its start pose for as long: the filtered noise alone, the
floor of the window statistic).

Usage: ``python bench/inertial_compensation.py [--seed N]``
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from driver_streams import FT, TRACKER, run_pipeline

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.emscon import PoseStatus, TrackerSample
from ftbridge.drivers.netft import NetFtReading
from ftbridge.drivers.netft_codec import RdtRecord
from ftbridge.estimator.frames import pose_from_xyz_quat
from ftbridge.estimator.identification import identify_dataset
from ftbridge.sim_devices.scenario import ScriptedTrajectory, WaveSegment, load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
ROTATION_S = (98.0, 152.0)
SETTLED_S, WINDOW_S = 1.5, 0.05
G0 = 9.80665


def _run(world: World, calibration: Calibration) -> tuple[FloatArray, FloatArray]:
    """Times (world s) and compensated wrenches of the free rotation."""
    start, end = ROTATION_S
    data = world.sample_dataset(end_s=end, start_s=start, tracker_rate_hz=1000.0)
    assert data.tracker is not None
    boot = 10**12
    events: list[tuple[int, int, Stamped[Any]]] = []
    A = pose_from_xyz_quat(data.tracker.xyz, data.tracker.q_wxyz)
    for i, t in enumerate(data.tracker.t):
        host = boot + round(t * 1e9) + 300_000
        sample = TrackerSample(PoseStatus.OK, A[i], A[i, :3, 3], None)
        events.append((host, TRACKER, Stamped(host, i, round(t * 1e9), sample)))
    for i, (t, wrench) in enumerate(zip(data.ft.t, data.ft.wrench, strict=True)):
        host = boot + round(t * 1e9) + 200_000
        record = RdtRecord(i + 1, i, 0, tuple(round(v * 1000.0) for v in wrench.tolist()))
        reading = NetFtReading(record, wrench.copy())
        events.append((host, FT, Stamped(host, i, round(t * 1e9), reading)))
    ordered = [(rank, stamped) for _, rank, stamped in sorted(events, key=lambda e: e[:2])]
    _, sink = run_pipeline(ordered, calibration, topics=(TOPIC_WRENCH_COMPENSATED,))
    compensated = sink.wrench_samples(TOPIC_WRENCH_COMPENSATED)
    seq = np.array([s.sensor_seq for s in compensated])
    wrench = np.array([[*s.force, *s.torque] for s in compensated])
    return data.ft.t[seq], wrench


def _figures(world: World, t: FloatArray, wrench: FloatArray) -> dict[str, float]:
    error = wrench - world.load_truth(t).external
    keep = t >= t[0] + SETTLED_S
    t, error = t[keep], error[keep]
    index = np.floor((t - t[0]) / WINDOW_S).astype(int)
    counts = np.bincount(index)
    means = np.stack([np.bincount(index, error[:, k]) for k in range(6)], axis=1) / counts[:, None]
    F, T = np.linalg.norm(error[:, :3], axis=1), np.linalg.norm(error[:, 3:], axis=1)
    mF, mT = np.linalg.norm(means[:, :3], axis=1), np.linalg.norm(means[:, 3:], axis=1)
    return {
        "windows": int(counts.size),
        "window_mean_max_F_N": float(mF.max()),
        "window_mean_max_T_Nm": float(mT.max()),
        "windows_over_0.15_N": int(np.count_nonzero(mF > 0.15)),
        "windows_over_0.02_Nm": int(np.count_nonzero(mT > 0.02)),
        "worst_window_start_s": float(t[0] + WINDOW_S * int(np.argmax(mF))),
        "sample_max_F_N": float(F.max()),
        "sample_max_T_Nm": float(T.max()),
        "rms_F_N": float(np.sqrt(np.mean(F**2))),
        "rms_T_Nm": float(np.sqrt(np.mean(T**2))),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    world = World(load_scenario("paper"), seed=args.seed, start_s=0.0)
    truth = world.truth
    identification = identify_dataset(world.sample_dataset(end_s=94.0, tracker_rate_hz=1000.0))
    frames = Calibration(
        identification.joint.payload, A_F_S=truth.A_F_S, A_LT_B=truth.A_LT_B, A_T_S=truth.A_T_S
    )
    J_true = np.asarray(world.scenario.payload.inertia_kgm2)
    true_inertia = {
        "inertial": {"mass_kg": truth.payload.weight_N / G0, "inertia_kgm2": J_true.tolist()}
    }
    true_calibration = replace(frames, payload=truth.payload, effects=true_inertia)
    runs = {
        "gravity_only": frames,
        "identified_inertia": replace(frames, effects=identification.calibration_effects()),
        "true_inertia": true_calibration,
    }
    result: dict[str, Any] = {
        "seed": args.seed,
        "rotation_s": list(ROTATION_S),
        "identified_inertia_kgm2": (
            identification.inertia.inertia_kgm2.tolist() if identification.inertia else None
        ),
        "true_inertia_kgm2": J_true.tolist(),
    }
    for name, calibration in runs.items():
        result[name] = _figures(world, *_run(world, calibration))
    paper = world.scenario
    quiet = replace(paper, sensor=replace(paper.sensor, noise=np.zeros(6)))
    program = paper.trajectory
    assert isinstance(program, ScriptedTrajectory)
    # the last segment is the free rotation: a wave without motion rests as long
    segments = (*program.segments[:-1], WaveSegment(duration_s=60.0, ramp_s=2.0))
    hold = replace(paper, trajectory=replace(program, segments=segments))
    for name, scenario in (("noise_free_sensor", quiet), ("static_hold", hold)):
        other = World(scenario, seed=args.seed, start_s=0.0)
        result[name] = _figures(other, *_run(other, true_calibration))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
