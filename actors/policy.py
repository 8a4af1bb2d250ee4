"""The Q-network in numpy, from the weights the learner broadcasts; actors never import torch."""

from __future__ import annotations

import numpy as np


class NumpyQNetwork:
    """``Linear → ReLU → Dropout`` per hidden layer, then a linear head, as ``learner.network``.

    ``params`` is ``[W1, b1, W2, b2, ...]`` with ``W`` shaped ``(in, out)``.
    """

    def __init__(self, params: list[np.ndarray], dropout: float) -> None:
        self.layers = [
            (np.asarray(params[i], np.float32), np.asarray(params[i + 1], np.float32))
            for i in range(0, len(params), 2)
        ]
        self.dropout = dropout
        self.obs_dim = self.layers[0][0].shape[0]
        self.n_actions = self.layers[-1][0].shape[1]

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(s, ·) with dropout off; ``obs`` is ``(d,)`` or ``(n, d)``."""
        return self._forward(np.atleast_2d(obs).astype(np.float32), None).reshape(
            (-1, self.n_actions) if np.ndim(obs) == 2 else (self.n_actions,)
        )

    def mc_q_values(self, obs: np.ndarray, passes: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Q(s, ·) with dropout off, and ``passes`` MC-dropout samples f^{θ_i}(s) of eq. 1, ``(M, A)``.

        All passes run as one batch of M+1 rows; row 0 carries no dropout mask.
        """
        x = np.repeat(np.asarray(obs, np.float32)[None, :], passes + 1, axis=0)
        out = self._forward(x, rng)
        return out[0], out[1:]

    def _forward(self, x: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        keep = 1.0 - self.dropout
        for w, b in self.layers[:-1]:
            x = np.maximum(x @ w + b, 0.0)
            if rng is not None:
                scale = (rng.random(x.shape, dtype=np.float32) < keep) / np.float32(keep)
                scale[0] = 1.0
                x = x * scale
        w, b = self.layers[-1]
        return x @ w + b
