"""Evaluation on maps never seen in training: a trained model against the baselines.

Every episode draws a new map from a seed stream disjoint from training's. UAVs fly "as
flown": arrival is declared by the on-board concentration test (not ground truth), and a
UAV succeeds when it is within the success threshold of the source at the episode's end and
did not crash. The baselines fly through the same :class:`~companion.offline.flight.Flight`:
``gradient`` moves along the sensed gradient (and holds when the on-board test says it
arrived), ``random`` picks uniformly among the 27 actions, ``cast-surge`` and ``infotaxis``
are the classical plume searches of ``companion.core.search_policies`` (docs/baselines.md).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from companion.core.actions import N_ACTIONS
from companion.core.policy import ActorCritic
from companion.core.search_policies import SearchInputs, SearchPolicy, make_search_policy
from companion.core.step import gradient_actions
from companion.offline.flight import ArrivalTest, Flight
from missions import Mission
from sim_vehicle import Swarm

PolicyFn = Callable[[np.ndarray, Flight], np.ndarray]
"""(state (n, d), flight) -> actions (n,)."""

# Evaluation maps come from this branch of the seed tree; training uses SeedSequence(seed)
# and its validation (learning.validation_maps) the branch after.
EVAL_STREAM = 0x5EE
VALIDATION_STREAM = 0x5EF


def model_policy(policy: ActorCritic, greedy: bool = True, seed: int = 0) -> PolicyFn:
    """A trained model as a policy (greedy = argmax; else sampled from its distribution)."""
    gen = torch.Generator().manual_seed(seed)

    def decide(obs: np.ndarray, flight: Flight) -> np.ndarray:
        return policy.act(obs, gen, greedy=greedy)[0]

    return decide


def gradient_policy() -> PolicyFn:
    """Baseline: the move best aligned with the sensed gas gradient."""

    def decide(obs: np.ndarray, flight: Flight) -> np.ndarray:
        return gradient_actions(flight.readings.gas, flight.cfg)

    return decide


def random_policy(seed: int = 0) -> PolicyFn:
    """Baseline: uniform over the 27 actions."""
    rng = np.random.default_rng(seed)

    def decide(obs: np.ndarray, flight: Flight) -> np.ndarray:
        return np.asarray(rng.integers(0, N_ACTIONS, size=obs.shape[0]))

    return decide


def search_policy(name: str, seed: int = 0, *, shared: bool = False) -> PolicyFn:
    """Baseline: the search strategy ``name`` (``cast-surge``, ``infotaxis``) of
    ``companion.core.search_policies``, built anew for each episode's map (its arrival and
    detection levels and its sensor noise) and reset at the episode's start."""
    episodes = np.random.SeedSequence(seed)
    current: list[SearchPolicy] = []

    def decide(obs: np.ndarray, flight: Flight) -> np.ndarray:
        if flight.t == 0 or not current:
            episode_seed = int(episodes.spawn(1)[0].generate_state(1)[0])
            policy = make_search_policy(
                name,
                flight.mission,
                flight.cfg,
                episode_seed,
                noise_std=flight.swarm.map.noise_std,
                shared=shared,
            )
            policy.reset(flight.n)
            current[:] = [policy]
        r = flight.readings
        inputs = SearchInputs(
            gas=r.gas,
            positions=r.positions,
            wind=r.wind,
            t=flight.t * flight.mission.episode.decision_period,
            live=flight.live,
        )
        return current[0].act(inputs)

    return decide


@dataclass(frozen=True)
class EvalResult:
    """Per-UAV outcomes over all episodes, each (episodes * n,), and the summary."""

    success: np.ndarray
    collided: np.ndarray
    steps_to_source: np.ndarray
    declared: np.ndarray
    declared_true: np.ndarray
    episode_collision: np.ndarray
    summary: dict[str, Any]


def fresh_maps(mission: Mission) -> Mission:
    """The mission with a new map every episode."""
    world = mission.world.model_copy(update={"map_change_period": 1})
    return mission.model_copy(update={"world": world})


