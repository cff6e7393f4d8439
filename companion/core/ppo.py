"""PPO with the clipped objective, for many agents' stacked networks in one pass.

Follows CleanRL's ``ppo.py`` (GAE with ``nextnonterminal``; the diagnostics
``losses/approx_kl``, ``losses/clipfrac``, ``losses/explained_variance`` and the losses,
returned per model by :meth:`PPO.update` as :class:`Diagnostics`) with two corrections over
the paper's reference [42]: advantages never leak across an episode's end, and an episode
cut off by the time limit bootstraps from the value of the state it was cut in
(``truncation_values``).

Data is laid out per model: ``(m, B, ...)`` where m is the number of stacked models (agents
in FRL, 1 for the centralized learner) and B the samples each model trains on. Samples a
model must not learn from (steps after its UAV arrived, crashed or was held by the safety
layer) carry ``valid = False`` and are left out of its losses; a model with no valid sample
in a minibatch is not moved by that optimizer step (its weights and Adam moments are put
back), as if it had skipped the step. One difference from separate optimizers remains:
Adam's step count is shared, so a model that skipped steps gets the bias correction of one
that did not, which matters only in Adam's first thousand or so steps.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch

from companion.core.policy import ActorCritic
from missions.schema import Learning

_TABLE3 = Learning()
"""The mission schema's learning defaults, which are the paper's Table 3: one source."""


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; the defaults are the mission schema's, i.e. the paper's Table 3."""

    learning_rate: float = _TABLE3.learning_rate
    """Adam step size."""
    minibatch_size: int = _TABLE3.minibatch_size
    """Samples per model per optimizer step."""
    epochs: int = _TABLE3.epochs
    """Passes over the rollout per update."""
    gamma: float = _TABLE3.gamma
    """Discount factor."""
    gae_lambda: float = _TABLE3.gae_lambda
    """GAE λ."""
    clip_coef: float = _TABLE3.clip_coef
    """Clipping parameter ε of L^CLIP."""
    vf_coef: float = _TABLE3.vf_coef
    """Value-loss coefficient."""
    ent_coef: float = _TABLE3.ent_coef
    """Entropy bonus; the paper has none."""
    max_grad_norm: float | None = _TABLE3.max_grad_norm
    """Gradient-norm clip, per model and per network (actor, critic); None disables it."""
    normalize_advantages: bool = _TABLE3.normalize_advantages
    """Normalize advantages per minibatch (off: a minibatch is 5 samples)."""

    @classmethod
    def from_learning(cls, lc: Learning) -> PPOConfig:
        """The PPO settings of a mission's learning section."""
        return cls(**{f.name: getattr(lc, f.name) for f in fields(cls)})


