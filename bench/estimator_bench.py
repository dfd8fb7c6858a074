"""Per-sample cost of the estimator hot path (pose sync + gravity compensator + Kalman filter).

Runs our :class:`WrenchKalmanFilter` (full-covariance and steady-state modes) and
:class:`GravityCompensator` beside a reference loop built from six
``filterpy.kalman.KalmanFilter`` objects (``predict``/``update`` per channel per sample) and
a ``scipy.spatial.transform.Rotation`` per sample for the compensation, on the same synthetic
data in the same run. Each sample is processed one at a time, as the daemon does; samples are
timed in batches with ``time.perf_counter_ns`` and each batch gives one per-sample time
(batch time / batch size). Reports median, p90 and p99 of those per-sample times and the
ratio reference / ours of the medians.

The full per-sample path, as the daemon's pipeline runs it ("sync + compensator + kalman"):
tracker poses arrive at 250 Hz (every 4th F/T sample, one pose ahead of the F/T stream) and
are pushed as they arrive; every F/T sample asks for the sensor pose at its own time
(interpolation between the two tracker samples around it), removes the gravity load at that
pose and filters the result. Ours is :class:`PoseSynchroniser` (SLERP on floats, segment
cached), :class:`GravityCompensator` and :class:`WrenchKalmanFilter`; the reference is
``scipy.spatial.transform.Slerp`` (built once per pair of tracker samples, evaluated per
sample), a scipy ``Rotation`` per sample for the compensation and six filterpy filters.
Both get the same poses and wrenches; their outputs agree to ``max_abs_difference_sync``.
The "harness only" row is the cost of the timing loop
itself (indexing the inputs, storing the output, one call), included in every other row.

Usage::

    python bench/estimator_bench.py [--samples N] [--repeats K] [--batch B] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from ftbridge.daemon.runtime.sync import PoseSynchroniser, SyncFrames
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.estimator.kalman import (
    MEASUREMENT_ROW,
    N_CHANNELS,
    KalmanParams,
    WrenchKalmanFilter,
)
from ftbridge.estimator.payload import PayloadParams, gravity_wrench

FloatArray = NDArray[np.float64]
#: Processes one sample: raw wrench (6,) and R_P_S (3, 3) in, a wrench (6,) out.
SampleFunction = Callable[[FloatArray, FloatArray], FloatArray]


@dataclass(frozen=True)
class BenchConfig:
    samples: int
    repeats: int
    batch: int
    seed: int
    json_path: Path | None


@dataclass(frozen=True)
class Timing:
    """Per-sample times of one pipeline, in microseconds."""

    name: str
    median_us: float
    p90_us: float
    p99_us: float
    batches: int


@dataclass(frozen=True)
class BenchResult:
    samples: int
    repeats: int
    batch: int
    seed: int
    python: str
    machine: str
    timings: list[Timing]
    #: reference / ours, of the medians, measured in the same run.
    ratios: dict[str, float]
    #: Largest difference between our full pipeline's outputs and the reference's.
    max_abs_difference: float
    #: The same for the path with the pose sync (ours full covariance against filterpy).
    max_abs_difference_sync: float


@dataclass(frozen=True)
class SyntheticData:
    payload: PayloadParams
    params: KalmanParams
    wrenches: FloatArray
    rotations: FloatArray


def synthetic_data(samples: int, seed: int) -> SyntheticData:
    """A flange swinging slowly about all three axes, carrying a 45 N payload, with
    external force steps and white sensor noise, sampled at 1000 Hz."""
    rng = np.random.default_rng(seed)
    params = KalmanParams()
    payload = PayloadParams(
        weight_N=45.0,
        cog_m=np.array([0.01, -0.02, 0.08]),
        F0_N=np.array([1.5, -0.8, 3.0]),
        M0_Nm=np.array([0.05, 0.02, -0.1]),
    )
    t = np.arange(samples) * params.sample_period_s
    rotvec = 0.6 * np.sin(2.0 * np.pi * np.outer(t, [0.11, 0.07, 0.05]) + [0.0, 1.0, 2.0])
    rotations = exp_so3(rotvec)
    external = np.zeros((samples, N_CHANNELS))
    external[samples // 3 :, :3] = [5.0, -3.0, 10.0]
    noise = rng.normal(scale=0.1, size=(samples, N_CHANNELS))
    offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
    wrenches = gravity_wrench(payload, rotations) + offsets + external + noise
    return SyntheticData(payload, params, wrenches, rotations)


#: F/T samples per tracker sample (1000 Hz against 250 Hz).
POSE_DECIMATION = 4
#: Sensor in the T-Mac frame of the synthetic cell.
A_T_S_BENCH = make_transform(exp_so3(np.array([0.1, -0.2, 0.3])), np.array([0.05, 0.0, 0.1]))


def tracker_poses(data: SyntheticData) -> tuple[np.ndarray, FloatArray]:
    """Tracker samples: times (ns) and ``A_LT_T`` every :data:`POSE_DECIMATION` F/T samples,
    such that ``A_LT_T @ A_T_S`` has the F/T sample's orientation at those times."""
    n = data.rotations.shape[0]
    period_ns = round(data.params.sample_period_s * 1e9)
    index = np.arange(0, n + POSE_DECIMATION, POSE_DECIMATION)
    rotations = data.rotations[np.minimum(index, n - 1)]
    A_LT_S = make_transform(rotations, np.zeros((index.size, 3)))
    return index * period_ns, A_LT_S @ np.linalg.inv(A_T_S_BENCH)


