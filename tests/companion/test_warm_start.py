"""The warm start (imitating infotaxis before PPO) and which arrivals training pays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_arrival_and_belief import placed_flight, quiet, with_state

from companion.core.step import arrival_value, make_policy, paid_arrivals
from companion.core.weights import load_checkpoint
from companion.offline.train import train
from companion.offline.warm_start import demonstrations, fit
from missions import Mission, load_mission, mission_from_dict


def short_guided(**learning: object) -> Mission:
    """The intermittent mission on the guided state, with short episodes (and without the
    mission's validation: 20 maps twice a training)."""
    data = quiet("intermittent_plume").model_dump(mode="json")
    data["episode"]["max_steps"] = 40
    data["learning"].update(state="guided", validation_maps=0, **learning)
    return mission_from_dict(data, source="test")


def test_the_fit_makes_the_actor_take_infotaxiss_moves() -> None:
    mission = short_guided(arrival_paid="within")
    demos = demonstrations(mission, 3, seed=1)
    assert demos.obs.shape[1] == 16 + 2 + 13 + 7 + 3
    assert demos.obs.shape[0] == demos.actions.size == demos.returns.size > 100
    assert np.isfinite(demos.returns).all()
    assert len(np.unique(demos.actions)) > 3  # it moves, not just stays

    policy = make_policy(mission, 1, demos.obs.shape[1], seed=0)
    with torch.no_grad():
        logits, _ = policy.logits_and_values(torch.as_tensor(demos.obs).unsqueeze(0))
    before = float((logits[0].argmax(-1).numpy() == demos.actions).mean())
    report = fit(policy, demos, epochs=30, seed=0)

    assert before < 0.5 and report["accuracy"] > 0.85, (before, report)
    # The critic predicts the returns better than their mean does.
    assert report["value_rms"] < 0.9 * float(np.std(demos.returns)), report


def test_training_with_a_warm_start_starts_every_uav_from_the_fit(tmp_path: Path) -> None:
    mission = short_guided(
        warm_start="infotaxis", warm_start_episodes=2, warm_start_epochs=5, arrival_paid="within"
    )
    result = train(mission, episodes=1, seed=0, out_dir=tmp_path / "warm", progress=False)
    report = json.loads((tmp_path / "warm" / "warm_start.json").read_text())
    assert report["samples"] > 50 and 0.0 <= report["demo_success"] <= 1.0

    cold = short_guided(arrival_paid="within", warm_start="none")
    cold_result = train(cold, episodes=1, seed=0, out_dir=tmp_path / "cold", progress=False)
    warm_weights, _ = load_checkpoint(result.model_path)
    cold_weights, _ = load_checkpoint(cold_result.model_path)
    # The same seed, the same network: only the warm start tells them apart.
    assert not np.allclose(warm_weights["actor.0.weight"], cold_weights["actor.0.weight"])


def test_a_false_declaration_is_paid_only_under_the_declared_rule() -> None:
    # An arrival level so low that the concentration test fires 15 m downwind of the leak.
    mission = quiet("wind_plume", arrival_concentration=1e-6)
    flight = placed_flight(mission, [[15.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    flight.declared[:] = False
    out = flight.step(np.zeros(2, dtype=np.int64))
    assert out.arrived.tolist() == [True, True]
    assert out.arrived_true.tolist() == [False, True]

    declared = with_state(mission, "search").learning.model_copy(
        update={"arrival_paid": "declared"}
    )
    within = declared.model_copy(update={"arrival_paid": "within"})
    assert paid_arrivals(declared, out.arrived, out.arrived_true).tolist() == [True, True]
    assert paid_arrivals(within, out.arrived, out.arrived_true).tolist() == [False, True]
    assert arrival_value(within) > 50.0  # what the false one forgoes


def test_under_the_within_rule_a_stay_at_the_source_pays_before_the_test_fires() -> None:
    # An arrival level no reading reaches: the test never fires; UAV 0 hovers 1 m from the
    # leak, UAV 1 10 m from it.
    rewards = {}
    for rule in ("declared", "within"):
        mission = quiet("wind_plume", arrival_concentration=1e9)
        learning = mission.learning.model_copy(update={"arrival_paid": rule})
        mission = mission.model_copy(update={"learning": learning})
        flight = placed_flight(mission, [[0.0, 0.0, 1.0], [0.0, 10.0, 0.0]])
        out = flight.step(np.zeros(2, dtype=np.int64))  # both stay
        assert not out.arrived.any()
        rewards[rule] = out.rewards.tolist()
    learning = quiet("wind_plume").learning
    assert rewards["declared"] == [-learning.reward_clip, -learning.reward_clip]
    assert rewards["within"] == [learning.arrival_reward, -learning.reward_clip]


def test_a_warm_start_on_gradient_following_fits_its_moves() -> None:
    # The isotropic plume on the search state: gradient following's flights, then the fit.
    overrides = {
        "learning.state": "search",
        "learning.reward": "progress",
        "learning.train_arrival": "onboard",
        "episode.max_steps": 30,
    }
    mission = load_mission("paper_gas_search", overrides)
    demos = demonstrations(mission, 2, seed=0, expert="gradient")
    flight_moves = set(np.unique(demos.actions).tolist())
    policy = make_policy(mission, 1, demos.obs.shape[1], seed=0)
    torch.set_num_threads(1)  # as training runs (two threads collapse on a busy machine)
    report = fit(policy, demos, epochs=60, seed=0)  # 106 steps: one batch an epoch

    assert demos.success > 0.5 and len(flight_moves) > 3  # it finds the source, not one way
    assert report["accuracy"] > 0.85, report
    with pytest.raises(ValueError, match="unknown expert"):
        demonstrations(mission, 1, seed=0, expert="cast-surge")
