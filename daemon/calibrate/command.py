"""``ftbridge calibrate handeye|payload|all``: plan, drive and solve a calibration run.

1. Open the cell (the configured devices, or with ``--sim NAME`` a virtual cell: ``ftbridge
   sim --commanded`` as a child process, the same emulators on loopback, its robot following
   EGM commands), wait for every stream, and read the current flange, T-Mac and wrench.
   The virtual cell has a process of its own so that a busy machine slows its emulators
   and this command alike instead of starving one stream behind the other's work (in one
   interpreter they share one lock: EGM went silent for over 0.5 s and the run aborted).
2. Plan the poses around the current pose within ``[calibrate]``'s limits
   (:func:`~ftbridge.estimator.calibration_plan.plan_calibration`) and print them with the
   predicted standard errors. ``--plan-only`` (the default) stops here.
3. With ``--execute`` (and ``[calibrate] allow_motion = true`` for a real robot) move
   through them (:class:`~ftbridge.daemon.calibrate.motion.MotionExecutor`). In ``all``
   the tilted poses come first; the hand-eye solution from them levels the zero point and
   the flip in the tracker frame before the robot goes there. At the zero point (modes
   ``payload`` and ``all``, ``[calibrate] excitation``) the wrist swings about each sensor
   axis (:func:`~ftbridge.estimator.calibration_plan.plan_excitation`), every stream
   recorded at its full rate, for the payload's inertia.
4. Solve (:func:`~ftbridge.estimator.calibration_solve.solve_run`; the inertia from the
   excitation with the solved payload, :func:`excitation_inertia`, stored as
   ``effects.inertial`` with its standard errors), report (standard errors,
   per-pose residuals, a PNG, the comparison with the previous calibration), write the run's
   data and report into ``<state>/calibrations/<stamp>-<mode>/`` and the calibration file
   through :class:`~ftbridge.daemon.calibration.CalibrationStore` (atomic, versioned). A
   running daemon picks the new file up (:mod:`ftbridge.daemon.runtime.calibration_watch`).

On any abort the robot holds and the old calibration file stays as it was.
``--from REC.mcap|DIR`` solves a recording or a dataset folder instead of moving.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibrate.motion import (
    CalibrationAbortedError,
    CellStreams,
    DwellRecord,
    ExcitationRecord,
    GravityCheck,
    MotionExecutor,
    MotionSettings,
)
from ftbridge.daemon.calibrate.plot import plot_residuals
from ftbridge.daemon.calibrate.tmac import latest_measured
from ftbridge.daemon.calibration import (
    Calibration,
    CalibrationError,
    CalibrationStore,
    with_tmac_to_sensor,
)
from ftbridge.daemon.children import ChildProcess, parse_sim_lines
from ftbridge.daemon.config import CalibrateSection, Config
from ftbridge.daemon.files import write_json_atomically
from ftbridge.daemon.offline.interchange import export_recording
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.tools import ToolLibrary, check_tool_name, tool_of
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.errors import ConfigError, EstimationError, PlotError
from ftbridge.estimator.calibration_plan import (
    CalibrationPlan,
    MotionBudget,
    PlanMode,
    PlanNoise,
    Prior,
    flange_targets,
    plan_calibration,
)
from ftbridge.estimator.calibration_solve import CalibrationSolution, solve_run
from ftbridge.estimator.dataset import Dataset, read_dataset, write_dataset
from ftbridge.estimator.dwell import DwellCriteria, static_poses
from ftbridge.estimator.frames import invert, log_so3
from ftbridge.estimator.global_model import PoseNoise
from ftbridge.estimator.gravity import identify_joint
from ftbridge.estimator.identification import transform_to_dict
from ftbridge.estimator.inertia_identification import (
    identify_inertia,
    inertial_effect,
    lost_fraction,
)
from ftbridge.estimator.inertial import INERTIA_PARAMETERS, InertiaFit
from ftbridge.estimator.payload import PayloadParams
from ftbridge.estimator.uncertainty import fit_covariance
from ftbridge.sim_devices.cell import CellAddresses, VirtualCell
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import Scenario, load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]

#: How long the cell's streams get to deliver their first samples.
STREAM_START_TIMEOUT_S = 10.0
#: ``--from``: a gap in a pose stream of up to this many sample steps does not end a dwell
#: window (a stalled host delivers late, not a moving robot: the stationarity test across
#: the gap still compares the poses on both sides).
FROM_GAP_FACTOR = 100.0


@dataclass(frozen=True)
class CalibrateOptions:
    """What the command line asked for (validated by the CLI)."""

    mode: PlanMode
    execute: bool = False
    #: A virtual cell in this process (with :attr:`on_sim_cell`, the tests' fault hooks).
    sim: Scenario | None = None
    #: A virtual cell as a child process: ``ftbridge sim --commanded`` of this scenario
    #: (a packaged name or a path), what ``--sim`` runs.
    sim_source: str | None = None
    sim_seed: int = 0
    source: Path | None = None
    json_path: Path | None = None
    plot: bool = True
    #: Called with the virtual cell once it runs (``--sim`` only): the place for fault
    #: injection below the devices (the emulators' fault hooks), as the abort tests do.
    on_sim_cell: Callable[[VirtualCell], object] | None = None
    #: Store the solved payload under this name in the tool library too (payload, all).
    tool: str = ""


@dataclass
class _Cell:
    streams: CellStreams
    A_T_S: FloatArray | None
    truth: World | None
    virtual: VirtualCell | None


# --- settings from [calibrate] -----------------------------------------------------------


def motion_settings(c: CalibrateSection) -> MotionSettings:
    """The executor's settings of ``[calibrate]``."""
    return MotionSettings(
        speed_m_s=c.speed_m_s,
        accel_m_s2=c.accel_m_s2,
        angular_speed_deg_s=c.angular_speed_deg_s,
        angular_accel_deg_s2=c.angular_accel_deg_s2,
        settle_window_s=c.settle_window_s,
        settle_timeout_s=c.settle_timeout_s,
        dwell_s=c.dwell_s,
        stream_timeout_s=c.stream_timeout_s,
        contact_force_N=c.contact_force_N,
    )


