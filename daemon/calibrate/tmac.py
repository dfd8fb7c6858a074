"""``ftbridge calibrate tmac-sensor``: the T-Mac pre-calibration, ``A_T_S`` from the housing.

For each reference point of the housing (:class:`~ftbridge.estimator.housing.HousingGeometry`)
with the robot holding still: a 6D stationary measurement of the T-Mac, the ball seated in
the point's nest and measured in stationary mode, the ball off, and the T-Mac again (which
is also the next point's first T-Mac measurement). The two T-Mac poses around a point must
agree (the sensor did not move in between, within ``MOVED_MM`` and ``MOVED_DEG``); the first
is the pose at the point's instant. Then the fit with its covariance
(:func:`~ftbridge.estimator.housing.fit_tmac_to_sensor`) is reported, and stored as the
calibration's ``tmac_to_sensor`` (the next version) when a calibration exists; a payload
identified under another ``tmac_to_sensor`` is marked invalid there (``payload_invalid``:
nothing is compensated until it is identified again), and the run says so.

On a real cell an operator seats the ball and points the tracker at it (a prompt per point);
with ``--sim`` the virtual cell's world seats it (:meth:`World.place_reflector`) and the
emulator serves the same measurements over emScon on loopback.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import CalibrationError, CalibrationStore, with_tmac_to_sensor
from ftbridge.daemon.config import Config
from ftbridge.daemon.files import write_json_atomically
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.emscon_stationary import StationaryClient
from ftbridge.estimator.frames import check_transform, log_so3, transform_error
from ftbridge.estimator.housing import (
    HousingFit,
    HousingGeometry,
    fit_tmac_to_sensor,
    points_in_tmac,
)
from ftbridge.sim_devices.cell import CellAddresses, VirtualCell
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]

#: Where a run's report goes: ``<state>/calibrations/<STAMP>-tmac/REPORT``.
STAMP = "%Y%m%dT%H%M%SZ"
REPORT = "report.json"

#: The two T-Mac poses around a point farther apart than this: the sensor moved.
MOVED_MM = 0.2
MOVED_DEG = 0.02

#: Seat the ball at a reference point: ``(label, s_i in the sensor frame)``.
Seat = Callable[[str, FloatArray], object]
#: Take it off again and have the tracker on the T-Mac: ``(label)``.
Release = Callable[[str], object]


def housing_geometry(config: Config) -> HousingGeometry:
    """The reference geometry of ``[calibrate] housing_*`` (millimetres in the file)."""
    c = config.calibrate
    return HousingGeometry(
        c.housing_diameter_mm / 1e3,
        c.housing_height_mm / 1e3,
        c.housing_nest_height_mm / 1e3,
        c.housing_face_point_radius_mm / 1e3,
    )


def prompt_operator(out: TextIO, read_line: Callable[[], str]) -> tuple[Seat, Release]:
    """A person seats the ball and points the tracker at it, then back at the T-Mac: a
    prompt each, Enter when done."""

    def seat(label: str, s: FloatArray) -> None:
        mm = " ".join(f"{v * 1e3:.1f}" for v in s)
        print(f"seat the ball in nest {label} (sensor frame {mm} mm), lock on it, Enter", file=out)
        read_line()

    def release(label: str) -> None:
        print(f"{label} measured: take the ball off, lock on the T-Mac again, Enter", file=out)
        read_line()

    return seat, release


@dataclass
class _Tracker:
    client: StationaryClient
    seat: Seat
    release: Release


@contextlib.contextmanager
def open_sim_tracker(world: World) -> Iterator[_Tracker]:
    """A virtual cell in this process whose robot holds its start pose (EGM guidance)."""
    robot = EgmDriver(EgmConfig(host="127.0.0.1", port=0))
    robot.start()
    robot.set_guidance_target(world.robot_measurement(0.0))
    try:
        with VirtualCell(world, CellAddresses(egm_to=robot.address)) as cell:
            host, port = cell.emscon.address
            with StationaryClient(host, port) as client:
                yield _Tracker(
                    client,
                    lambda _label, s: world.place_reflector(s),
                    lambda _label: world.place_reflector(None),
                )
    finally:
        robot.close()


def measure_points(tracker: _Tracker, geometry: HousingGeometry, out: TextIO) -> dict[str, Any]:
    """Measure every reference point; returns ``s``, ``p`` and ``A_LT_T`` stacked."""
    labels, s_all, p_all, A_all = [], [], [], []
    # nothing moves the T-Mac between one point's second measurement and the next point's
    # first: the one measurement serves both (2N + 1 of them for N points, not 3N)
    before = tracker.client.measure_tmac()
    for label, s in geometry.points():
        tracker.seat(label, s)
        point = tracker.client.measure_point()
        tracker.release(label)
        after = tracker.client.measure_tmac()
        angle, distance = transform_error(before, after)
        if distance * 1e3 > MOVED_MM or math.degrees(angle) > MOVED_DEG:
            raise CalibrationError(
                f"point {label}: the T-Mac moved {distance * 1e3:.3f} mm / "
                f"{math.degrees(angle):.4f} deg during the measurement; hold the robot still"
            )
        labels.append(label)
        s_all.append(s)
        p_all.append(point.position_m)
        A_all.append(before)
        print(f"  {label}: point at " + " ".join(f"{v:.5f}" for v in point.position_m), file=out)
        before = after
    return {"labels": labels, "s": np.stack(s_all), "p": np.stack(p_all), "A": np.stack(A_all)}


def fit_document(fit: HousingFit, labels: list[str]) -> dict[str, Any]:
    """The report's ``fit`` entry."""
    return {
        "tmac_to_sensor": fit.A_T_S.tolist(),
        "covariance": fit.covariance.tolist(),
        "rotation_std_deg": fit.rotation_std_deg.tolist(),
        "translation_std_mm": fit.translation_std_mm.tolist(),
        "residual_rms_mm": fit.rms_mm,
        "residuals_mm": {
            label: (r * 1e3).tolist() for label, r in zip(labels, fit.residuals_m, strict=True)
        },
    }


