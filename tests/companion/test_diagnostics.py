"""Training diagnostics (issue 14 item 5): PPO's per-model numbers under CleanRL's names,
checked against hand-computed ones, and where they go: updates.csv, TensorBoard (written
and read back), and the on-board learner's answers and flight log."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from companion.cli import main
from companion.core.policy import ActorCritic
from companion.core.ppo import DIAGNOSTIC_NAMES, PPO, Batch, Diagnostics, PPOConfig, RolloutBuffer
from companion.offline.ppo_reference import PerAgentLoop
from companion.offline.train import train
from companion.offline.train_log import SHARED_MODEL, UPDATE_FIELDS
from companion.onboard.learner_process import LearnerProcess
from missions import load_mission

SMALL = {"learning.actor_hidden": [32, 32], "learning.critic_hidden": [32, 32]}
CLEANRL = {
    "losses/policy_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def rollout(
    policy: ActorCritic, b: int, rng: np.random.Generator, valid: np.ndarray
) -> tuple[Batch, dict[str, np.ndarray]]:
    """A batch acted by ``policy`` itself (so its log-probs are the policy's own), and the
    policy's per-sample loss terms before any update, by hand: (m, b) each."""
    m, d = policy.n_agents, policy.obs_dim
    obs = torch.as_tensor(rng.standard_normal((m, b, d)), dtype=torch.float32)
    with torch.no_grad():
        logits, values = policy.logits_and_values(obs)
    logp_all = torch.log_softmax(logits, dim=-1).double().numpy()
    actions = rng.integers(0, policy.n_actions, (m, b))
    logp = np.take_along_axis(logp_all, actions[..., None], axis=-1)[..., 0]
    advantages = rng.standard_normal((m, b))
    returns = rng.standard_normal((m, b))
    batch = Batch(
        obs=obs,
        actions=torch.as_tensor(actions),
        logprobs=torch.as_tensor(logp, dtype=torch.float32),
        values=torch.as_tensor(returns + 0.5 * rng.standard_normal((m, b)), dtype=torch.float32),
        advantages=torch.as_tensor(advantages, dtype=torch.float32),
        returns=torch.as_tensor(returns, dtype=torch.float32),
        valid=torch.as_tensor(valid),
    )
    terms = {
        "policy_loss": -advantages,  # the ratio is 1: both sides of L^CLIP are -A
        "value_loss": 0.5 * (values.double().numpy() - returns) ** 2,
        "entropy": -(np.exp(logp_all) * logp_all).sum(axis=-1),
    }
    return batch, terms


def masked_mean(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.array([x[i][valid[i]].mean() for i in range(x.shape[0])])


def test_an_unmoved_policy_has_zero_kl_and_clipfrac_and_the_hand_computed_losses() -> None:
    # One epoch of one minibatch: its statistics are taken before the optimizer step, when
    # the policy that acted is the policy that is measured.
    policy = ActorCritic(2, 5, 27, (16,), (16,), seed=0)
    valid = np.ones((2, 8), bool)
    valid[1, 5:] = False  # masked samples: their (garbage) terms must be left out
    batch, terms = rollout(policy, 8, np.random.default_rng(0), valid)
    cfg = PPOConfig(minibatch_size=8, epochs=1)

    got = PPO(policy, cfg).update(batch)

    assert isinstance(got, Diagnostics)
    np.testing.assert_allclose(got.approx_kl, 0.0, atol=1e-7)
    np.testing.assert_array_equal(got.clipfrac, 0.0)
    for name, per_sample in terms.items():
        want = masked_mean(per_sample, valid)
        np.testing.assert_allclose(getattr(got, name), want, rtol=1e-5, err_msg=name)
    np.testing.assert_array_equal(got.samples, [8, 5])
    assert {name for name, _ in got.named()} == CLEANRL
    assert all(values.shape == (2,) for _, values in got.named())


def test_means_are_over_every_epochs_and_minibatchs_valid_samples() -> None:
    # With a zero step size the policy never moves, so every epoch and every minibatch
    # measures the same numbers: the mean over samples is the mean over the valid rollout,
    # although the minibatches hold 4, 3 and 0 valid samples (a mean of minibatch means
    # would weigh them alike).
    policy = ActorCritic(3, 5, 27, (16,), (16,), seed=1)
    valid = np.ones((3, 7), bool)
    valid[1, 4:] = False
    valid[2] = False  # a UAV with no sample at all
    batch, terms = rollout(policy, 7, np.random.default_rng(1), valid)
    cfg = PPOConfig(minibatch_size=5, epochs=3, learning_rate=0.0)

    got = PPO(policy, cfg).update(batch)

    for name, per_sample in terms.items():
        want = masked_mean(per_sample[:2], valid[:2])
        np.testing.assert_allclose(getattr(got, name)[:2], want, rtol=1e-5, err_msg=name)
    np.testing.assert_allclose(got.approx_kl[:2], 0.0, atol=1e-7)
    np.testing.assert_array_equal(got.clipfrac[:2], 0.0)
    for _, values in got.named():
        assert np.isnan(values[2])
    assert got.samples[2] == 0
    assert got.of_model(2)["samples"] == 0


def test_a_moving_policy_has_positive_kl_and_a_clip_fraction_in_range() -> None:
    policy = ActorCritic(2, 5, 27, (16,), (16,), seed=2)
    batch, _ = rollout(policy, 20, np.random.default_rng(2), np.ones((2, 20), bool))
    cfg = PPOConfig(learning_rate=1e-2, epochs=4, minibatch_size=5, clip_coef=0.05)

    got = PPO(policy, cfg).update(batch)

    assert (got.approx_kl > 0).all()  # (r - 1) - log r >= 0, = 0 only where r = 1
    assert ((got.clipfrac > 0) & (got.clipfrac <= 1)).all()


def test_each_models_diagnostics_are_those_of_the_model_trained_alone() -> None:
    # One minibatch per epoch, so the batched update and the per-agent loop take the same
    # steps (test_ppo); their diagnostics must agree model by model too.
    policy = ActorCritic(3, 5, 27, (16,), (16,), seed=3)
    valid = np.ones((3, 8), bool)
    valid[1, 5:] = False
    batch, _ = rollout(policy, 8, np.random.default_rng(6), valid)
    cfg = PPOConfig(minibatch_size=8, epochs=3, learning_rate=1e-3)
    loop = PerAgentLoop.copy_of(policy, cfg)

    got = PPO(policy, cfg).update(batch)
    alone = [
        learner.update(Batch(*(x[i : i + 1] for x in batch)))
        for i, learner in enumerate(loop.learners)
    ]

    for name, values in got.named():
        want = [dict(d.named())[name][0] for d in alone]
        np.testing.assert_allclose(values, want, rtol=1e-4, atol=1e-7, err_msg=name)
    np.testing.assert_array_equal(got.samples, [d.samples[0] for d in alone])


def test_explained_variance_is_cleanrls_per_model_over_valid_samples() -> None:
    rng = np.random.default_rng(3)
    policy = ActorCritic(3, 5, 27, (8,), (8,), seed=0)
    batch, _ = rollout(policy, 10, rng, np.ones((3, 10), bool))
    returns = rng.standard_normal((3, 10))
    values = returns + 0.3 * rng.standard_normal((3, 10))
    values[0] = returns[0]  # a perfect critic
    valid = np.ones((3, 10), bool)
    valid[1, 6:] = False
    values[1, 6:] = 1e6  # masked: left out
    returns[2] = 4.0  # returns that do not vary: undefined
    batch = batch._replace(
        returns=torch.as_tensor(returns, dtype=torch.float32),
        values=torch.as_tensor(values, dtype=torch.float32),
        valid=torch.as_tensor(valid),
    )

    got = PPO(policy, PPOConfig()).update(batch).explained_variance

    y, v = returns[1, :6], values[1, :6]
    assert got[0] == pytest.approx(1.0)
    assert got[1] == pytest.approx(1.0 - np.var(y - v) / np.var(y), rel=1e-5)
    assert np.isnan(got[2])


def test_no_valid_sample_anywhere_gives_nan_diagnostics() -> None:
    policy = ActorCritic(2, 5, 27, (8,), (8,), seed=0)
    batch, _ = rollout(policy, 5, np.random.default_rng(4), np.zeros((2, 5), bool))

    got = PPO(policy, PPOConfig()).update(batch)

    assert all(np.isnan(values).all() for _, values in got.named())
    np.testing.assert_array_equal(got.samples, 0)


@pytest.mark.parametrize("mode", ["frl", "central"])
def test_training_writes_one_updates_row_per_update_and_uav(tmp_path: Path, mode: str) -> None:
    mission = load_mission("quick", SMALL)
    n = mission.swarm.n_uavs
    train(mission, mode=mode, episodes=3, seed=0, out_dir=tmp_path, progress=False)  # type: ignore[arg-type]

    with (tmp_path / "updates.csv").open() as fh:
        header = next(csv.reader(fh))
    rs = rows(tmp_path / "updates.csv")

    assert tuple(header) == UPDATE_FIELDS
    assert header[:4] == ["update", "episode", "uav", "samples"]
    assert {f"losses/{c}" for c in header[4:-1]} == CLEANRL and header[-1] == "sps"
    updates = sorted({int(r["update"]) for r in rs})
    assert updates == list(range(len(updates))) and len(updates) >= 3
    per_update = 1 if mode == "central" else n
    assert len(rs) == len(updates) * per_update
    uavs = {int(r["uav"]) for r in rs}
    assert uavs == ({SHARED_MODEL} if mode == "central" else set(range(n)))
    episodes = [int(r["episode"]) for r in rs]
    assert episodes == sorted(episodes) and set(episodes) <= {0, 1, 2}
    for r in rs:
        if int(r["samples"]) > 0:
            assert float(r["approx_kl"]) >= 0.0 and 0.0 <= float(r["clipfrac"]) <= 1.0
            assert float(r["entropy"]) > 0.0 and float(r["value_loss"]) >= 0.0
        assert float(r["sps"]) > 0.0


def test_tensorboard_events_round_trip(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, tb = tmp_path / "run", tmp_path / "tb"
    code = main(
        ["train", "--mission", "quick", "--episodes", "3", "--no-progress", "--out", str(out),
         "--tensorboard", str(tb),
         "--set", "learning.actor_hidden=[32, 32]", "--set", "learning.critic_hidden=[32, 32]"]
    )  # fmt: skip
    assert code == 0

    events = EventAccumulator(str(tb))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    n = load_mission("quick").swarm.n_uavs
    per_uav = {f"{name}/uav{i}" for name in CLEANRL | {"charts/score"} for i in range(n)}
    charts = {"charts/SPS", "charts/score", "charts/score_avg100", "charts/success_rate"}
    assert CLEANRL | per_uav | charts <= tags

    updates = rows(out / "updates.csv")
    n_updates = len({r["update"] for r in updates})
    kl = events.Scalars("losses/approx_kl")
    assert len(kl) == n_updates
    for u, event in enumerate(kl):
        mine = [float(r["approx_kl"]) for r in updates if int(r["update"]) == u]
        assert event.value == pytest.approx(np.nanmean(mine), rel=1e-4, abs=1e-9)
    uav1 = [float(r["value_loss"]) for r in updates if r["uav"] == "1"]
    got = [e.value for e in events.Scalars("losses/value_loss/uav1")]
    np.testing.assert_allclose(got, uav1, rtol=1e-4)
    episodes = rows(out / "episodes.csv")
    score = [e.value for e in events.Scalars("charts/score")]
    success = [e.value for e in events.Scalars("charts/success_rate")]
    for ep in range(3):
        mine = [r for r in episodes if int(r["episode"]) == ep]
        assert score[ep] == pytest.approx(np.mean([float(r["score"]) for r in mine]), abs=1e-3)
        assert success[ep] == pytest.approx(np.mean([int(r["success"]) for r in mine]))
    steps = [e.step for e in events.Scalars("charts/score")]
    assert steps == sorted(steps) and steps[-1] > 0  # CleanRL's global_step: agent-steps


def test_tensorboard_without_the_extra_is_a_one_line_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    out = tmp_path / "run"

    code = main(
        ["train", "--mission", "quick", "--episodes", "1", "--no-progress", "--out", str(out),
         "--tensorboard", str(tmp_path / "tb")]
    )  # fmt: skip

    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "pip install 'frl-swarm[tensorboard]'" in err
    assert not out.exists()  # it failed before writing anything


def test_the_learner_process_answers_with_cleanrls_names() -> None:
    mission = load_mission("quick", {**SMALL, "learning.horizon": 5})
    policy = ActorCritic(1, 16, 27, (32, 32), (32, 32), seed=0)
    rng = np.random.default_rng(5)
    buf = RolloutBuffer(5, 1, 16)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        obs = rng.standard_normal((1, 16)).astype(np.float32)
        a, lp, v = policy.act(obs, gen)
        buf.add(obs, a, lp, v, rng.standard_normal(1), np.zeros(1, bool), np.ones(1, bool))
    proc = LearnerProcess(policy, mission)
    try:
        proc.send_update(buf, 0.0)
        answer = proc.reply(timeout=60.0)
    finally:
        proc.stop()

    assert answer is not None
    ms, diagnostics = answer
    assert ms > 0
    assert set(diagnostics) == CLEANRL | {"samples"}
    assert diagnostics["samples"] == 5
    assert diagnostics["losses/approx_kl"] == pytest.approx(0.0, abs=1e-3)
    assert set(DIAGNOSTIC_NAMES.values()) == CLEANRL


def test_fly_learn_logs_each_ppo_update(tmp_path: Path) -> None:
    from test_fly import Sim, fly

    sim = Sim("px4")
    try:
        summary = fly(
            sim, tmp_path, "--learn", "--set", "learning.horizon=5",
            "--time-limit", "20", "--end", "hold",
        )  # fmt: skip
    finally:
        sim.server.stop()

    events: list[dict[str, Any]] = [
        json.loads(line) for line in (tmp_path / "flight.jsonl").read_text().splitlines()
    ]
    updates = [e for e in events if e["event"] == "ppo_update"]
    assert summary["learning"]["updates"] >= 1 and updates
    assert [e["update"] for e in updates] == list(range(1, len(updates) + 1))
    for e in updates:
        assert CLEANRL | {"samples", "ms"} <= set(e)
        assert e["samples"] >= 1 and e["losses/approx_kl"] >= 0.0
