"""Double DQN with the dynamically weighted loss of eq. 6."""

from __future__ import annotations

import copy
from typing import Any, NamedTuple, Self

import numpy as np
import torch
from torch import nn

from learner.fastnet import BlockLayout, DropoutMasks, FastQ, FlatTraining
from learner.network import QNetwork
from learner.replay import Batch
from protocol.config import Config
from protocol.schedule import optional_decay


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


def q_filter_pass(q_all: np.ndarray, q_expert: np.ndarray, tolerance: float) -> np.ndarray:
    """The Q-filter's verdict per row: Q(s, a_E) ≥ max_a Q(s, a) − τ, the critic does not rate its own best
    action above the expert's by more than the tolerance τ."""
    return q_expert >= q_all.max(axis=1) - np.float32(tolerance)


def churn_loss(q: torch.Tensor, q_previous: torch.Tensor) -> torch.Tensor:
    """CHAIN's value-churn term (Tang & Berseth 2024): mean over the reference rows and every action of
    (Q_θ(s, a) − Q_θ_prev(s, a))², ``q_previous`` the outputs of the parameters one update back."""
    return (q - q_previous).square().mean()


def autograd_step(optimizer: torch.optim.Optimizer, module: nn.Module, loss: torch.Tensor, lr: float,
                  grad_clip: float) -> None:
    """One optimiser step on ``loss`` at learning rate ``lr``, the gradient's global norm clipped at ``grad_clip``."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(module.parameters(), grad_clip)
    optimizer.step()


class UpdateResult(NamedTuple):
    stats: dict[str, float]
    td_abs: np.ndarray
    advantage: np.ndarray


class _DDQNBase:
    """What both implementations share: the networks' initialisation, the settings, the lr schedule, the
    target network's schedule.

    The target θ⁻ is a copy of the online θ every ``target_update_every`` updates, or with ``target_tau``
    τ > 0 moves after every update: θ⁻ ← (1 − τ)·θ⁻ + τ·θ (Polyak averaging, DDPG/SAC/RLPD). With
    ``churn_weight`` λ > 0 the loss adds λ·L_VCR on the batch's ``reference_obs`` (:func:`churn_loss`,
    both networks with dropout off), θ_prev the online parameters before the last update, kept as a copy.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: list[int], dropout: float, lr: float,
                 loss: str, grad_clip: float, target_update_every: int, seed: int,
                 margin: float = 0.8, margin_weight: float = 0.0, lr_end: float | None = None,
                 lr_decay_updates: int = 0, q_filter: bool = False, filter_tolerance: float = 0.8,
                 layer_norm: bool = False, target_tau: float = 0.0, churn_weight: float = 0.0) -> None:
        torch.manual_seed(seed)
        self.seed, self.dropout = seed, dropout
        self.online = QNetwork(obs_dim, n_actions, hidden, dropout, layer_norm)
        self.target = copy.deepcopy(self.online).eval()
        self.huber = loss == "huber"
        self.grad_clip = grad_clip
        self.target_update_every, self.target_tau, self.churn_weight = target_update_every, target_tau, churn_weight
        self.margin, self.margin_weight = margin, margin_weight
        self.q_filter, self.filter_tolerance = q_filter, filter_tolerance
        self.lr, self.lr_end, self.lr_decay_updates = lr, lr if lr_end is None else lr_end, lr_decay_updates
        self.updates = 0

    @classmethod
    def from_config(cls, cfg: Config, obs_dim: int, n_actions: int) -> Self:
        """The update a run's config describes (the imitation term only for a method that has it)."""
        L = cfg.learner
        return cls(obs_dim, n_actions, cfg.network.hidden, cfg.network.dropout, L.lr, L.loss, L.grad_clip,
                   L.target_update_every, cfg.run.seed, margin=cfg.imitation.margin,
                   margin_weight=cfg.imitation.weight if cfg.method.imitation else 0.0,
                   lr_end=L.lr * L.lr_end_ratio, lr_decay_updates=L.lr_decay_updates,
                   q_filter=cfg.imitation.q_filter, filter_tolerance=cfg.imitation.filter_tolerance,
                   layer_norm=cfg.network.layer_norm, target_tau=L.target_tau, churn_weight=L.churn_weight)

    def learning_rate(self) -> float:
        """``lr`` falling linearly to ``lr_end`` over the first ``lr_decay_updates`` updates, then flat."""
        return optional_decay(self.lr, self.lr_end, self.lr_decay_updates, self.updates)

    def _count_update(self) -> None:
        """One more update; the target network moves τ of the way to the online one, or with τ = 0 takes
        its parameters every ``target_update_every`` updates."""
        self.updates += 1
        if self.target_tau:
            self._soften_target()
        elif self.updates % self.target_update_every == 0:
            self._sync_target()

    def _reference(self, batch: Batch) -> np.ndarray:
        """The batch's reference rows for the churn term (the learner draws them when ``churn_weight`` > 0)."""
        if batch.reference_obs is None:
            raise ValueError("churn_weight > 0 needs batches with reference_obs (ReplayBuffer.sample_many(reference=True))")
        return batch.reference_obs

    def _sync_target(self) -> None:
        raise NotImplementedError

    def _soften_target(self) -> None:
        raise NotImplementedError


