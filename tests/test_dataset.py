"""Dataset interchange layout: literal files for every rule, round trips, garbage input."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.errors import DatasetError
from ftbridge.estimator.dataset import (
    Dataset,
    ForceTorqueTable,
    Meta,
    PoseTable,
    SkippedRow,
    read_dataset,
    write_dataset,
)
from ftbridge.estimator.frames import (
    make_transform,
    matrix_to_quat_wxyz,
    pose_from_xyz_quat,
    random_rotation,
)

pytestmark = pytest.mark.offline

FT_HEADER = "t,fx,fy,fz,tx,ty,tz\n"
POSE_HEADER = "t,x,y,z,qw,qx,qy,qz\n"
FT_ROWS = "0.0,1,2,3,0.1,0.2,0.3\n0.5,1,2,3,0.1,0.2,0.3\n1.0,1,2,3,0.1,0.2,0.3\n"
POSE_ROWS = "0.0,1,2,3,1,0,0,0\n0.4,1,2,3,1,0,0,0\n0.8,1,2,3,0,1,0,0\n"
FloatArray = NDArray[np.float64]
PROPERTY_SETTINGS = settings(
    derandomize=True,
    deadline=None,
    max_examples=100,
    suppress_health_check=[HealthCheck.too_slow],
)


def session(folder: Path, **files: str | bytes) -> Path:
    """Write a session folder; keyword ``ft`` becomes ``ft.csv``, ``meta`` ``meta.toml``."""
    folder.mkdir(parents=True, exist_ok=True)
    for key, content in files.items():
        name = "meta.toml" if key == "meta" else f"{key}.csv"
        data = content.encode() if isinstance(content, str) else content
        (folder / name).write_bytes(data)
    return folder


def valid(folder: Path, **files: str | bytes) -> Path:
    """A valid ft + tracker session, with ``files`` replacing or adding files."""
    contents: dict[str, str | bytes] = {
        "ft": FT_HEADER + FT_ROWS,
        "tracker": POSE_HEADER + POSE_ROWS,
    }
    contents.update(files)
    return session(folder, **contents)


# ---------------------------------------------------------------------------------------------
# Reading valid sessions
# ---------------------------------------------------------------------------------------------


def test_reads_a_minimal_session(tmp_path: Path) -> None:
    ds = read_dataset(valid(tmp_path))
    np.testing.assert_array_equal(ds.ft.t, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(ds.ft.wrench[1], [1, 2, 3, 0.1, 0.2, 0.3])
    assert ds.ft.temp_c is None
    assert ds.robot is None
    assert ds.tracker is not None
    np.testing.assert_array_equal(ds.tracker.xyz[2], [1, 2, 3])
    np.testing.assert_array_equal(ds.tracker.q_wxyz[2], [0, 1, 0, 0])
    assert ds.meta.tmac_to_sensor is None
    assert ds.meta.flange_to_sensor is None
    np.testing.assert_array_equal(ds.meta.gravity_in_tracker, [0, 0, -1])
    assert ds.skipped == ()


def test_reads_optional_columns_in_any_order_with_crlf_and_bom(tmp_path: Path) -> None:
    ft = "\ufefftemp_c, tz,ty,tx,fz,fy,fx,t\r\n25.5,6,5,4,3,2,1,0\r\n25.75,6,5,4,3,2,1,0.001\r\n"
    robot = (
        "j6,j5,j4,j3,j2,j1,qz,qy,qx,qw,z,y,x,t\n"
        "60,50,40,30,20,10,0,0,0,1,0.3,0.2,0.1,0\n"
        "61,51,41,31,21,11,0,0,1,0,0.3,0.2,0.1,0.001\n"
    )
    ds = read_dataset(session(tmp_path, ft=ft, robot=robot))
    np.testing.assert_array_equal(ds.ft.wrench[0], [1, 2, 3, 4, 5, 6])
    assert ds.ft.temp_c is not None
    np.testing.assert_array_equal(ds.ft.temp_c, [25.5, 25.75])
    assert ds.tracker is None
    assert ds.robot is not None
    assert ds.robot.joints_deg is not None
    np.testing.assert_array_equal(ds.robot.joints_deg[1], [11, 21, 31, 41, 51, 61])
    np.testing.assert_array_equal(ds.robot.xyz[0], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(ds.robot.q_wxyz[1], [0, 1, 0, 0])


def test_pose_table_gives_transforms(tmp_path: Path) -> None:
    ds = read_dataset(valid(tmp_path))
    assert ds.tracker is not None
    A = ds.tracker.transforms()
    assert A.shape == (3, 4, 4)
    np.testing.assert_allclose(A[2, :3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_array_equal(A[:, :3, 3], [[1, 2, 3]] * 3)


def test_near_unit_quaternions_are_normalised(tmp_path: Path) -> None:
    tracker = POSE_HEADER + "0,0,0,0,1.0009,0,0,0\n1,0,0,0,0,0.6,0.8,0.0002\n"
    ds = read_dataset(valid(tmp_path, tracker=tracker))
    assert ds.tracker is not None
    np.testing.assert_allclose(np.linalg.norm(ds.tracker.q_wxyz, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ds.tracker.q_wxyz[0], [1, 0, 0, 0])


def test_reads_meta_toml(tmp_path: Path) -> None:
    meta = (
        "[frames]\n"
        "tmac_to_sensor = { xyz = [0.15, 0.05, -0.1], quat_wxyz = [0, 0, 0, 1] }\n"
        "flange_to_sensor = { xyz = [0, 0, 0.045], quat_wxyz = [1.0, 0.0, 0.0, 0.0] }\n"
        "gravity_in_tracker = [0.0, 0.6, -0.8]\n"
    )
    ds = read_dataset(valid(tmp_path, meta=meta))
    expected_T = make_transform(np.diag([-1.0, -1.0, 1.0]), [0.15, 0.05, -0.1])
    assert ds.meta.tmac_to_sensor is not None
    np.testing.assert_allclose(ds.meta.tmac_to_sensor, expected_T, atol=1e-15)
    np.testing.assert_array_equal(
        ds.meta.flange_to_sensor, make_transform(np.eye(3), [0, 0, 0.045])
    )
    np.testing.assert_array_equal(ds.meta.gravity_in_tracker, [0.0, 0.6, -0.8])


def test_tables_are_read_only(tmp_path: Path) -> None:
    ds = read_dataset(valid(tmp_path))
    with pytest.raises(ValueError, match="read-only"):
        ds.ft.wrench[0, 0] = 0.0


# ---------------------------------------------------------------------------------------------
# Every error path, each with a literal file
# ---------------------------------------------------------------------------------------------

ErrorCase = tuple[str, str | bytes, list[str]]

ROW_ERRORS: dict[str, tuple[str, str, list[str]]] = {
    "non-numeric cell": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n0.1,1,abc,3,4,5,6\n",
        ["ft.csv: line 3 (data row 2), column 'fy'", "not a number: 'abc'"],
    ),
    "empty cell": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,3,4,,6\n",
        ["line 3 (data row 2), column 'ty'", "not a number: ''"],
    ),
    "too few fields": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5\n",
        ["ft.csv: line 2 (data row 1)", "expected 7 comma-separated fields, found 6"],
    ),
    "too many fields": (
        "tracker",
        POSE_HEADER + "0,1,2,3,1,0,0,0,9\n",
        ["tracker.csv: line 2 (data row 1)", "expected 8 comma-separated fields, found 9"],
    ),
    "empty line": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n\n1,1,2,3,4,5,6\n",
        ["ft.csv: line 3 (data row 2)", "empty line"],
    ),
    "descending t": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n1,1,2,3,4,5,6\n0.5,1,2,3,4,5,6\n",
        ["ft.csv: line 4 (data row 3), column 't'", "t = 0.5 does not exceed the t = 1.0"],
    ),
    "equal t": (
        "tracker",
        POSE_HEADER + "0,1,2,3,1,0,0,0\n0,1,2,3,1,0,0,0\n",
        ["tracker.csv: line 3 (data row 2), column 't'", "ascend strictly"],
    ),
    "NaN": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,nan,4,5,6\n",
        ["ft.csv: line 3 (data row 2), column 'fz'", "NaN is not allowed"],
    ),
    "infinity": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,-inf\n",
        ["ft.csv: line 2 (data row 1), column 'tz'", "infinity is not allowed"],
    ),
    "overflowing number": (
        "ft",
        FT_HEADER + "0,1,2,3,4,5,6\n1,1e999,2,3,4,5,6\n",
        ["line 3 (data row 2), column 'fx'", "infinity"],
    ),
    "non-unit quaternion": (
        "tracker",
        POSE_HEADER + "0,1,2,3,1,0,0,0\n0.5,1,2,3,1.002,0,0,0\n",
        ["tracker.csv: line 3 (data row 2), column 'qw,qx,qy,qz'", "norm 1.002 is not 1"],
    ),
    "huge quaternion": (
        "tracker",
        POSE_HEADER + "0,1,2,3,1e200,0,0,0\n",
        ["tracker.csv: line 2 (data row 1), column 'qw,qx,qy,qz'", "norm inf is not 1"],
    ),
    "temperature NaN": (
        "ft",
        "t,fx,fy,fz,tx,ty,tz,temp_c\n0,1,2,3,4,5,6,NaN\n",
        ["ft.csv: line 2 (data row 1), column 'temp_c'", "NaN"],
    ),
    "robot joint not a number": (
        "robot",
        POSE_HEADER.strip() + ",j1,j2,j3,j4,j5,j6\n0,1,2,3,1,0,0,0,1,2,3,4,5,6\n"
        "0.5,1,2,3,1,0,0,0,1,2,3,4,five,6\n",
        ["robot.csv: line 3 (data row 2), column 'j5'", "'five'"],
    ),
}

HEADER_ERRORS: dict[str, ErrorCase] = {
    "missing column": ("ft", "t,fx,fy,fz,tx,ty\n0,1,2,3,4,5\n", ["missing required columns tz"]),
    "unknown column": (
        "ft",
        FT_HEADER.strip() + ",humidity\n0,1,2,3,4,5,6,50\n",
        ["column 8 'humidity': unknown column"],
    ),
    "joints in tracker": (
        "tracker",
        POSE_HEADER.strip() + ",j1\n0,1,2,3,1,0,0,0,5\n",
        ["tracker.csv: line 1 (header), column 9 'j1': unknown column"],
    ),
    "duplicate column": (
        "tracker",
        "t,x,y,z,qw,qx,qy,qz,x\n0,1,2,3,1,0,0,0,1\n",
        ["duplicate columns x"],
    ),
    "some joints only": (
        "robot",
        POSE_HEADER.strip() + ",j1,j2,j3\n0,1,2,3,1,0,0,0,1,2,3\n",
        ["all together or not at all", "missing j4, j5, j6"],
    ),
    "empty file": ("ft", "", ["ft.csv: line 1 (header): empty"]),
    "header only": ("ft", FT_HEADER, ["ft.csv: no data rows"]),
    "not UTF-8": ("ft", b"t,fx,fy,fz,tx,ty,tz\n0,1,2,3,4,5,\xff\n", ["ft.csv: not UTF-8"]),
}


@pytest.mark.parametrize("case", list(ROW_ERRORS) + list(HEADER_ERRORS))
def test_bad_input_raises_naming_file_row_and_column(tmp_path: Path, case: str) -> None:
    file, content, fragments = {**ROW_ERRORS, **HEADER_ERRORS}[case]
    folder = valid(tmp_path, **{file: content})
    with pytest.raises(DatasetError) as excinfo:
        read_dataset(folder)
    message = str(excinfo.value)
    assert str(tmp_path) in message
    for fragment in fragments:
        assert fragment in message


@pytest.mark.parametrize("case", list(ROW_ERRORS))
def test_lenient_read_skips_and_records_the_bad_row(tmp_path: Path, case: str) -> None:
    file, content, fragments = ROW_ERRORS[case]
    n_data_rows = content.count("\n") - 1
    names = content.split("\n", 1)[0].split(",")
    cells = {"t": "9", "qw": "1", "qx": "0", "qy": "0", "qz": "0"}
    good_row = ",".join(cells.get(name, "1") for name in names) + "\n"
    # long enough streams to overlap whatever is left of the bad file
    wide = {"ft": FT_HEADER + "0,1,2,3,4,5,6\n100,1,2,3,4,5,6\n"}
    wide["tracker"] = POSE_HEADER + "0,1,2,3,1,0,0,0\n100,1,2,3,1,0,0,0\n"
    # a good row after the bad one, so that there is something left to read
    wide[file] = content + good_row
    ds = read_dataset(valid(tmp_path, **wide), on_bad_row="skip")
    (skipped,) = ds.skipped
    assert skipped.file == f"{file}.csv"
    assert skipped.line == skipped.row + 1
    assert fragments[-1] in skipped.reason
    assert fragments[0].removeprefix(f"{file}.csv: ") in str(skipped)
    table = {"ft": ds.ft, "tracker": ds.tracker, "robot": ds.robot}[file]
    assert table is not None
    assert len(table) == n_data_rows  # all rows but the bad one, plus the good row added
    assert ds.skipped_by_file() == {f"{file}.csv": 1}


def test_strict_error_counts_the_further_bad_rows(tmp_path: Path) -> None:
    ft = FT_HEADER + "0,1,2,3,4,5,6\n0.1,x,2,3,4,5,6\n0.2,1,2,3,4,5\n0.3,1,2,3,4,5,nan\n"
    with pytest.raises(DatasetError, match=r"line 3 \(data row 2\).*\(2 more bad rows follow\)"):
        read_dataset(valid(tmp_path, ft=ft))


def test_lenient_read_records_every_skipped_row_in_order(tmp_path: Path) -> None:
    ft = (
        FT_HEADER + "0,1,2,3,4,5,6\n"
        "0.1,x,2,3,4,5,6\n"  # line 3: not a number
        "0.2,1,2,3,4,5,6\n"
        "0.15,1,2,3,4,5,6\n"  # line 5: t out of order
        "\n"  # line 6: empty
        "0.3,1,2,3,4,5,inf\n"  # line 7: infinity
        "0.4,1,2,3,4,5,6\n"
    )
    tracker = POSE_HEADER + "0,0,0,0,1,0,0,0\n0.2,0,0,0,0.5,0,0,0\n0.4,0,0,0,0,1,0,0\n"
    ds = read_dataset(valid(tmp_path, ft=ft, tracker=tracker), on_bad_row="skip")
    assert [(s.file, s.line, s.row, s.column) for s in ds.skipped] == [
        ("ft.csv", 3, 2, "fx"),
        ("ft.csv", 5, 4, "t"),
        ("ft.csv", 6, 5, None),
        ("ft.csv", 7, 6, "tz"),
        ("tracker.csv", 3, 2, "qw,qx,qy,qz"),
    ]
    np.testing.assert_array_equal(ds.ft.t, [0.0, 0.2, 0.4])
    assert ds.tracker is not None
    np.testing.assert_array_equal(ds.tracker.t, [0.0, 0.4])
    assert ds.skipped_by_file() == {"ft.csv": 4, "tracker.csv": 1}


def test_lenient_read_raises_when_no_row_is_valid(tmp_path: Path) -> None:
    ft = FT_HEADER + "0,x,2,3,4,5,6\n1,1,2,3,4,5\n"
    with pytest.raises(DatasetError, match="none of the 2 data rows is valid"):
        read_dataset(valid(tmp_path, ft=ft), on_bad_row="skip")


@pytest.mark.parametrize("case", list(HEADER_ERRORS))
def test_lenient_read_still_raises_for_header_errors(tmp_path: Path, case: str) -> None:
    file, content, fragments = HEADER_ERRORS[case]
    with pytest.raises(DatasetError, match=re.escape(fragments[0])):
        read_dataset(valid(tmp_path, **{file: content}), on_bad_row="skip")


def test_bisection_finds_scattered_bad_rows_in_a_large_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 5000
    table = np.column_stack([np.arange(n) * 1e-3, rng.normal(size=(n, 6))])
    lines = [",".join(repr(float(x)) for x in row) for row in table]
    bad = sorted(rng.choice(n, size=12, replace=False).tolist())
    for i in bad:
        lines[i] = lines[i].replace(",", ",?", 1)
    tracker = POSE_HEADER + "0,0,0,0,1,0,0,0\n"
    ds = read_dataset(
        valid(tmp_path, ft=FT_HEADER + "\n".join(lines) + "\n", tracker=tracker),
        on_bad_row="skip",
    )
    assert [s.row - 1 for s in ds.skipped] == bad
    keep = np.setdiff1d(np.arange(n), bad)
    np.testing.assert_array_equal(ds.ft.t, table[keep, 0])
    np.testing.assert_array_equal(ds.ft.wrench, table[keep, 1:])


def test_missing_ft_csv(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"ft\.csv is missing"):
        read_dataset(session(tmp_path, tracker=POSE_HEADER + POSE_ROWS))


def test_no_pose_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"neither tracker\.csv nor robot\.csv exists"):
        read_dataset(session(tmp_path, ft=FT_HEADER + FT_ROWS))


def test_not_a_folder(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a folder"):
        read_dataset(tmp_path / "nowhere")


def test_empty_time_overlap(tmp_path: Path) -> None:
    tracker = POSE_HEADER + "5,0,0,0,1,0,0,0\n6,0,0,0,1,0,0,0\n"
    with pytest.raises(DatasetError, match="no time in common") as excinfo:
        read_dataset(valid(tmp_path, tracker=tracker))
    assert "ft.csv covers [0.0, 1.0] s" in str(excinfo.value)
    assert "tracker.csv covers [5.0, 6.0] s" in str(excinfo.value)


def test_empty_time_overlap_between_the_pose_streams(tmp_path: Path) -> None:
    tracker = POSE_HEADER + "0,0,0,0,1,0,0,0\n0.4,0,0,0,1,0,0,0\n"
    robot = POSE_HEADER + "0.6,0,0,0,1,0,0,0\n1,0,0,0,1,0,0,0\n"
    with pytest.raises(DatasetError, match=r"robot\.csv covers"):
        read_dataset(valid(tmp_path, tracker=tracker, robot=robot))


def test_bad_on_bad_row_argument(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="on_bad_row"):
        read_dataset(valid(tmp_path), on_bad_row="ignore")  # type: ignore[arg-type]


META_ERRORS = {
    "TOML syntax": (
        "[frames]\ngravity_in_tracker = [0, 0, -1]\ntmac_to_sensor == 3\n",
        ["invalid TOML", "line 3, column"],
    ),
    "unknown key": ("[frames]\ntracker_to_base = [0, 0, 0]\n", ["frames.tracker_to_base"]),
    "frames not a table": ("frames = 3\n", ["frames: expected a table, got 3"]),
    "xyz too short": (
        "[frames]\ntmac_to_sensor = { xyz = [0, 0], quat_wxyz = [1, 0, 0, 0] }\n",
        ["frames.tmac_to_sensor.xyz: expected a list of 3 numbers"],
    ),
    "quaternion not unit": (
        "[frames]\nflange_to_sensor = { xyz = [0, 0, 0], quat_wxyz = [1, 0.1, 0, 0] }\n",
        ["frames.flange_to_sensor: quat_wxyz is not of unit length"],
    ),
    "missing quaternion": (
        "[frames]\nflange_to_sensor = { xyz = [0, 0, 0] }\n",
        ["frames.flange_to_sensor.quat_wxyz: missing"],
    ),
    "transform not a table": (
        "[frames]\ntmac_to_sensor = [1, 0, 0, 0]\n",
        ["frames.tmac_to_sensor: expected"],
    ),
    "boolean": ("[frames]\ngravity_in_tracker = [0, 0, true]\n", ["[2]: expected a number"]),
    "string": ("[frames]\ngravity_in_tracker = '0 0 -1'\n", ["3 numbers"]),
    "gravity not unit": ("[frames]\ngravity_in_tracker = [0, 0, -9.81]\n", ["unit length"]),
    "gravity NaN": (
        "[frames]\ngravity_in_tracker = [0, 0, nan]\n",
        ["[2]: expected a finite number"],
    ),
    "unknown table": ("[frame]\n", ["frame: unknown key (did you mean 'frames'?)"]),
    "unknown ft frame": ("[ft]\nframe = 'flange'\n", ["ft.frame: expected one of 'sensor'"]),
    "unknown ft key": ("[ft]\nframe = 'base'\npoint = [0, 0, 0]\n", ["ft.point: unknown key"]),
    "ft moment point": ("[ft]\nmoment_point = [0, 0]\n", ["ft.moment_point"]),
    "base frame without flange_to_sensor": (
        "[ft]\nframe = 'base'\n",
        ["ft.frame = 'base' needs robot.csv and [frames] flange_to_sensor"],
    ),
}


@pytest.mark.parametrize("case", list(META_ERRORS))
def test_malformed_meta_toml(tmp_path: Path, case: str) -> None:
    content, fragments = META_ERRORS[case]
    with pytest.raises(DatasetError) as excinfo:
        read_dataset(valid(tmp_path, meta=content), on_bad_row="skip")
    message = str(excinfo.value)
    assert "meta.toml" in message
    for fragment in fragments:
        assert fragment in message


# ---------------------------------------------------------------------------------------------
# Construction checks
# ---------------------------------------------------------------------------------------------


def test_tables_check_their_shapes_and_order() -> None:
    with pytest.raises(ValueError, match=r"ft.wrench must have shape \(N, 6\)"):
        ForceTorqueTable(np.zeros(2), np.zeros((2, 5)))
    with pytest.raises(ValueError, match="ascend strictly"):
        ForceTorqueTable(np.array([0.0, 0.0]), np.zeros((2, 6)))
    with pytest.raises(ValueError, match="wrench has 3 rows, t has 2"):
        ForceTorqueTable(np.array([0.0, 1.0]), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="NaN or infinity"):
        PoseTable(np.array([0.0]), np.array([[np.nan, 0, 0]]), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="unit length"):
        PoseTable(np.array([0.0]), np.zeros((1, 3)), np.array([[2.0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="unit length"):
        Meta(gravity_in_tracker=np.array([0.0, 0.0, 1e300]))
    with pytest.raises(ValueError, match="at least one row"):
        PoseTable(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))


def test_dataset_needs_a_pose_stream_that_overlaps_in_time() -> None:
    ft = ForceTorqueTable(np.array([0.0, 1.0]), np.zeros((2, 6)))
    pose = PoseTable(np.array([2.0]), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="tracker or a robot"):
        Dataset(ft)
    with pytest.raises(ValueError, match="no time in common"):
        Dataset(ft, robot=pose)
    joints = PoseTable(
        np.array([0.5]), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 6))
    )
    with pytest.raises(ValueError, match="no joint angles"):
        Dataset(ft, tracker=joints)


def test_meta_checks_transforms() -> None:
    with pytest.raises(ValueError, match="last row"):
        Meta(tmac_to_sensor=np.zeros((4, 4)))
    with pytest.raises(ValueError, match=r"one \(4, 4\) transform"):
        Meta(flange_to_sensor=np.stack([np.eye(4)] * 2))


def test_skipped_row_describes_itself() -> None:
    row = SkippedRow("ft.csv", 12, 11, "fx", "not a number: 'a'")
    assert str(row) == "ft.csv: line 12 (data row 11), column 'fx': not a number: 'a'"
    assert row.describe("/data/s1/ft.csv").startswith("/data/s1/ft.csv: line 12")


# ---------------------------------------------------------------------------------------------
# Writing and round trips
# ---------------------------------------------------------------------------------------------


def test_write_replaces_the_layout_files_and_keeps_other_files(tmp_path: Path) -> None:
    folder = valid(tmp_path, robot=POSE_HEADER + POSE_ROWS)
    (folder / "notes.txt").write_text("keep me")
    ds = read_dataset(folder)
    write_dataset(Dataset(ds.ft, robot=ds.robot), folder)
    assert not (folder / "tracker.csv").exists()
    assert (folder / "notes.txt").read_text() == "keep me"
    again = read_dataset(folder)
    assert again.tracker is None
    assert again.robot is not None
    np.testing.assert_array_equal(again.robot.q_wxyz, ds.robot.q_wxyz)  # type: ignore[union-attr]


def _meta_transform(draw: st.DrawFn, rng: np.random.Generator) -> FloatArray:
    xyz = draw(st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3))
    return make_transform(random_rotation(rng), xyz)


finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def datasets(draw: st.DrawFn) -> Dataset:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    times = st.lists(finite, min_size=1, max_size=12, unique=True)
    t_ft = np.sort(draw(times))
    n = t_ft.size

    def column_block(rows: int, width: int) -> FloatArray:
        cells = draw(st.lists(finite, min_size=rows * width, max_size=rows * width))
        return np.array(cells, dtype=np.float64).reshape(rows, width)

    temp = column_block(n, 1)[:, 0] if draw(st.booleans()) else None
    ft = ForceTorqueTable(t_ft, column_block(n, 6), temp)

    def pose_table(with_joints: bool) -> PoseTable:
        # the first ft time stamp is in every stream, so the streams overlap in time
        t = np.sort(np.unique(np.append(draw(times), t_ft[0])))
        q = matrix_to_quat_wxyz(random_rotation(rng, t.size)) * rng.choice([-1.0, 1.0], (t.size, 1))
        joints = column_block(t.size, 6) if with_joints else None
        return PoseTable(t, column_block(t.size, 3), q, joints)

    which = draw(st.sampled_from(["tracker", "robot", "both"]))
    tracker = pose_table(False) if which != "robot" else None
    robot = pose_table(draw(st.booleans())) if which != "tracker" else None
    g = rng.normal(size=3)
    meta = Meta(
        _meta_transform(draw, rng) if draw(st.booleans()) else None,
        _meta_transform(draw, rng) if draw(st.booleans()) else None,
        g / np.linalg.norm(g),
    )
    return Dataset(ft, tracker, robot, meta)


def _assert_same_pose(a: PoseTable | None, b: PoseTable | None) -> None:
    assert (a is None) == (b is None)
    if a is not None and b is not None:
        for name in ("t", "xyz", "q_wxyz", "joints_deg"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), name
            if x is not None:
                assert x.tobytes() == y.tobytes(), name


@PROPERTY_SETTINGS
@given(datasets())
def test_write_then_read_round_trips_exactly(ds: Dataset) -> None:
    with tempfile.TemporaryDirectory() as folder:
        write_dataset(ds, folder)
        back = read_dataset(folder)
    # bytes, not values: -0.0 and subnormals must come back as they were
    assert back.ft.t.tobytes() == ds.ft.t.tobytes()
    assert back.ft.wrench.tobytes() == ds.ft.wrench.tobytes()
    assert (back.ft.temp_c is None) == (ds.ft.temp_c is None)
    if ds.ft.temp_c is not None:
        assert back.ft.temp_c is not None
        assert back.ft.temp_c.tobytes() == ds.ft.temp_c.tobytes()
    _assert_same_pose(back.tracker, ds.tracker)
    _assert_same_pose(back.robot, ds.robot)
    assert back.meta.gravity_in_tracker.tobytes() == ds.meta.gravity_in_tracker.tobytes()
    for name in ("tmac_to_sensor", "flange_to_sensor"):
        A, B = getattr(ds.meta, name), getattr(back.meta, name)
        assert (A is None) == (B is None)
        if A is not None:
            # stored as position + quaternion: the translation is exact, the rotation to 1 ulp
            assert B[:3, 3].tobytes() == A[:3, 3].tobytes()
            np.testing.assert_allclose(B, A, rtol=0, atol=1e-15)
    assert back.skipped == ()


def test_round_trip_of_a_pose_table_built_from_transforms(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    A = make_transform(random_rotation(rng, 50), rng.normal(size=(50, 3)))
    xyz, q = A[:, :3, 3], matrix_to_quat_wxyz(A[:, :3, :3])
    ft = ForceTorqueTable(np.arange(50.0), rng.normal(size=(50, 6)))
    write_dataset(Dataset(ft, tracker=PoseTable(np.arange(50.0), xyz, q)), tmp_path)
    back = read_dataset(tmp_path)
    assert back.tracker is not None
    np.testing.assert_allclose(back.tracker.transforms(), A, atol=1e-15)
    np.testing.assert_array_equal(back.tracker.transforms(), pose_from_xyz_quat(xyz, q))


# ---------------------------------------------------------------------------------------------
# Garbage never raises anything but DatasetError
# ---------------------------------------------------------------------------------------------

TOKENS = [
    "0", "1", "-2.5", "1e3", "1e200", ".5", "+7", "1.", "1e999", "nan", "-inf", "",
    " ", "x", "0x10", "1_0", "\u0663", "\x00", "\r", "\t1", "1e", "--1", "\x85",
]  # fmt: skip
HEADERS = [FT_HEADER, POSE_HEADER, "t,fx,fy,fz,tx,ty,tz,temp_c\n", "t,fx\n", "", ",\n"]


@st.composite
def garbage_csv(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["rows", "text", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "text":
        return draw(st.text(alphabet=st.characters(codec="utf-8"), max_size=200)).encode()
    rows = draw(
        st.lists(
            st.lists(st.sampled_from(TOKENS), min_size=0, max_size=9).map(",".join),
            max_size=8,
        )
    )
    end = draw(st.sampled_from(["\n", "\r\n", "", "\n\n"]))
    return (draw(st.sampled_from(HEADERS)) + "\n".join(rows) + end).encode()


@PROPERTY_SETTINGS
@given(
    garbage_csv(), st.sampled_from(["ft", "tracker", "meta"]), st.sampled_from(["raise", "skip"])
)
def test_garbage_raises_only_dataset_error(content: bytes, file: str, on_bad_row: str) -> None:
    with tempfile.TemporaryDirectory() as folder:
        valid(Path(folder), **{file: content})
        try:
            ds = read_dataset(folder, on_bad_row=on_bad_row)  # type: ignore[arg-type]
        except DatasetError:
            return
    # what was read is a valid dataset: every table strictly ascending and finite
    assert np.all(ds.ft.t[1:] > ds.ft.t[:-1])
    assert np.all(np.isfinite(ds.ft.wrench))


# ---------------------------------------------------------------------------------------------
# A wrench recorded in another frame ([ft] of meta.toml)
# ---------------------------------------------------------------------------------------------

#: The sensor turns at a constant rate about one fixed axis: its rotation between any two
#: samples is exactly the interpolation on SO(3), so the truth at the wrench's own times is
#: known in closed form whatever the pose stream's times.
SPIN_AXIS = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
SPIN_RATE = 0.7  # rad/s


def spin(t: FloatArray) -> FloatArray:
    """Rodrigues: R(t) = I + sin(a) K + (1 - cos(a)) K^2, a = rate t, K = [axis]x."""
    K = np.array(
        [
            [0.0, -SPIN_AXIS[2], SPIN_AXIS[1]],
            [SPIN_AXIS[2], 0.0, -SPIN_AXIS[0]],
            [-SPIN_AXIS[1], SPIN_AXIS[0], 0.0],
        ]
    )
    a = SPIN_RATE * np.asarray(t)[:, None, None]
    R: FloatArray = np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)
    return R


def turned_session(
    folder: Path, frame: str, moment_point: FloatArray
) -> tuple[Path, FloatArray, FloatArray]:
    """A session whose ft.csv holds a known sensor-frame wrench expressed in ``frame`` about
    ``moment_point``; the pose stream is sampled at other times than the wrench."""
    rng = np.random.default_rng(7)
    t_ft = np.linspace(0.0, 4.0, 401)
    wrench_S = rng.normal(size=(t_ft.size, 6)) * [20, 20, 20, 2, 2, 2]  # about the origin
    R_P_S = random_rotation(rng)  # the sensor in the flange (or T-Mac) frame
    R_X_S = spin(t_ft) @ R_P_S  # the sensor in base/tracker: the flange spins
    force_X = np.einsum("nij,nj->ni", R_X_S, wrench_S[:, :3])
    # the moment about p: M_p = M_o - p x F
    moment_p_S = wrench_S[:, 3:] - np.cross(moment_point, wrench_S[:, :3])
    moment_X = np.einsum("nij,nj->ni", R_X_S, moment_p_S)
    t_pose = np.linspace(-0.013, 4.2, 97)  # other instants, beyond the wrench at both ends
    q = matrix_to_quat_wxyz(spin(t_pose))
    pose = PoseTable(t_pose, np.zeros((t_pose.size, 3)), q)
    A_P_S = make_transform(R_P_S, [0.01, 0.02, 0.1])
    meta = Meta(flange_to_sensor=A_P_S) if frame == "base" else Meta(tmac_to_sensor=A_P_S)
    data = Dataset(
        ForceTorqueTable(t_ft, np.hstack([force_X, moment_X])),
        tracker=pose if frame == "tracker" else None,
        robot=pose if frame == "base" else None,
        meta=meta,
    )
    write_dataset(data, folder)
    point = ", ".join(repr(float(v)) for v in moment_point)
    with (folder / "meta.toml").open("a") as out:
        out.write(f"[ft]\nframe = '{frame}'\nmoment_point = [{point}]\n")
    return folder, t_ft, wrench_S


@pytest.mark.parametrize("frame", ["base", "tracker"])
def test_a_wrench_in_the_base_or_tracker_frame_is_read_in_the_sensor_frame(
    tmp_path: Path, frame: str
) -> None:
    point = np.array([0.02, -0.01, 0.15])  # a tool point, m in S
    folder, t_ft, wrench_S = turned_session(tmp_path, frame, point)
    data = read_dataset(folder)
    assert data.ft_recorded_frame == frame
    np.testing.assert_array_equal(data.ft.t, t_ft)
    np.testing.assert_allclose(data.ft.wrench, wrench_S, rtol=0, atol=1e-9)
    assert data.skipped == ()


def test_a_moment_point_alone_moves_the_moments_to_the_sensor_origin(tmp_path: Path) -> None:
    # A pure force F at the point p, with no moment about p, is p x F about the origin.
    p, F = np.array([0.0, 0.0, 0.2]), np.array([10.0, 0.0, 0.0])
    ft = FT_HEADER + "".join(f"{t},{F[0]},{F[1]},{F[2]},0,0,0\n" for t in (0.0, 0.5))
    data = read_dataset(valid(tmp_path, ft=ft, meta="[ft]\nmoment_point = [0, 0, 0.2]\n"))
    np.testing.assert_allclose(data.ft.wrench[:, 3:], [np.cross(p, F)] * 2, atol=1e-15)
    assert data.ft.wrench[0, 4] == pytest.approx(2.0)  # 0.2 m x 10 N along +y


def test_wrench_rows_outside_the_pose_span_are_reported_not_extrapolated(
    tmp_path: Path,
) -> None:
    folder, t_ft, wrench_S = turned_session(tmp_path, "base", np.zeros(3))
    robot = (folder / "robot.csv").read_text().splitlines()
    # the pose stream now starts at its 10th sample
    (folder / "robot.csv").write_text("\n".join([robot[0], *robot[10:]]) + "\n")
    data = read_dataset(folder)
    start = float(robot[10].split(",")[0])
    kept = t_ft >= start
    np.testing.assert_allclose(data.ft.wrench, wrench_S[kept], rtol=0, atol=1e-9)
    outside = [row for row in data.skipped if row.file == "ft.csv"]
    assert [row.line for row in outside] == [k + 2 for k in np.flatnonzero(~kept)]
    assert all("outside the pose stream" in row.reason for row in outside)


def test_wrench_rows_in_a_pose_gap_are_reported_not_bridged(tmp_path: Path) -> None:
    # Poses to t = 1 s, then from 3 s turned by 180 deg: across the gap an interpolation
    # would turn the wrench by 90 deg at 2 s, a wrong number unflagged.
    t_pose = np.r_[np.linspace(0.0, 1.0, 11), np.linspace(3.0, 4.0, 11)]
    angle = np.where(t_pose < 2.0, 0.0, np.pi)
    q = np.stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)], axis=1)
    t_ft = np.linspace(0.0, 4.0, 81)
    force_B = np.where((t_ft < 2.0)[:, None], [10.0, 0, 0], [-10.0, 0, 0])
    data = Dataset(
        ForceTorqueTable(t_ft, np.hstack([force_B, np.zeros((t_ft.size, 3))])),
        robot=PoseTable(t_pose, np.zeros((t_pose.size, 3)), q),
        meta=Meta(flange_to_sensor=np.eye(4)),
    )
    write_dataset(data, tmp_path)
    with (tmp_path / "meta.toml").open("a") as out:
        out.write("[ft]\nframe = 'base'\n")
    read = read_dataset(tmp_path)
    in_gap = (t_ft > 1.0) & (t_ft < 3.0)
    np.testing.assert_array_equal(read.ft.t, t_ft[~in_gap])
    np.testing.assert_allclose(
        read.ft.wrench[:, :3], [[10.0, 0, 0]] * int((~in_gap).sum()), atol=1e-9
    )
    reasons = [row.reason for row in read.skipped]
    assert len(reasons) == int(in_gap.sum())
    assert all("in a pose gap of 2 s" in r for r in reasons)
