"""Imitation only: the policy of the ``bc``, ``thrifty`` and ``hgdagger`` baselines, trained on the expert's rows.

The network is the same dropout network the actors sample (so b, eq. 1, is still the MC-dropout
variance of the chosen action's output, here a logit); its outputs are trained as the logits of a
softmax policy by cross-entropy against the expert's actions, with dropout on as in the DDQN. Rows
the agent acted in carry no label and do not enter the loss: a batch without expert rows is no update.

:class:`ImitationPolicy` is the update the learner runs, written by hand on ``learner/fastnet.py``'s
pieces as the DDQN's is; :class:`ReferenceImitation` is the same update in torch autograd, which
``tests/test_fast_update.py`` compares it with.
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np
import torch
from torch import nn

from learner.ddqn import UpdateResult, autograd_step
from learner.fastnet import DropoutMasks, FlatTraining
from learner.network import QNetwork
from learner.replay import Batch
from protocol.config import Config
from protocol.schedule import optional_decay


class _ImitationBase:
    """L = −(1/|E|) Σ_{i ∈ E} log softmax(f(s_i))[a_i] over the batch's expert rows E, f with dropout on;
    Adam, the learner's learning-rate schedule and gradient clipping. The interface of
    :class:`learner.ddqn.DDQN` that the learner uses: :meth:`update`, ``updates``, ``online`` (exported as
    the weights), state."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float, lr: float, grad_clip: float,
                 seed: int, lr_end: float, lr_decay_updates: int, layer_norm: bool = False) -> None:
        torch.manual_seed(seed)
        self.seed, self.dropout = seed, dropout
        self.online = QNetwork(obs_dim, n_actions, hidden, dropout, layer_norm)
        self.lr, self.lr_end, self.lr_decay_updates, self.grad_clip = lr, lr_end, lr_decay_updates, grad_clip
        self.updates = 0

    @classmethod
    def from_config(cls, cfg: Config, obs_dim: int, n_actions: int) -> Self:
        L = cfg.learner
        return cls(obs_dim, n_actions, cfg.network.hidden, cfg.network.dropout, L.lr, L.grad_clip, cfg.run.seed,
                   L.lr * L.lr_end_ratio, L.lr_decay_updates, cfg.network.layer_norm)

    def learning_rate(self) -> float:
        return optional_decay(self.lr, self.lr_end, self.lr_decay_updates, self.updates)

    def update(self, batch: Batch) -> UpdateResult:
        """One gradient step on the batch's expert rows (none: no step, counted all the same, so the
        replay ratio stays the configured one)."""
        zeros, lr = np.zeros(len(batch.action), np.float32), self.learning_rate()
        self.updates += 1
        experts = int(np.count_nonzero(batch.expert))
        if not experts:
            return UpdateResult({"imitation_rows": 0.0}, zeros, zeros)
        return UpdateResult({**self._step(batch, lr), "imitation_rows": float(experts)}, zeros, zeros)

    def _step(self, batch: Batch, lr: float) -> dict[str, float]:
        """The step on a batch with expert rows; its loss and accuracy (argmax f(s_i) = a_i, dropout on)."""
        raise NotImplementedError


class ReferenceImitation(_ImitationBase):
    """The update in plain torch autograd: ``nn.functional.cross_entropy`` on the expert rows of the
    whole batch's forward, ``torch.optim.Adam``. With ``masks`` it draws the dropout masks the hand-written
    :class:`ImitationPolicy` of the same seed draws; with None, ``nn.Dropout``'s own (the learner's update
    before the hand-written one, which the bench measures as the baseline)."""

    def __init__(self, *args: Any, masks: DropoutMasks | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.masks = masks
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=self.lr, fused=True)

    def loss(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(L, the expert rows' logits, their actions), L differentiable in the parameters."""
        expert = torch.from_numpy(batch.expert)
        logits = self.online.train_forward(torch.from_numpy(batch.obs), self.masks)[expert]
        target = torch.from_numpy(batch.action)[expert]
        return nn.functional.cross_entropy(logits, target), logits, target

    def _step(self, batch: Batch, lr: float) -> dict[str, float]:
        loss, logits, target = self.loss(batch)
        autograd_step(self.optimizer, self.online, loss, lr, self.grad_clip)
        return {"loss": float(loss.detach()), "accuracy": float((logits.detach().argmax(dim=1) == target).float().mean())}

    def state_dict(self) -> dict:
        return {"online": self.online.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])


class ImitationPolicy(_ImitationBase):
    """:class:`ReferenceImitation`'s update by hand (:class:`learner.fastnet.FlatTraining`): the whole
    batch forward with dropout on, ∂L/∂f in closed form, the network's backward, clipping and Adam on
    flat tensors."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.flat = FlatTraining(self.online, self.dropout, self.seed, self.grad_clip)

    def gradient(self, batch: Batch) -> dict[str, float]:
        """∂L/∂θ into ``self.flat.optimizer.grad``, before clipping; the loss and the accuracy.

        With p_i = softmax(f(s_i)) and w_i = [i ∈ E]/|E|, ∂L/∂f(s_i) = w_i·(p_i − e_(a_i)): rows of the agent
        get no gradient. The softmax is shifted by each row's largest logit, log p_i[a_i] = z_i[a_i] − log Σ e^z_i.
        """
        rows, flat = len(batch.action), self.flat
        logits = flat.net.train_forward(torch.from_numpy(batch.obs), flat.masks.draw(rows)).numpy()
        taken = flat.row_starts(rows) + batch.action
        shifted = logits - logits.max(axis=1, keepdims=True)
        exp = np.exp(shifted)
        total = exp.sum(axis=1)
        weight = batch.expert / np.float32(np.count_nonzero(batch.expert))
        loss = -float(weight @ (shifted.ravel()[taken] - np.log(total)))
        grad = exp * (weight / total)[:, None]
        grad.ravel()[taken] -= weight
        flat.backward(grad.astype(np.float32, copy=False))
        accuracy = float(weight @ (shifted.argmax(axis=1) == batch.action))
        return {"loss": loss, "accuracy": accuracy}

    def _step(self, batch: Batch, lr: float) -> dict[str, float]:
        stats = self.gradient(batch)
        self.flat.optimizer.step(lr)
        return stats

    def state_dict(self) -> dict:
        return {"online": self.online.state_dict(), "updates": self.updates, **self.flat.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.updates = int(state["updates"])
        self.flat.load_state_dict(state)