def evaluate(
    mission: Mission,
    decide: PolicyFn,
    *,
    episodes: int = 100,
    seed: int = 0,
    arrival: ArrivalTest = "onboard",
    n_agents: int | None = None,
    stream: int = EVAL_STREAM,
) -> EvalResult:
    """Fly ``episodes`` episodes on unseen maps and summarize (``stream``: the maps' branch
    of the seed tree; :data:`VALIDATION_STREAM` for training's validation maps)."""
    mission = fresh_maps(mission)
    rng = np.random.default_rng(np.random.SeedSequence([seed, stream]))
    swarm = Swarm(mission, rng, n_agents=n_agents)
    flight = Flight(mission, swarm, arrival=arrival)
    rows: dict[str, list[np.ndarray]] = {
        k: [] for k in ("success", "collided", "steps", "declared", "declared_true", "detected")
    }
    episode_collision = []
    for _ in range(episodes):
        obs = flight.start()
        over = False
        while not over:
            out = flight.step(decide(obs, flight))
            obs, over = out.obs, out.episode_over
        rows["success"].append(flight.success())
        rows["collided"].append(flight.collisions > 0)
        rows["steps"].append(flight.reached_step.copy())
        rows["declared"].append(flight.declared.copy())
        rows["declared_true"].append(flight.declared_true.copy())
        rows["detected"].append(flight.memory.detected.copy())
        episode_collision.append(bool((flight.collisions > 0).any()))
    success = np.concatenate(rows["success"])
    collided = np.concatenate(rows["collided"])
    steps = np.concatenate(rows["steps"])
    declared = np.concatenate(rows["declared"])
    declared_true = np.concatenate(rows["declared_true"])
    ep_coll = np.asarray(episode_collision)
    return EvalResult(
        success=success,
        collided=collided,
        steps_to_source=steps,
        declared=declared,
        declared_true=declared_true,
        episode_collision=ep_coll,
        summary={
            **summarize(
                success,
                collided,
                steps,
                declared,
                declared_true,
                ep_coll,
                limit=mission.episode.max_steps,
            ),
            # UAVs whose mean reading never reached the detection level (docs/plume.md).
            "never_detected_rate": float(1.0 - np.concatenate(rows["detected"]).mean()),
        },
    )


def summarize(
    success: np.ndarray,
    collided: np.ndarray,
    steps: np.ndarray,
    declared: np.ndarray,
    declared_true: np.ndarray,
    episode_collision: np.ndarray,
    limit: int | None = None,
) -> dict[str, Any]:
    """The JSON summary: rates, and distributions as quantiles.

    ``median_steps_to_source`` counts the UAVs that reached the source. Between policies
    that reach it for different shares of their UAVs that is not like for like, so with
    ``limit`` (the episode's ``max_steps``) the summary also gives
    ``median_steps_all``: every UAV, a successful one at its steps to the source and any
    other at the limit (as if it had found the source as the episode ended).
    """
    reached = steps[steps >= 0]
    quantiles = (0.1, 0.25, 0.5, 0.75, 0.9)
    extra: dict[str, Any] = {}
    if limit is not None and success.size:
        extra["median_steps_all"] = median_steps_all(steps[success], int(success.size), limit)
    return {
        "uavs": int(success.size),
        "episodes": int(episode_collision.size),
        "success_rate": float(success.mean()),
        "collision_rate": float(collided.mean()),
        "collision_episode_rate": float(episode_collision.mean()),
        "median_steps_to_source": float(np.median(reached)) if reached.size else None,
        "steps_to_source_quantiles": (
            {str(q): float(np.quantile(reached, q)) for q in quantiles} if reached.size else {}
        ),
        "reached_rate": float((steps >= 0).mean()),
        "arrival_test_rate": float(declared.mean()),
        # Of the UAVs the on-board test declared arrived, the share truly within th_succ then;
        # and overall, how often the on-board test and the true-distance test agree at the end.
        "arrival_test_precision": float(declared_true[declared].mean()) if declared.any() else None,
        "arrival_agreement": float((declared == success).mean()),
        **extra,
    }


def median_steps_all(success_steps: Sequence[int] | np.ndarray, uavs: int, limit: int) -> float:
    """The median steps over ``uavs`` UAVs: the successful ones' ``success_steps``, every
    other UAV at ``limit``."""
    found = np.asarray(success_steps, dtype=float)
    if found.size > uavs:
        raise ValueError(f"{found.size} successful UAVs of {uavs}")
    return float(np.median(np.concatenate([found, np.full(uavs - found.size, float(limit))])))


@dataclass(frozen=True)
class EpisodeTrace:
    """One unseen-map episode flown and recorded, for a map of it."""

    tracks: np.ndarray
    """(steps + 1, n, 3) ENU positions."""
    first_detection: np.ndarray
    """(n, 3) where each UAV first detected gas (NaN rows: never)."""
    success: np.ndarray
    """(n,) within th_succ at the end and not crashed."""
    flight: Flight
    """The flight at its end: its map (sources, towers, the plume) and wind."""


def trace_episode(
    mission: Mission, decide: PolicyFn, *, seed: int = 0, episode: int = 0
) -> EpisodeTrace:
    """Fly unseen-map episode ``episode`` of ``evaluate``'s seed ``seed`` (the same maps)
    and record every UAV's track and first detection."""
    mission = fresh_maps(mission)
    rng = np.random.default_rng(np.random.SeedSequence([seed, EVAL_STREAM]))
    flight = Flight(mission, Swarm(mission, rng), arrival="onboard")
    for _ in range(episode + 1):
        obs = flight.start()
        tracks = [flight.readings.positions.copy()]
        first = np.full((flight.n, 3), np.nan)
        over = False
        while not over:
            newly = flight.memory.detected & np.isnan(first[:, 0])
            first[newly] = flight.readings.positions[newly]
            out = flight.step(decide(obs, flight))
            obs, over = out.obs, out.episode_over
            tracks.append(flight.readings.positions.copy())
        newly = flight.memory.detected & np.isnan(first[:, 0])
        first[newly] = flight.readings.positions[newly]
    return EpisodeTrace(np.asarray(tracks), first, flight.success(), flight)
