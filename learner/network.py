"""The dropout Q-network (MC-dropout, eq. 1) and its export to the wire format actors run in numpy."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from learner.fastnet import DropoutMasks


class QNetwork(nn.Module):
    """``Linear → ReLU → Dropout(p)`` per hidden layer, then a linear head giving Q(s, ·)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU(), nn.Dropout(dropout)]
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
        """``[W1, b1, W2, b2, ...]`` as float32 with W shaped (in, out), the layout of PolicyWeights."""
        out = []
        for layer in self.body:
            if isinstance(layer, nn.Linear):
                out += [layer.weight.detach().T.numpy().astype(np.float32, order="C"),
                        layer.bias.detach().numpy().astype(np.float32)]
        return out
