"""Identification from recorded runs (Salcudean et al. §5.1–5.2). Pure functions.

``first_order_pole`` estimates the pole ``a`` of the closed position loop
P(s) = a / (s + a) (eq 35) by least squares, the way §5.1 does from the
response to a low-pass-filtered white-noise reference.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from hilcan.errors import ConfigError


def first_order_pole(l_d_m: ArrayLike, l_m: ArrayLike, dt_s: float) -> float:
    """Least-squares pole ``a`` (1/s) of P(s) = a/(s+a) from sampled l_d and l.

    The model is P discretized for a reference held over each period:
    l[k+1] = e^{-aT} l[k] + (1 - e^{-aT}) l_d[k], i.e. the equation error
    l[k+1] - l[k] = alpha (l_d[k] - l[k]) with alpha = 1 - e^{-aT}, linear in
    alpha; then a = -ln(1 - alpha) / T.

    Parameters
    ----------
    l_d_m, l_m:
        Desired and measured extension at the same sample instants, m.
    dt_s:
        Sample period T, s.
    """
    ld = np.asarray(l_d_m, dtype=float)
    l = np.asarray(l_m, dtype=float)
    if ld.shape != l.shape or ld.ndim != 1 or ld.size < 3:
        raise ConfigError("l_d and l must be 1-D arrays of the same length (>= 3 samples)")
    if not (np.all(np.isfinite(ld)) and np.all(np.isfinite(l))):
        raise ConfigError("l_d and l must be finite")
    x = ld[:-1] - l[:-1]
    y = l[1:] - l[:-1]
    denom = float(x @ x)
    if denom == 0.0:
        raise ConfigError("the reference never differs from the response: nothing to identify")
    alpha = float(x @ y) / denom
    if not 0.0 < alpha < 1.0:
        raise ConfigError(
            f"least-squares alpha = {alpha:.4g} is not that of a stable first-order lag"
        )
    return -math.log(1.0 - alpha) / dt_s
