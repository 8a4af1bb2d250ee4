"""Double DQN with the dynamically weighted loss of eq. 6."""

from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from learner.network import QNetwork
from learner.replay import Batch
from protocol.schedule import linear_schedule


def double_q_target(online: nn.Module, target: nn.Module, reward: torch.Tensor, next_obs: torch.Tensor,
                    terminated: torch.Tensor, discount: torch.Tensor) -> torch.Tensor:
    """y = r + γ^k (1 − terminated) Q_target(s', argmax_a Q_online(s', a)), both nets with dropout off.

    With k = 1 this is eq. 6's target with double-Q action selection; the actors send γ^k per row.
    """
    with torch.no_grad():
        next_action = online(next_obs).argmax(dim=1, keepdim=True)
        return reward + discount * (1.0 - terminated) * target(next_obs).gather(1, next_action).squeeze(1)


def large_margin_loss(q_all: torch.Tensor, expert_action: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's imitation term per sample: max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), l = margin off a_E."""
    margins = torch.full_like(q_all, margin).scatter(1, expert_action[:, None], 0.0)
    return (q_all + margins).max(dim=1).values - q_all.gather(1, expert_action[:, None]).squeeze(1)


class UpdateResult(NamedTuple):
    stats: dict[str, float]
    td_abs: np.ndarray
    advantage: np.ndarray


class DDQN:
    """Online and target Q-networks; one :meth:`update` is one gradient step on one batch.

    Eq. 6: L = mean_i ω_i·N · ℓ(y_i − Q(s_i, a_i; θ)) with ℓ the squared error (``mse``, the paper) or
    the Huber loss (``huber``, DQN's usual choice). Q(s_i, a_i) is computed with dropout on (the
    network is trained as the MC-dropout model it is sampled as); targets with dropout off. With
    ``margin_weight`` > 0 the expert rows add ``margin_weight`` times the weighted large-margin
    loss, averaged over the batch: eq. 6 plus the imitation term of DQfD. The learning rate decays
    linearly from ``lr`` to ``lr_end`` over ``lr_decay_updates`` updates (0: constant), so the
    policy stops churning once learnt.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float, lr: float,
                 loss: str, grad_clip: float, target_update_every: int, seed: int,
                 margin: float = 0.8, margin_weight: float = 0.0, lr_end: float | None = None,
                 lr_decay_updates: int = 0) -> None:
        torch.manual_seed(seed)
        self.online = QNetwork(obs_dim, n_actions, hidden, dropout)
        self.target = copy.deepcopy(self.online).eval()
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=lr, fused=True)
        self.loss_fn = nn.functional.smooth_l1_loss if loss == "huber" else nn.functional.mse_loss
        self.grad_clip = grad_clip
        self.target_update_every = target_update_every
        self.margin, self.margin_weight = margin, margin_weight
        self.lr, self.lr_end, self.lr_decay_updates = lr, lr if lr_end is None else lr_end, lr_decay_updates
        self.updates = 0

    def learning_rate(self) -> float:
        """``lr`` falling linearly to ``lr_end`` over the first ``lr_decay_updates`` updates, then flat."""
        return linear_schedule(self.lr, self.lr_end, self.lr_decay_updates, self.updates) if self.lr_decay_updates else self.lr

    def update(self, batch: Batch) -> UpdateResult:
        """One step; returns stats, |δ_i| and Q(s_i, a_i) − Q(s_i, agent_action_i) for priorities."""
        obs = torch.from_numpy(batch.obs)
        next_obs = torch.from_numpy(batch.next_obs)
        reward = torch.from_numpy(batch.reward)
        terminated = torch.from_numpy(batch.terminated.astype(np.float32))
        weight = torch.from_numpy(batch.weight)
        action = torch.from_numpy(batch.action)
        self.online.eval()
        y = double_q_target(self.online, self.target, reward, next_obs, terminated, torch.from_numpy(batch.discount))
        self.online.train()
        q_all = self.online(obs)
        q = q_all.gather(1, action[:, None]).squeeze(1)
        loss = (weight * self.loss_fn(q, y, reduction="none")).mean()
        stats = {}
        if self.margin_weight > 0 and batch.expert.any():
            expert = torch.from_numpy(batch.expert)
            imitation = (weight[expert] * large_margin_loss(q_all[expert], action[expert], self.margin)).sum() / len(q)
            loss = loss + self.margin_weight * imitation
            stats["margin_loss"] = float(imitation.detach())
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), self.grad_clip)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.target_update_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        with torch.no_grad():
            td_abs = (y - q).abs().numpy()
            advantage = (q - q_all.gather(1, torch.from_numpy(batch.agent_action)[:, None]).squeeze(1)).numpy()
        stats.update(loss=float(loss.detach()), q_mean=float(q.detach().mean()))
        return UpdateResult(stats, td_abs, advantage)

    def state_dict(self) -> dict:
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