def plan_noise(c: CalibrateSection) -> PlanNoise:
    """The noise the predicted standard errors assume, per dwell."""
    return PlanNoise(
        force_N=c.force_noise_N,
        torque_Nm=c.torque_noise_Nm,
        ft_samples=max(1, int(c.dwell_s * c.ft_rate_hz)),
        tracker_samples=max(1, int(c.dwell_s * c.tracker_rate_hz)),
        poses=PoseNoise(
            robot_position_std_m=c.robot_position_std_mm / 1e3,
            robot_rotation_std_deg=c.robot_rotation_std_deg,
        ),
    )


def motion_budget(c: CalibrateSection) -> MotionBudget:
    """The limits and per-pose times of the plan's time estimate."""
    return MotionBudget(
        c.speed_m_s,
        c.accel_m_s2,
        c.angular_speed_deg_s,
        c.angular_accel_deg_s2,
        c.settle_window_s,
        c.dwell_s,
    )


# --- the cell ----------------------------------------------------------------------------


@contextlib.contextmanager
def _started_all(*drivers: Any) -> Iterator[None]:
    with contextlib.ExitStack() as stack:
        for driver in drivers:
            driver.start()
            stack.callback(driver.close)
        yield


@contextlib.contextmanager
def open_sim_cell(scenario: Scenario, seed: int) -> Iterator[_Cell]:
    """A virtual cell in this process, on loopback, with the drivers connected to it.

    ``scenario`` must have a commanded trajectory (:func:`commanded_scenario`).
    """
    world = World(scenario, seed)
    robot = EgmDriver(EgmConfig(host="127.0.0.1", port=0))
    robot.start()
    # The virtual controller runs EGMRunPose from its start and stops after its CommTimeout
    # without answers: answer from the first cycle on with the robot's own start pose.
    robot.set_guidance_target(world.robot_measurement(0.0))
    try:
        with VirtualCell(world, CellAddresses(egm_to=robot.address)) as cell:
            ft = NetFtDriver(
                NetFtConfig(
                    "127.0.0.1",
                    rdt_port=cell.netft.rdt_address[1],
                    http_port=cell.netft.http_address[1],
                    tcp_port=cell.netft.tcp_address[1],
                )
            )
            tracker = EmsconDriver(EmsconConfig("127.0.0.1", port=cell.emscon.address[1]))
            with _started_all(ft, tracker):
                yield _Cell(CellStreams(ft, tracker, robot), world.truth.A_T_S, world, cell)
    finally:
        robot.close()


@contextlib.contextmanager
def open_sim_process(source: str, seed: int, folder: Path) -> Iterator[_Cell]:
    """A virtual cell as a child process (``ftbridge sim --commanded``), with the drivers
    connected to it; the child dies with this process (:mod:`ftbridge.daemon.lifeline`).

    The world is rebuilt here from the same scenario and seed for its truth and the robot's
    start pose; its clock is not needed.

    Raises
    ------
    ConfigError
        When the scenario cannot be loaded.
    DemoError
        When ``ftbridge sim`` does not start.
    """
    try:
        world = World(commanded_scenario(load_scenario(source), seed), seed)
    except (OSError, ValueError) as err:
        raise ConfigError(f"--sim {source}: {err}") from err
    with contextlib.ExitStack() as stack:
        robot = EgmDriver(EgmConfig(host="127.0.0.1", port=0))
        robot.start()
        stack.callback(robot.close)
        # as in open_sim_cell: answer the controller from its first cycle on
        robot.set_guidance_target(world.robot_measurement(0.0))
        sim = ChildProcess(
            "ftbridge sim",
            [
                "sim", "--commanded", "--scenario", source, "--seed", str(seed),
                "--netft", "127.0.0.1:0", "--emscon", "127.0.0.1:0",
                "--egm-to", f"{robot.address[0]}:{robot.address[1]}",
            ],
            watch="stdout",
            ready=lambda line: line == "ready",
            log_path=folder / "sim.log",
        )  # fmt: skip
        stack.callback(sim.close)
        lines = sim.wait_ready(threading.Event())
        assert lines is not None  # only a set event returns None
        where = parse_sim_lines(lines)
        n = where.netft
        ft = NetFtDriver(
            NetFtConfig(n.host, rdt_port=n.rdt_port, http_port=n.http_port, tcp_port=n.tcp_port)
        )
        tracker = EmsconDriver(EmsconConfig(where.tracker.host, port=where.tracker.port))
        with _started_all(ft, tracker):
            streams = CellStreams(ft, tracker, robot, cell_pid=sim.process.pid)
            yield _Cell(streams, world.truth.A_T_S, world, None)


