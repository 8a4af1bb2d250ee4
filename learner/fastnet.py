"""The Q-network's training step written out by hand on preallocated buffers: dropout masks, forward,
backward into one flat gradient, grad-norm clipping and Adam over one flat parameter tensor.

Autograd, ``nn.Dropout``, ``clip_grad_norm_`` and ``torch.optim.Adam`` dispatch about 60 small ops and
as many Python calls per update; at batch 128 that overhead costs more than the matmuls. The maths is
the same: ``tests/test_fast_update.py`` checks the gradient against autograd and whole updates against
:class:`learner.ddqn.ReferenceDDQN`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

MASK_LEVELS = 1 << 16


class DropoutMasks:
    """Inverted-dropout keep masks from 16-bit draws of numpy's SFC64.

    A unit is kept iff u < K for u uniform on 0..65535 and K = round((1 − p)·65536), so it is kept with
    probability q = K/65536 (within 2⁻¹⁷ of 1 − p) and a kept unit is scaled by 1/q: the mean mask is
    exactly 1, as with ``nn.Dropout``. One draw serves every hidden layer of a batch.
    """

    def __init__(self, p: float, widths: list[int], seed: int) -> None:
        self.threshold = max(1, min(MASK_LEVELS, round((1.0 - p) * MASK_LEVELS)))
        self.scale = MASK_LEVELS / self.threshold
        self.widths = widths
        self.bits = np.random.SFC64(seed)
        self._keep: dict[int, tuple[np.ndarray, torch.Tensor, list[torch.Tensor]]] = {}

    def state_dict(self) -> dict:
        """The generator's position as plain ints (a checkpoint loads with ``weights_only=True``)."""
        state = self.bits.state
        return {"state": [int(w) for w in state["state"]["state"]], "has_uint32": int(state["has_uint32"]),
                "uinteger": int(state["uinteger"])}

    def load_state_dict(self, state: dict) -> None:
        self.bits.state = {"bit_generator": "SFC64", "has_uint32": state["has_uint32"], "uinteger": state["uinteger"],
                           "state": {"state": np.array(state["state"], np.uint64)}}

    def draw(self, rows: int) -> list[torch.Tensor]:
        """Keep masks of 0.0 and 1.0 (unscaled), (rows, width) per hidden layer; overwritten by the next draw."""
        if rows not in self._keep:
            kept = np.empty(rows * sum(self.widths), bool)
            masks = torch.empty(len(kept))
            bounds = np.cumsum([0, *self.widths]) * rows
            self._keep[rows] = kept, masks, [masks[a:b].view(rows, -1) for a, b in zip(bounds, bounds[1:])]
        kept, masks, views = self._keep[rows]
        words = self.bits.random_raw(-(-len(kept) // 4))
        np.less(words.view(np.uint16)[: len(kept)], self.threshold, out=kept)
        masks.copy_(torch.from_numpy(kept))
        return views


def flatten_parameters(module: nn.Module) -> torch.Tensor:
    """Move every parameter of ``module`` into one contiguous tensor (the parameters become views of it)."""
    params = list(module.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    offset = 0
    for p in params:
        p.data = flat[offset: offset + p.numel()].view_as(p)
        offset += p.numel()
    return flat


class FastQ:
    """Forward and backward of ``QNetwork`` (Linear → ReLU → Dropout per hidden layer, linear head).

    ``layers`` are the network's (weight (out, in), bias) pairs. :meth:`train_forward` keeps what
    :meth:`backward` needs. A hidden activation is stored unscaled, a = ReLU(z)·keep, and the dropout
    scale 1/q rides on the next matmul's ``alpha``; a > 0 exactly where the unit passed both the ReLU
    and the mask, which is where the backward lets the gradient through.
    """

    def __init__(self, layers: list[tuple[torch.Tensor, torch.Tensor]], scale: float) -> None:
        self.layers = [(w, w.T, b) for w, b in layers]
        self.scale = scale
        self._buffers: dict[tuple[str, int], list[torch.Tensor]] = {}

    def _buffer(self, name: str, rows: int) -> list[torch.Tensor]:
        """One (rows, out) tensor per layer, allocated on first use for each batch size."""
        key = (name, rows)
        if key not in self._buffers:
            self._buffers[key] = [torch.empty(rows, w.shape[0]) for w, _, _ in self.layers]
        return self._buffers[key]

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Q(s, ·) with dropout off; the result is overwritten by the next call."""
        x = obs
        out = self._buffer("eval", obs.shape[0])
        for (_, w_t, b), z in zip(self.layers[:-1], out):
            x = torch.addmm(b, x, w_t, out=z).relu_()
        _, w_t, b = self.layers[-1]
        return torch.addmm(b, x, w_t, out=out[-1])

    def train_forward(self, obs: torch.Tensor, keep: list[torch.Tensor]) -> torch.Tensor:
        """Q(s, ·) with dropout on (0/1 masks ``keep``); the result is overwritten by the next call."""
        acts = self._buffer("train", obs.shape[0])
        self.inputs = obs
        x, alpha = obs, 1.0
        for (_, w_t, b), a, kept in zip(self.layers[:-1], acts, keep):
            x, alpha = torch.addmm(b, x, w_t, alpha=alpha, out=a).relu_().mul_(kept), self.scale
        _, w_t, b = self.layers[-1]
        return torch.addmm(b, x, w_t, alpha=alpha, out=acts[-1])

    def backward(self, grad_q: torch.Tensor, grads: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        """∂L/∂θ into ``grads`` (views of the flat gradient) from ∂L/∂Q of the last :meth:`train_forward`."""
        acts = self._buffer("train", grad_q.shape[0])
        g = grad_q
        for i in range(len(self.layers) - 1, -1, -1):
            w = self.layers[i][0]
            gw, gb = grads[i]
            x, alpha = (acts[i - 1], self.scale) if i else (self.inputs, 1.0)
            torch.addmm(gw, g.T, x, beta=0.0, alpha=alpha, out=gw)
            torch.sum(g, 0, out=gb)
            if i:
                g = torch.ops.aten.threshold_backward(torch.mm(g, w).mul_(self.scale), x, 0.0)


class FlatAdam:
    """Adam (Kingma & Ba; ``torch.optim.Adam``'s defaults) on one flat tensor, after clipping the
    gradient's global L2 norm to ``max_norm`` as ``clip_grad_norm_`` does: g ← g·min(1, c/(‖g‖ + 1e-6)).

    The update is torch's fused Adam kernel called once, on the single flat tensor.
    """

    def __init__(self, params: torch.Tensor, max_norm: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params, self.max_norm, self.betas, self.eps = params, max_norm, betas, eps
        self.grad = torch.zeros_like(params)
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.step_count = torch.zeros(())
        self.lr = 0.0

    def step(self, lr: float) -> None:
        """Clip the gradient in place, then one Adam step with learning rate ``lr``."""
        self.lr = lr
        norm = float(torch.linalg.vector_norm(self.grad))
        if norm + 1e-6 > self.max_norm:
            self.grad.mul_(self.max_norm / (norm + 1e-6))
        self.step_count += 1
        torch._fused_adam_([self.params], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_count],
                           lr=lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                           amsgrad=False, maximize=False)

    def state_dict(self) -> dict:
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "step": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self.step_count.copy_(state["step"])