def run_tmac_calibration(
    config: Config,
    out: TextIO,
    *,
    sim_world: World | None = None,
    read_line: Callable[[], str] = input,
) -> dict[str, Any]:
    """Measure the housing, fit ``A_T_S``, store it; returns the report.

    Raises
    ------
    CalibrationError
        The sensor moved, or the stored calibration cannot be read or replaced.
    DriverError, EstimationError
    """
    geometry = housing_geometry(config)
    store = CalibrationStore(config.state.dir)
    previous = store.load()
    if sim_world is not None:
        opened = open_sim_tracker(sim_world)
    else:
        t = config.tracker
        opened = _real_tracker(t.host, t.port, *prompt_operator(out, read_line))
    with opened as tracker:
        print(f"measuring {len(geometry.points())} reference points on the housing", file=out)
        measured = measure_points(tracker, geometry, out)
    fit = fit_tmac_to_sensor(measured["s"], points_in_tmac(measured["p"], measured["A"]))
    report: dict[str, Any] = {
        "status": "ok",
        "mode": "tmac-sensor",
        "geometry": {k: float(v) for k, v in vars(geometry).items()},
        "fit": fit_document(fit, measured["labels"]),
    }
    print(
        f"A_T^S +- {np.max(fit.rotation_std_deg):.4f} deg / "
        f"{np.max(fit.translation_std_mm):.3f} mm (1 sigma, largest axis); residual "
        f"{fit.rms_mm:.3f} mm rms over {len(measured['labels'])} points",
        file=out,
    )
    if sim_world is not None:
        angle, distance = transform_error(fit.A_T_S, sim_world.truth.A_T_S)
        error = np.concatenate(
            [
                # (w, dt) of the fit's covariance: R = exp(w) R_true, t = t_true + dt
                log_so3(fit.A_T_S[:3, :3] @ sim_world.truth.A_T_S[:3, :3].T),
                fit.A_T_S[:3, 3] - sim_world.truth.A_T_S[:3, 3],
            ]
        )
        report["truth_errors"] = {
            "rotation_deg": math.degrees(float(angle)),
            "translation_mm": float(distance) * 1e3,
            "nees": float(error @ np.linalg.solve(fit.covariance, error)),
        }
    run_dir = config.state.dir / "calibrations" / f"{time.strftime(STAMP, time.gmtime())}-tmac"
    write_json_atomically(run_dir / REPORT, report)
    print(f"report written to {run_dir / REPORT}", file=out)
    if previous is None:
        print(
            f"no calibration at {store.path} to put it in: ftbridge calibrate handeye|payload|"
            "all takes it from this report",
            file=out,
        )
        return report
    stored = store.replace(
        with_tmac_to_sensor(previous, fit.A_T_S, "calibrate tmac-sensor"),
        expected_version=previous.version,
    )
    report["calibration"] = {
        "version": stored.version,
        "id": stored.id,
        "path": str(store.path),
        "payload_invalid": stored.payload_invalid,
    }
    print(f"calibration version {stored.version} ({stored.id}) written to {store.path}", file=out)
    if stored.payload_invalid:
        print(f"warning: {stored.payload_invalid}", file=out)
    return report


@contextlib.contextmanager
def _real_tracker(host: str, port: int, seat: Seat, release: Release) -> Iterator[_Tracker]:
    with StationaryClient(host, port) as client:
        yield _Tracker(client, seat, release)


def latest_measured(state_dir: Path) -> tuple[FloatArray, Path] | None:
    """The newest ``tmac-sensor`` run's ``A_T_S`` in ``state_dir`` and its report, if any
    (for a cell whose calibration does not exist yet)."""
    runs = sorted((state_dir / "calibrations").glob(f"*-tmac/{REPORT}"))
    if not runs:
        return None
    doc = json.loads(runs[-1].read_text(encoding="utf-8"))
    return check_transform(np.asarray(doc["fit"]["tmac_to_sensor"]), "tmac_to_sensor"), runs[-1]