@contextlib.contextmanager
def open_real_cell(config: Config) -> Iterator[_Cell]:
    """The configured devices (the daemon must not hold them meanwhile)."""
    tracker, robot = build_pose_drivers(config)
    if tracker is None or robot is None:
        raise ConfigError(
            "calibrate needs the tracker and the robot: [tracker] enabled and [robot] enabled"
        )
    ft = build_ft_driver(config)
    with _started_all(robot, tracker, ft):
        yield _Cell(CellStreams(ft, tracker, robot), None, None, None)


# --- prior, plan, print ------------------------------------------------------------------


def make_prior(
    previous: Calibration | None,
    A_T_S: FloatArray,
    A_B_F_now: FloatArray,
    A_LT_T_now: FloatArray,
    wrench_now: FloatArray,
) -> Prior:
    """Frames and payload before the run: the previous calibration's, else guesses.

    Without a previous ``A_F_S`` the flange frame is taken as the sensor frame; without a
    previous ``A_LT_B`` it follows from the current pair,
    ``A_LT_B = A_LT_T A_T_S A_F_S^-1 A_B_F^-1``; without a previous payload the weight is
    the current force's magnitude and the rest zero.
    """
    A_F_S = previous.A_F_S if previous is not None and previous.A_F_S is not None else np.eye(4)
    if previous is not None and previous.A_LT_B is not None:
        A_LT_B = previous.A_LT_B
    else:
        A_LT_B = A_LT_T_now @ A_T_S @ invert(A_F_S) @ invert(A_B_F_now)
    if previous is not None:
        payload = previous.payload
    else:
        payload = PayloadParams(
            float(np.linalg.norm(wrench_now[:3])), np.zeros(3), np.zeros(3), np.zeros(3)
        )
    return Prior(A_F_S, A_LT_B, A_T_S, payload, payload.gravity_dir)


def plan_lines(plan: CalibrationPlan) -> list[str]:
    """The plan for a person: one line per pose, then the predicted standard errors."""
    lines = [
        f"plan ({plan.mode}): {len(plan)} poses, about {plan.motion_time_s:.0f} s of motion; "
        f"rotation-axis spread {plan.axis_spread:.2f}, gravity-direction spread "
        f"{plan.gravity_spread:.3f}"
    ]
    for i, (pose, A) in enumerate(zip(plan.poses, plan.A_B_F, strict=True)):
        p = A[:3, 3]
        lines.append(
            f"  {i + 1:2d} {pose.label:8s} tilt {pose.tilt_deg:6.1f} deg  tool "
            f"{pose.tool_rotation_deg:+6.1f} deg  flange ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m"
        )
    if plan.excitation is not None:
        e = plan.excitation
        first = {s.axis: s for s in reversed(e.swings)}  # each axis's first swing
        first = dict(sorted(first.items()))
        lines.append(
            f"  excitation at the zero point for the inertia: {e.duration_s:.1f} s of swings "
            "about the sensor X, Y, Z by "
            + ", ".join(f"{math.degrees(abs(s.amplitude_rad)):.0f}" for s in first.values())
            + " deg, peak "
            + f"{max(math.degrees(s.peak_rate_rad_s) for s in e.swings):.0f} deg/s and "
            + f"{max(math.degrees(s.peak_acceleration_rad_s2) for s in e.swings):.0f} deg/s^2"
        )
    lines.append("expected standard errors (largest axis):")
    lines += [f"  {key:22s} {value:.4g}" for key, value in plan.predicted.items()]
    return lines