IndexedFunction = Callable[[int], FloatArray]


def synced_pipelines(data: SyntheticData) -> dict[str, IndexedFunction]:
    """Sample index -> compensated, filtered wrench, with the pose from the tracker stream."""
    times, A_LT_T = tracker_poses(data)
    period_ns = round(data.params.sample_period_s * 1e9)
    W = data.wrenches

    def ours_synced(steady_state: bool) -> IndexedFunction:
        sync = PoseSynchroniser(SyncFrames(A_T_S=A_T_S_BENCH))
        sync.add_tracker(int(times[0]), A_LT_T[0])
        sync.add_tracker(int(times[1]), A_LT_T[1])
        compensate = GravityCompensator(data.payload).compensate
        kf = WrenchKalmanFilter(data.params, steady_state=steady_state)
        kf.step(compensate(W[0], data.rotations[0]))

        def process(k: int) -> FloatArray:
            if k % POSE_DECIMATION == 0:  # the next tracker sample arrives
                i = k // POSE_DECIMATION + 1
                sync.add_tracker(int(times[i]), A_LT_T[i])
            pose = sync.pose_at(k * period_ns)
            return kf.step(compensate(W[k], pose.R_P_S))

        return process

    reference = ReferencePipeline(
        data.params, data.payload, W[0] - _reference_gravity_load(data, 0)
    )
    R_LT_S = Rotation.from_matrix(A_LT_T[:, :3, :3] @ A_T_S_BENCH[:3, :3])
    slerps: dict[int, Slerp] = {}

    def reference_synced(k: int) -> FloatArray:
        i = k // POSE_DECIMATION
        slerp = slerps.get(i)
        if slerp is None:  # a new pair of tracker samples: one Slerp for the pair
            slerps.clear()
            slerp = slerps[i] = Slerp(times[i : i + 2].astype(float), R_LT_S[i : i + 2])
        R = slerp([float(k * period_ns)]).as_matrix()[0]
        return reference.filter(reference.compensate(W[k], R))

    return {
        "ours: sync + compensator + kalman steady-state": ours_synced(True),
        "ours: sync + compensator + kalman full": ours_synced(False),
        "reference: Slerp + Rotation + filterpy x6": reference_synced,
    }


def _reference_gravity_load(data: SyntheticData, k: int) -> FloatArray:
    offsets = np.concatenate([data.payload.F0_N, data.payload.M0_Nm])
    return np.asarray(gravity_wrench(data.payload, data.rotations[k]) + offsets)


