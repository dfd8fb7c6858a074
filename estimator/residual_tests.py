"""What is left in a residual: whiteness, and which signals still explain part of it.

Both work on whitened window residuals (unit variance when only noise is left, see
:mod:`ftbridge.estimator.fitting`):

- :func:`whiteness` -- the lag-1 autocorrelation and the Ljung-Box statistic per channel,
  ``Q = n (n + 2) sum_{k=1..L} rho_k^2 / (n - k)``, about ``chi^2(L)`` for white noise;
- :func:`explaining_signals` -- for each family of candidate regressors (time, temperature,
  pose features, angular rate, the residual's strongest frequency), the relative drop of the
  blocked cross-validated RMS when the family is regressed out of every channel. A family
  counts when it lowers the out-of-sample RMS by at least ``min_gain``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftbridge.estimator.fitting import folds

FloatArray = NDArray[np.float64]

#: Lags of the Ljung-Box statistic.
LJUNG_BOX_LAGS = 10
#: 99.9 % quantile of chi^2(10): above it a channel is not white.
LJUNG_BOX_LIMIT = 29.59


@dataclass(frozen=True)
class Whiteness:
    """Whiteness of a whitened residual.

    Attributes
    ----------
    lag1 : ndarray, shape (6,)
        Lag-1 autocorrelation per channel.
    ljung_box : ndarray, shape (6,)
        Ljung-Box ``Q`` over :data:`LJUNG_BOX_LAGS` lags per channel.
    rms : ndarray, shape (6,)
        RMS of the whitened residual per channel (1: noise only).
    """

    lag1: FloatArray
    ljung_box: FloatArray
    rms: FloatArray

    @property
    def white(self) -> bool:
        """Whether every channel passes the Ljung-Box test at the 0.1 % level."""
        return bool(np.all(self.ljung_box < LJUNG_BOX_LIMIT))

    def to_dict(self) -> dict[str, object]:
        """JSON form."""
        return {
            "white": self.white,
            "lag1_autocorrelation": self.lag1.tolist(),
            "ljung_box_q": self.ljung_box.tolist(),
            "ljung_box_limit": LJUNG_BOX_LIMIT,
            "whitened_rms": self.rms.tolist(),
        }


def whiteness(residual: FloatArray) -> Whiteness:
    """Autocorrelation tests of a (K, 6) whitened residual."""
    r = residual - residual.mean(axis=0)
    n = r.shape[0]
    var = np.sum(r * r, axis=0)
    rho = np.array([np.sum(r[k:] * r[:-k], axis=0) / var for k in range(1, LJUNG_BOX_LAGS + 1)])
    lags = np.arange(1, LJUNG_BOX_LAGS + 1)[:, None]
    q = n * (n + 2) * np.sum(rho**2 / (n - lags), axis=0)
    return Whiteness(rho[0], q, np.sqrt(np.mean(residual**2, axis=0)))


@dataclass(frozen=True)
class Correlate:
    """A signal family that still explains part of the residual.

    Attributes
    ----------
    correlates_with : str
        What the family is, for a person.
    strength : float
        Relative drop of the out-of-sample RMS (0..1) when it is regressed out.
    explained : ndarray, shape (6,)
        RMS per channel of the part it explains, in the residual's units before whitening.
    """

    correlates_with: str
    strength: float
    explained: FloatArray

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's ``unexplained`` item, with the explained RMS per channel."""
        return {
            "correlates_with": self.correlates_with,
            "strength": self.strength,
            "explained_rms": self.explained.tolist(),
        }


def _cv_sse(y: FloatArray, X: FloatArray) -> float:
    """Blocked cross-validated SSE of regressing every column of ``y`` on ``X``."""
    total = 0.0
    for block in folds(y.shape[0]):
        test = np.zeros(y.shape[0], dtype=bool)
        test[block] = True
        coef, *_ = np.linalg.lstsq(X[~test], y[~test], rcond=1e-10)
        e = y[test] - X[test] @ coef
        total += float(np.sum(e * e))
    return total


def explaining_signals(
    residual: FloatArray,
    sigma: FloatArray,
    families: Mapping[str, FloatArray],
    *,
    min_gain: float,
) -> list[Correlate]:
    """The families that lower the residual's out-of-sample RMS by at least ``min_gain``.

    Parameters
    ----------
    residual : ndarray, shape (K, 6)
        Whitened residual.
    sigma : ndarray, shape (6,)
        The whitening, to report the explained part in N and N*m.
    families : mapping of str to ndarray, shape (K, m)
        Regressors of each family (a constant is added).

    Returns
    -------
    list of Correlate
        Strongest first.
    """
    ones = np.ones((residual.shape[0], 1))
    reference = _cv_sse(residual, ones)
    found: list[Correlate] = []
    for name, X in families.items():
        design = np.hstack([ones, X])
        cv = _cv_sse(residual, design)
        gain = 1.0 - float(np.sqrt(cv / reference))
        if gain >= min_gain:
            coef, *_ = np.linalg.lstsq(design, residual, rcond=1e-10)
            part = (design @ coef - ones @ coef[:1]) * sigma
            found.append(Correlate(name, gain, np.sqrt(np.mean(part**2, axis=0))))
    return sorted(found, key=lambda c: -c.strength)


def strongest_frequency(residual: FloatArray, step_s: float) -> float:
    """Frequency (Hz) of the largest periodogram peak of the residual, channels summed,
    above the two lowest bins (slow trends are the time family's)."""
    r = residual - residual.mean(axis=0)
    power = np.sum(np.abs(np.fft.rfft(r, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(r.shape[0], step_s)
    if power.size <= 3:
        return float(freqs[-1])
    return float(freqs[3 + int(np.argmax(power[3:]))])