def plan_document(plan: CalibrationPlan) -> dict[str, Any]:
    return {
        "mode": plan.mode,
        "poses": [
            {
                "label": p.label,
                "tilt_deg": p.tilt_deg,
                "tool_rotation_deg": p.tool_rotation_deg,
                "flange_in_base": transform_to_dict(A),
            }
            for p, A in zip(plan.poses, plan.A_B_F, strict=True)
        ],
        "predicted_std": plan.predicted,
        "axis_spread": plan.axis_spread,
        "gravity_spread": plan.gravity_spread,
        "estimated_motion_s": plan.motion_time_s,
        "excitation": (
            None
            if plan.excitation is None
            else {
                "duration_s": plan.excitation.duration_s,
                "swings": [
                    {
                        "axis": "xyz"[s.axis],
                        "amplitude_deg": math.degrees(s.amplitude_rad),
                        "frequency_hz": s.omega_rad_s / (2.0 * math.pi),
                        "peak_rate_deg_s": math.degrees(s.peak_rate_rad_s),
                        "peak_acceleration_deg_s2": math.degrees(s.peak_acceleration_rad_s2),
                    }
                    for s in plan.excitation.swings
                ],
            }
        ),
    }


# --- solve and report --------------------------------------------------------------------


def _rotation_deg(A: FloatArray, B: FloatArray) -> float:
    return float(np.degrees(np.linalg.norm(log_so3(A[:3, :3].T @ B[:3, :3]))))


def _translation_mm(A: FloatArray, B: FloatArray) -> float:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1e3)


def compare(new: Calibration, old: Calibration) -> dict[str, float]:
    """Differences between two calibrations (new minus old, sizes)."""
    out = {
        "weight_N": new.payload.weight_N - old.payload.weight_N,
        "cog_mm": float(np.linalg.norm(new.payload.cog_m - old.payload.cog_m) * 1e3),
        "F0_N": float(np.linalg.norm(new.payload.F0_N - old.payload.F0_N)),
    }
    for name in ("A_F_S", "A_LT_B"):
        a, b = getattr(new, name), getattr(old, name)
        if a is not None and b is not None:
            out[f"{name}_rotation_deg"] = _rotation_deg(a, b)
            out[f"{name}_translation_mm"] = _translation_mm(a, b)
    return out


def truth_errors(calibration: Calibration, world: World) -> dict[str, float]:
    """Errors of a calibration against a virtual cell's truth."""
    t = world.truth
    out = {
        "weight_N": abs(calibration.payload.weight_N - t.payload.weight_N),
        "cog_mm": float(np.max(np.abs(calibration.payload.cog_m - t.payload.cog_m)) * 1e3),
        "F0_N": float(np.max(np.abs(calibration.payload.F0_N - t.payload.F0_N))),
        "M0_Nm": float(np.max(np.abs(calibration.payload.M0_Nm - t.payload.M0_Nm))),
    }
    for name, true in (("A_F_S", t.A_F_S), ("A_LT_B", t.A_LT_B)):
        value = getattr(calibration, name)
        if value is not None:
            out[f"{name}_rotation_deg"] = _rotation_deg(value, true)
            out[f"{name}_translation_mm"] = _translation_mm(value, true)
    inertial = calibration.effects.get("inertial")
    if isinstance(inertial, dict) and "std_errors_kgm2" in inertial:
        J_true = np.asarray(world.scenario.payload.inertia_kgm2)
        error = np.asarray(inertial["inertia_kgm2"]) - J_true
        six = error[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]
        std = np.array([inertial["std_errors_kgm2"][k] for k in INERTIA_PARAMETERS])
        out["inertia_kgm2"] = float(np.max(np.abs(six)))
        # the largest error in its own standard errors (about 2 or less when they are right)
        out["inertia_error_in_std"] = float(np.max(np.abs(six) / std))
    return out


#: The largest share of F/T samples the swings may lose for the inertia to be fitted: the
#: largest measured with the errors still covered (bursts of 10-60 ms lost, 8 seeds of the
#: virtual cell: within two stated errors 94-100 % at 5-30 % lost).
MAX_LOST_FT_FRACTION = 0.3


def excitation_inertia(
    dataset: Dataset, solution: CalibrationSolution, A_F_S: FloatArray | None
) -> tuple[InertiaFit | None, str | None]:
    """The inertia from the excitation's samples with the solved payload, or why not.

    The static fit's errors of the centre of gravity and the offsets are fitted beside it
    (``fit_payload_errors``): the swings' angular acceleration follows their orientation.
    Swings that lost more than :data:`MAX_LOST_FT_FRACTION` of their F/T samples are not
    fitted.
    """
    if solution.payload is None:
        return None, "no payload solved in this mode"
    lost = lost_fraction(dataset.ft.t)
    if lost > MAX_LOST_FT_FRACTION:
        return None, (
            f"{100 * lost:.0f} % of the F/T samples were lost in the swings (need at most "
            f"{100 * MAX_LOST_FT_FRACTION:.0f} %): run the excitation again with the daemon "
            "alone on the machine"
        )
    try:
        fit = identify_inertia(dataset, solution.payload.payload, A_F_S, fit_payload_errors=True)
    except EstimationError as err:
        return None, str(err)
    if fit.implausible is not None:
        return fit, f"not stored: {fit.implausible}"
    return fit, None


