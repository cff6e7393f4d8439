"""Checkpoint selection on validation maps (``learning.validation_maps``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from companion.core.step import make_policy
from companion.core.weights import load_checkpoint
from companion.offline.evaluate import (
    EVAL_STREAM,
    VALIDATION_STREAM,
    evaluate,
    fresh_maps,
    model_policy,
)
from companion.offline.train import train
from missions import Mission, load_mission
from sim_vehicle import Swarm


def small(**learning: object) -> Mission:
    """The quick mission with small networks and short episodes."""
    return load_mission(
        "quick",
        {
            "learning.actor_hidden": [32],
            "learning.critic_hidden": [32],
            "episode.max_steps": 25,
            **{f"learning.{k}": v for k, v in learning.items()},
        },
    )


def test_the_best_validated_model_is_saved_and_training_is_unchanged(tmp_path: Path) -> None:
    # Execute: the same seed with and without validation (2 maps after 0, 2 and 3 episodes).
    plain = train(small(), episodes=3, seed=3, out_dir=tmp_path / "plain", progress=False)
    mission = small(validation_maps=2, validation_period=2)
    checked = train(mission, episodes=3, seed=3, out_dir=tmp_path / "checked", progress=False)

    # Assert: training flew the same episodes (scoring draws on none of its generators).
    with (
        (tmp_path / "plain" / "episodes.csv").open() as a,
        (tmp_path / "checked" / "episodes.csv").open() as b,
    ):
        assert list(csv.DictReader(a)) == list(csv.DictReader(b))
    last, _ = load_checkpoint(tmp_path / "checked" / "model_last.safetensors")
    plain_weights, _ = load_checkpoint(plain.model_path)
    for name, value in plain_weights.items():
        np.testing.assert_array_equal(last[name], value)
    # The scores: after 0, 2 and the last 3 episodes; the saved model is the best one,
    # and it scores on those maps what the table says.
    with (tmp_path / "checked" / "validation.csv").open() as fh:
        scores = list(csv.DictReader(fh))
    assert [int(r["episodes_trained"]) for r in scores] == [0, 2, 3]
    report = json.loads((tmp_path / "checked" / "validation.json").read_text())
    key = [(float(r["success_rate"]), -float(r["median_steps_to_source"] or "inf")) for r in scores]
    best = max(range(len(key)), key=lambda i: (key[i], -i))  # the first of the best
    assert report["chosen_after_episodes"] == int(scores[best]["episodes_trained"])
    assert [int(r["best"]) for r in scores][best] == 1
    chosen, _ = load_checkpoint(checked.model_path)
    same_as_last = all(np.array_equal(chosen[k], last[k]) for k in last)
    assert same_as_last == (report["chosen_after_episodes"] == 3)
    policy = make_policy(mission, 1, checked.policy.obs_dim, seed=0)
    policy.set_weights(0, chosen)
    again = evaluate(
        mission, model_policy(policy), episodes=2, seed=3, stream=VALIDATION_STREAM
    ).summary
    assert again["success_rate"] == pytest.approx(float(scores[best]["success_rate"]), abs=1e-4)
    # Validation maps are neither the evaluation's nor training's first.
    sources = []
    for stream in (VALIDATION_STREAM, EVAL_STREAM):
        rng = np.random.default_rng(np.random.SeedSequence([3, stream]))
        swarm = Swarm(fresh_maps(mission), rng)
        swarm.reset()
        sources.append(np.asarray(swarm.map.sources[0]))
    training = Swarm(mission, np.random.default_rng(np.random.SeedSequence(3).spawn(4)[0]))
    training.reset()
    sources.append(np.asarray(training.map.sources[0]))
    assert len({tuple(np.round(s, 6)) for s in sources}) == 3, sources


def test_validation_in_a_worker_process_scores_and_chooses_as_in_line(tmp_path: Path) -> None:
    """``validation_background`` (the default) flies the scores in a process of its own
    while training goes on: the same scores, in the same order, the same model chosen."""
    runs = {}
    for name, background in (("worker", True), ("in_line", False)):
        mission = small(validation_maps=3, validation_period=1, validation_background=background)
        train(mission, episodes=4, seed=5, out_dir=tmp_path / name, progress=False)
        runs[name] = (
            (tmp_path / name / "validation.csv").read_text(),
            json.loads((tmp_path / name / "validation.json").read_text()),
            load_checkpoint(tmp_path / name / "model.safetensors")[0],
        )

    (csv_worker, report_worker, chosen_worker), (csv_line, report_line, chosen_line) = (
        runs["worker"],
        runs["in_line"],
    )
    assert csv_worker == csv_line
    assert [int(line.split(",")[0]) for line in csv_line.splitlines()[1:]] == [0, 1, 2, 3, 4]
    assert report_worker == report_line
    for name, value in chosen_line.items():
        np.testing.assert_array_equal(chosen_worker[name], value)
