"""The pictures of ``ftbridge analyze --plots DIR``, written as PNGs.

- ``residual_before_after.png``: force and torque norm of the compensated windows over
  time, baseline against final model, on the evaluation data;
- ``residual_vs_effects.png``: for each effect taken, the residual before it was added
  against the term the effect fitted (the channel where the term is largest): points on
  the diagonal are structure the effect explains;
- ``error_per_effect.png``: force and torque RMS after each step, with the noise level.

matplotlib is optional (``ftbridge[plot]``) and imported inside the function, as in
:mod:`ftbridge.daemon.demo.plot`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ftbridge.errors import PlotError
from ftbridge.estimator.analysis import Analysis

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")


def write_plots(analysis: Analysis, directory: Path) -> list[Path]:
    """Draw the three pictures into ``directory`` (created); returns their paths.

    Raises
    ------
    PlotError
        If matplotlib is not installed or a file cannot be written.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise PlotError(
            "matplotlib is not installed, so no plot is drawn: pip install 'ftbridge[plot]'"
        ) from err
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PlotError(f"cannot create {directory}: {err}") from err
    paths: list[Path] = []
    data = analysis.evaluation_data
    t = data.t - data.t[0]

    figure = Figure(figsize=(10.0, 6.0), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 1, sharex=True)
    for stage, colour in ((analysis.baseline, "tab:red"), (analysis.final, "tab:blue")):
        comp = analysis.compensated(stage)
        label = "baseline" if stage is analysis.baseline else "final"
        axes[0].plot(t, np.linalg.norm(comp[:, :3], axis=1), color=colour, lw=0.8, label=label)
        axes[1].plot(t, np.linalg.norm(comp[:, 3:], axis=1), color=colour, lw=0.8, label=label)
    axes[0].set_ylabel("|F| residual (N)")
    axes[1].set_ylabel("|M| residual (N*m)")
    axes[1].set_xlabel(f"time in the {analysis.evaluated_on} data (s)")
    axes[0].legend(loc="upper right")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    figure.suptitle("Compensated wrench, 50 ms windows: before and after the effects")
    paths.append(_save(figure, directory / "residual_before_after.png"))

    n = max(len(analysis.effects), 1)
    figure = Figure(figsize=(4.0 * n, 4.0), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes_row = np.atleast_1d(figure.subplots(1, n))
    fit_data = analysis.data
    if not analysis.effects:
        r = analysis.final.fit.model.compensate(fit_data)
        ax = axes_row[0]
        ax.plot(fit_data.t - fit_data.t[0], r[:, :3], lw=0.6)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("residual force (N)")
        ax.set_title("no effect taken: the residual over time")
    for ax, i in zip(axes_row, range(1, len(analysis.stages)), strict=False):
        before = analysis.stages[i - 1].fit.model
        after = analysis.stages[i].fit.model
        term = after.predict(fit_data) - before.predict(fit_data)
        scale = np.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0])
        c = int(np.argmax(np.std(term * scale, axis=0)))
        residual = before.residual(fit_data)[:, c]  # the measurement domain, as the term
        term_c = term[:, c] - term[:, c].mean()
        ax.plot(term_c, residual - residual.mean(), ".", ms=2, alpha=0.5)
        lim = float(np.max(np.abs(term_c))) or 1.0
        ax.plot([-lim, lim], [-lim, lim], color="k", lw=0.8)
        unit = "N" if c < 3 else "N*m"
        ax.set_xlabel(f"{analysis.stages[i].label} term, {_CHANNELS[c]} ({unit})")
        ax.set_ylabel(f"residual before it, {_CHANNELS[c]} ({unit})")
        ax.grid(True, alpha=0.3)
    figure.suptitle("Residual against the chosen effects' regressors (fit session)")
    paths.append(_save(figure, directory / "residual_vs_effects.png"))

    figure = Figure(figsize=(8.0, 4.0), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    ax_f, ax_m = figure.subplots(1, 2)
    labels = [s.label if s.label == "baseline" else f"+ {s.label}" for s in analysis.stages]
    x = np.arange(len(labels))
    ax_f.bar(x, [s.metric.force_rms for s in analysis.stages], color="tab:blue")
    ax_m.bar(x, [s.metric.torque_rms for s in analysis.stages], color="tab:orange")
    noise_f = float(np.sqrt(np.sum(analysis.sigma[:3] ** 2)))
    noise_m = float(np.sqrt(np.sum(analysis.sigma[3:] ** 2)))
    ax_f.axhline(noise_f, color="k", ls="--", lw=0.8, label="noise level")
    ax_m.axhline(noise_m, color="k", ls="--", lw=0.8, label="noise level")
    for ax, unit in ((ax_f, "force RMS (N)"), (ax_m, "torque RMS (N*m)")):
        ax.set_xticks(x, labels, rotation=30, ha="right")
        ax.set_ylabel(unit)
        ax.legend(loc="upper right")
        ax.grid(True, axis="y", alpha=0.3)
    figure.suptitle(f"Error after each effect added ({analysis.evaluated_on} data)")
    paths.append(_save(figure, directory / "error_per_effect.png"))
    return paths


def _save(figure: Figure, path: Path) -> Path:
    try:
        figure.savefig(path)
    except OSError as err:
        raise PlotError(f"cannot write {path}: {err}") from err
    return path
