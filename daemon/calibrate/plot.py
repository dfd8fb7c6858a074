"""The calibration run's picture: per-pose residuals of the solve, written as a PNG.

matplotlib is optional (the ``plot`` extra), imported inside :func:`plot_residuals` and used
through its object API with the Agg canvas, as :mod:`ftbridge.daemon.demo.plot` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import PlotError

FloatArray = NDArray[np.float64]


def plot_residuals(
    path: Path,
    labels: Sequence[str],
    *,
    force_N: FloatArray | None,
    torque_Nm: FloatArray | None,
    rotation_deg: FloatArray | None,
    position_mm: FloatArray | None,
    title: str = "",
) -> Path:
    """Bar charts of the per-pose residuals: payload fit (force, torque) and global model
    (rotation, position); a panel for each quantity given.

    Raises
    ------
    PlotError
        If matplotlib is not installed.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise PlotError(
            "the plot needs matplotlib: pip install 'ftbridge[plot]' (or leave out the plot)"
        ) from err
    panels = [
        (values, name, unit)
        for values, name, unit in (
            (force_N, "payload fit: force residual", "N"),
            (torque_Nm, "payload fit: torque residual", "N*m"),
            (rotation_deg, "global model: rotation residual", "deg"),
            (position_mm, "global model: position residual", "mm"),
        )
        if values is not None
    ]
    figure = Figure(figsize=(9.0, 2.2 * max(len(panels), 1) + 0.6))
    FigureCanvasAgg(figure)
    x = np.arange(len(labels))
    for i, (values, name, unit) in enumerate(panels):
        ax = figure.add_subplot(len(panels), 1, i + 1)
        ax.bar(x, values, color="tab:blue")
        ax.set_ylabel(unit)
        ax.set_title(name, fontsize=9, loc="left")
        ax.set_xticks(x, labels if i == len(panels) - 1 else [""] * len(labels), fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    return path
