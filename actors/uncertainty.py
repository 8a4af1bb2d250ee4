"""Decision uncertainty b of eq. 1 from MC-dropout samples."""

from __future__ import annotations

import numpy as np


def decision_uncertainties(q_samples: np.ndarray, actions: np.ndarray, scalar: str = "chosen",
                           tau_inv: float = 0.0) -> np.ndarray:
    """b = E[a_mᵀa_m] − E[a_m]ᵀE[a_m] with the τ⁻¹I term of eq. 1b, for N decisions at once: ``q_samples``
    of shape (N, M, A), the chosen ``actions`` (N,); returns b of shape (N,).

    Q-values are a vector per state, so eq. 1c needs a scalar:

    - ``"chosen"``: the variance across the M passes of the chosen action's Q, plus τ⁻¹;
    - ``"mean"``: the mean over actions of the per-action variance, plus τ⁻¹.

    Variances are the population form (1/M), exactly as eq. 1a/1b average over the M passes.
    """
    q = np.asarray(q_samples, np.float64)
    passes = q.shape[1]
    if scalar == "chosen":
        column = q[np.arange(q.shape[0]), :, np.asarray(actions)]
        value = np.add.reduce(column * column, axis=1) / passes - (np.add.reduce(column, axis=1) / passes) ** 2
    elif scalar == "mean":
        per_action = np.add.reduce(q * q, axis=1) / passes - (np.add.reduce(q, axis=1) / passes) ** 2
        value = np.add.reduce(per_action, axis=1) / q.shape[2]
    else:
        raise ValueError(f"unknown uncertainty scalar {scalar!r}")
    return np.maximum(value, 0.0) + tau_inv


def decision_uncertainty(q_samples: np.ndarray, action: int, scalar: str = "chosen", tau_inv: float = 0.0) -> float:
    """b of one decision from ``q_samples`` of shape (M, A): :func:`decision_uncertainties` of one."""
    return float(decision_uncertainties(np.asarray(q_samples)[None], np.array([action]), scalar, tau_inv)[0])
