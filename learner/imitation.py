"""Imitation only: the policy of the ``bc``, ``thrifty`` and ``hgdagger`` baselines, trained on the expert's rows.

The network is the same dropout network the actors sample (so b, eq. 1, is still the MC-dropout
variance of the chosen action's output, here a logit); its outputs are trained as the logits of a
softmax policy by cross-entropy against the expert's actions, with dropout on as in the DDQN. Rows
the agent acted in carry no label and do not enter the loss: a batch without expert rows is no update.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from learner.ddqn import UpdateResult, autograd_step
from learner.network import QNetwork
from learner.replay import Batch
from protocol.config import Config
from protocol.schedule import linear_schedule


class ImitationPolicy:
    """L = −(1/|E|) Σ_{i ∈ E} log softmax(f(s_i))[a_i] over the batch's expert rows E; Adam, the learner's
    learning-rate schedule and gradient clipping. The interface of :class:`learner.ddqn.DDQN` that the
    learner uses: :meth:`update`, ``updates``, ``online`` (exported as the weights), state."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float, lr: float, grad_clip: float,
                 seed: int, lr_end: float, lr_decay_updates: int) -> None:
        torch.manual_seed(seed)
        self.online = QNetwork(obs_dim, n_actions, hidden, dropout)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=lr)
        self.lr, self.lr_end, self.lr_decay_updates, self.grad_clip = lr, lr_end, lr_decay_updates, grad_clip
        self.updates = 0

    @classmethod
    def from_config(cls, cfg: Config, obs_dim: int, n_actions: int) -> ImitationPolicy:
        L = cfg.learner
        return cls(obs_dim, n_actions, cfg.network.hidden, cfg.network.dropout, L.lr, L.grad_clip, cfg.run.seed,
                   L.lr * L.lr_end_ratio, L.lr_decay_updates)

    def learning_rate(self) -> float:
        if not self.lr_decay_updates:
            return self.lr
        return linear_schedule(self.lr, self.lr_end, self.lr_decay_updates, self.updates)

    def update(self, batch: Batch) -> UpdateResult:
        """One gradient step on the batch's expert rows (none: no step, counted all the same, so the
        replay ratio stays the configured one)."""
        rows, lr = len(batch.action), self.learning_rate()
        self.updates += 1
        zeros = np.zeros(rows, np.float32)
        if not batch.expert.any():
            return UpdateResult({"imitation_rows": 0.0}, zeros, zeros)
        self.online.train()
        logits = self.online(torch.from_numpy(batch.obs[batch.expert]))
        target = torch.from_numpy(batch.action[batch.expert])
        loss = nn.functional.cross_entropy(logits, target)
        autograd_step(self.optimizer, self.online, loss, lr, self.grad_clip)
        accuracy = float((logits.detach().argmax(dim=1) == target).float().mean())
        return UpdateResult({"loss": float(loss.detach()), "accuracy": accuracy,
                             "imitation_rows": float(batch.expert.sum())}, zeros, zeros)

    def state_dict(self) -> dict:
        return {"online": self.online.state_dict(), "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
