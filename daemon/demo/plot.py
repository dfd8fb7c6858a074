"""The demo's picture: raw against compensated wrench over time, written as a PNG.

matplotlib is an optional dependency (``pip install ftbridge[plot]``); it is imported inside
:func:`plot_raw_vs_compensated`, never at module level, and used through its object API
with the Agg canvas, so no pyplot state and no interactive backend are involved.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import PlotError

if TYPE_CHECKING:
    from matplotlib.axes import Axes

FloatArray = NDArray[np.float64]

#: Points drawn per line at most; longer traces are decimated (every k-th sample).
MAX_POINTS = 5000
_COMPONENT_COLOURS = ("tab:red", "tab:green", "tab:blue")


@dataclass(frozen=True)
class WrenchTrace:
    """A wrench over time.

    Parameters
    ----------
    t_s : ndarray, shape (N,)
        Time (s), ascending.
    force : ndarray, shape (N, 3)
        N.
    torque : ndarray, shape (N, 3)
        N*m.
    """

    t_s: FloatArray
    force: FloatArray
    torque: FloatArray

    def __post_init__(self) -> None:
        n = np.shape(self.t_s)[0] if np.ndim(self.t_s) == 1 else -1
        if n < 0 or np.shape(self.force) != (n, 3) or np.shape(self.torque) != (n, 3):
            raise ValueError(
                f"expected t_s (N,), force (N, 3) and torque (N, 3), got {np.shape(self.t_s)}, "
                f"{np.shape(self.force)} and {np.shape(self.torque)}"
            )

    def decimated(self, max_points: int = MAX_POINTS) -> WrenchTrace:
        """Every k-th sample, with k chosen so that at most ``max_points`` remain."""
        step = max(1, -(-len(self.t_s) // max_points))
        return WrenchTrace(self.t_s[::step], self.force[::step], self.torque[::step])


def plot_raw_vs_compensated(
    path: Path,
    raw: WrenchTrace,
    compensated: WrenchTrace,
    *,
    dwell_windows_s: Sequence[tuple[float, float]] = (),
    calibrated_at_s: float | None = None,
    settled_at_s: float | None = None,
    rotation_start_s: float | None = None,
    ramps_s: Sequence[tuple[float, float]] = (),
    title: str = "",
) -> Path:
    """Draw raw force, compensated force and compensated torque, one panel each.

    The raw panel spans the whole run; the compensated panels span the compensated trace
    (its own time axis, so the rotation is not squeezed by the identification before it).

    Parameters
    ----------
    path : Path
        The PNG to write (its folder is created).
    raw : WrenchTrace
        The sensor's raw wrench; its force is drawn.
    compensated : WrenchTrace
        The compensated wrench to draw (the caller passes the part computed with the
        calibration of interest).
    dwell_windows_s : sequence of (start, end)
        Static poses used by the identification, shaded on the raw panel.
    calibrated_at_s : float, optional
        When the identified calibration was put into use (a vertical line).
    settled_at_s : float, optional
        When the filter had settled after that; the time between is shaded, and the
        compensated panels are scaled to what follows it.
    rotation_start_s : float, optional
        When the free rotation began (a vertical line).
    ramps_s : sequence of (start, end)
        The motion's ramps in and out, where the payload's inertia (which gravity
        compensation leaves in) dominates; shaded on the compensated panels.
    title : str

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    PlotError
        If matplotlib is not installed or the file cannot be written.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise PlotError(
            "matplotlib is not installed, so no plot is drawn: pip install 'ftbridge[plot]'"
        ) from err

    figure = Figure(figsize=(10.0, 7.5), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(3, 1)
    axes[2].sharex(axes[1])
    raw_d, comp_d = raw.decimated(), compensated.decimated()
    panels = (
        (axes[0], raw_d.t_s, raw_d.force, "raw force (N)", "F"),
        (axes[1], comp_d.t_s, comp_d.force, "compensated force (N)", "F"),
        (axes[2], comp_d.t_s, comp_d.torque, "compensated torque (N*m)", "T"),
    )
    for ax, t, values, y_label, symbol in panels:
        for i, (axis, colour) in enumerate(zip("xyz", _COMPONENT_COLOURS, strict=True)):
            ax.plot(t, values[:, i], color=colour, linewidth=0.8, label=f"{symbol}{axis}")
        ax.set_ylabel(y_label)
        ax.grid(True, alpha=0.3)
        for when in (calibrated_at_s, rotation_start_s):
            if when is not None:
                ax.axvline(when, color="0.3", linestyle="--", linewidth=0.8)
        if calibrated_at_s is not None and settled_at_s is not None:
            span_label = "filter settling" if ax is axes[1] else None
            ax.axvspan(calibrated_at_s, settled_at_s, color="0.85", linewidth=0, label=span_label)
    for k, (start, end) in enumerate(ramps_s):
        for ax in axes[1:]:
            ramp_label = "motion ramps (inertia)" if k == 0 and ax is axes[1] else None
            ax.axvspan(start, end, color="tab:cyan", alpha=0.15, linewidth=0, label=ramp_label)
    for k, (start, end) in enumerate(dwell_windows_s):
        dwell_label = "static poses (identification)" if k == 0 else None
        axes[0].axvspan(start, end, color="tab:orange", alpha=0.2, linewidth=0, label=dwell_label)
    # Labels of the vertical lines: the rotation's to the left, the calibration's to the right.
    for when, name, side in (
        (rotation_start_s, "rotation", -1),
        (calibrated_at_s, "calibrated", 1),
    ):
        if when is not None:
            axes[0].annotate(
                name,
                (when, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3 * side, -12),
                textcoords="offset points",
                ha="left" if side > 0 else "right",
                fontsize="small",
            )
    for ax in axes:
        # above the panel, right-aligned: never over the traces
        ax.legend(
            loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=5, fontsize="small", frameon=False
        )
    if len(comp_d.t_s):
        axes[1].set_xlim(float(comp_d.t_s[0]) - 1.0, float(comp_d.t_s[-1]))
    # Scaled to the settled trace away from the ramps (and the filter's settling after
    # them): what the compensation is responsible for.
    settle_s = 0.0
    if calibrated_at_s is not None and settled_at_s is not None:
        settle_s = settled_at_s - calibrated_at_s
    shown = comp_d.t_s >= (settled_at_s if settled_at_s is not None else -np.inf)
    for start, end in ramps_s:
        shown &= (comp_d.t_s < start) | (comp_d.t_s > end + settle_s)
    if np.any(shown):
        _symmetric_limits(axes[1], comp_d.force[shown], floor=0.5)
        _symmetric_limits(axes[2], comp_d.torque[shown], floor=0.05)
    axes[0].set_xlabel("scenario time (s)")
    axes[-1].set_xlabel("scenario time (s)")
    if title:
        figure.suptitle(title)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, format="png")
    except OSError as err:
        raise PlotError(f"cannot write the plot {path}: {err.strerror}") from err
    return path


def _symmetric_limits(ax: Axes, values: FloatArray, floor: float) -> None:
    """Y limits symmetric about zero, at least ``floor``, so "near zero" reads as such."""
    limit = max(1.3 * float(np.max(np.abs(values))), floor)
    ax.set_ylim(-limit, limit)
