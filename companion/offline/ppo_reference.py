"""The per-agent loop: n separate single-agent learners, updated one after another.

Kept only as the reference that the batched trainer is checked against (tests) and
measured against (bench/train_throughput.py); training never uses it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, Batch, PPOConfig


class PerAgentLoop:
    """n :class:`ActorCritic` models of one agent each, each with its own PPO and Adam."""

    def __init__(self, models: Sequence[ActorCritic], cfg: PPOConfig, seed: int = 0) -> None:
        if any(m.n_agents != 1 for m in models):
            raise ValueError("every model of the per-agent loop holds exactly one agent")
        self.models = list(models)
        self.learners = [PPO(m, cfg, seed=seed + i) for i, m in enumerate(self.models)]

    @classmethod
    def copy_of(cls, batched: ActorCritic, cfg: PPOConfig, seed: int = 0) -> PerAgentLoop:
        """One single-agent model per agent of ``batched``, with the same weights."""
        models = []
        for i in range(batched.n_agents):
            hidden_a = batched.actor.sizes[1:-1]
            hidden_c = batched.critic.sizes[1:-1]
            m = ActorCritic(1, batched.obs_dim, batched.n_actions, hidden_a, hidden_c, seed)
            m.set_weights(0, batched.get_weights(i))
            models.append(m)
        return cls(models, cfg, seed)

    def act(
        self, obs: np.ndarray, generator: torch.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        outs = [m.act(obs[i : i + 1], generator) for i, m in enumerate(self.models)]
        return tuple(np.concatenate(parts) for parts in zip(*outs, strict=True))  # type: ignore[return-value]

    def values(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([m.values(obs[i : i + 1]) for i, m in enumerate(self.models)])

    def update(self, batch: Batch) -> None:
        for i, learner in enumerate(self.learners):
            learner.update(Batch(*(x[i : i + 1] for x in batch)))
