"""How identification (and ``analyze``) time grows with the data: the fitted exponent.

- Identification: :func:`~ftbridge.estimator.identification.identify_dataset` (dwell
  windows, averaging, global kinematic model, joint and paper payload fits) on the paper's
  case of ``tests/paper_case.py`` with 18 static poses, the F/T rate chosen so the session
  holds 1e4 ... 1e6 F/T samples (the pose streams, the same at every size, stay at
  250 Hz). Beside it, the one stage whose work grows with the F/T samples:
  :func:`~ftbridge.estimator.dwell.static_poses` (dwell windows and their averages). Time:
  the best of ``--repeats`` runs, in this process, data generation excluded.
- Hand-eye: :func:`~ftbridge.estimator.global_model.solve_global_model` on 10 ... 1000
  static poses (closed-form AX=XB and robot-world start, then the joint refinement).
- ``analyze``: the ``ftbridge analyze DIR`` command on the same sessions written as docs/dataset.md
  folders, timed as a process, when the installed ``ftbridge`` has that command; otherwise
  the result says it is not available (no number is made up).

The exponent ``e`` is the least-squares slope of ``log(time)`` against ``log(size)``:
``time ~ size^e``. Fixed costs (the fits on 18 poses) flatten the small sizes, so the slope
over the two largest sizes is reported beside it.

Usage::

    python bench/scaling_bench.py [--max-samples 1e6] [--max-poses 1000] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from paper_case import identification_poses, paper_cell, sample_streams

from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable, write_dataset
from ftbridge.estimator.dwell import static_poses
from ftbridge.estimator.frames import exp_so3, invert, make_transform, pose_to_xyz_quat
from ftbridge.estimator.global_model import solve_global_model
from ftbridge.estimator.identification import identify_dataset

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))
#: Poses of the identification sessions (the paper's 2 flip poses and 16 tilted ones).
N_TILTED = 16
DWELL_S, MOVE_S = 2.0, 1.5


def _table(t: np.ndarray, A: np.ndarray) -> PoseTable:
    xyz, q = pose_to_xyz_quat(A)
    return PoseTable(t, xyz, q)


def session(samples: int, seed: int = 0) -> Dataset:
    """The paper's identification session holding about ``samples`` F/T samples.

    The poses and the pose streams are the same at every size (drawn from their own
    generator); only the F/T stream's rate, and so its length, changes.
    """
    cell = paper_cell()
    poses = identification_poses(cell, np.random.default_rng(seed), n_tilted=N_TILTED)
    span_s = poses.shape[0] * (DWELL_S + MOVE_S) - MOVE_S
    pose_streams = sample_streams(
        cell, poses, np.random.default_rng(seed + 1), dwell_s=DWELL_S, move_s=MOVE_S
    )
    ft_stream = sample_streams(
        cell,
        poses,
        np.random.default_rng(seed + 2),
        dwell_s=DWELL_S,
        move_s=MOVE_S,
        ft_rate_hz=samples / span_s,
    )
    return Dataset(
        ForceTorqueTable(ft_stream.ft_t, ft_stream.wrench),
        _table(pose_streams.tracker_t, pose_streams.A_LT_T),
        _table(pose_streams.robot_t, pose_streams.A_B_F),
        Meta(tmac_to_sensor=cell.A_T_S),
    )


def handeye_poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` static poses of the paper's cell: ``A_B_F``, ``A_LT_T`` (with tracker and robot
    noise as in ``tests/paper_case.py``) and ``A_T_S``."""
    cell = paper_cell()
    rng = np.random.default_rng(seed)
    A_B_F = identification_poses(cell, rng, n_tilted=n - 2)
    A_LT_T = cell.A_LT_B @ A_B_F @ cell.A_F_S @ invert(cell.A_T_S)
    A_LT_T[:, :3, 3] += rng.normal(0.0, 15e-6, (n, 3))
    A_LT_T[:, :3, :3] = exp_so3(rng.normal(0.0, np.radians(0.002), (n, 3))) @ A_LT_T[:, :3, :3]
    errors = make_transform(
        exp_so3(rng.normal(0.0, np.radians(0.005), (n, 3))), rng.normal(0.0, 0.05e-3, (n, 3))
    )
    return A_B_F @ errors, A_LT_T, cell.A_T_S


