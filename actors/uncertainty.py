"""Decision uncertainty b of eq. 1 from MC-dropout samples."""

from __future__ import annotations

import numpy as np


def decision_uncertainty(q_samples: np.ndarray, action: int, scalar: str = "chosen", tau_inv: float = 0.0) -> float:
    """b = E[a_mᵀa_m] − E[a_m]ᵀE[a_m] with the τ⁻¹I term of eq. 1b, from ``q_samples`` of shape (M, A).

    Q-values are a vector per state, so eq. 1c needs a scalar:

    - ``"chosen"``: the variance across the M passes of the chosen action's Q, plus τ⁻¹;
    - ``"mean"``: the mean over actions of the per-action variance, plus τ⁻¹.

    Variances are the population form (1/M), exactly as eq. 1a/1b average over the M passes.
    """
    q = np.asarray(q_samples, np.float64)
    if scalar == "chosen":
        column = q[:, action]
        value = np.mean(column * column) - np.mean(column) ** 2
    elif scalar == "mean":
        value = float(np.mean(np.mean(q * q, axis=0) - np.mean(q, axis=0) ** 2))
    else:
        raise ValueError(f"unknown uncertainty scalar {scalar!r}")
    return max(float(value), 0.0) + tau_inv
