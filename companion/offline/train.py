"""Offline training against the bundled simulator: FRL, centralized RL, independent learners.

- ``frl`` (the paper): every UAV trains its own PPO learner on its own experience; every
  ``round_period`` episodes the local weights go through the simulated lossy channel to
  the strategy (FedAvg by default) and the global model comes back (Section 4.2).
- ``central`` (Section 5.2's baseline): the UAVs fly one shared model; after each flight
  their raw trajectories are shipped to the server, which trains on them and sends the
  model back.
- ``independent``: local PPO with no federation at all.

FRL's rounds go through the in-process ``SimulatedChannel`` by default (losses, duplicates
and participation simulated), or with ``federation="http"`` through a real ``fedserver
serve`` process on loopback and one ``FedClient`` per UAV (``send_paths`` > 1 becomes real
duplicate sending to two server ports). Without losses and with every UAV taking part,
both give the same models bit for bit.

All UAVs fly in the same world at once, so they can collide with each other. Per-episode,
per-agent metrics go to ``episodes.csv``, each PPO update's diagnostics per UAV to
``updates.csv`` (and TensorBoard, ``tensorboard=``: :mod:`companion.offline.train_log`); the final
model to ``model.safetensors``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, Diagnostics, PPOConfig, RolloutBuffer
from companion.core.step import arrival_value, learner_rewards, make_policy, paid_arrivals
from companion.core.weights import model_nbytes, save_checkpoint
from companion.offline.federation import HttpFederation
from companion.offline.flight import Flight
from companion.offline.train_log import TrainingLog, require_tensorboard
from companion.offline.validation import Validation
from companion.offline.warm_start import warm_start
from fedserver.channel import SimulatedChannel
from missions import Mission
from sim_vehicle import Swarm

Mode = Literal["frl", "central", "independent"]
Federation = Literal["channel", "http"]

CSV_FIELDS = (
    "episode",
    "agent",
    "score",
    "score_avg100",
    "reached",
    "steps_to_source",
    "success",
    "collisions",
    "bytes_sent",
    "bytes_received",
    "env_steps",
    "final_east",
    "final_north",
    "final_up",
    "source_east",
    "source_north",
    "source_up",
)


@dataclass(frozen=True)
class TrainResult:
    """What a training run produced."""

    policy: ActorCritic
    """Trained networks (one model per agent, or one shared model for ``central``)."""
    global_weights: dict[str, np.ndarray]
    """The model to deploy: the federated global model, the central model, or agent 0's."""
    csv_path: Path
    model_path: Path
    wall_time_s: float
    env_steps: int
    final_score_avg100: float


def train(
    mission: Mission,
    *,
    mode: Mode = "frl",
    n_agents: int | None = None,
    episodes: int = 300,
    seed: int = 0,
    out_dir: Path,
    progress: bool = True,
    federation: Federation = "channel",
    tensorboard: Path | None = None,
) -> TrainResult:
    """Train on the bundled simulator; write episodes.csv, updates.csv and model.safetensors.

    ``federation``: how FRL's rounds travel (module docstring); ignored by other modes.
    ``tensorboard``: a folder for TensorBoard events too (the ``tensorboard`` extra).
    """
    if tensorboard is not None:
        require_tensorboard()  # a missing extra fails before anything is written
    torch.set_num_threads(mission.learning.torch_threads)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()  # the warm start is part of the training time
    run = _Training(mission, mode, n_agents, seed, out_dir, federation)
    if run.warm_report is not None:
        (out_dir / "warm_start.json").write_text(json.dumps(run.warm_report, indent=1) + "\n")
    n = run.n
    recent: deque[float] = deque(maxlen=100)
    csv_path = out_dir / "episodes.csv"
    bar = tqdm(range(episodes), desc=f"train {mode} x{n}", disable=not progress, unit="ep")
    with contextlib.ExitStack() as stack, csv_path.open("w", newline="") as fh:
        validation = None
        if mission.learning.validation_maps:
            # A worker pays off only where the run also scores during training.
            background = mission.learning.validation_background and (
                episodes > mission.learning.validation_period
            )
            validation = stack.enter_context(
                Validation(mission, run.obs_dim, seed, out_dir, background)
            )
            validation.submit(0, run.deployed())

        def validated(wait: bool = False) -> None:
            if validation is not None:
                for row in validation.collect(wait):
                    bar.write(f"validation after {row['episodes_trained']} episodes: {row}")

        if isinstance(run.channel, HttpFederation):
            stack.enter_context(run.channel)
        writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        writer.writeheader()
        log = stack.enter_context(
            TrainingLog(out_dir / "updates.csv", n, shared=run.shared, tensorboard=tensorboard)
        )

        def log_update(diagnostics: Diagnostics) -> None:
            sps = run.env_steps / max(time.perf_counter() - t0, 1e-9)  # CleanRL's charts/SPS
            log.update(diagnostics, episode=episode, env_steps=run.env_steps, sps=sps)

        for episode in bar:
            if episode > 0:
                run.obs = run.flight.start()
            run.fly(log_update)
            bytes_up, bytes_down = run.exchange(episode, log_update)
            _write_episode(writer, episode, run.flight, recent, bytes_up, bytes_down)
            log.episode(
                scores=run.flight.score,
                success=run.flight.success(),
                score_avg100=float(np.mean(recent)),
                env_steps=run.env_steps,
            )
            if validation is not None and validation.due(episode + 1):
                validation.submit(episode + 1, run.deployed())
            validated()
            bar.set_postfix(score=f"{np.mean(recent):.2f}")
        run.global_weights = run.deployed()
        if validation is not None:
            # The last model too, for comparison; the best validated is the one deployed.
            if validation.scored_at != episodes:
                validation.submit(episodes, run.global_weights)
            validated(wait=True)
    model_path = out_dir / "model.safetensors"
    if validation is not None:
        save_checkpoint(
            out_dir / "model_last.safetensors", run.global_weights, mission, run.obs_dim
        )
        assert validation.best_weights is not None
        run.global_weights = validation.best_weights
        (out_dir / "validation.json").write_text(json.dumps(validation.report(), indent=1) + "\n")
    save_checkpoint(model_path, run.global_weights, mission, run.obs_dim)
    return TrainResult(
        policy=run.policy,
        global_weights=run.global_weights,
        csv_path=csv_path,
        model_path=model_path,
        wall_time_s=time.perf_counter() - t0,
        env_steps=run.env_steps,
        final_score_avg100=float(np.mean(recent)) if recent else float("nan"),
    )


