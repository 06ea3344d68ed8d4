"""Identification from recorded runs (Salcudean et al. §5.1–5.2). Pure functions.

``first_order_pole`` estimates the pole ``a`` of the closed position loop
P(s) = a / (s + a) (eq 35) by least squares, the way §5.1 does from the
response to a low-pass-filtered white-noise reference. ``environment`` estimates
the stiffness K_e and damping B_e of the environment (eq 37) by least squares
from the extension and load-pin force recorded in contact, as §5.2 does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


@dataclass(frozen=True)
class EnvironmentEstimate:
    """Least-squares environment model f = K_e (l - l_c) + B_e dl/dt (§5.2, eq 37).

    Attributes
    ----------
    k_e_n_per_m:
        Stiffness K_e, N/m.
    b_e_n_s_per_m:
        Damping B_e, N s/m.
    l_contact_m:
        Extension l_c where the force vanishes at rest (the contact point), m.
    rms_residual_n:
        RMS of the equation error over the fitted samples, N.
    samples:
        Number of samples fitted (in contact, with a valid derivative).
    """

    k_e_n_per_m: float
    b_e_n_s_per_m: float
    l_contact_m: float
    rms_residual_n: float
    samples: int


def environment(
    t_s: ArrayLike,
    l_m: ArrayLike,
    f_n: ArrayLike,
    contact: ArrayLike | None = None,
    *,
    min_force_n: float = 50.0,
    l_contact_m: float | None = None,
) -> EnvironmentEstimate:
    """Least-squares K_e and B_e of a spring-damper environment from contact data (§5.2).

    The model is eq 37 of Salcudean et al., f = K_e (l - l_c) + B_e dl/dt, fitted to the
    samples in contact as f = K_e l + B_e dl/dt + c (linear in K_e, B_e, c), then
    l_c = -c / K_e. dl/dt is the central difference of l over the sample times (a sensor
    trace has no velocity), so a sample enters the fit only when it and both of its
    neighbours are in contact.

    Parameters
    ----------
    t_s:
        Sample times, s (strictly increasing after duplicates are removed: a repeated time
        keeps its last sample).
    l_m:
        Extension l at those times, m.
    f_n:
        Force on the environment (load pin), N; positive pushing into it.
    contact:
        Truthy where the rod is in contact. When None, contact is ``f > min_force_n``
        (a real machine has no contact flag; its load pin says it).
    min_force_n:
        Force threshold of contact when ``contact`` is None, N.
    l_contact_m:
        The contact point when known (e.g. the plant's ``rope_contact_m``); then only K_e
        and B_e are fitted.

    Returns
    -------
    EnvironmentEstimate

    Raises
    ------
    ConfigError
        Arrays of different lengths, or fewer than 10 samples in contact.
    """
    t = np.asarray(t_s, dtype=float)
    l = np.asarray(l_m, dtype=float)
    f = np.asarray(f_n, dtype=float)
    if not (t.shape == l.shape == f.shape) or t.ndim != 1:
        raise ConfigError("t, l and f must be 1-D arrays of the same length")
    in_contact = (f > min_force_n) if contact is None else np.asarray(contact, dtype=bool)
    if in_contact.shape != t.shape:
        raise ConfigError("contact must have the length of t")
    keep = np.append(np.diff(t) > 0, True)  # a repeated time stamp keeps its last sample
    t, l, f, in_contact = t[keep], l[keep], f[keep], in_contact[keep]
    finite = np.isfinite(t) & np.isfinite(l) & np.isfinite(f)
    ok = in_contact & finite
    inner = np.zeros_like(ok)
    inner[1:-1] = ok[1:-1] & ok[:-2] & ok[2:]
    n = int(inner.sum())
    if n < 10:
        rule = "the contact flag" if contact is not None else f"f > {min_force_n} N"
        raise ConfigError(
            f"only {n} samples in contact (need >= 10; contact from {rule}): "
            "is there contact in this run?"
        )
    idx = np.flatnonzero(inner)
    v = (l[idx + 1] - l[idx - 1]) / (t[idx + 1] - t[idx - 1])
    y = f[idx]
    if l_contact_m is None:
        a = np.column_stack([l[idx], v, np.ones(n)])
    else:
        a = np.column_stack([l[idx] - l_contact_m, v])
    x, *_ = np.linalg.lstsq(a, y, rcond=None)
    residual = y - a @ x
    k_e, b_e = float(x[0]), float(x[1])
    if k_e <= 0:
        raise ConfigError(f"least-squares K_e = {k_e:.4g} N/m is not that of a spring")
    l_c = -float(x[2]) / k_e if l_contact_m is None else float(l_contact_m)
    return EnvironmentEstimate(k_e, b_e, l_c, float(np.sqrt(np.mean(residual**2))), n)