def new_calibration(
    solution: CalibrationSolution,
    previous: Calibration | None,
    A_T_S: FloatArray,
    wrench: FloatArray,
    R_LT_S: FloatArray,
    source: str,
    inertia: InertiaFit | None = None,
) -> Calibration:
    """The calibration to store: what was solved, the rest from the previous one.

    A hand-eye run without a previous payload identifies the payload from its own poses.
    A plausible ``inertia`` (the excitation's) becomes ``effects.inertial``.
    """
    tool = invalid = ""
    covariance: FloatArray | None
    if solution.payload is not None:
        payload, covariance = solution.payload.payload, fit_covariance(solution.payload)
    elif previous is not None:
        payload, tool = previous.payload, previous.tool  # still the previous tool's
        covariance = previous.payload_covariance
        # identified under the previous A_T_S: invalid under another one
        invalid = with_tmac_to_sensor(previous, A_T_S, source).payload_invalid
    else:
        fit = identify_joint(wrench, R_LT_S)
        payload, covariance = fit.payload, fit_covariance(fit)
    gm = solution.global_model
    effects = dict(previous.effects) if previous is not None else {}
    if inertia is not None and inertia.implausible is None:
        effects["inertial"] = inertial_effect(payload, inertia)
    return Calibration(
        payload=payload,
        payload_covariance=covariance,
        A_F_S=gm.A_F_S if gm is not None else (previous.A_F_S if previous else None),
        A_LT_B=gm.A_LT_B if gm is not None else (previous.A_LT_B if previous else None),
        A_T_S=A_T_S,
        effects=effects,
        source=source,
        tool=tool,
        payload_invalid=invalid,
    )


def solution_document(solution: CalibrationSolution, labels: list[str]) -> dict[str, Any]:
    """Solved values with standard errors, and the per-pose residuals."""
    doc: dict[str, Any] = {}
    per_pose: list[dict[str, Any]] = [{"label": label} for label in labels]
    gm = solution.global_model
    if gm is not None:
        doc["flange_to_sensor"] = {
            **transform_to_dict(gm.A_F_S),
            "rotation_std_deg": gm.A_F_S_rotation_std_deg.tolist(),
            "translation_std_mm": gm.A_F_S_translation_std_mm.tolist(),
        }
        doc["tracker_to_base"] = {
            **transform_to_dict(gm.A_LT_B),
            "rotation_std_deg": gm.A_LT_B_rotation_std_deg.tolist(),
            "translation_std_mm": gm.A_LT_B_translation_std_mm.tolist(),
        }
        for row, rot, pos in zip(
            per_pose, gm.residual_rotation_deg, gm.residual_position_mm, strict=True
        ):
            row["rotation_residual_deg"] = float(rot)
            row["position_residual_mm"] = float(pos)
    fit = solution.payload
    if fit is not None:
        doc["payload"] = fit.payload.to_dict()
        doc["payload_std"] = {k: np.asarray(v).tolist() for k, v in fit.std_errors.items()}
        for row, r in zip(per_pose, fit.residuals, strict=True):
            row["force_residual_N"] = float(np.linalg.norm(r[:3]))
            row["torque_residual_Nm"] = float(np.linalg.norm(r[3:]))
    if solution.paper is not None:
        doc["paper_procedure"] = solution.paper.payload.to_dict()
    elif solution.paper_unavailable:
        doc["paper_procedure_unavailable"] = solution.paper_unavailable
    doc["per_pose"] = per_pose
    return doc


def solution_lines(solution: CalibrationSolution) -> list[str]:
    lines = []
    gm = solution.global_model
    if gm is not None:
        lines.append(
            f"A_F^S  +- {np.max(gm.A_F_S_rotation_std_deg):.4f} deg / "
            f"{np.max(gm.A_F_S_translation_std_mm):.3f} mm;  A_LT^B +- "
            f"{np.max(gm.A_LT_B_rotation_std_deg):.4f} deg / "
            f"{np.max(gm.A_LT_B_translation_std_mm):.3f} mm;  residual "
            f"{gm.rms_rotation_deg:.4f} deg / {gm.rms_position_mm:.3f} mm rms"
        )
    fit = solution.payload
    if fit is not None:
        p, se = fit.payload, fit.std_errors
        lines.append(
            f"weight {p.weight_N:.4f} N +- {float(se['weight_N']):.4f}; cog "
            + " ".join(f"{v * 1e3:.3f}" for v in p.cog_m)
            + " mm +- "
            + " ".join(f"{v * 1e3:.3f}" for v in se["cog_m"])
            + f"; residual {fit.force_rms:.3f} N / {fit.torque_rms:.4f} N*m rms"
        )
    return lines


# --- the run -----------------------------------------------------------------------------


