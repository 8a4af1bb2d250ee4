"""The Q-network's training step written out by hand on preallocated buffers: dropout masks, forward,
backward into one flat gradient, grad-norm clipping and Adam over one flat parameter tensor laid out so
that each layer, bias included, is one row-major GEMM (a LayerNorm's gain and shift beside its layer's).

Autograd, ``nn.Dropout``, ``clip_grad_norm_`` and ``torch.optim.Adam`` dispatch about 60 small ops and
as many Python calls per update; at batch 128 that overhead costs more than the matmuls. The maths is
the same: ``tests/test_fast_update.py`` checks the gradient against autograd and whole updates against
:class:`learner.ddqn.ReferenceDDQN`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from protocol.messages import LAYER_NORM_EPS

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
        self._keep: dict[int, tuple[np.ndarray, list[torch.Tensor]]] = {}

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
            masks = torch.empty(rows * sum(self.widths))
            bounds = np.cumsum([0, *self.widths]) * rows
            self._keep[rows] = masks.numpy(), [masks[a:b].view(rows, -1) for a, b in zip(bounds, bounds[1:])]
        kept, views = self._keep[rows]
        words = self.bits.random_raw(-(-len(kept) // 4))
        np.less(words.view(np.uint16)[: len(kept)], self.threshold, out=kept, casting="unsafe")
        return views


class BlockLayout:
    """Every parameter of a network in one flat tensor, module by module. An ``nn.Linear`` i is a block
    A_i = [W_iᵀ; b_i] of shape (in + 1, out): x·W_iᵀ + b_i = [x, 1]·A_i, one GEMM with the bias inside,
    both operands row-major. An ``nn.LayerNorm`` is a block N = [gain; shift] of shape (2, width), after
    the A of its layer.

    The module's parameters become views of the blocks (weight = A[:in].T, bias = A[in]; a LayerNorm's
    weight = N[0], bias = N[1]), so torch code, ``state_dict`` and the export still see ordinary
    modules. :meth:`canonical` gives any tensor of this layout in the order ``module.parameters()``
    concatenates (what checkpoints store).
    """

    def __init__(self, module: nn.Module) -> None:
        held = [m for m in module.modules() if isinstance(m, (nn.Linear, nn.LayerNorm))]
        if any(m.bias is None or m.weight is None or m.weight.ndim != 1 for m in held if isinstance(m, nn.LayerNorm)) \
                or any(m.bias is None for m in held) \
                or sum(p.numel() for p in module.parameters()) != sum(m.weight.numel() + m.bias.numel() for m in held):
            raise ValueError("BlockLayout holds Linear layers with a bias and LayerNorms over one dimension with a "
                             "gain and a shift, and no other parameters")
        self.is_linear = [isinstance(m, nn.Linear) for m in held]
        self.shapes = [(m.in_features + 1, m.out_features) if isinstance(m, nn.Linear) else (2, m.weight.numel())
                       for m in held]
        self.ends = np.cumsum([rows * cols for rows, cols in self.shapes]).tolist()
        self.params = torch.empty(self.ends[-1])
        for m, block in zip(held, self._all(self.params)):
            weight, bias = self._views(block, isinstance(m, nn.Linear))
            weight.copy_(m.weight.detach())
            bias.copy_(m.bias.detach())
            m.weight.data, m.bias.data = weight, bias

    def _all(self, flat: torch.Tensor) -> list[torch.Tensor]:
        return [flat[end - rows * cols: end].view(rows, cols) for (rows, cols), end in zip(self.shapes, self.ends)]

    @staticmethod
    def _views(block: torch.Tensor, linear: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """A block as its module's (weight, bias)."""
        return (block[:-1].T, block[-1]) if linear else (block[0], block[1])

    def blocks(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """The (in + 1, out) blocks of the Linear layers in ``flat``, a tensor of this layout."""
        return [block for block, linear in zip(self._all(flat), self.is_linear) if linear]

    def norms(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """The (2, width) blocks [gain; shift] of the LayerNorms in ``flat`` (none without LayerNorm)."""
        return [block for block, linear in zip(self._all(flat), self.is_linear) if not linear]

    def _parts(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``flat`` as the module's parameters, in ``module.parameters()`` order: W_1, b_1, W_2, b_2, ...
        (each LayerNorm's gain and shift after its layer's W and b)."""
        return [part for block, linear in zip(self._all(flat), self.is_linear) for part in self._views(block, linear)]

    def canonical(self, flat: torch.Tensor) -> torch.Tensor:
        """``flat`` as W_1 (out, in), b_1, W_2, b_2, ... each row-major, concatenated: a new tensor."""
        return torch.cat([part.reshape(-1) for part in self._parts(flat)])

    def load_canonical(self, flat: torch.Tensor, canonical: torch.Tensor) -> None:
        """Write ``canonical`` (:meth:`canonical`'s order) into ``flat`` (this layout)."""
        offset = 0
        for part in self._parts(flat):
            part.copy_(canonical[offset: offset + part.numel()].view_as(part))
            offset += part.numel()


class FastQ:
    """Forward and backward of ``QNetwork`` (Linear → [LayerNorm →] ReLU → Dropout per hidden layer, linear
    head) on the blocks of a :class:`BlockLayout`: ``blocks`` the Linear layers', ``norms`` the LayerNorms'
    (empty: no LayerNorm).

    Each layer's input lives in a preallocated (rows, in + 1) buffer whose last column is the constant
    that multiplies the bias row. A hidden activation is stored unscaled, a = ReLU(y)·keep, and the
    dropout scale 1/q rides on the next GEMM's ``alpha``; that layer's constant column is q, so the
    bias comes out unscaled. y is the GEMM's output z, or with LayerNorm y = gain·ẑ + shift with
    ẑ = (z − mean(z))·rstd, rstd = 1/sqrt(var(z) + ε) over the layer's units (z, its mean and rstd are
    kept for the backward). a > 0 exactly where the unit passed both the ReLU and the mask, which is
    where the backward lets the gradient through.
    """

    def __init__(self, blocks: list[torch.Tensor], norms: list[torch.Tensor], scale: float) -> None:
        if norms and len(norms) != len(blocks) - 1:
            raise ValueError(f"{len(norms)} LayerNorms for {len(blocks) - 1} hidden layers")
        self.blocks, self.norms = blocks, norms
        self.weights = [block[:-1].T for block in blocks]
        self.scale = scale
        self._buffers: dict[tuple[bool, bool, int], _Buffers] = {}

    def _prepared(self, dropout: bool, backward: bool, rows: int) -> _Buffers:
        key = (dropout, backward, rows)
        if key not in self._buffers:
            self._buffers[key] = _Buffers(self.blocks, bool(self.norms), rows, 1.0 / self.scale if dropout else 1.0,
                                          backward)
        return self._buffers[key]

    def _forward(self, obs: torch.Tensor, keep: list[torch.Tensor] | None, backward: bool) -> torch.Tensor:
        bufs = self._prepared(keep is not None, backward, obs.shape[0])
        bufs.obs.copy_(obs)
        alpha = 1.0
        for i, (block, x, y) in enumerate(zip(self.blocks, bufs.inputs, bufs.outputs)):
            if i == len(self.blocks) - 1:
                torch.addmm(y, x, block, beta=0.0, alpha=alpha, out=y)
                break
            if self.norms:
                z, norm = bufs.pre_norm[i], self.norms[i]
                torch.addmm(z, x, block, beta=0.0, alpha=alpha, out=z)
                normed, bufs.mean[i], bufs.rstd[i] = torch.native_layer_norm(z, [z.shape[1]], norm[0], norm[1],
                                                                             LAYER_NORM_EPS)
                torch.clamp_min(normed, 0.0, out=y)
            else:
                torch.addmm(y, x, block, beta=0.0, alpha=alpha, out=y)
                y.relu_()
            if keep is not None:
                y.mul_(keep[i])
                alpha = self.scale
        return bufs.outputs[-1]

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Q(s, ·) with dropout off; the result is overwritten by the next call."""
        return self._forward(obs, None, backward=False)

    def train_forward(self, obs: torch.Tensor, keep: list[torch.Tensor]) -> torch.Tensor:
        """Q(s, ·) with dropout on (0/1 masks ``keep``); the result is overwritten by the next call."""
        return self._forward(obs, keep, backward=True)

    def plain_forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Q(s, ·) with dropout off, kept for a :meth:`backward` with ``dropout=False`` (buffers of their own:
        :meth:`q_values` and :meth:`train_forward` leave it be); overwritten by the next call."""
        return self._forward(obs, None, backward=True)

    def backward(self, grad_q: torch.Tensor, grads: list[torch.Tensor], norm_grads: list[torch.Tensor],
                 dropout: bool = True, accumulate: bool = False) -> None:
        """∂L/∂A_i into ``grads`` and ∂L/∂N_i into ``norm_grads`` (the blocks of the flat gradient) from
        ∂L/∂Q of the last :meth:`train_forward` (``dropout``) or :meth:`plain_forward`; ``accumulate`` adds
        to what they hold instead of overwriting it.

        ∂L/∂A_i = α_i·X_iᵀ·G_i gives the weights' and the bias's gradient in one GEMM (the constant column
        times α_i is 1); ∂L/∂y_(i−1) = α_i·G_i·W_i masked where X_i > 0. Without LayerNorm that is
        G_(i−1); with it, for g = ∂L/∂y: ∂L/∂gain = Σ_rows g·ẑ, ∂L/∂shift = Σ_rows g, and with h = g·gain,
        G_(i−1) = rstd·(h − mean(h) − ẑ·mean(h·ẑ)), means over the layer's units (aten's LayerNorm backward
        kernel, on the z, mean and rstd the forward kept).
        """
        bufs = self._prepared(dropout, True, grad_q.shape[0])
        g, beta = grad_q, 1.0 if accumulate else 0.0
        for i in range(len(self.blocks) - 1, -1, -1):
            alpha = self.scale if i and dropout else 1.0
            torch.addmm(grads[i], bufs.inputs_t[i], g, beta=beta, alpha=alpha, out=grads[i])
            if i:
                grad_in = bufs.input_grads[i]
                assert grad_in is not None, "every block but the first has input gradients"
                g = torch.addmm(grad_in, g, self.weights[i], beta=0.0, alpha=alpha, out=grad_in)
                torch.ops.aten.threshold_backward.grad_input(g, bufs.outputs[i - 1], 0.0, grad_input=g)
                if self.norms:
                    j = i - 1
                    z, norm = bufs.pre_norm[j], self.norms[j]
                    g, grad_gain, grad_shift = torch.ops.aten.native_layer_norm_backward(
                        g, z, [z.shape[1]], bufs.mean[j], bufs.rstd[j], norm[0], norm[1], [True, True, True])
                    if accumulate:
                        norm_grads[j][0].add_(grad_gain)
                        norm_grads[j][1].add_(grad_shift)
                    else:
                        norm_grads[j][0].copy_(grad_gain)
                        norm_grads[j][1].copy_(grad_shift)


class _Buffers:
    """One batch size's preallocated tensors: each layer's (rows, in + 1) input X_i with its constant
    column set, the view of X_(i+1) a layer writes (the last layer: the Q-values); with LayerNorm each
    hidden layer's GEMM output z and the (rows, 1) mean and rstd of the last forward (aten's kernels
    return new ones: their ``out=`` forms copy, and cost more); for a ``backward`` also X_iᵀ and ∂L/∂X_i of
    each layer but the first (index i; None at 0). ``hidden_constant`` is the hidden layers' constant
    column: q with dropout, 1 without."""

    def __init__(self, blocks: list[torch.Tensor], layer_norm: bool, rows: int, hidden_constant: float,
                 backward: bool) -> None:
        self.inputs = [torch.empty(rows, block.shape[0]) for block in blocks]
        for i, x in enumerate(self.inputs):
            x[:, -1] = hidden_constant if i else 1.0
        self.obs = self.inputs[0][:, :-1]
        self.outputs = [x[:, :-1] for x in self.inputs[1:]] + [torch.empty(rows, blocks[-1].shape[1])]
        widths = [block.shape[1] for block in blocks[:-1]] if layer_norm else []
        self.pre_norm = [torch.empty(rows, w) for w in widths]
        self.mean = [torch.empty(rows, 1) for _ in widths]
        self.rstd = [torch.empty(rows, 1) for _ in widths]
        if backward:
            self.inputs_t = [x.T for x in self.inputs]
            self.input_grads = [None] + [torch.empty(rows, block.shape[0] - 1) for block in blocks[1:]]


class FlatAdam:
    """Adam (Kingma & Ba; ``torch.optim.Adam``'s defaults) on a :class:`BlockLayout`'s flat parameters,
    after clipping the gradient's global L2 norm to ``max_norm`` as ``clip_grad_norm_`` does:
    g ← g·min(1, c/(‖g‖ + 1e-6)).

    The update is torch's fused Adam kernel called once, on the single flat tensor. Its state is saved
    in the layout's canonical order, so a checkpoint does not depend on the layout.
    """

    def __init__(self, layout: BlockLayout, max_norm: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.layout, self.params = layout, layout.params
        self.max_norm, self.betas, self.eps = max_norm, betas, eps
        self.grad = torch.zeros_like(self.params)
        self.grad_values = self.grad.numpy()
        self.exp_avg = torch.zeros_like(self.params)
        self.exp_avg_sq = torch.zeros_like(self.params)
        self.step_count = torch.zeros(())
        self.lr = 0.0

    def step(self, lr: float) -> None:
        """Clip the gradient in place, then one Adam step with learning rate ``lr``."""
        self.lr = lr
        norm = float(np.dot(self.grad_values, self.grad_values)) ** 0.5
        if norm + 1e-6 > self.max_norm:
            self.grad.mul_(self.max_norm / (norm + 1e-6))
        self.step_count += 1
        torch._fused_adam_([self.params], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_count],
                           lr=lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                           amsgrad=False, maximize=False)

    def state_dict(self) -> dict:
        return {"exp_avg": self.layout.canonical(self.exp_avg), "exp_avg_sq": self.layout.canonical(self.exp_avg_sq),
                "step": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.layout.load_canonical(self.exp_avg, state["exp_avg"])
        self.layout.load_canonical(self.exp_avg_sq, state["exp_avg_sq"])
        self.step_count.copy_(state["step"])


class FlatTraining:
    """What a hand-written update of one dropout network needs: its parameters as a :class:`BlockLayout`
    (``params``), :class:`FastQ` over them (``net``), the :class:`DropoutMasks` of its hidden layers, the
    flat gradient's blocks (``grads``, and ``norm_grads`` of the LayerNorms if it has them) and :class:`FlatAdam`.

    It turns on flush-to-zero for the process: dead ReLUs leave Adam's moments denormal, which made Adam
    8× slower on this CPU.
    """

    def __init__(self, module: nn.Module, dropout: float, seed: int, grad_clip: float) -> None:
        torch.set_flush_denormal(True)
        self.layout = BlockLayout(module)
        self.params = self.layout.params
        blocks = self.layout.blocks(self.params)
        self.masks = DropoutMasks(dropout, [block.shape[1] for block in blocks[:-1]], seed)
        self.optimizer = FlatAdam(self.layout, grad_clip)
        self.net = FastQ(blocks, self.layout.norms(self.params), self.masks.scale)
        self.grads = self.layout.blocks(self.optimizer.grad)
        self.norm_grads = self.layout.norms(self.optimizer.grad)
        self._row_index: dict[int, np.ndarray] = {}

    def row_starts(self, rows: int) -> np.ndarray:
        """Where each row of a C-ordered (rows, outputs) array of the network's outputs starts in its ravel."""
        if rows not in self._row_index:
            self._row_index[rows] = np.arange(0, rows * self.layout.shapes[-1][1], self.layout.shapes[-1][1])
        return self._row_index[rows]

    def backward(self, grad_out: np.ndarray, dropout: bool = True, accumulate: bool = False) -> None:
        """∂L/∂θ into ``optimizer.grad`` from ∂L/∂outputs of the last ``net.train_forward`` (``dropout``) or
        ``net.plain_forward``; ``accumulate``: added to the gradient there."""
        self.net.backward(torch.from_numpy(grad_out), self.grads, self.norm_grads, dropout, accumulate)

    def state_dict(self) -> dict:
        """Adam's state and the masks' generator (the parameters are the module's, saved with it)."""
        return {"optimizer": self.optimizer.state_dict(), "masks": self.masks.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.masks.load_state_dict(state["masks"])
