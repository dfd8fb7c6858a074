"""Least squares of an :class:`~ftbridge.estimator.effects_model.EffectModel` on windows.

Residuals are whitened per channel by the window noise ``sigma`` (N or N*m), so that a
complete model leaves a residual of unit variance and forces and torques weigh alike::

    r = (w_measured - w_model(theta)) / sigma          (K windows x 6 channels, flattened)

The Jacobian is taken by forward differences (most parameters enter linearly, where the
difference is exact); Gauss-Newton steps are halved until the cost falls. Blocked
cross-validation over time works on the problem linearised at a fit: for a linear
parameter it is exactly the refit on the training blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftbridge.estimator.effects_model import EffectModel, WindowData

FloatArray = NDArray[np.float64]

#: Forward-difference step of each parameter block (its units).
_STEPS = {
    "weight_N": 1e-3,
    "F0_N": 1e-3,
    "cog_m": 1e-5,
    "M0_Nm": 1e-4,
    "offset_s": 1e-4,
    "rate": 1e-4,
    "mass_kg": 1e-3,
    "inertia": 1e-4,
    "tilt_rad": 1e-6,
    "dK": 1e-5,
    "fraction": 1e-4,
    "log_tau_s": 1e-3,
    "gain": 1e-5,
    "initial": 1e-3,
    "pull_N": 1e-3,
    "stiffness": 1e-2,
    "attach_m": 1e-5,
}
#: An initial state whose decay has fallen below this is invisible in a window.
_STATE_VISIBLE = 1e-6
#: Number of blocks of the blocked cross-validation.
N_FOLDS = 5
#: Relative eigenvalue below which a direction of the (column-scaled) normal matrix is
#: taken as undetermined by the data.
_RANK_TOL = 1e-10


@dataclass(frozen=True)
class Normal:
    """Normal equations of ``min |r - J x|``, columns scaled to unit norm.

    ``G = Js^T Js``, ``b = Js^T r``, ``Js = J / scale``: solving the small ``p x p``
    system is far cheaper than a factorisation of the tall ``J``, and the blocks of a
    cross-validation are differences of such sums.
    """

    G: FloatArray
    b: FloatArray
    rr: float
    scale: FloatArray

    @classmethod
    def of(cls, J: FloatArray, r: FloatArray, scale: FloatArray | None = None) -> Normal:
        """The normal equations of rows ``J``, ``r`` (``scale``: that of a larger set)."""
        if scale is None:
            scale = np.linalg.norm(J, axis=0)
            scale[scale == 0.0] = 1.0
        Js = J / scale
        return cls(Js.T @ Js, Js.T @ r, float(r @ r), scale)

    def minus(self, other: Normal) -> Normal:
        """The equations without the rows of ``other`` (same scale)."""
        return Normal(self.G - other.G, self.b - other.b, self.rr - other.rr, self.scale)

    def solve(self) -> FloatArray:
        """The least-squares ``x`` (minimum norm in undetermined directions)."""
        w, V = np.linalg.eigh(self.G)
        keep = w > _RANK_TOL * max(float(w[-1]), 1e-300)
        xs = V[:, keep] @ ((V[:, keep].T @ self.b) / w[keep])
        return np.asarray(xs / self.scale)

    def rank(self) -> int:
        """The number of directions the rows determine."""
        w = np.linalg.eigvalsh(self.G)
        return int(np.count_nonzero(w > _RANK_TOL * max(float(w[-1]), 1e-300)))

    def sse(self, x: FloatArray) -> float:
        """``|r - J x|^2`` of these rows."""
        xs = x * self.scale
        return float(self.rr - 2.0 * xs @ self.b + xs @ self.G @ xs)


def noise_sigma(residual: FloatArray) -> FloatArray:
    """Per-channel white-noise level of window residuals, from first differences.

    ``sigma = 1.4826 median|r[k+1] - r[k]| / sqrt(2)``: slow structure hardly enters a
    difference of neighbouring windows, outliers do not move a median.
    """
    diff = np.diff(residual, axis=0)
    sigma = 1.4826 * np.median(np.abs(diff - np.median(diff, axis=0)), axis=0) / np.sqrt(2.0)
    return np.asarray(np.maximum(sigma, 1e-9))


def whitened_residual(model: EffectModel, data: WindowData, sigma: FloatArray) -> FloatArray:
    """``(w - model) / sigma``, flattened window by window, shape (6 K,)."""
    return np.asarray((model.residual(data) / sigma).reshape(-1))


def _additive_columns(model: EffectModel, data: WindowData, key: str) -> FloatArray | None:
    """Exact columns ``d w_model / d theta`` (K, 6, m) of the blocks added to the reading
    after everything else: offsets, drift and the initial states; None for the others."""
    k = len(data)
    if key in ("base.F0_N", "base.M0_Nm"):
        first = 0 if key == "base.F0_N" else 3
        cols = np.zeros((k, 6, 3))
        for i in range(3):
            cols[:, first + i, i] = 1.0
        return cols
    if key == "bias_drift.rate":
        s = model.structure
        if s.drift_per == "K":
            if data.temp_c is None:
                return None
            x = data.temp_c - s.temp_ref
        else:
            x = data.t - s.t_ref
        cols = np.zeros((k, 6, 6))
        for i in range(6):
            cols[:, i, i] = x
        return cols
    if key in ("creep.initial", "signal_filter.initial"):
        effect = key.split(".", 1)[0]
        decay = np.exp(-np.maximum(data.t - data.start, 0.0) / model.tau_s(effect))
        # Windows long after the start do not see the state: a column of e-24s would be
        # scaled up to unit norm and "determine" it (a held-out first block).
        decay[decay < _STATE_VISIBLE] = 0.0
        cols = np.zeros((k, 6, 6))
        for i in range(6):
            cols[:, i, i] = decay
        return cols
    return None


def jacobian(
    model: EffectModel, data: WindowData, sigma: FloatArray, blocks: set[str] | None = None
) -> FloatArray:
    """``d (w_model / sigma) / d theta``, shape (6 K, p); columns outside ``blocks``
    (keys ``"effect.block"``, None: all) are zero."""
    base = model.predict(data)
    slices = model.structure.slices()
    J = np.zeros((base.size, model.structure.size))
    for key, sl in slices.items():
        if blocks is not None and key not in blocks:
            continue
        exact = _additive_columns(model, data, key)
        if exact is not None:
            J[:, sl] = (exact / sigma[None, :, None]).reshape(base.size, -1)
            continue
        h = _STEPS[key.split(".", 1)[1]]
        for j in range(sl.start, sl.stop):
            p = model.params.copy()
            p[j] += h
            shifted = EffectModel(model.structure, p).predict(data)
            J[:, j] = ((shifted - base) / sigma).reshape(-1) / h
    return J


@dataclass(frozen=True)
class Fit:
    """A fitted model and its statistics.

    Attributes
    ----------
    model : EffectModel
    sse : float
        Sum of squared whitened residuals.
    n : int
        Number of residuals.
    rank : int
        Numerical rank of the Jacobian (the parameters the data determine).
    covariance : ndarray, shape (p, p)
        Of the parameters, scaled by ``sse / (n - rank)``.
    residual : ndarray, shape (n,)
    jacobian : ndarray, shape (n, p)
    """

    model: EffectModel
    sse: float
    n: int
    rank: int
    covariance: FloatArray
    residual: FloatArray
    jacobian: FloatArray

    @property
    def bic(self) -> float:
        """``n ln(sse / n) + rank ln n``."""
        return float(self.n * np.log(self.sse / self.n) + self.rank * np.log(self.n))

    def std(self, key: str) -> FloatArray:
        """One-sigma standard errors of the parameter block ``key`` (``"effect.block"``)."""
        sl = self.model.structure.slices()[key]
        return np.asarray(np.sqrt(np.maximum(np.diag(self.covariance)[sl], 0.0)))


def _statistics(model: EffectModel, data: WindowData, sigma: FloatArray) -> Fit:
    r = whitened_residual(model, data, sigma)
    J = jacobian(model, data, sigma)
    sse = float(r @ r)
    rank = Normal.of(J, r).rank()
    dof = max(r.size - rank, 1)
    cov = np.linalg.pinv(J.T @ J) * (sse / dof)
    return Fit(model, sse, r.size, rank, np.asarray(cov), r, J)


def gauss_newton(
    model: EffectModel, data: WindowData, sigma: FloatArray, *, max_iter: int = 12
) -> Fit:
    """Refine all parameters of ``model`` on ``data``; returns the fit at the minimum."""
    params = model.params.copy()
    r = whitened_residual(model, data, sigma)
    cost = float(r @ r)
    for _ in range(max_iter):
        current = EffectModel(model.structure, params)
        J = jacobian(current, data, sigma)
        step = Normal.of(J, r).solve()
        scale = 1.0
        improved = False
        while scale > 1e-3:
            trial = EffectModel(model.structure, params + scale * step)
            r_trial = whitened_residual(trial, data, sigma)
            cost_trial = float(r_trial @ r_trial)
            if cost_trial < cost:
                improved = True
                break
            scale *= 0.5
        if not improved:
            break
        params = params + scale * step
        relative = (cost - cost_trial) / max(cost_trial, 1e-300)
        cost, r = cost_trial, r_trial
        if relative < 1e-9:
            break
    return _statistics(EffectModel(model.structure, params), data, sigma)


def folds(n_windows: int, n_folds: int = N_FOLDS) -> list[NDArray[np.int64]]:
    """Contiguous blocks of window indices: the folds of blocked cross-validation."""
    return [np.asarray(b, dtype=np.int64) for b in np.array_split(np.arange(n_windows), n_folds)]


def cv_sse(
    residual: FloatArray,
    J: FloatArray,
    n_windows: int,
    free: NDArray[np.bool_] | None = None,
) -> float:
    """Blocked cross-validated sum of squares of the problem linearised at a fit.

    For each block of windows, the parameter change is fitted on the other blocks,
    ``dtheta = argmin |r_train - J_train dtheta|``, and the block's residual
    ``r_test - J_test dtheta`` is summed.

    Columns ``free`` (a session's initial states) are projected out first, as if fitted
    on every block too: a state is the session's, estimated on whatever data the model
    is applied to, and the blocks after the first hardly see it.
    """
    if free is not None and np.any(free):
        Q, _ = np.linalg.qr(J[:, free])
        residual = residual - Q @ (Q.T @ residual)
        J = J[:, ~free] - Q @ (Q.T @ J[:, ~free])
    rows = residual.size // n_windows
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0.0] = 1.0
    parts = [
        Normal.of(
            J[b[0] * rows : (b[-1] + 1) * rows], residual[b[0] * rows : (b[-1] + 1) * rows], scale
        )
        for b in folds(n_windows)
    ]
    total = Normal(
        np.sum([p.G for p in parts], axis=0),
        np.sum([p.b for p in parts], axis=0),
        sum(p.rr for p in parts),
        scale,
    )
    return sum(part.sse(total.minus(part).solve()) for part in parts)