class ReferencePipeline:
    """Six filterpy filters and a scipy Rotation per sample."""

    def __init__(self, params: KalmanParams, payload: PayloadParams, z0: FloatArray) -> None:
        P0 = params.initial_covariance()
        r = params.measurement_variances()
        self._filters: list[Any] = []  # filterpy is untyped
        for j in range(N_CHANNELS):
            kf = KalmanFilter(dim_x=2, dim_z=1)
            kf.x = np.array([[z0[j]], [0.0]])
            kf.P = P0[j].copy()
            kf.F = params.transition_matrix()
            kf.Q = params.process_covariance()[j]
            kf.H = MEASUREMENT_ROW[None, :].copy()
            kf.R = np.array([[r[j]]])
            self._filters.append(kf)
        self._gravity = payload.gravity_vector
        self._cog = payload.cog_m
        self._offsets = np.concatenate([payload.F0_N, payload.M0_Nm])

    def filter(self, z: FloatArray) -> FloatArray:
        out = np.empty(N_CHANNELS)
        for j, kf in enumerate(self._filters):
            kf.predict()
            kf.update(z[j])
            out[j] = kf.x[0, 0]
        return out

    def compensate(self, wrench: FloatArray, R_P_S: FloatArray) -> FloatArray:
        F_G = Rotation.from_matrix(R_P_S).apply(self._gravity, inverse=True)
        gravity_load = np.concatenate([F_G, np.cross(self._cog, F_G)])
        return np.asarray(wrench - self._offsets - gravity_load, dtype=np.float64)

    def process(self, z: FloatArray, R_P_S: FloatArray) -> FloatArray:
        return self.compensate(self.filter(z), R_P_S)


def ours(data: SyntheticData, steady_state: bool) -> tuple[WrenchKalmanFilter, SampleFunction]:
    """Our filter (initialised with the first sample) chained with our compensator."""
    kf = WrenchKalmanFilter(data.params, steady_state=steady_state)
    kf.step(data.wrenches[0])
    compensate = GravityCompensator(data.payload).compensate

    def process(z: FloatArray, R_P_S: FloatArray) -> FloatArray:
        return compensate(kf.step(z), R_P_S)

    return kf, process


def pipelines(data: SyntheticData) -> dict[str, SampleFunction]:
    """Fresh pipelines, each started from the first sample, keyed by report name."""
    reference = ReferencePipeline(data.params, data.payload, data.wrenches[0])
    kf_full, full = ours(data, steady_state=False)
    kf_steady, steady = ours(data, steady_state=True)
    compensate = GravityCompensator(data.payload).compensate
    return {
        "harness only (z -> z)": lambda z, R: z,
        "ours: kalman full": lambda z, R: kf_full.step(z),
        "ours: kalman steady-state": lambda z, R: kf_steady.step(z),
        "ours: compensator": compensate,
        "ours: kalman full + compensator": full,
        "ours: kalman steady-state + compensator": steady,
        "reference: filterpy x6": lambda z, R: reference.filter(z),
        "reference: scipy Rotation compensator": reference.compensate,
        "reference: filterpy x6 + Rotation": reference.process,
    }


def time_per_sample(
    process: SampleFunction, data: SyntheticData, batch: int, out: FloatArray
) -> list[float]:
    """Run ``process`` over samples 1..N-1 one at a time; return one per-sample time (ns)
    per batch."""
    W, R = data.wrenches, data.rotations
    times: list[float] = []
    clock = time.perf_counter_ns
    for start in range(1, W.shape[0] - batch + 1, batch):
        rows = range(start, start + batch)
        t0 = clock()
        for k in rows:
            out[k] = process(W[k], R[k])
        times.append((clock() - t0) / batch)
    return times


def time_indexed(
    process: IndexedFunction, samples: int, batch: int, out: FloatArray
) -> list[float]:
    """As :func:`time_per_sample` for a function of the sample index."""
    times: list[float] = []
    clock = time.perf_counter_ns
    for start in range(1, samples - batch + 1, batch):
        t0 = clock()
        for k in range(start, start + batch):
            out[k] = process(k)
        times.append((clock() - t0) / batch)
    return times


def summarise(name: str, times_ns: Sequence[float]) -> Timing:
    us = np.asarray(times_ns) / 1e3
    median, p90, p99 = np.percentile(us, [50.0, 90.0, 99.0]).tolist()
    return Timing(name, median, p90, p99, len(us))


