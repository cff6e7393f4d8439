"""Offline training end to end on the bundled simulator, in all three modes."""

import csv

import numpy as np
import pytest

from companion.core.step import load_policy, make_policy
from companion.core.weights import CheckpointError, load_checkpoint, model_nbytes, save_checkpoint
from companion.offline.evaluate import (
    evaluate,
    gradient_policy,
    median_steps_all,
    model_policy,
    random_policy,
)
from companion.offline.train import CSV_FIELDS, train
from missions import load_mission

SMALL = {"learning.actor_hidden": [64, 64], "learning.critic_hidden": [64, 64]}


def rows(path):
    with path.open() as fh:
        return list(csv.DictReader(fh))


def by_episode(rs, key):
    eps = sorted({int(r["episode"]) for r in rs})
    return np.array([np.mean([float(r[key]) for r in rs if int(r["episode"]) == e]) for e in eps])


def test_frl_training_raises_the_score(tmp_path):
    mission = load_mission("quick")
    result = train(mission, mode="frl", episodes=60, seed=3, out_dir=tmp_path, progress=False)
    rs = rows(result.csv_path)
    assert len(rs) == 60 * mission.swarm.n_uavs
    score = by_episode(rs, "score")
    success = by_episode(rs, "success")
    assert score[-20:].mean() > score[:10].mean() + 2.0
    assert success[-20:].mean() > success[:10].mean()
    # Every UAV uploads its model once a round over one path, and downloads the global one.
    nbytes = model_nbytes(result.global_weights)
    assert {int(r["bytes_sent"]) for r in rs} == {nbytes}
    assert result.env_steps > 0 and result.model_path.is_file()


@pytest.mark.parametrize("mode", ["central", "independent"])
def test_baseline_modes_train_and_count_bytes(tmp_path, mode):
    mission = load_mission("quick", SMALL)
    result = train(mission, mode=mode, episodes=4, seed=0, out_dir=tmp_path, progress=False)
    rs = rows(result.csv_path)
    assert list(rs[0]) == list(CSV_FIELDS)
    sent = np.array([int(r["bytes_sent"]) for r in rs])
    if mode == "central":
        # raw trajectories: (state + action + reward + done) float32 per step flown
        obs_dim = 16
        assert (sent > 0).all() and (sent % ((obs_dim + 3) * 4) == 0).all()
        assert result.policy.n_agents == 1
    else:
        assert (sent == 0).all()
        assert result.policy.n_agents == mission.swarm.n_uavs


def test_federation_with_total_upload_loss_never_changes_models(tmp_path):
    mission = load_mission("quick", {**SMALL, "federation.upload_loss": 1.0})
    result = train(mission, mode="frl", episodes=3, seed=0, out_dir=tmp_path, progress=False)
    w0, w1 = result.policy.get_weights(0), result.policy.get_weights(1)
    # Each UAV kept training its own model: without a delivered upload they drift apart.
    assert any(not np.array_equal(w0[k], w1[k]) for k in w0)


def test_checkpoint_round_trip_and_evaluation(tmp_path):
    mission = load_mission("quick", SMALL)
    result = train(mission, mode="frl", episodes=2, seed=0, out_dir=tmp_path, progress=False)
    weights, meta = load_checkpoint(result.model_path)
    assert meta["state"] == "paper" and meta["obs_dim"] == "16"
    for k, v in result.global_weights.items():
        np.testing.assert_array_equal(weights[k], v)
    summary = evaluate(mission, model_policy(result.policy), episodes=3, seed=1).summary
    for key in ("success_rate", "collision_rate", "median_steps_to_source", "arrival_test_rate"):
        assert key in summary
    (tmp_path / "bad.safetensors").write_bytes(b"\x80\x04not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "bad.safetensors")


@pytest.mark.parametrize("trained", ["own", "shared"])
def test_a_guided_checkpoint_flies_on_the_belief_it_was_trained_on(tmp_path, trained):
    # A checkpoint's metadata says which guided belief it learned on; the mission it is
    # flown with says the other: the checkpoint's wins, as its state kind does.
    trained_on = load_mission("intermittent_plume", {"learning.guided_belief": trained})
    weights = make_policy(trained_on, 1, 41, seed=0).get_weights(0)
    save_checkpoint(tmp_path / "m.safetensors", weights, trained_on, 41)
    other = "own" if trained == "shared" else "shared"
    flown_on = load_mission("intermittent_plume", {"learning.guided_belief": other})

    _, mission = load_policy(tmp_path / "m.safetensors", flown_on)

    assert mission.learning.state == "guided" and mission.learning.guided_belief == trained


def test_gradient_following_beats_random_on_unseen_maps():
    mission = load_mission("quick")
    grad = evaluate(mission, gradient_policy(), episodes=10, seed=0).summary
    rand = evaluate(mission, random_policy(0), episodes=10, seed=0).summary
    assert grad["success_rate"] > 0.6 > rand["success_rate"] + 0.3
    # The on-board test declares only UAVs that truly are near the source.
    assert grad["arrival_test_precision"] > 0.9


def test_the_median_over_every_uav_counts_a_failure_at_the_episode_limit():
    # Median steps over the UAVs that found the source flatter a policy that finds it for
    # few: random finds it for almost none, so its median over every UAV is the limit.
    mission = load_mission("quick")
    limit = mission.episode.max_steps
    grad = evaluate(mission, gradient_policy(), episodes=10, seed=0)
    rand = evaluate(mission, random_policy(0), episodes=10, seed=0)
    for res in (grad, rand):
        found = np.sort(res.steps_to_source[res.success]).astype(float)
        whole = np.concatenate([found, np.full(res.success.size - found.size, float(limit))])
        assert res.summary["median_steps_all"] == float(np.median(whole))
    assert rand.summary["median_steps_all"] == limit
    assert grad.summary["median_steps_all"] < limit
    assert median_steps_all([10, 20, 30], 5, 100) == 30.0
    assert median_steps_all([10, 20, 30], 3, 100) == 20.0
    with pytest.raises(ValueError, match="4 successful UAVs of 3"):
        median_steps_all([1, 2, 3, 4], 3, 100)