class Batch(NamedTuple):
    """One update's training data, per model: every array is (m, B) or (m, B, d)."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    valid: torch.Tensor


DIAGNOSTIC_NAMES = {
    "policy_loss": "losses/policy_loss",
    "value_loss": "losses/value_loss",
    "entropy": "losses/entropy",
    "approx_kl": "losses/approx_kl",
    "clipfrac": "losses/clipfrac",
    "explained_variance": "losses/explained_variance",
}
""":class:`Diagnostics` field -> CleanRL's metric name (``charts/SPS`` is the trainer's)."""


class Diagnostics(NamedTuple):
    """What one :meth:`PPO.update` measured, per stacked model: every field is (m,).

    Each loss and ratio statistic is the mean over every sample the model trained on, in
    every epoch and minibatch (masked samples left out, as they are from the losses); NaN
    for a model with no valid sample. ``explained_variance`` compares the rollout's values
    with its returns, as CleanRL does (NaN where the returns do not vary).
    """

    policy_loss: np.ndarray
    """The clipped surrogate, ``max(-A r, -A clip(r, 1-ε, 1+ε))``, as minimised."""
    value_loss: np.ndarray
    """``0.5 (V(s) - R)²``, before ``vf_coef``."""
    entropy: np.ndarray
    """The policy's entropy (nats)."""
    approx_kl: np.ndarray
    """KL(old || new) by CleanRL's estimator ``(r - 1) - log r``."""
    clipfrac: np.ndarray
    """Fraction of samples whose ratio r left ``[1-ε, 1+ε]``."""
    explained_variance: np.ndarray
    """``1 - Var(R - V) / Var(R)`` over the rollout's valid samples."""
    samples: np.ndarray
    """Valid samples of the rollout the model trained on (int; not counting epochs)."""

    def named(self) -> Iterator[tuple[str, np.ndarray]]:
        """(CleanRL name, (m,) values) of each diagnostic, ``samples`` left out."""
        for field, name in DIAGNOSTIC_NAMES.items():
            yield name, getattr(self, field)

    def of_model(self, i: int) -> dict[str, float]:
        """Model i's diagnostics by CleanRL name, and ``samples``: one JSON-ready record."""
        out = {name: float(values[i]) for name, values in self.named()}
        out["samples"] = int(self.samples[i])
        return out


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    gae_lambda: float,
    truncation_values: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (T, n) by GAE, not leaking across episode ends.

    rewards, values, dones: (T, n); ``dones[t]`` is True when the episode ended after step
    t (terminated or truncated). last_values (n,): value of the state after the last step,
    used when the last step did not end an episode. truncation_values (T, n): where an
    episode was cut off by the time limit after step t, the value of the state it was cut
    in (0 where it truly terminated); it is bootstrapped as ``r + γ V(s_cut)``.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    dones_f = np.asarray(dones, dtype=np.float64)
    if truncation_values is not None:
        rewards = rewards + gamma * np.asarray(truncation_values, dtype=np.float64)
    horizon = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last_gae = np.zeros(rewards.shape[1:], dtype=np.float64)
    next_values = np.asarray(last_values, dtype=np.float64)
    for t in reversed(range(horizon)):
        next_nonterminal = 1.0 - dones_f[t]
        delta = rewards[t] + gamma * next_values * next_nonterminal - values[t]
        last_gae = delta + gamma * gae_lambda * next_nonterminal * last_gae
        advantages[t] = last_gae
        next_values = values[t]
    return advantages, advantages + values


class RolloutBuffer:
    """Preallocated trajectory memory of ``horizon`` steps for n agents (SB3's idea)."""

    def __init__(self, horizon: int, n_agents: int, obs_dim: int) -> None:
        self.horizon, self.n_agents, self.obs_dim = horizon, n_agents, obs_dim
        self.obs = np.zeros((horizon, n_agents, obs_dim), dtype=np.float32)
        self.actions = np.zeros((horizon, n_agents), dtype=np.int64)
        self.logprobs = np.zeros((horizon, n_agents), dtype=np.float32)
        self.values = np.zeros((horizon, n_agents), dtype=np.float32)
        self.rewards = np.zeros((horizon, n_agents), dtype=np.float32)
        self.dones = np.zeros((horizon, n_agents), dtype=bool)
        self.truncation_values = np.zeros((horizon, n_agents), dtype=np.float32)
        self.valid = np.zeros((horizon, n_agents), dtype=bool)
        self.pos = 0

    @property
    def full(self) -> bool:
        return self.pos >= self.horizon

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        logprobs: np.ndarray,
        values: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        valid: np.ndarray,
        truncation_values: np.ndarray | None = None,
    ) -> None:
        """Store one step for every agent (arrays with a leading agent axis)."""
        if self.full:
            raise RuntimeError("rollout buffer is full; call batch() and reset() first")
        t = self.pos
        self.obs[t], self.actions[t], self.logprobs[t] = obs, actions, logprobs
        self.values[t], self.rewards[t], self.dones[t], self.valid[t] = (
            values,
            rewards,
            dones,
            valid,
        )
        self.truncation_values[t] = 0.0 if truncation_values is None else truncation_values
        self.pos += 1

    def reset(self) -> None:
        self.pos = 0

    def batch(self, last_values: np.ndarray, cfg: PPOConfig, n_models: int | None = None) -> Batch:
        """GAE over the stored steps, laid out per model (see :func:`per_model_batch`)."""
        t = self.pos
        adv, ret = compute_gae(
            self.rewards[:t],
            self.values[:t],
            self.dones[:t],
            last_values,
            cfg.gamma,
            cfg.gae_lambda,
            self.truncation_values[:t],
        )
        return per_model_batch(
            self.obs[:t],
            self.actions[:t],
            self.logprobs[:t],
            self.values[:t],
            adv,
            ret,
            self.valid[:t],
            n_models,
        )