def run_benchmark(config: BenchConfig) -> BenchResult:
    """Time every pipeline ``config.repeats`` times (interleaved) on the same data."""
    data = synthetic_data(config.samples, config.seed)
    names = list(pipelines(data)) + list(synced_pipelines(data))
    times: dict[str, list[float]] = {name: [] for name in names}
    outputs: dict[str, FloatArray] = {}
    for _ in range(config.repeats):
        for name, process in pipelines(data).items():
            out = np.zeros_like(data.wrenches)
            times[name].extend(time_per_sample(process, data, config.batch, out))
            outputs[name] = out
        for name, indexed in synced_pipelines(data).items():
            out = np.zeros_like(data.wrenches)
            times[name].extend(time_indexed(indexed, config.samples, config.batch, out))
            outputs[name] = out
    timings = {name: summarise(name, times[name]) for name in names}
    ref = "reference: filterpy x6 + Rotation"

    def ratio(reference_name: str, our_name: str) -> float:
        return timings[reference_name].median_us / timings[our_name].median_us

    ratios = {
        "filter (full)": ratio("reference: filterpy x6", "ours: kalman full"),
        "filter (steady-state)": ratio("reference: filterpy x6", "ours: kalman steady-state"),
        "compensator": ratio("reference: scipy Rotation compensator", "ours: compensator"),
        "pipeline (full)": ratio(ref, "ours: kalman full + compensator"),
        "pipeline (steady-state)": ratio(ref, "ours: kalman steady-state + compensator"),
        "sync + compensator + filter (steady-state)": ratio(
            "reference: Slerp + Rotation + filterpy x6",
            "ours: sync + compensator + kalman steady-state",
        ),
        "sync + compensator + filter (full)": ratio(
            "reference: Slerp + Rotation + filterpy x6", "ours: sync + compensator + kalman full"
        ),
    }
    # The reference is filterpy's full-covariance filter: our full pipeline must match it.
    agreement = float(np.abs(outputs[ref] - outputs["ours: kalman full + compensator"]).max())
    synced = outputs["ours: sync + compensator + kalman full"]
    agreement_sync = float(
        np.abs(outputs["reference: Slerp + Rotation + filterpy x6"] - synced)[1:].max()
    )
    return BenchResult(
        samples=config.samples,
        repeats=config.repeats,
        batch=config.batch,
        seed=config.seed,
        python=platform.python_version(),
        machine=platform.machine(),
        timings=list(timings.values()),
        ratios=ratios,
        max_abs_difference=agreement,
        max_abs_difference_sync=agreement_sync,
    )


def report(result: BenchResult) -> str:
    """The result as a table for the terminal."""
    width = max(len(t.name) for t in result.timings) + 2
    lines = [
        f"{result.samples} samples x {result.repeats} repeats, batches of {result.batch}, "
        f"Python {result.python} on {result.machine}",
        f"{'per-sample time (us)':<{width}}{'median':>10}{'p90':>10}{'p99':>10}",
    ]
    lines += [
        f"{t.name:<{width}}{t.median_us:>10.2f}{t.p90_us:>10.2f}{t.p99_us:>10.2f}"
        for t in result.timings
    ]
    lines.append("")
    lines.append("reference / ours (medians, same run):")
    lines += [f"  {name:<44}{value:>8.1f} x" for name, value in result.ratios.items()]
    lines.append("")
    lines.append(f"max |ours full - reference| over all outputs: {result.max_abs_difference:.2e}")
    lines.append(
        f"max |ours full - reference| with the pose sync: {result.max_abs_difference_sync:.2e}"
    )
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--samples", type=int, default=20_000, help="samples per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs of every pipeline")
    parser.add_argument("--batch", type=int, default=50, help="samples per timed batch")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = parser.parse_args(argv)
    if args.samples < 2 * args.batch or args.batch < 1 or args.repeats < 1:
        parser.error("need --batch >= 1, --repeats >= 1 and --samples >= 2 * --batch")
    return BenchConfig(args.samples, args.repeats, args.batch, args.seed, args.json)


def main(config: BenchConfig) -> int:
    result = run_benchmark(config)
    print(report(result))
    if config.json_path is not None:
        config.json_path.write_text(json.dumps(asdict(result), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(parse_args()))
