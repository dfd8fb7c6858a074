"""Lines for a person on a terminal or a log: permanent lines and one live status line."""

from __future__ import annotations

import threading
from typing import TextIO


class Console:
    """Lines for a person: permanent lines, and one status line redrawn in place when live.

    Parameters
    ----------
    out : TextIO
    live : bool
        Redraw a status line under the permanent ones (ANSI escapes; for a terminal).
    """

    def __init__(self, out: TextIO, live: bool) -> None:
        self._out = out
        self._live = live
        self._status = ""
        self._lock = threading.Lock()

    def line(self, text: str) -> None:
        """Print ``text`` as a line of its own (thread-safe)."""
        with self._lock:
            if self._status:
                self._out.write("\r\x1b[K")
            self._out.write(text + "\n")
            if self._status:
                self._out.write(self._status)
            self._out.flush()

    def status(self, text: str) -> None:
        """Replace the live status line (ignored unless live)."""
        if not self._live:
            return
        with self._lock:
            self._status = text
            self._out.write("\r\x1b[K" + text)
            self._out.flush()

    def clear_status(self) -> None:
        """Remove the status line."""
        with self._lock:
            if self._status:
                self._out.write("\r\x1b[K")
                self._out.flush()
            self._status = ""