def per_model_batch(
    obs: np.ndarray,
    actions: np.ndarray,
    logprobs: np.ndarray,
    values: np.ndarray,
    advantages: np.ndarray,
    returns: np.ndarray,
    valid: np.ndarray,
    n_models: int | None = None,
) -> Batch:
    """Time-major (T, n, ...) arrays to a per-model Batch (m, B, ...).

    With ``n_models`` None every agent is its own model (m = n, B = T); with 1, all agents'
    samples train one shared model (m = 1, B = T * n), as the centralized learner does.
    """

    def lay(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
        x = np.swapaxes(x, 0, 1)  # (n, T, ...)
        if n_models == 1:
            x = x.reshape(1, -1, *x.shape[2:])
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

    return Batch(
        obs=lay(obs, torch.float32),
        actions=lay(actions, torch.int64),
        logprobs=lay(logprobs, torch.float32),
        values=lay(values, torch.float32),
        advantages=lay(advantages, torch.float32),
        returns=lay(returns, torch.float32),
        valid=lay(valid, torch.bool),
    )


_STEP_STATS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")
"""The :class:`Diagnostics` summed per sample in every minibatch step, in this order."""


class PPO:
    """Clipped-objective PPO over the stacked networks of an :class:`ActorCritic`."""

    def __init__(self, policy: ActorCritic, cfg: PPOConfig, seed: int = 0) -> None:
        self.policy = policy
        self.cfg = cfg
        self.params = list(policy.parameters())
        # Gradient norms are clipped per model and per network: the critic's gradients
        # (returns reach ~1/(1-γ)) must not shrink the actor's step. The networks record
        # what backward needs and write their gradients once the clip is known.
        self.networks = [policy.actor, policy.critic]
        for net in self.networks:
            net.deferred = []
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.learning_rate, eps=1e-5, fused=True)
        self.generator = torch.Generator().manual_seed(seed)
        self.n_updates = 0

    def update(self, batch: Batch) -> Diagnostics:
        """``epochs`` passes of minibatch steps over the batch; returns its diagnostics."""
        cfg = self.cfg
        m, b = batch.actions.shape
        n_valid = batch.valid.sum(dim=1)  # (m,)
        # Per model, sums over every sample trained on (all epochs and minibatches) of the
        # per-sample statistics of _STEP_STATS, and in the last row the count of those
        # samples: one small add per minibatch step, read once at the end.
        sums = torch.zeros(len(_STEP_STATS) + 1, m)
        if int(n_valid.sum()) == 0:
            return self._diagnostics(sums, batch, n_valid)
        n_minibatches = max(1, -(-b // cfg.minibatch_size))
        rows = torch.arange(m).unsqueeze(1)
        # A model with no valid sample at all (its UAV arrived or crashed before this
        # horizon) is saved once and put back at the end, not around every step.
        absent = n_valid == 0
        saved_absent = self._save_rows(absent) if bool(absent.any()) else None
        for _ in range(cfg.epochs):
            # Each model shuffles its own valid samples and deals them round-robin to the
            # minibatches, so every minibatch gets some when the model has enough of them.
            keys = torch.rand(m, b, generator=self.generator)
            keys = torch.where(batch.valid, keys, keys + 2.0)
            order = torch.argsort(keys, dim=1)
            rank = torch.arange(b).expand(m, b)
            slot_valid = rank < n_valid.unsqueeze(1)
            for j in range(n_minibatches):
                cols = order[:, j::n_minibatches]
                mask = slot_valid[:, j::n_minibatches]
                self._step(batch, rows, cols, mask, absent, sums)
        if saved_absent is not None:
            self._restore_rows(absent, saved_absent)
        self.n_updates += 1
        return self._diagnostics(sums, batch, n_valid)

    @staticmethod
    def _diagnostics(sums: torch.Tensor, batch: Batch, n_valid: torch.Tensor) -> Diagnostics:
        """Means of the summed statistics, and each model's explained variance."""
        means = (sums[:-1] / sums[-1]).double().numpy()  # 0/0 -> NaN: a model never trained
        valid = batch.valid.double()
        count = valid.sum(dim=1)

        def variance(x: torch.Tensor) -> torch.Tensor:
            mean = (x * valid).sum(dim=1) / count
            return (((x - mean.unsqueeze(1)) ** 2) * valid).sum(dim=1) / count

        returns = batch.returns.double()
        var_y = variance(returns)
        explained = 1.0 - variance(returns - batch.values.double()) / var_y
        explained = torch.where(var_y > 0, explained, torch.nan)
        stats = dict(zip(_STEP_STATS, means, strict=True))
        return Diagnostics(
            **stats,
            explained_variance=explained.numpy(),
            samples=n_valid.numpy().astype(np.int64),
        )

    def _step(
        self,
        batch: Batch,
        rows: torch.Tensor,
        cols: torch.Tensor,
        mask: torch.Tensor,
        absent: torch.Tensor,
        sums: torch.Tensor,
    ) -> None:
        cfg = self.cfg
        maskf = mask.float()
        count = maskf.sum(dim=1)  # (m,)
        idle = count == 0
        if bool(idle.all()):
            return
        denom = count.clamp(min=1.0)
        obs = batch.obs[rows, cols]
        actions = batch.actions[rows, cols]
        logits, new_values = self.policy.logits_and_values(obs)
        logp_all = torch.log_softmax(logits, dim=-1)
        new_logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(dim=-1)
        adv = batch.advantages[rows, cols]
        if cfg.normalize_advantages:
            mean = (adv * maskf).sum(1, keepdim=True) / denom.unsqueeze(1)
            var = (((adv - mean) ** 2) * maskf).sum(1, keepdim=True) / denom.unsqueeze(1)
            adv = (adv - mean) / (var.sqrt() + 1e-8)
        log_ratio = new_logp - batch.logprobs[rows, cols]
        ratio = log_ratio.exp()
        pg = torch.max(
            -adv * ratio, -adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
        )
        v_loss = 0.5 * (new_values - batch.returns[rows, cols]) ** 2
        per_sample = pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
        # Sum over models of each model's mean loss: the models' gradients stay independent
        # and each is scaled exactly as if it trained alone.
        loss = ((per_sample * maskf).sum(dim=1) / denom).sum()
        loss.backward()
        for net in self.networks:
            scale = None
            if cfg.max_grad_norm is not None:
                norm = net.deferred_sq_norms().sqrt()
                scale = (cfg.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)
            net.write_grads(scale)
        idle_present = idle & ~absent  # absent models are put back once, after update()
        saved = self._save_rows(idle_present) if bool(idle_present.any()) else None
        self.optimizer.step()
        if saved is not None:
            self._restore_rows(idle_present, saved)
        with torch.no_grad():
            kl = (ratio - 1.0) - log_ratio  # CleanRL's approx_kl estimator, per sample
            clipped = ((ratio - 1.0).abs() > cfg.clip_coef).to(maskf.dtype)
            sums[:-1] += (torch.stack((pg, v_loss, entropy, kl, clipped)) * maskf).sum(dim=2)
            sums[-1] += count

    def _save_rows(self, idle: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
        saved = []
        for p in self.params:
            state = self.optimizer.state.get(p, {})
            tensors = [p.data[idle].clone()]
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    tensors.append(state[key][idle].clone())
            saved.append(tuple(tensors))
        return saved

    def _restore_rows(self, idle: torch.Tensor, saved: list[tuple[torch.Tensor, ...]]) -> None:
        for p, tensors in zip(self.params, saved, strict=True):
            p.data[idle] = tensors[0]
            state = self.optimizer.state.get(p, {})
            for key, value in zip(("exp_avg", "exp_avg_sq"), tensors[1:], strict=False):
                state[key][idle] = value
