"""A running daemon notices a calibration file that another process replaced."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.runtime.calibration_watch import CalibrationWatch
from ftbridge.estimator.payload import PayloadParams

pytestmark = pytest.mark.offline


def _calibration(weight_N: float) -> Calibration:
    return Calibration(PayloadParams(weight_N, np.zeros(3), np.zeros(3), np.zeros(3)))


def _bump_mtime(path: Path) -> None:
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))


def test_a_replaced_file_is_returned_once_and_the_same_id_is_not(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    first = store.replace(_calibration(100.0), expected_version=0)
    watch = CalibrationWatch(store, io.StringIO())
    assert watch.poll(first.id) is None  # unchanged
    second = store.replace(_calibration(101.0), expected_version=1)
    _bump_mtime(store.path)
    found = watch.poll(first.id)
    assert found is not None
    assert (found.id, found.version) == (second.id, 2)
    assert watch.poll(second.id) is None  # seen already
    _bump_mtime(store.path)
    assert watch.poll(second.id) is None  # touched, but the calibration in use is that one


def test_an_invalid_replacement_is_reported_and_the_one_in_use_kept(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    first = store.replace(_calibration(100.0), expected_version=0)
    log = io.StringIO()
    watch = CalibrationWatch(store, log)
    store.path.write_text("{not json", encoding="utf-8")
    _bump_mtime(store.path)
    assert watch.poll(first.id) is None
    assert "refused, keeping the one in use" in log.getvalue()