class _Training:
    """One training run's swarm, learners, channel and counters between episodes.

    Built in one fixed order: the seeded generators are drawn from in that order, so
    changing it changes the results.
    """

    def __init__(
        self,
        mission: Mission,
        mode: Mode,
        n_agents: int | None,
        seed: int,
        out_dir: Path,
        federation: Federation,
    ) -> None:
        self.mission = mission
        self.mode = mode
        seeds = np.random.SeedSequence(seed).spawn(4)
        rng_world, self.rng_channel = (np.random.default_rng(s) for s in seeds[:2])
        swarm = Swarm(mission, rng_world, n_agents=n_agents)
        self.n = n = swarm.n_agents
        self.flight = Flight(mission, swarm, arrival=mission.learning.train_arrival)
        self.obs = self.flight.start()
        self.obs_dim = obs_dim = self.obs.shape[1]
        self.cfg = PPOConfig.from_learning(mission.learning)
        self.shared = shared = mode == "central"
        self.policy = policy = make_policy(mission, 1 if shared else n, obs_dim, seed)
        self.warm_report: dict[str, float] | None = None
        if mission.learning.warm_start != "none":
            init, self.warm_report = warm_start(mission, obs_dim, seed)
            for i in range(policy.n_agents):
                policy.set_weights(i, init)
        elif not shared:
            # Section 4.2: the server sends one initial global model to every UAV.
            init = policy.get_weights(0)
            for i in range(1, n):
                policy.set_weights(i, init)
        self.learner = PPO(policy, self.cfg, seed=seed)
        self.act_gen = torch.Generator().manual_seed(int(seeds[2].generate_state(1)[0]))
        self.global_weights = policy.get_weights(0)
        self.channel: SimulatedChannel | HttpFederation | None = None
        if mode == "frl":
            self.channel = (
                HttpFederation(mission, self.global_weights, out_dir / "fedserver", n)
                if federation == "http"
                else SimulatedChannel(mission.federation, n)
            )
        self.model_bytes = model_nbytes(self.global_weights)
        horizon = mission.learning.horizon
        self.buffer = RolloutBuffer(
            horizon if not shared else mission.episode.max_steps, n, obs_dim
        )
        # Learnable steps per UAV since its last round: the weights of its model in FedAvg.
        self.experience = np.zeros(n, dtype=np.int64)
        self.arrived_worth = arrival_value(mission.learning)
        self.env_steps = 0

    def deployed(self) -> dict[str, np.ndarray]:
        """The model this run would deploy now: the global model, or agent 0's
        (``independent``)."""
        return self.policy.get_weights(0) if self.mode == "independent" else self.global_weights

    def fly(self, log_update: Callable[[Diagnostics], None]) -> None:
        """Fly one episode from ``self.obs``, each UAV updating its learner every horizon
        (not ``central``, whose learner trains after the flight)."""
        policy, flight, buffer = self.policy, self.flight, self.buffer
        over = False
        while not over:
            actions, logp, values = policy.act(self.obs, self.act_gen)
            out = flight.step(actions)
            over = out.episode_over
            valid = out.learnable
            # An agent's trajectory ends when it arrives or crashes, at the time limit,
            # and on every step it was not in control; the time limit bootstraps.
            truncated = out.live & ~out.terminated & over
            trunc_values = (
                np.where(truncated, policy.values(out.obs), 0.0) if truncated.any() else None
            )
            dones = out.terminated | over | ~out.live
            buffer.add(
                self.obs,
                out.actions,
                logp,
                values,
                learner_rewards(
                    out.rewards,
                    paid_arrivals(self.mission.learning, out.arrived, out.arrived_true),
                    self.arrived_worth,
                ),
                dones,
                valid,
                trunc_values,
            )
            self.experience += valid
            self.env_steps += int(valid.sum())
            self.obs = out.obs
            if not self.shared and buffer.full:
                log_update(self.learner.update(buffer.batch(policy.values(self.obs), self.cfg)))
                buffer.reset()

    def exchange(
        self, episode: int, log_update: Callable[[Diagnostics], None]
    ) -> tuple[np.ndarray, np.ndarray]:
        """After an episode: ``central``'s training on the server, or FRL's round when one
        is due; the bytes each UAV sent and received."""
        bytes_up = np.zeros(self.n, dtype=np.int64)
        bytes_down = np.zeros(self.n, dtype=np.int64)
        if self.shared:
            up, diagnostics = _central_round(self.buffer, self.learner, self.cfg, self.obs_dim)
            bytes_up += up
            log_update(diagnostics)
            bytes_down += self.model_bytes
            self.global_weights = self.policy.get_weights(0)
        elif self.channel is not None and (episode + 1) % self.mission.federation.round_period == 0:
            self.global_weights, up, down = _federate(
                self.channel,
                episode,
                self.policy,
                self.experience,
                self.global_weights,
                self.rng_channel,
            )
            bytes_up += up
            bytes_down += down
            self.experience[:] = 0
        return bytes_up, bytes_down