def best_time(run: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return min(times)


def exponent(sizes: list[int], times: list[float]) -> dict[str, float]:
    """Slope of log(time) over log(size): all points, and the two largest sizes."""
    x, y = np.log(np.asarray(sizes, dtype=float)), np.log(np.asarray(times))
    slope = float(np.polyfit(x, y, 1)[0])
    tail = float((y[-1] - y[-2]) / (x[-1] - x[-2]))
    return {"all_sizes": slope, "two_largest": tail}


def _run_quietly(command: list[str]) -> None:
    subprocess.run(command, check=True, capture_output=True)


def analyze_available() -> str | None:
    """None if ``ftbridge analyze`` exists, else why not."""
    result = subprocess.run(
        [FTBRIDGE, "analyze", "--help"], capture_output=True, text=True, check=False
    )
    if result.returncode == 0:
        return None
    last_line = (result.stderr.strip().splitlines() or ["no output"])[-1]
    return f"`ftbridge analyze` is not available in this build ({last_line})"


def run(max_samples: int, max_poses: int, repeats: int) -> dict[str, Any]:
    sample_sizes = [n for n in (10_000, 30_000, 100_000, 300_000, 1_000_000) if n <= max_samples]
    pose_sizes = [n for n in (10, 30, 100, 300, 1000) if n <= max_poses]
    identify: list[float] = []
    averaging: list[float] = []
    analyze: list[float] = []
    reason = analyze_available()
    with tempfile.TemporaryDirectory(prefix="ftbridge-scaling-") as folder:
        for n in sample_sizes:
            dataset = session(n)
            identify.append(best_time(partial(identify_dataset, dataset), repeats))
            averaging.append(best_time(partial(static_poses, dataset), repeats))
            if reason is None:
                path = Path(folder) / f"session-{n}"
                write_dataset(dataset, path)
                report = Path(folder) / f"report-{n}.json"
                command = [FTBRIDGE, "analyze", str(path), "--report", str(report)]
                analyze.append(best_time(partial(_run_quietly, command), 1))
            print(
                f"identify {n} samples: {identify[-1]:.3f} s (static poses {averaging[-1]:.3f} s)",
                file=sys.stderr,
                flush=True,
            )
    handeye: list[float] = []
    for n in pose_sizes:
        A_B_F, A_LT_T, A_T_S = handeye_poses(n)
        handeye.append(best_time(partial(solve_global_model, A_B_F, A_LT_T, A_T_S), repeats))
        print(f"hand-eye {n} poses: {handeye[-1]:.3f} s", file=sys.stderr, flush=True)
    identify_fit = exponent(sample_sizes, identify)
    averaging_fit = exponent(sample_sizes, averaging)
    handeye_fit = exponent(pose_sizes, handeye)
    result: dict[str, Any] = {
        "identify_exponent": identify_fit["all_sizes"],
        "identify_exponent_two_largest": identify_fit["two_largest"],
        "identify_s": dict(zip(map(str, sample_sizes), identify, strict=True)),
        "static_poses_exponent": averaging_fit["all_sizes"],
        "static_poses_exponent_two_largest": averaging_fit["two_largest"],
        "static_poses_s": dict(zip(map(str, sample_sizes), averaging, strict=True)),
        "handeye_exponent": handeye_fit["all_sizes"],
        "handeye_exponent_two_largest": handeye_fit["two_largest"],
        "handeye_s": dict(zip(map(str, pose_sizes), handeye, strict=True)),
        "repeats": repeats,
        "timing": "best of repeats, data generation excluded",
    }
    if reason is None:
        analyze_fit = exponent(sample_sizes, analyze)
        result["analyze_exponent"] = analyze_fit["all_sizes"]
        result["analyze_exponent_two_largest"] = analyze_fit["two_largest"]
        result["analyze_s"] = dict(zip(map(str, sample_sizes), analyze, strict=True))
    else:
        result["analyze_exponent"] = None
        result["analyze"] = {"available": False, "reason": reason}
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--max-samples", type=float, default=1e6)
    parser.add_argument("--max-poses", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.max_samples < 30_000 or args.max_poses < 30 or args.repeats < 1:
        parser.error("need --max-samples >= 3e4, --max-poses >= 30 and --repeats >= 1")
    result = run(int(args.max_samples), args.max_poses, args.repeats)
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