def _stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _store_result(
    config: Config,
    options: CalibrateOptions,
    solution: CalibrationSolution,
    labels: list[str],
    wrench: FloatArray,
    A_LT_T: FloatArray,
    A_T_S: FloatArray,
    previous: Calibration | None,
    run_dir: Path,
    report: dict[str, Any],
    out: TextIO,
    inertia: InertiaFit | None = None,
) -> Calibration:
    """Report, plot and store the calibration; returns it as stored."""
    R_LT_S = (A_LT_T @ A_T_S)[:, :3, :3]
    calibration = new_calibration(
        solution,
        previous,
        A_T_S,
        wrench,
        R_LT_S,
        f"calibrate {options.mode} {run_dir}",
        inertia,
    )
    report["solution"] = solution_document(solution, labels)
    if inertia is not None:
        report["solution"]["inertia"] = inertia.to_dict()
    for line in solution_lines(solution):
        print(line, file=out)
    if inertia is not None:
        J, se = inertia.inertia_kgm2, inertia.std_errors
        print(
            "inertia about the cog (Ixx Iyy Izz Ixy Ixz Iyz) "
            + " ".join(f"{v:.4f}" for v in J[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]])
            + " kg*m^2 +- "
            + " ".join(f"{v:.4f}" for v in se)
            + f"; torque residual {inertia.torque_rms_before:.3f} -> "
            f"{inertia.torque_rms_after:.3f} N*m rms",
            file=out,
        )
    if previous is not None:
        changes = compare(calibration, previous)
        report["previous"] = {"version": previous.version, "id": previous.id, "changes": changes}
        print(
            f"against version {previous.version}: "
            + ", ".join(f"{k} {v:+.4g}" for k, v in changes.items()),
            file=out,
        )
    if options.plot:
        rows = report["solution"]["per_pose"]

        def column(key: str) -> FloatArray | None:
            return np.array([r[key] for r in rows]) if key in rows[0] else None

        try:
            report["plot"] = str(
                plot_residuals(
                    run_dir / "residuals.png",
                    labels,
                    force_N=column("force_residual_N"),
                    torque_Nm=column("torque_residual_Nm"),
                    rotation_deg=column("rotation_residual_deg"),
                    position_mm=column("position_residual_mm"),
                    title=f"ftbridge calibrate {options.mode}: per-pose residuals",
                )
            )
        except PlotError as err:
            print(f"no plot: {err}", file=out)
    if options.tool and solution.payload is not None:
        calibration = dataclasses.replace(calibration, tool=check_tool_name(options.tool))
    store = CalibrationStore(config.state.dir)
    stored = store.replace(calibration, expected_version=previous.version if previous else 0)
    if stored.tool and solution.payload is not None:
        library = ToolLibrary(config.state.dir).store(tool_of(stored, stored.tool, stored.source))
        report["tool"] = {"name": stored.tool, "library_version": library.version}
        print(f"payload stored as tool {stored.tool!r} in {config.state.dir}", file=out)
    report["calibration"] = {"version": stored.version, "id": stored.id, "path": str(store.path)}
    print(f"calibration version {stored.version} ({stored.id}) written to {store.path}", file=out)
    return stored


def _previous(config: Config, out: TextIO) -> Calibration | None:
    try:
        return CalibrationStore(config.state.dir).load()
    except CalibrationError as err:
        raise CalibrationError(
            f"the stored calibration cannot be read ({err}); fix or remove it first, "
            "so a run cannot silently replace a file nobody has checked"
        ) from err


def _write_report(options: CalibrateOptions, run_dir: Path | None, report: dict[str, Any]) -> None:
    if run_dir is not None:
        write_json_atomically(run_dir / "report.json", report)
    if options.json_path is not None:
        write_json_atomically(options.json_path, report)