class ReferenceDDQN(_DDQNBase):
    """The update in plain torch autograd: the readable definition of eq. 6 with the margin term.

    :class:`DDQN` computes the same update by hand and is tested against this one with the same
    dropout ``masks``; with ``masks=None`` the network's own ``nn.Dropout`` draws them (the learner's
    update before the hand-written one, which ``udwer bench`` measures as the baseline).
    """

    def __init__(self, *args: Any, masks: DropoutMasks | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.masks = masks
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=self.lr, fused=True)
        self.loss_fn = nn.functional.smooth_l1_loss if self.huber else nn.functional.mse_loss
        self.previous = copy.deepcopy(self.online).eval()

    def loss(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float], torch.Tensor, torch.Tensor, torch.Tensor]:
        """(L, stats, y, Q(s_i, a_i), Q(s_i, ·)) of one batch, L differentiable in the online parameters."""
        obs = torch.from_numpy(batch.obs)
        weight = torch.from_numpy(batch.weight)
        action = torch.from_numpy(batch.action)
        self.online.eval()
        y = double_q_target(self.online, self.target, torch.from_numpy(batch.reward), torch.from_numpy(batch.next_obs),
                            torch.from_numpy(batch.terminated.astype(np.float32)), torch.from_numpy(batch.discount))
        churn = None
        if self.churn_weight > 0:
            reference = torch.from_numpy(self._reference(batch))
            with torch.no_grad():
                q_previous = self.previous(reference)
            churn = churn_loss(self.online(reference), q_previous)
        q_all = self.online.train_forward(obs, self.masks)
        q = q_all.gather(1, action[:, None]).squeeze(1)
        loss = (weight * self.loss_fn(q, y, reduction="none")).mean()
        stats = {}
        if batch.expert.any():
            expert = torch.from_numpy(batch.expert)
            passed = expert & torch.from_numpy(q_filter_pass(q_all.detach().numpy(), q.detach().numpy(),
                                                             self.filter_tolerance))
            stats["expert_pass"] = float(passed.sum()) / float(expert.sum())
            if self.margin_weight > 0:
                imitated = passed if self.q_filter else expert
                imitation = (weight[imitated] * large_margin_loss(q_all[imitated], action[imitated],
                                                                  self.margin)).sum() / len(q)
                loss = loss + self.margin_weight * imitation
                stats["margin_loss"] = float(imitation.detach())
        if churn is not None:
            loss = loss + self.churn_weight * churn
            stats["churn_loss"] = float(churn.detach())
        stats.update(loss=float(loss.detach()), q_mean=float(q.detach().mean()))
        return loss, stats, y, q, q_all

    def update(self, batch: Batch) -> UpdateResult:
        """One step; returns stats, |δ_i| and Q(s_i, a_i) − Q(s_i, agent_action_i) for priorities."""
        loss, stats, y, q, q_all = self.loss(batch)
        if self.churn_weight > 0:
            self.previous.load_state_dict(self.online.state_dict())
        autograd_step(self.optimizer, self.online, loss, self.learning_rate(), self.grad_clip)
        self._count_update()
        with torch.no_grad():
            td_abs = (y - q).abs().numpy()
            advantage = (q - q_all.gather(1, torch.from_numpy(batch.agent_action)[:, None]).squeeze(1)).numpy()
        return UpdateResult(stats, td_abs, advantage)

    def _sync_target(self) -> None:
        self.target.load_state_dict(self.online.state_dict())

    def _soften_target(self) -> None:
        with torch.no_grad():
            for target, online in zip(self.target.parameters(), self.online.parameters(), strict=True):
                target.lerp_(online, self.target_tau)


