"""The dropout Q-network (MC-dropout, eq. 1), optionally with LayerNorm, and its export to the wire format actors run in numpy."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from learner.fastnet import DropoutMasks
from protocol.messages import LAYER_NORM_EPS


class QNetwork(nn.Module):
    """``Linear → ReLU → Dropout(p)`` per hidden layer, with ``layer_norm`` ``Linear → LayerNorm → ReLU →
    Dropout(p)``, then a linear head giving Q(s, ·)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float, layer_norm: bool = False) -> None:
        super().__init__()
        self.layer_norm = layer_norm
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            norm = [nn.LayerNorm(h, eps=LAYER_NORM_EPS)] if layer_norm else []
            layers += [nn.Linear(width, h), *norm, nn.ReLU(), nn.Dropout(dropout)]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.body = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(obs)

    def train_forward(self, obs: torch.Tensor, masks: DropoutMasks | None) -> torch.Tensor:
        """The outputs with dropout on: ``nn.Dropout``'s own draws (``masks`` None), or the next draw of
        ``masks`` (the draw a hand-written update of the same generator makes, so the two can be compared)."""
        self.train()
        if masks is None:
            return self.body(obs)
        keep = iter(masks.draw(len(obs)))
        x = obs
        for layer in self.body:
            x = x * next(keep) * masks.scale if isinstance(layer, nn.Dropout) else layer(x)
        return x

    def export(self) -> list[np.ndarray]:
        """``[W1, b1, W2, b2, ...]`` (with LayerNorm ``[W1, b1, gain1, shift1, W2, ...]``) as float32 with W
        shaped (in, out), the layout of PolicyWeights."""
        out = []
        for layer in self.body:
            if isinstance(layer, nn.Linear):
                out += [layer.weight.detach().T.numpy().astype(np.float32, order="C"),
                        layer.bias.detach().numpy().astype(np.float32)]
            elif isinstance(layer, nn.LayerNorm):
                out += [layer.weight.detach().numpy().astype(np.float32), layer.bias.detach().numpy().astype(np.float32)]
        return out
