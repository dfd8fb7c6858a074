"""A running daemon notices a calibration file replaced by another process.

``ftbridge calibrate`` (or an operator) replaces ``calibration.json`` atomically; the
daemon's main loop calls :meth:`CalibrationWatch.poll` once a second: when the file's
``(st_mtime_ns, st_size, st_ino)`` changed and it holds a calibration with another id than
the one in use, that calibration is returned to be put into use. A file that cannot be read
or is invalid is reported once per change and the calibration in use is kept.
"""

from __future__ import annotations

import os
from typing import TextIO

from ftbridge.daemon.calibration import Calibration, CalibrationError, CalibrationStore

_Stamp = tuple[int, int, int] | None


class CalibrationWatch:
    """Watches one store's file (see the module docstring).

    Parameters
    ----------
    store : CalibrationStore
    log : TextIO
        Where a refused file is reported.
    """

    def __init__(self, store: CalibrationStore, log: TextIO) -> None:
        self._store = store
        self._log = log
        self._stamp = self._stat()

    def _stat(self) -> _Stamp:
        try:
            st = os.stat(self._store.path)
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def poll(self, current_id: str | None) -> Calibration | None:
        """The stored calibration if the file changed and differs from ``current_id``."""
        stamp = self._stat()
        if stamp == self._stamp:
            return None
        self._stamp = stamp
        try:
            calibration = self._store.load()
        except CalibrationError as err:
            print(
                f"ftbridge run: changed calibration file refused, keeping the one in use: {err}",
                file=self._log,
                flush=True,
            )
            return None
        if calibration is None or calibration.id == current_id:
            return None
        return calibration
