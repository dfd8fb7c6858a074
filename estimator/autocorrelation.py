"""The integrated autocorrelation time of a residual: how many samples of it are worth one
independent sample, for standard errors of fits to correlated data (the drift of a static
hold, :mod:`ftbridge.estimator.static_drift`; the inertia from motion,
:func:`ftbridge.estimator.inertial.fit_inertia`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Sokal's window constant for the integrated autocorrelation time.
_SOKAL_C = 10.0


def autocorrelation_time(e: FloatArray, fitted: int = 1) -> float:
    """Integrated autocorrelation time ``tau_int = 1 + 2 sum_{k=1..M} rho_k`` of a series,
    ``M`` Sokal's automatic window; at least 1 (a negative sum is not trusted to shrink
    the error).

    ``e`` is a residual of ``fitted`` smooth regressors (the mean among them): each pulls
    every ``rho_k`` down by about ``tau_int / n``, so the sum is low by ``2 M fitted
    tau_int / n``, which is undone, ``tau_int = tau_M / (1 - 2 M fitted / n)``; the
    autocovariance is the unbiased one (over ``n - k`` pairs).
    """
    n = e.size
    x = e - e.mean()
    # zero-padded to a power of two >= 2n: no circular wrap, and a fast length
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, size)
    acov = np.fft.irfft(f * np.conj(f), size)[:n] / (n - np.arange(n))
    if acov[0] <= 0.0:
        return 1.0
    rho = acov / acov[0]
    tau = 2.0 * np.cumsum(rho) - 1.0
    m = np.arange(n)
    window = np.flatnonzero(m >= _SOKAL_C * tau)
    M = int(window[0]) if window.size else n - 1
    shrink = max(0.5, 1.0 - 2.0 * M * fitted / n)
    return max(1.0, float(tau[M]) / shrink)
