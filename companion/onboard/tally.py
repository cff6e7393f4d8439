"""One live episode's score as the offline trainer counts it (``companion.offline.flight``):
the sum of Algorithm 2's rewards of the moves flown (the collision penalty in place of a
colliding move's), and on arrival the stay-at-target reward for every step left of the
episode, as a UAV holding at the source would be paid. The same columns as ``companion
train``'s episodes.csv, for ``companion swarm``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class EpisodeTally:
    """Counted by the live agent, one move at a time."""

    max_steps: int
    arrival_reward: float
    score: float = 0.0
    steps: int = 0
    """Decisions flown."""
    collisions: int = 0
    steps_to_source: int | None = None

    def move(self, reward: float, collided: bool) -> None:
        """A flown move's reward, once the next readings are in."""
        self.score += reward
        self.collisions += int(collided)

    def decided(self) -> None:
        self.steps += 1

    def arrived(self) -> None:
        """The on-board test declared arrival: the remaining steps are paid as holding."""
        if self.steps_to_source is None:
            self.steps_to_source = self.steps
            self.score += self.arrival_reward * max(0, self.max_steps - self.steps)

    def row(self) -> dict[str, Any]:
        return {
            "score": round(self.score, 4),
            "reached": self.steps_to_source is not None,
            "steps_to_source": self.steps_to_source,
            "collisions": self.collisions,
            "env_steps": self.steps,
        }


def percentile(values: list[float], q: float) -> float | None:
    """The q-th percentile of ``values`` to 4 decimals, None when there are none."""
    return None if not values else round(float(np.percentile(values, q)), 4)


def setpoint_rate(sent_wall: list[float], speedup: float) -> float:
    """Setpoints per vehicle second, from their wall send times."""
    if len(sent_wall) < 2:
        return 0.0
    return (len(sent_wall) - 1) / ((sent_wall[-1] - sent_wall[0]) * speedup)


def setpoint_jitter_ms(sent_wall: list[float], wall_rate_hz: float) -> float | None:
    """p99 of |interval - target| between setpoints sent at wall times ``sent_wall``, ms."""
    if len(sent_wall) < 3:
        return None
    deviation = np.abs(np.diff(np.array(sent_wall)) - 1.0 / wall_rate_hz)
    return round(float(np.percentile(deviation, 99)) * 1e3, 3)


def jsonable(value: Any) -> Any:
    """``json.dumps``'s default for the flight log: arrays and numpy scalars as numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