def run_calibrate(config: Config, options: CalibrateOptions, out: TextIO) -> dict[str, Any]:
    """Run ``ftbridge calibrate`` (see the module docstring); returns the report.

    Raises
    ------
    ConfigError
        Moving a real robot without ``[calibrate] allow_motion = true``, or a missing
        T-Mac calibration.
    CalibrationAbortedError
        A fault during the run (the robot holds; the calibration file is unchanged; the
        report, with ``status = "aborted"``, is still written).
    EstimationError
        Poses the solve cannot use.
    """
    previous = _previous(config, out)
    if options.source is not None:
        return _solve_source(config, options, previous, out)
    c = config.calibrate
    if options.sim_source is not None and (
        options.sim is not None or options.on_sim_cell is not None
    ):
        raise ConfigError(
            "a virtual cell runs in this process (sim, on_sim_cell) or as a child (sim_source)"
        )
    simulated = options.sim is not None or options.sim_source is not None
    if options.execute and not simulated and not c.allow_motion:
        raise ConfigError(
            "moving the robot needs [calibrate] allow_motion = true in the configuration "
            "(or run with --plan-only, the default, to see the plan)"
        )
    report: dict[str, Any] = {"status": "planned", "mode": options.mode}
    with contextlib.ExitStack() as opened:
        if options.sim_source is not None:
            folder = opened.enter_context(tempfile.TemporaryDirectory(prefix="ftbridge-sim-"))
            cell_cm = open_sim_process(options.sim_source, options.sim_seed, Path(folder))
        elif options.sim is not None:
            cell_cm = open_sim_cell(options.sim, options.sim_seed)
        else:
            cell_cm = open_real_cell(config)
        cell = opened.enter_context(cell_cm)
        streams = cell.streams
        streams.wait_for_all(STREAM_START_TIMEOUT_S)
        if options.execute:
            # EGMRunPose expects an answer every cycle: hold where the robot stands while the
            # plan is made (the controller stops after its CommTimeout otherwise)
            streams.robot.set_guidance_target(streams.robot_poses.values[-1])
            streams.wait_for_guidance(STREAM_START_TIMEOUT_S, out)
        if cell.virtual is not None and options.on_sim_cell is not None:
            options.on_sim_cell(cell.virtual)
        A_T_S = cell.A_T_S
        measured = latest_measured(config.state.dir) if A_T_S is None else None
        if A_T_S is None and (previous is None or previous.A_T_S is None) and measured:
            A_T_S = measured[0]
            print(f"tmac_to_sensor from {measured[1]}", file=out)
        if A_T_S is None:
            if previous is None or previous.A_T_S is None:
                raise ConfigError(
                    "the T-Mac calibration (frames.tmac_to_sensor) is needed: measure it "
                    "with ftbridge calibrate tmac-sensor (or store it through srv/calibration)"
                )
            A_T_S = previous.A_T_S
        A_B_F0 = streams.robot_poses.values[-1]
        A_LT_T0 = streams.tracker.values[-1]
        wrench0 = np.mean(streams.ft.newest(50), axis=0)
        prior = make_prior(previous, A_T_S, A_B_F0, A_LT_T0, wrench0)
        plan = plan_calibration(
            options.mode,
            A_B_F0,
            A_LT_T0 @ A_T_S,
            prior,
            c.limits(),
            noise=plan_noise(c),
            budget=motion_budget(c),
            seed=c.seed,
            excitation=c.excitation,
        )
        report["plan"] = plan_document(plan)
        for line in plan_lines(plan):
            print(line, file=out, flush=True)
        if not options.execute:
            print("plan only: nothing moved (run with --execute to move the robot)", file=out)
            _write_report(options, None, report)
            return report
        run_dir = config.state.dir / "calibrations" / f"{_stamp()}-{options.mode}"
        try:
            records, motion_s, excited, A_F_S_used = _execute(plan, prior, streams, A_T_S, c, out)
        except CalibrationAbortedError as err:
            report["status"] = "aborted"
            report["abort"] = {"reason": err.reason, "pose": err.pose_index + 1, "detail": str(err)}
            print(f"ABORTED: {err}; the robot holds, the calibration file is unchanged", file=out)
            run_dir.mkdir(parents=True, exist_ok=True)
            write_dataset(streams.dataset(A_T_S), run_dir / "data")
            _write_report(options, run_dir, report)
            raise
        write_dataset(streams.dataset(A_T_S), run_dir / "data")
        excitation = streams.excitation_dataset(excited, A_T_S) if excited is not None else None
        if excitation is not None:  # on the device clocks, as the inertia is fitted
            write_dataset(excitation, run_dir / "excitation")
    labels = [r.label for r in records]
    wrench = np.stack([r.wrench for r in records])
    A_B_F = np.stack([r.A_B_F for r in records])
    A_LT_T = np.stack([r.A_LT_T for r in records])
    report["status"] = "ok"
    report["motion_s"] = motion_s
    report["dwells"] = [
        {
            "label": r.label,
            "t_s": [r.t_start, r.t_end],
            "ft_samples": r.n_ft,
            "tracker_samples": r.n_tracker,
            "robot_samples": r.n_robot,
        }
        for r in records
    ]
    solution = solve_run(options.mode, A_B_F, A_LT_T, wrench, A_T_S, gravity_dir=prior.gravity_dir)
    inertia: InertiaFit | None = None
    if excitation is not None:
        assert excited is not None
        gm = solution.global_model
        inertia, why = excitation_inertia(
            excitation, solution, gm.A_F_S if gm is not None else A_F_S_used
        )
        report["excitation"] = {
            "t_s": [excited.t_start, excited.t_end],
            "ft_samples": len(excitation.ft),
            "tracker_samples": len(excitation.tracker) if excitation.tracker else 0,
        }
        if why is not None:
            report["excitation"]["inertia_unavailable"] = why
            print(f"inertia from the excitation: {why}", file=out)
    stored = _store_result(
        config,
        options,
        solution,
        labels,
        wrench,
        A_LT_T,
        A_T_S,
        previous,
        run_dir,
        report,
        out,
        inertia,
    )
    if cell.truth is not None:
        report["truth_errors"] = truth_errors(stored, cell.truth)
    report["run_dir"] = str(run_dir)
    _write_report(options, run_dir, report)
    return report


