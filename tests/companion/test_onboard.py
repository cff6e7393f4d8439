"""The on-board learner through its public interface, with its real learner process.

Each test starts the real child (``python -m companion.onboard.learner_process``); a short horizon
keeps every update small. Process checks read /proc (Linux).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, PPOConfig, RolloutBuffer
from companion.core.step import make_policy, perception_config
from companion.core.weights import load_checkpoint, save_checkpoint
from companion.onboard.learner import OnboardLearner
from fedserver.client import BackgroundClient, FedClient
from fedserver.local import LocalServer
from fedserver.weights import NamedArrays
from missions import Mission, load_mission

HORIZON = 5
"""Decisions per update here (one minibatch of 5, 4 epochs)."""
WAIT_S = 30.0
"""The longest any test waits for the learner process (a loaded 2-core host is slow)."""

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture
def mission() -> Mission:
    return load_mission("quick", {"learning.horizon": HORIZON})


def _policy(mission: Mission, seed: int = 0) -> ActorCritic:
    return make_policy(mission, 1, perception_config(mission, 1.0).state_size, seed=seed)


@pytest.fixture
def learners() -> Iterator[list[OnboardLearner]]:
    """Learners made in a test, closed after it even when it fails."""
    made: list[OnboardLearner] = []
    yield made
    for learner in made:
        learner.close()


def _running(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _fly(learner: OnboardLearner, decisions: int, rng: np.random.Generator) -> None:
    """Decisions as the agent makes them: next_state, poll, act, record."""
    d = learner.policy.obs_dim
    for _ in range(decisions):
        state = rng.normal(size=(1, d)).astype(np.float32)
        learner.next_state(state, reward=float(rng.normal()), collided=False, arrived=False)
        learner.poll()
        action, logp, value = learner.act(state)
        learner.record(state, action, logp, value, True)
    last = rng.normal(size=(1, d)).astype(np.float32)
    learner.next_state(last, reward=float(rng.normal()), collided=False, arrived=False)


def _poll_until(learner: OnboardLearner, done: Callable[[], bool]) -> None:
    end = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < end, "the learner process did not answer in time"
        learner.poll()
        time.sleep(0.01)


def _distance(a: NamedArrays, b: NamedArrays) -> float:
    return max(float(np.abs(a[k] - b[k]).max()) for k in a)


def test_an_update_runs_in_another_process_and_changes_the_flying_weights(
    mission: Mission, learners: list[OnboardLearner]
) -> None:
    policy = _policy(mission)
    before = policy.get_weights(0)
    learner = OnboardLearner(policy, mission)
    learners.append(learner)

    _fly(learner, HORIZON, np.random.default_rng(0))
    pid = learner.pid
    assert learner.updating
    _poll_until(learner, lambda: learner.updates == 1)

    assert pid is not None and pid != os.getpid() and _running(pid)
    assert not learner.updating
    assert len(learner.update_ms) == 1 and learner.update_ms[0] > 0
    assert _distance(before, policy.get_weights(0)) > 0


def test_the_checkpoint_resumes_and_close_keeps_the_last_update(
    mission: Mission, tmp_path: Path, learners: list[OnboardLearner]
) -> None:
    ckpt = tmp_path / "learned" / "ckpt.safetensors"
    policy = _policy(mission)
    learner = OnboardLearner(policy, mission, checkpoint=ckpt)
    learners.append(learner)

    _fly(learner, HORIZON, np.random.default_rng(1))
    _poll_until(learner, lambda: learner.updates == 1)
    weights, meta = load_checkpoint(ckpt)
    resumed = _policy(mission, seed=7)
    resumed.set_weights(0, weights)
    again = OnboardLearner(resumed, mission, checkpoint=ckpt)
    _fly(again, HORIZON, np.random.default_rng(2))
    running = again.updating
    pid = again.pid
    again.close()  # while its update runs
    after, _ = load_checkpoint(ckpt)

    assert _distance(weights, policy.get_weights(0)) == 0.0  # what flies is what was kept
    assert int(meta["obs_dim"]) == policy.obs_dim and meta["mission"] == mission.name
    assert running and again.updates == 1 and again.failures == 0
    assert pid is not None and not _running(pid)
    # The resumed learner took one small step from the kept weights, and kept it.
    assert (
        0 < _distance(after, weights) < 0.1 * _distance(weights, _policy(mission, 7).get_weights(0))
    )
    assert _distance(after, resumed.get_weights(0)) == 0.0


def test_a_global_model_reaches_the_learning_copy(
    mission: Mission, learners: list[OnboardLearner]
) -> None:
    policy = _policy(mission)
    learner = OnboardLearner(policy, mission)
    learners.append(learner)
    global_model = _policy(mission, seed=5).get_weights(0)

    learner.adopt_global(global_model, version=3)
    flying = policy.get_weights(0)
    _fly(learner, HORIZON, np.random.default_rng(4))
    _poll_until(learner, lambda: learner.updates == 1)
    learned = policy.get_weights(0)

    assert _distance(flying, global_model) == 0.0
    assert learner.global_version == 3 and learner.globals_adopted == 1
    # One small step from the global model, not from the weights the learner started with.
    assert (
        0
        < _distance(learned, global_model)
        < 0.1 * _distance(global_model, _policy(mission).get_weights(0))
    )


def test_a_killed_learner_is_reported_restarted_and_the_flight_goes_on(
    mission: Mission, learners: list[OnboardLearner], caplog: pytest.LogCaptureFixture
) -> None:
    policy = _policy(mission)
    learner = OnboardLearner(policy, mission)
    learners.append(learner)
    rng = np.random.default_rng(5)
    first = learner.pid
    assert first is not None

    _fly(learner, HORIZON, rng)  # an update is out when the learner dies
    os.kill(first, signal.SIGKILL)
    with caplog.at_level(logging.ERROR, logger="companion.onboard.learner"):
        _poll_until(learner, lambda: learner.failures == 1)
    second = learner.pid
    _fly(learner, HORIZON, rng)
    _poll_until(learner, lambda: learner.updates == 1)

    assert "killed by SIGKILL" in (learner.error or "")
    assert any(
        "SIGKILL" in r.getMessage() and "restarting" in r.getMessage() for r in caplog.records
    )
    assert second is not None and second != first and _running(second)
    assert not _running(first)


def test_a_learner_that_raises_is_reported_and_learning_stops_without_ending_the_flight(
    mission: Mission,
    tmp_path: Path,
    learners: list[OnboardLearner],
    caplog: pytest.LogCaptureFixture,
) -> None:
    (tmp_path / "not_a_dir").write_text("")
    policy = _policy(mission)
    before = policy.get_weights(0)
    learner = OnboardLearner(
        policy, mission, checkpoint=tmp_path / "not_a_dir" / "ckpt.safetensors", max_restarts=0
    )
    learners.append(learner)
    rng = np.random.default_rng(6)

    with caplog.at_level(logging.ERROR, logger="companion.onboard.learner"):
        _fly(learner, HORIZON, rng)
        _poll_until(learner, lambda: learner.failures == 1)
        _fly(learner, 3 * HORIZON, rng)  # flying on, learning stopped

    assert learner.pid is None and not learner.updating and learner.updates == 0
    assert "raised" in (learner.error or "") and "FileExistsError" in (learner.error or "")
    assert any("learning stopped after 1 failure" in r.getMessage() for r in caplog.records)
    assert _distance(before, policy.get_weights(0)) == 0.0
    learner.act(np.zeros((1, policy.obs_dim), np.float32))  # the policy still flies


PARENT = textwrap.dedent(
    """
    import sys, time, torch
    torch.set_num_threads(1)
    from companion.core.step import perception_config
    from companion.onboard.learner import OnboardLearner
    from companion.core.step import make_policy
    from missions import load_mission

    mission = load_mission("quick")
    policy = make_policy(mission, 1, perception_config(mission, 1.0).state_size, seed=0)
    learner = OnboardLearner(policy, mission)
    print(learner.pid, flush=True)
    time.sleep(600)
    """
)


def test_the_learner_exits_when_its_parent_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        time.sleep(0.5)  # the learner process is up (importing or waiting for work)
        assert _running(child)
    finally:
        parent.kill()
        parent.wait(10)
    end = time.monotonic() + 10.0
    while _running(child) and time.monotonic() < end:
        time.sleep(0.05)

    assert not _running(child)


def test_a_trajectory_cut_by_the_time_limit_bootstraps_its_value_in_the_learner_process(
    mission: Mission, learners: list[OnboardLearner]
) -> None:
    """The learner process runs the offline update on exactly the stored batch, the
    time limit's bootstrap included: the same PPO step in this process gives the same
    weights (the child ignored the cut before, and learned a different step)."""
    policy = _policy(mission)
    reference = _policy(mission)
    learner = OnboardLearner(policy, mission, seed=0)
    learners.append(learner)
    rng = np.random.default_rng(9)
    d = policy.obs_dim
    states = rng.normal(size=(HORIZON + 1, 1, d)).astype(np.float32)
    rewards = rng.normal(size=HORIZON)
    cut_at = 2
    buffer = RolloutBuffer(HORIZON, 1, d)
    for t in range(HORIZON):
        action, logp, value = int(rng.integers(27)), float(-rng.random() - 3), float(rng.normal())
        learner.record(states[t], action, logp, value, True)
        cut = t == cut_at
        learner.next_state(
            states[t + 1], reward=float(rewards[t]), collided=False, arrived=False, cut=cut
        )
        bootstrap = reference.values(states[t + 1]) if cut else None
        buffer.add(
            states[t],
            np.array([action]),
            np.array([logp], dtype=np.float32),
            np.array([value], dtype=np.float32),
            np.array([rewards[t]], dtype=np.float32),
            np.array([cut]),
            np.array([True]),
            bootstrap,
        )
    _poll_until(learner, lambda: learner.updates == 1)
    cfg = PPOConfig.from_learning(mission.learning)
    PPO(reference, cfg, seed=0).update(buffer.batch(reference.values(states[-1]), cfg))

    assert _distance(policy.get_weights(0), reference.get_weights(0)) < 1e-6
    assert _distance(policy.get_weights(0), _policy(mission).get_weights(0)) > 1e-4


def test_episode_rounds_upload_once_per_episode_and_fly_the_rounds_global_model(
    mission: Mission, tmp_path: Path, learners: list[OnboardLearner]
) -> None:
    """``rounds="episode"`` (companion swarm): no upload after an update, one per UAV at
    the end of the episode with every update of it in, and the next episode starts from
    the round's model: the experience-weighted mean of the two UAVs' weights."""
    initial = _policy(mission)
    init_path = tmp_path / "init.safetensors"
    save_checkpoint(init_path, initial.get_weights(0), mission, initial.obs_dim)
    server = LocalServer(tmp_path / "fed", mission="quick", init_model=init_path, clients=2).start()
    backgrounds: list[BackgroundClient] = []
    try:
        uavs = []
        for i in (1, 2):
            bg = BackgroundClient(FedClient(server.url, f"uav{i}"))
            backgrounds.append(bg)
            learner = OnboardLearner(_policy(mission), mission, federation=bg, rounds="episode")
            learners.append(learner)
            learner.adopt_global(initial.get_weights(0), 0)
            uavs.append(learner)
        one, two = uavs
        _fly(one, HORIZON, np.random.default_rng(11))  # two updates: 10 steps
        _poll_until(one, lambda: one.updates == 1)
        _fly(one, HORIZON, np.random.default_rng(12))
        _poll_until(one, lambda: one.updates == 2)
        _fly(two, HORIZON, np.random.default_rng(13))  # one update: 5 steps
        _poll_until(two, lambda: two.updates == 1)
        flown = [u.policy.get_weights(0) for u in uavs]
        time.sleep(1.5)  # a background client would have sent an upload by now
        uploads_during = [u.uploads for u in uavs] + [len(bg.receipts) for bg in backgrounds]

        first = threading.Thread(target=one.end_episode, args=(0,))
        first.start()  # waits for the round, which waits for uav2
        time.sleep(0.5)
        waiting = first.is_alive() and one.global_version == 0
        two.end_episode(0)
        first.join(WAIT_S)
    finally:
        for bg in backgrounds:
            bg.close()
        server.stop()

    assert uploads_during == [0, 0, 0, 0]
    assert waiting
    assert [u.global_version for u in uavs] == [1, 1] and [u.uploads for u in uavs] == [1, 1]
    mean = {k: (10 * flown[0][k] + 5 * flown[1][k]) / 15 for k in flown[0]}
    for u in uavs:
        assert _distance(u.policy.get_weights(0), mean) < 1e-5
    assert _distance(flown[0], flown[1]) > 1e-4
