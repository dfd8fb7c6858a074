"""``ftbridge identify`` on the paper's case: streams -> dataset folder -> report."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from paper_case import PaperCell, identification_poses, paper_cell, sample_streams

from ftbridge.daemon.cli import main
from ftbridge.estimator.dataset import (
    Dataset,
    ForceTorqueTable,
    Meta,
    PoseTable,
    write_dataset,
)
from ftbridge.estimator.frames import pose_from_xyz_quat, pose_to_xyz_quat, transform_error

pytestmark = pytest.mark.offline

CELL = paper_cell()


def _pose_table(t: np.ndarray, A: np.ndarray) -> PoseTable:
    xyz, q = pose_to_xyz_quat(A)
    return PoseTable(t, xyz, q)


def write_paper_session(
    path: Path, seed: int, *, tracker: bool = True, robot: bool = True, cell: PaperCell = CELL
) -> None:
    rng = np.random.default_rng(seed)
    streams = sample_streams(cell, identification_poses(cell, rng), rng)
    dataset = Dataset(
        ft=ForceTorqueTable(streams.ft_t, streams.wrench),
        tracker=_pose_table(streams.tracker_t, streams.A_LT_T) if tracker else None,
        robot=_pose_table(streams.robot_t, streams.A_B_F) if robot else None,
        meta=Meta(tmac_to_sensor=cell.A_T_S if tracker else None),
    )
    write_dataset(dataset, path)


def _transform(report_frame: dict[str, list[float]]) -> np.ndarray:
    return pose_from_xyz_quat(report_frame["xyz"], report_frame["quat_wxyz"])


@pytest.mark.parametrize("seed", [0, 1])
def test_identify_reproduces_the_paper_case(tmp_path: Path, seed: int) -> None:
    write_paper_session(tmp_path / "session", seed)
    out = tmp_path / "out.json"
    assert main(["identify", str(tmp_path / "session"), "--json", str(out)]) == 0
    report = json.loads(out.read_text())

    payload = report["payload"]
    assert abs(payload["weight_N"] - 176.032) < 0.05
    assert np.max(np.abs(np.subtract(payload["cog_m"], CELL.payload.cog_m))) < 0.3e-3
    np.testing.assert_allclose(payload["F0_N"], CELL.payload.F0_N, atol=0.05)
    np.testing.assert_allclose(payload["M0_Nm"], CELL.payload.M0_Nm, atol=0.01)

    rot, trans = transform_error(_transform(report["frames"]["flange_to_sensor"]), CELL.A_F_S)
    assert np.degrees(rot) < 0.02
    assert trans < 0.2e-3
    rot, trans = transform_error(_transform(report["frames"]["tracker_to_base"]), CELL.A_LT_B)
    assert np.degrees(rot) < 0.02
    assert trans < 0.5e-3

    paper = report["paper_procedure"]
    assert paper["method"] == "paper"
    assert abs(paper["weight_N"] - 176.032) < 0.05
    assert report["static_poses"]["count"] == 18
    assert report["pose_source"] == "tracker"
    assert report["std_errors"]["weight_N"] > 0
    assert report["skipped_rows"] == {}


def test_robot_only_session_estimates_the_base_tilt(tmp_path: Path) -> None:
    write_paper_session(tmp_path / "s", 3, tracker=False)
    out = tmp_path / "out.json"
    assert main(["identify", str(tmp_path / "s"), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["pose_source"] == "robot"
    # robot.csv gives the flange, not the sensor: the sensor mount's rotation is then
    # absorbed as if it were part of the pose, which the report states as an assumption.
    assert any("flange_to_sensor" in a for a in report["assumptions"])
    assert report["frames"]["tracker_to_base"] is None


def test_errors_are_reported_not_raised(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s"
    write_paper_session(session, 0)
    text = (session / "ft.csv").read_text().splitlines()
    text[5] = text[5].replace(",", ",x", 1)
    (session / "ft.csv").write_text("\n".join(text) + "\n")
    assert main(["identify", str(session)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("ftbridge identify: error:")
    assert "ft.csv: line 6" in err

    assert main(["identify", str(session), "--lenient"]) == 0
    assert "skipped" in capsys.readouterr().out


def test_console_script_runs_identify(tmp_path: Path) -> None:
    write_paper_session(tmp_path / "s", 5)
    exe = Path(sys.executable).with_name("ftbridge")
    result = subprocess.run(
        [str(exe), "identify", str(tmp_path / "s"), "--json", str(tmp_path / "r.json")],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "joint least squares" in result.stdout
    assert "paper's procedure" in result.stdout
    assert json.loads((tmp_path / "r.json").read_text())["payload"]["weight_N"] > 0
