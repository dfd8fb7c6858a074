"""The calibration file: versioned, replaced atomically, corrupt files refused."""

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ftbridge.daemon.calibration import Calibration, CalibrationError, CalibrationStore
from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.estimator.payload import PayloadParams

pytestmark = pytest.mark.offline

PAYLOAD = PayloadParams(176.032, np.array([0.032, 0.013, 0.043]), np.array([1.0, 2, 3]))
A_F_S = make_transform(exp_so3([0.0, 0.0, 0.3]), [0.001, 0.0, 0.045])


def test_round_trip_and_versions(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    assert store.load() is None
    first = store.replace(Calibration(PAYLOAD, A_F_S=A_F_S, source="test"), expected_version=0)
    assert first.version == 1
    loaded = store.load()
    assert loaded is not None
    assert loaded.id == first.id
    assert loaded.payload.weight_N == pytest.approx(176.032)
    assert loaded.A_F_S is not None
    np.testing.assert_allclose(loaded.A_F_S, A_F_S, atol=1e-15)
    assert loaded.A_LT_B is None
    second = store.replace(loaded, expected_version=1)
    assert second.version == 2
    assert second.id == first.id  # same content, new version


def test_a_stale_update_is_refused(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    store.replace(Calibration(PAYLOAD), expected_version=0)
    store.replace(Calibration(PAYLOAD, source="other client"), expected_version=1)
    with pytest.raises(CalibrationError, match="stored version is 2, the update was based on 1"):
        store.replace(Calibration(PAYLOAD), expected_version=1)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format=7), "format: expected 1"),
        (lambda d: d["payload"].pop("weight_N"), "payload: payload is missing the key 'weight_N'"),
        (lambda d: d["payload"].update(weight_N=-3), "payload: weight_N must be a positive"),
        (lambda d: d["frames"].update(flange_to_sensor={"xyz": [0]}), "frames.flange_to_sensor"),
        (lambda d: d["payload"].update(cog_m=[0, 0, 0.5]), "content hashes to"),
        (lambda d: d.update(version="two"), "version: expected a non-negative integer"),
    ],
)
def test_corrupt_files_are_refused_with_the_key(
    tmp_path: Path, edit: Callable[[dict[str, Any]], object], message: str
) -> None:
    store = CalibrationStore(tmp_path)
    store.replace(Calibration(PAYLOAD, A_F_S=A_F_S), expected_version=0)
    doc = json.loads(store.path.read_text())
    edit(doc)
    store.path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=message):
        store.load()


def test_invalid_json_is_refused_and_a_failed_write_leaves_the_old_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = CalibrationStore(tmp_path)
    stored = store.replace(Calibration(PAYLOAD), expected_version=0)
    before = store.path.read_bytes()

    def disk_fails(fd: int) -> None:  # a fault below the file system API: the disk fails
        raise OSError(5, "Input/output error")

    monkeypatch.setattr("ftbridge.daemon.calibration.os.fsync", disk_fails)
    with pytest.raises(CalibrationError, match="cannot write: Input/output error"):
        store.replace(Calibration(PAYLOAD, source="x"), expected_version=stored.version)
    monkeypatch.undo()
    assert store.path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.json"]  # no temporary left
    store.path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        store.load()