class DDQN(_DDQNBase):
    """Online and target Q-networks; one :meth:`update` is one gradient step on one batch.

    Eq. 6: L = mean_i ω_i·N · ℓ(y_i − Q(s_i, a_i; θ)) with ℓ the squared error (``mse``, the paper) or
    the Huber loss (``huber``, DQN's usual choice). Q(s_i, a_i) is computed with dropout on (the
    network is trained as the MC-dropout model it is sampled as); targets with dropout off. With
    ``margin_weight`` > 0 the expert rows add ``margin_weight`` times the weighted large-margin
    loss, averaged over the batch: eq. 6 plus the imitation term of DQfD. With ``q_filter`` that term
    applies only to the expert rows that pass the Q-filter (:func:`q_filter_pass`); the share that pass
    is measured on every batch either way (``expert_pass``). The learning rate decays
    linearly from ``lr`` to ``lr_end`` over ``lr_decay_updates`` updates (0: constant), so the
    policy stops churning once learnt.

    The step is :class:`ReferenceDDQN`'s, written out by hand (``learner/fastnet.py``): ∂L/∂Q in
    closed form, then the network's backward, clipping and Adam on flat tensors
    (:class:`learner.fastnet.FlatTraining`).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.flat = FlatTraining(self.online, self.dropout, self.seed, self.grad_clip)
        self.target_flat = BlockLayout(self.target).params
        self.fast_target = self._fast_copy(self.target_flat)
        self.previous_flat = self.flat.params.clone()
        self.fast_previous = self._fast_copy(self.previous_flat)
        self._grad_q_buffers: dict[int, np.ndarray] = {}

    def _fast_copy(self, params: torch.Tensor) -> FastQ:
        """The forward of the online network's layout on ``params``, another tensor of it."""
        return FastQ(self.flat.layout.blocks(params), self.flat.layout.norms(params), self.flat.masks.scale)

    def gradient(self, batch: Batch) -> tuple[dict[str, float], np.ndarray, np.ndarray, np.ndarray]:
        """∂L/∂θ of eq. 6 (plus the margin term) into ``self.flat.optimizer.grad``, before clipping.

        Returns (stats, y, Q(s_i, a_i), Q(s_i, agent_action_i)). With δ = Q(s_i, a_i) − y_i and
        c_i = ω_i·N / B, ∂L/∂Q(s_i, a_i) = c_i·ℓ'(δ_i) (Huber: clip(δ, −1, 1); mse: 2δ); the margin
        term adds m·c_i·h_i at argmax_a [Q(s_i, a) + l(a_i, a)] and −m·c_i·h_i at a_i, h_i the expert flag
        (times the Q-filter's verdict on the dropout-on Q(s_i, ·) with ``q_filter``). The networks run
        in torch; this per-row algebra on (B,) and (B, |A|) arrays runs in numpy, where a call costs less.
        With ``churn_weight`` the churn term's gradient is added (:meth:`_churn_gradient`).
        """
        rows, flat = len(batch.action), self.flat
        at = flat.row_starts(rows)
        weight = batch.weight / np.float32(rows)
        next_obs = torch.from_numpy(batch.next_obs)
        next_action = at + flat.net.q_values(next_obs).numpy().argmax(axis=1)
        bootstrap = np.where(batch.terminated, np.float32(0.0), batch.discount)
        y = batch.reward + bootstrap * self.fast_target.q_values(next_obs).numpy().ravel()[next_action]
        q_all = flat.net.train_forward(torch.from_numpy(batch.obs), flat.masks.draw(rows)).numpy()
        taken = at + batch.action
        q = q_all.ravel()[taken]
        delta = q - y
        if self.huber:
            slope = np.clip(delta, -1.0, 1.0)
            loss = float(weight @ (slope * (delta - 0.5 * slope)))
        else:
            slope = 2.0 * delta
            loss = float(weight @ (delta * delta))
        grad_q = self._grad_q(rows, q_all.shape[1])
        grad_q.fill(0.0)
        grad_q.ravel()[taken] = weight * slope
        stats = {}
        if batch.expert.any():
            passed = batch.expert & q_filter_pass(q_all, q, self.filter_tolerance)
            stats["expert_pass"] = float(np.count_nonzero(passed)) / float(np.count_nonzero(batch.expert))
        if self.margin_weight > 0 and batch.expert.any():
            expert_weight = weight * (passed if self.q_filter else batch.expert)
            shifted = q_all + np.float32(self.margin)
            shifted.ravel()[taken] = q
            best = at + shifted.argmax(axis=1)
            imitation = float(expert_weight @ (shifted.ravel()[best] - q))
            loss += self.margin_weight * imitation
            stats["margin_loss"] = imitation
            expert_weight *= np.float32(self.margin_weight)
            grad_q.ravel()[taken] -= expert_weight
            grad_q.ravel()[best] += expert_weight
        agent_q = q_all.ravel()[at + batch.agent_action]
        flat.backward(grad_q)
        if self.churn_weight > 0:
            churn = self._churn_gradient(self._reference(batch))
            loss += self.churn_weight * churn
            stats["churn_loss"] = churn
        stats.update(loss=loss, q_mean=float(q.sum()) / rows)
        return stats, y, q, agent_q

    def _churn_gradient(self, reference: np.ndarray) -> float:
        """λ·∂L_VCR/∂θ added to the gradient; returns L_VCR. With D = Q_θ(s, ·) − Q_θ_prev(s, ·) on the
        reference rows (dropout off in both), L_VCR = ΣD²/n over its n = rows·|A| entries and ∂L_VCR/∂D = 2D/n."""
        obs = torch.from_numpy(reference)
        previous = self.fast_previous.q_values(obs).numpy()
        diff = self.flat.net.plain_forward(obs).numpy() - previous
        self.flat.backward(diff * np.float32(2.0 * self.churn_weight / diff.size), dropout=False, accumulate=True)
        flat_diff = diff.ravel()
        return float(flat_diff @ flat_diff) / diff.size

    def _grad_q(self, rows: int, actions: int) -> np.ndarray:
        if rows not in self._grad_q_buffers:
            self._grad_q_buffers[rows] = np.empty((rows, actions), np.float32)
        return self._grad_q_buffers[rows]

    def update(self, batch: Batch) -> UpdateResult:
        """One step; returns stats, |δ_i| and Q(s_i, a_i) − Q(s_i, agent_action_i) for priorities."""
        stats, y, q, agent_q = self.gradient(batch)
        if self.churn_weight > 0:
            self.previous_flat.copy_(self.flat.params)
        self.flat.optimizer.step(self.learning_rate())
        self._count_update()
        return UpdateResult(stats, np.abs(y - q), q - agent_q)

    def _sync_target(self) -> None:
        self.target_flat.copy_(self.flat.params)

    def _soften_target(self) -> None:
        self.target_flat.lerp_(self.flat.params, self.target_tau)

    def state_dict(self) -> dict:
        """The networks, the update count, Adam's and the masks' state; with ``churn_weight`` θ_prev too
        (canonical order)."""
        previous = {"previous": self.flat.layout.canonical(self.previous_flat)} if self.churn_weight > 0 else {}
        return {"online": self.online.state_dict(), "target": self.target.state_dict(), "updates": self.updates,
                **self.flat.state_dict(), **previous}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.updates = int(state["updates"])
        self.flat.load_state_dict(state)
        if self.churn_weight > 0:
            self.flat.layout.load_canonical(self.previous_flat, state["previous"])