def _execute(
    plan: CalibrationPlan,
    prior: Prior,
    streams: CellStreams,
    A_T_S: FloatArray,
    c: CalibrateSection,
    out: TextIO,
) -> tuple[list[DwellRecord], float, ExcitationRecord | None, FloatArray]:
    """Visit the plan's poses; in ``all`` level the zero point and flip after the tilts;
    run the excitation after the zero point's dwell.

    Returns the dwells, the time spent moving, settling and dwelling (s), the excitation
    (None without one) and the ``A_F_S`` the targets were made with last.
    """

    def progress(line: str) -> None:
        print(line, file=out, flush=True)

    executor = MotionExecutor(
        streams,
        motion_settings(c),
        c.limits(),
        A_T_S,
        GravityCheck.from_payload(prior.payload),
        progress,
    )
    p_S_start = (streams.tracker.values[-1] @ A_T_S)[:3, 3]
    n = len(plan)
    records: list[DwellRecord] = []
    targets = list(plan.A_B_F)
    A_F_S = prior.A_F_S
    excited: ExcitationRecord | None = None
    try:
        for i, pose in enumerate(plan.poses):
            if plan.mode == "all" and pose.label == "zero" and len(records) >= 3:
                # level the zero point and the flip with the hand-eye solution so far
                solved = solve_run(
                    "handeye",
                    np.stack([r.A_B_F for r in records]),
                    np.stack([r.A_LT_T for r in records]),
                    np.stack([r.wrench for r in records]),
                    A_T_S,
                ).global_model
                assert solved is not None
                better = dataclasses.replace(prior, A_F_S=solved.A_F_S, A_LT_B=solved.A_LT_B)
                A_F_S = solved.A_F_S
                targets[i:] = list(flange_targets(plan.poses[i:], p_S_start, better))
                progress("zero point and flip levelled with the hand-eye solution")
            try:
                record = executor.visit(i, pose.label, targets[i], n)
            except KeyboardInterrupt as err:
                raise executor.abort("interrupted", i, "stopped by the user (Ctrl-C)") from err
            records.append(record)
            progress(
                f"pose {i + 1}/{n} {pose.label}: {record.n_ft} F/T samples, "
                f"{_running_residual(records, A_T_S)}"
            )
            if pose.label == "zero" and plan.excitation is not None:
                try:
                    excited = executor.excite(i, pose.label, targets[i], plan.excitation, A_F_S)
                except KeyboardInterrupt as err:
                    raise executor.abort("interrupted", i, "stopped by the user (Ctrl-C)") from err
    finally:
        executor.finish()
    progress(f"motion done: {executor.motion_s:.1f} s of moves, settling and dwells")
    return records, executor.motion_s, excited, A_F_S


def _running_residual(records: list[DwellRecord], A_T_S: FloatArray) -> str:
    """The payload fit's residual on the dwells so far ("-" before it is possible)."""
    if len(records) < 4:
        return "residual so far: - (needs 4 poses)"
    R = np.stack([(r.A_LT_T @ A_T_S)[:3, :3] for r in records])
    try:
        fit = identify_joint(np.stack([r.wrench for r in records]), R)
    except EstimationError:
        return "residual so far: - (poses not yet spread)"
    return f"residual so far {fit.force_rms:.3f} N / {fit.torque_rms:.4f} N*m rms"


def _solve_source(
    config: Config, options: CalibrateOptions, previous: Calibration | None, out: TextIO
) -> dict[str, Any]:
    """``--from``: solve a recording (MCAP) or a dataset folder; nothing moves."""
    source = options.source
    assert source is not None
    with tempfile.TemporaryDirectory(prefix="ftbridge-calibrate-") as tmp:
        folder = source
        if source.is_file():
            folder = Path(tmp) / "session"
            export_recording(source, folder, calibration=previous)
        dataset = read_dataset(folder)
    poses = static_poses(dataset, DwellCriteria(gap_factor=FROM_GAP_FACTOR))
    if poses.A_B_F is None or poses.A_LT_T is None:
        raise EstimationError(
            f"{source}: a calibration needs both pose streams (tracker.csv and robot.csv)"
        )
    A_T_S = dataset.meta.tmac_to_sensor
    if A_T_S is None:
        A_T_S = previous.A_T_S if previous is not None else None
    if A_T_S is None:
        raise ConfigError(f"{source}: no tmac_to_sensor in meta.toml and none stored")
    print(f"{source}: {len(poses)} static poses", file=out)
    solution = solve_run(
        options.mode,
        poses.A_B_F,
        poses.A_LT_T,
        poses.wrench,
        A_T_S,
        gravity_dir=dataset.meta.gravity_in_tracker,
    )
    report: dict[str, Any] = {"status": "ok", "mode": options.mode, "source": str(source)}
    run_dir = config.state.dir / "calibrations" / f"{_stamp()}-{options.mode}-from"
    run_dir.mkdir(parents=True, exist_ok=True)
    labels = [f"pose-{i + 1}" for i in range(len(poses))]
    _store_result(
        config,
        options,
        solution,
        labels,
        poses.wrench,
        poses.A_LT_T,
        A_T_S,
        previous,
        run_dir,
        report,
        out,
    )
    report["run_dir"] = str(run_dir)
    _write_report(options, run_dir, report)
    return report
