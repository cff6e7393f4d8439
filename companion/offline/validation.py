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
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from companion.core.step import make_policy
from companion.offline.evaluate import VALIDATION_STREAM, evaluate, model_policy
from missions import Mission

__all__ = ["Validation"]

FIELDS = ("episodes_trained", "success_rate", "median_steps_to_source", "reached_rate", "best")


class Validation:
    """One training run's validation (``validation_maps`` > 0): its scores
    (``validation.csv``) and the best model."""

    def __init__(self, mission: Mission, obs_dim: int, seed: int, out_dir: Path) -> None:
        learning = mission.learning
        self.mission = mission
        self.maps = learning.validation_maps
        self.period = learning.validation_period
        self.seed = seed
        self.path = out_dir / "validation.csv"
        self._policy = make_policy(mission, 1, obs_dim, seed)
        self.best_weights: dict[str, np.ndarray] | None = None
        self.best_episodes = -1
        """Training episodes behind the best model (0: the warm start's or the initial)."""
        self.best_key: tuple[float, float] = (-np.inf, -np.inf)
        self.scored_at = -1
        self.rows: list[dict[str, object]] = []
        with self.path.open("w", newline="") as fh:
            csv.DictWriter(fh, fieldnames=FIELDS).writeheader()

    def due(self, episodes_trained: int) -> bool:
        """A score is due after this many training episodes."""
        return episodes_trained % self.period == 0

    def score(self, episodes_trained: int, weights: dict[str, np.ndarray]) -> dict[str, object]:
        """Fly ``weights`` on the validation maps; keep them if they are the best yet."""
        self._policy.set_weights(0, weights)
        result = evaluate(
            self.mission,
            model_policy(self._policy),
            episodes=self.maps,
            seed=self.seed,
            stream=VALIDATION_STREAM,
        )
        s = result.summary
        median = s["median_steps_to_source"]
        key = (float(s["success_rate"]), -float(median) if median is not None else -np.inf)
        best = key > self.best_key
        if best:
            self.best_key = key
            self.best_weights = {k: v.copy() for k, v in weights.items()}
            self.best_episodes = episodes_trained
        row: dict[str, object] = {
            "episodes_trained": episodes_trained,
            "success_rate": round(float(s["success_rate"]), 4),
            "median_steps_to_source": median,
            "reached_rate": round(float(s["reached_rate"]), 4),
            "best": int(best),
        }
        self.rows.append(row)
        self.scored_at = episodes_trained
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