def _federate(
    channel: SimulatedChannel | HttpFederation,
    episode: int,
    policy: ActorCritic,
    experience: np.ndarray,
    global_weights: dict[str, np.ndarray],
    rng: np.random.Generator,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    n = policy.n_agents
    local = [policy.get_weights(i) for i in range(n)]
    weights = [float(max(1, e)) for e in experience]
    result = channel.run_round(episode, local, weights, global_weights, rng)
    if result.new_global is None:
        return global_weights, result.bytes_up, result.bytes_down
    for i in np.flatnonzero(result.received):
        policy.set_weights(int(i), result.new_global)
    return result.new_global, result.bytes_up, result.bytes_down


def _central_round(
    buffer: RolloutBuffer,
    learner: PPO,
    cfg: PPOConfig,
    obs_dim: int,
) -> tuple[np.ndarray, Diagnostics]:
    """Ship the flight's raw trajectories to the server and train the shared model there:
    the bytes each UAV sent, and the update's diagnostics."""
    # Raw data per step: the state, the action, the reward and the done flag, float32 each.
    steps_flown = buffer.valid[: buffer.pos].sum(axis=0).astype(np.int64)
    # Every trajectory of the flight has ended (arrival, crash or the time limit), so no
    # value past the last step is needed.
    diagnostics = learner.update(buffer.batch(np.zeros(buffer.n_agents), cfg, n_models=1))
    buffer.reset()
    return steps_flown * (obs_dim + 3) * 4, diagnostics


def _write_episode(
    writer: csv.DictWriter[str],
    episode: int,
    flight: Flight,
    recent: deque[float],
    bytes_up: np.ndarray,
    bytes_down: np.ndarray,
) -> None:
    success = flight.success()
    recent.append(float(flight.score.mean()))
    avg = float(np.mean(recent))
    positions = flight.readings.positions
    source = flight.swarm.map.sources[0]
    for i in range(flight.n):
        writer.writerow(
            {
                "episode": episode,
                "agent": i,
                "score": round(float(flight.score[i]), 4),
                "score_avg100": round(avg, 4),
                "reached": int(flight.reached_step[i] >= 0),
                "steps_to_source": int(flight.reached_step[i]),
                "success": int(success[i]),
                "collisions": int(flight.collisions[i]),
                "bytes_sent": int(bytes_up[i]),
                "bytes_received": int(bytes_down[i]),
                "env_steps": flight.t,
                "final_east": round(float(positions[i, 0]), 3),
                "final_north": round(float(positions[i, 1]), 3),
                "final_up": round(float(positions[i, 2]), 3),
                "source_east": round(float(source[0]), 3),
                "source_north": round(float(source[1]), 3),
                "source_up": round(float(source[2]), 3),
            }
        )
