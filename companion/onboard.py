"""Learning on board: PPO from the flight's own experience, beside the control loop.

The control loop acts with ``policy`` (sampled actions, as in training) and hands every
decision to ``record``; every ``learning.horizon`` decisions the batch goes to a worker
thread, which runs the same ``PPO.update`` as offline training on a second copy of the
networks, so a setpoint never waits for a gradient step. ``poll`` (called by the control
loop between decisions) adopts the updated weights when the worker is done, hands them to
the federation client (in the background; never blocking), adopts a newer global model
when one has come down, and keeps a local checkpoint so that a restart resumes.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from companion.actions import N_ACTIONS
from companion.policy import ActorCritic
from companion.ppo import PPO, Batch, PPOConfig, RolloutBuffer
from companion.weights import save_checkpoint
from fedserver.client import BackgroundClient
from fedserver.weights import NamedArrays
from missions import Mission

__all__ = ["OnboardLearner"]

log = logging.getLogger("companion.onboard")


class OnboardLearner:
    """PPO for one UAV in flight, with optional federation through a ``BackgroundClient``."""

    def __init__(
        self,
        policy: ActorCritic,
        mission: Mission,
        *,
        federation: BackgroundClient | None = None,
        checkpoint: Path | None = None,
        seed: int = 0,
    ) -> None:
        if policy.n_agents != 1:
            raise ValueError("the on-board learner flies one model")
        self.mission = mission
        self.policy = policy
        """The acting model (the control loop's)."""
        lc = mission.learning
        self._learn = ActorCritic(
            1, policy.obs_dim, N_ACTIONS, lc.actor_hidden, lc.critic_hidden, seed
        )
        self._learn.set_weights(0, policy.get_weights(0))
        self.cfg = PPOConfig.from_learning(lc)
        self._ppo = PPO(self._learn, self.cfg, seed=seed)
        self._buffer = RolloutBuffer(lc.horizon, 1, policy.obs_dim)
        self._arrival_value = self.cfg.gamma * lc.arrival_reward / (1.0 - self.cfg.gamma)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ppo")
        self._future: Future[float] | None = None
        self._lock = threading.Lock()
        self.federation = federation
        self.checkpoint = checkpoint
        self.global_version = 0
        self.updates = 0
        self.update_ms: list[float] = []
        self.uploads = 0
        self.globals_adopted = 0
        self._experience = 0
        self._gen = torch.Generator().manual_seed(seed)
        self._last: tuple[np.ndarray, int, float, float, float, bool] | None = None

    def act(self, state: np.ndarray) -> tuple[int, float, float]:
        """A sampled action for state (1, d): (action, log-prob, value)."""
        with self._lock:
            actions, logp, values = self.policy.act(state, self._gen)
        return int(actions[0]), float(logp[0]), float(values[0])

    def value(self, state: np.ndarray) -> float:
        with self._lock:
            return float(self.policy.values(state)[0])

    def record(
        self,
        state: np.ndarray,
        action: int,
        logp: float,
        value: float,
        reward: float,
        learnable: bool,
    ) -> None:
        """One decision: (1, d) state, the action flown, and its Algorithm 2 reward.

        The transition is stored once the next state is known (``next_state``), which also
        brings the collision penalty that only the next ranging can show.
        """
        self._last = (state, action, logp, value, reward, learnable)

    def next_state(self, state: np.ndarray, *, collided: bool, arrived: bool) -> None:
        """The state after the last recorded decision; stores that transition."""
        if self._last is None:
            return
        s, a, logp, v, r, learnable = self._last
        self._last = None
        if collided:
            r += self.mission.learning.collision_reward
        done = collided or arrived
        if arrived:
            r += self._arrival_value
        self._buffer.add(
            s,
            np.array([a]),
            np.array([logp], dtype=np.float32),
            np.array([v], dtype=np.float32),
            np.array([r], dtype=np.float32),
            np.array([done]),
            np.array([learnable]),
        )
        self._experience += int(learnable)
        if self._buffer.full and self._future is None:
            last = np.array([0.0 if done else self.value(state)])
            batch = self._buffer.batch(last, self.cfg)
            self._buffer.reset()
            self._future = self._pool.submit(self._update, batch)
        elif self._buffer.full:
            self._buffer.reset()  # the worker is still busy: drop this batch, fly on

    def _update(self, batch: Batch) -> float:
        t0 = time.perf_counter()
        self._ppo.update(batch)
        return 1e3 * (time.perf_counter() - t0)

    @property
    def updating(self) -> bool:
        return self._future is not None and not self._future.done()

    def poll(self) -> None:
        """Between decisions: adopt a finished update, upload it, adopt a newer global."""
        if self._future is not None and self._future.done():
            self.update_ms.append(self._future.result())
            self._future = None
            self.updates += 1
            weights = self._learn.get_weights(0)
            with self._lock:
                self.policy.set_weights(0, weights)
            if self.federation is not None:
                self.federation.submit(
                    weights,
                    base_version=self.global_version,
                    experience=float(max(1, self._experience)),
                )
                self._experience = 0
                self.uploads += 1
            self._save(weights)
        if self.federation is not None and self._future is None:
            model = self.federation.latest()
            if model is not None and model.version > self.global_version:
                self.adopt_global(model.arrays, model.version)

    def adopt_global(self, weights: NamedArrays, version: int) -> None:
        """Fly and learn from a global model from now on."""
        with self._lock:
            self.policy.set_weights(0, weights)
        self._learn.set_weights(0, weights)
        self.global_version = version
        self.globals_adopted += 1
        log.info("adopted global model version %d", version)

    def close(self) -> None:
        """Wait for a running update and keep the final weights."""
        if self._future is not None:
            self._future.result()
            self.poll()
        self._pool.shutdown(wait=True)

    def _save(self, weights: NamedArrays) -> None:
        if self.checkpoint is not None:
            self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
            save_checkpoint(self.checkpoint, weights, self.mission, self.policy.obs_dim)
