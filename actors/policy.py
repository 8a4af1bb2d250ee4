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
        """Q(s, ·) with dropout off, and ``passes`` MC-dropout samples f^{θ_i}(s) of eq. 1, ``(M, A)``:
        :meth:`mc_q_values_batch` of the one observation."""
        q_det, q_mc = self.mc_q_values_batch(np.asarray(obs)[None, :], passes, rng)
        return q_det[0], q_mc[0]

    def mc_q_values_batch(self, obs: np.ndarray, passes: int,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 1's samples for N observations ``(N, d)`` in one forward of N·(M+1) rows: Q with dropout
        off ``(N, A)`` (each observation's row 0, no mask) and the M MC-dropout samples ``(N, M, A)``.

        The masks of all layers are drawn in one call, observation by observation, so the result equals
        N calls of one observation each on the same ``rng``, in order.
        """
        obs = np.asarray(obs, np.float32)
        n, rows = obs.shape[0], passes + 1
        x = np.repeat(obs[:, None, :], rows, axis=1).reshape(n * rows, -1)
        widths = [w.shape[1] for w, _ in self.layers[:-1]]
        keep = 1.0 - self.dropout
        scales = (rng.random((n, rows, sum(widths)), dtype=np.float32) < keep) / np.float32(keep)
        scales[:, 0] = 1.0
        out = self._forward(x, np.split(scales.reshape(n * rows, -1), np.cumsum(widths)[:-1], axis=1))
        out = out.reshape(n, rows, self.n_actions)
        return out[:, 0], out[:, 1:]

    def _forward(self, x: np.ndarray, scales: list[np.ndarray] | None) -> np.ndarray:
        for i, (w, b) in enumerate(self.layers[:-1]):
            x = np.maximum(x @ w + b, 0.0)
            if scales is not None:
                x = x * scales[i]
        w, b = self.layers[-1]
        return x @ w + b
