"""The Q-network in numpy, from the weights the learner broadcasts; actors never import torch."""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from protocol.messages import LAYER_NORM_EPS, Layer, PolicyWeights, network_layers


def one_blas_thread() -> threadpool_limits:
    """numpy's BLAS on one thread, for an actor process (a context manager). The batched pass of
    N·(M+1) rows is large enough for OpenBLAS to go parallel, and beside the learner, the router and
    other actors its threads wait on each other: on this 2-core machine, 8 envs per process ran at
    248 env steps/s with OpenBLAS's default threads and 2,382 with one."""
    return threadpool_limits(limits=1, user_api="blas")


MASK_LEVELS = 1 << 16
"""Dropout masks are drawn as 16-bit integers (two per 32-bit draw: half the cost of float draws)."""


class NumpyQNetwork:
    """Per hidden layer ``Linear → [LayerNorm →] ReLU → Dropout``, then a linear head, as ``learner.network``.

    ``params`` is laid out as :class:`protocol.messages.PolicyWeights` carries it (``W`` shaped
    ``(in, out)``); weights of any other layout raise ProtocolError naming the layer.
    """

    def __init__(self, params: list[np.ndarray], dropout: float, layer_norm: bool = False) -> None:
        self.layers = network_layers([np.asarray(p, np.float32) for p in params], layer_norm)
        self.dropout = dropout
        self.obs_dim = self.layers[0].w.shape[0]
        self.n_actions = self.layers[-1].w.shape[1]
        self.keep_below = round((1.0 - dropout) * MASK_LEVELS)
        self.keep = self.keep_below / MASK_LEVELS
        self.widths = [layer.w.shape[1] for layer in self.layers[:-1]]
        self.mc_weights = [self.layers[0].w, *(layer.w / np.float32(self.keep) for layer in self.layers[1:])]
        self.averaging = {w: np.full(w, 1.0 / w, np.float32) for w in self.widths}

    @classmethod
    def from_weights(cls, weights: PolicyWeights) -> NumpyQNetwork:
        """The network a weights message describes."""
        return cls(weights.params, weights.dropout, weights.layer_norm)

    def _hidden(self, x: np.ndarray, w: np.ndarray, layer: Layer) -> np.ndarray:
        """ReLU of the hidden layer's affine map of ``x`` by ``w`` (its own W or the MC pass's scaled
        one), normalised first where the layer has a LayerNorm (the means over units as products with a
        vector of 1/width: BLAS does them faster than numpy's reductions)."""
        z = x @ w + layer.b
        if layer.gain is not None:
            averaging = self.averaging[z.shape[1]]
            z -= (z @ averaging)[:, None]
            z *= (1.0 / np.sqrt(np.square(z) @ averaging + np.float32(LAYER_NORM_EPS)))[:, None]
            z *= layer.gain
            z += layer.shift
        return np.maximum(z, 0.0, out=z)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q(s, ·) with dropout off; ``obs`` is ``(d,)`` or ``(n, d)``."""
        x = np.atleast_2d(obs).astype(np.float32)
        for layer in self.layers[:-1]:
            x = self._hidden(x, layer.w, layer)
        head = self.layers[-1]
        return (x @ head.w + head.b).reshape((-1, self.n_actions) if np.ndim(obs) == 2 else (self.n_actions,))

    def mc_q_values_batch(self, obs: np.ndarray, passes: int,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 1's samples for N observations ``(N, d)`` in one forward of N·(M+1) rows: Q with dropout
        off ``(N, A)`` (each observation's row 0, no mask) and the M MC-dropout samples ``(N, M, A)``.

        A unit is kept iff a 16-bit draw is below ``keep_below``, so with probability q = keep_below/2¹⁶
        (within 2⁻¹⁷ of 1 − dropout), and scaled by 1/q, so the mean mask is exactly 1; the 1/q is folded
        into the next layer's weights, and row 0 is multiplied by q instead of masked (a LayerNorm acts on
        z = x @ W + b, which the fold leaves as it is). The draws of all
        layers come from one call, observation by observation (an even count of 16-bit words each), so
        the result equals N calls of one observation each on the same ``rng``, in order.
        """
        obs = np.asarray(obs, np.float32)
        n, rows = obs.shape[0], passes + 1
        total = sum(self.widths)
        words = total + total % 2
        draws = np.frombuffer(rng.bytes(2 * n * rows * words), np.uint16).reshape(n, rows, words)
        scale = (draws[:, :, :total] < self.keep_below).astype(np.float32)
        scale[:, 0] = np.float32(self.keep)
        scale = scale.reshape(n * rows, total)
        x = np.repeat(obs[:, None, :], rows, axis=1).reshape(n * rows, -1)
        start = 0
        for w, layer, width in zip(self.mc_weights, self.layers, self.widths):
            x = self._hidden(x, w, layer)
            x *= scale[:, start:start + width]
            start += width
        out = (x @ self.mc_weights[-1] + self.layers[-1].b).reshape(n, rows, self.n_actions)
        return out[:, 0], out[:, 1:]
