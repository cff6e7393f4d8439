"""Checkpoint selection on validation maps (``learning.validation_maps``).

PPO's greedy success swings between checkpoints of one run (10 to 20 points between
25-episode windows on the intermittent plume, docs/results.md), so the last model is a draw
from that swing. With ``validation_maps`` > 0 the trainer scores the model it would deploy
after the warm start and every ``validation_period`` episodes, on the same maps every time
(greedy actions, the on-board arrival test, as ``companion evaluate``), and keeps the best:
the highest success, then the fewest median steps to the source. The maps come from their
own branch of the seed tree (``evaluate.VALIDATION_STREAM``), so they are neither the
training maps nor the evaluation's; scoring draws nothing from training's generators, so a
run with validation trains exactly as one without.

With ``learning.validation_background`` (the default) the scores are flown in a worker
process of their own while training goes on: on a 2-core machine the spare core flies them
(an intermittent run's seven scores on 20 maps: 929 s in line, 771 s beside it). A run with
no score between its first and its last (no more episodes than ``validation_period``) flies
them in line: starting the worker costs a few seconds.
The scores are the same either way (a fresh policy of the same weights on the same maps);
they are taken in the order they were asked for, so ties still go to the earlier model, and
training waits only for the last.
"""

from __future__ import annotations

import csv
import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.core.policy import ActorCritic
from companion.core.step import make_policy
from companion.offline.evaluate import VALIDATION_STREAM, evaluate, model_policy
from missions import Mission

__all__ = ["Validation"]

FIELDS = ("episodes_trained", "success_rate", "median_steps_to_source", "reached_rate", "best")


class Validation:
    """One training run's validation (``validation_maps`` > 0): its scores
    (``validation.csv``) and the best model."""

    def __init__(
        self, mission: Mission, obs_dim: int, seed: int, out_dir: Path, background: bool
    ) -> None:
        """``background``: fly the scores in a worker process (``validation_background``,
        where the run scores during training too)."""
        learning = mission.learning
        self.mission = mission
        self.maps = learning.validation_maps
        self.period = learning.validation_period
        self.seed = seed
        self.path = out_dir / "validation.csv"
        self.best_weights: dict[str, np.ndarray] | None = None
        self.best_episodes = -1
        """Training episodes behind the best model (0: the warm start's or the initial)."""
        self.best_key: tuple[float, float] = (-np.inf, -np.inf)
        self.scored_at = -1
        """Training episodes behind the latest score asked for."""
        self.rows: list[dict[str, object]] = []
        self._pending: list[tuple[int, dict[str, np.ndarray], Future[dict[str, Any]]]] = []
        self._pool: ProcessPoolExecutor | None = None
        self._policy: ActorCritic | None = None
        setup = (mission, obs_dim, seed, learning.torch_threads)
        if background:
            self._pool = ProcessPoolExecutor(
                1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker,
                initargs=setup,
            )
        else:
            self._policy = make_policy(mission, 1, obs_dim, seed)
        with self.path.open("w", newline="") as fh:
            csv.DictWriter(fh, fieldnames=FIELDS).writeheader()

    def __enter__(self) -> Validation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker (scores not yet taken are dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def due(self, episodes_trained: int) -> bool:
        """A score is due after this many training episodes."""
        return episodes_trained % self.period == 0

    def submit(self, episodes_trained: int, weights: dict[str, np.ndarray]) -> None:
        """Ask for ``weights``'s score on the validation maps (in the worker, or now)."""
        kept = {k: np.array(v, copy=True) for k, v in weights.items()}
        future: Future[dict[str, Any]]
        if self._pool is not None:
            future = self._pool.submit(_score_in_worker, kept)
        else:
            assert self._policy is not None
            future = Future()
            future.set_result(_score(self._policy, self.mission, self.maps, self.seed, kept))
        self._pending.append((episodes_trained, kept, future))
        self.scored_at = episodes_trained

    def collect(self, wait: bool = False) -> list[dict[str, object]]:
        """The rows of the scores finished since the last call, in the order asked for
        (``wait``: all of them); each is written to validation.csv and weighed for best."""
        rows = []
        while self._pending and (wait or self._pending[0][2].done()):
            episodes_trained, weights, future = self._pending.pop(0)
            rows.append(self._take(episodes_trained, weights, future.result()))
        return rows

    def _take(
        self, episodes_trained: int, weights: dict[str, np.ndarray], s: dict[str, Any]
    ) -> dict[str, object]:
        median = s["median_steps_to_source"]
        key = (float(s["success_rate"]), -float(median) if median is not None else -np.inf)
        best = key > self.best_key
        if best:
            self.best_key = key
            self.best_weights = weights
            self.best_episodes = episodes_trained
        row: dict[str, object] = {
            "episodes_trained": episodes_trained,
            "success_rate": round(float(s["success_rate"]), 4),
            "median_steps_to_source": median,
            "reached_rate": round(float(s["reached_rate"]), 4),
            "best": int(best),
        }
        self.rows.append(row)
        with self.path.open("a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=FIELDS).writerow(row)
        return row

    def report(self) -> dict[str, object]:
        """For ``validation.json``: the maps, the period, the chosen model and every score."""
        return {
            "maps": self.maps,
            "period": self.period,
            "chosen_after_episodes": self.best_episodes,
            "chosen_success_rate": self.best_key[0],
            "chosen_median_steps": -self.best_key[1] if np.isfinite(self.best_key[1]) else None,
            "scores": self.rows,
        }


def _score(
    policy: ActorCritic, mission: Mission, maps: int, seed: int, weights: dict[str, np.ndarray]
) -> dict[str, Any]:
    """The summary of ``weights`` flown on the validation maps."""
    policy.set_weights(0, weights)
    result = evaluate(
        mission, model_policy(policy), episodes=maps, seed=seed, stream=VALIDATION_STREAM
    )
    return dict(result.summary)


_WORKER: dict[str, Any] = {}
"""The worker process's mission, maps, seed and policy (:func:`_start_worker`)."""


def _start_worker(mission: Mission, obs_dim: int, seed: int, threads: int) -> None:
    torch.set_num_threads(threads)
    _WORKER.update(
        mission=mission,
        maps=mission.learning.validation_maps,
        seed=seed,
        policy=make_policy(mission, 1, obs_dim, seed),
    )


def _score_in_worker(weights: dict[str, np.ndarray]) -> dict[str, Any]:
    w = _WORKER
    return _score(w["policy"], w["mission"], w["maps"], w["seed"], weights)
