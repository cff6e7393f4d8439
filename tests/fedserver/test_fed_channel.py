"""SimulatedChannel: participation, lossy uploads over several paths, lossy downloads."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver import (
    IncompatibleUpdate,
    NamedArrays,
    RoundResult,
    SimulatedChannel,
    encode,
    fedavg,
    median,
    participants,
)
from fedserver.channel import adversarial
from missions.schema import Federation

N_ROUNDS = 2000


def _models(n: int) -> list[NamedArrays]:
    return [
        {
            "actor.0.weight": np.full((2, 3), float(i), dtype=np.float32),
            "actor.0.bias": np.full(2, float(i), dtype=np.float32),
        }
        for i in range(n)
    ]


def _global() -> NamedArrays:
    return {
        "actor.0.weight": np.zeros((2, 3), dtype=np.float32),
        "actor.0.bias": np.zeros(2, dtype=np.float32),
    }


def _run(cfg: Federation, n: int, rounds: int, seed: int = 0) -> list[RoundResult]:
    channel = SimulatedChannel(cfg, n)
    models, weights = _models(n), [1.0] * n
    rng = np.random.default_rng(seed)
    return [channel.run_round(r, models, weights, _global(), rng) for r in range(rounds)]


@pytest.mark.parametrize(
    ("ratio", "n", "expected"),
    [
        (1.0, 3, 3),
        (0.67, 3, 2),
        (0.34, 3, 1),
        (0.01, 3, 1),
        (0.5, 5, 3),
        (0.35, 10, 4),
        (0.3, 10, 3),
    ],
)
def test_participants(ratio: float, n: int, expected: int) -> None:
    assert participants(ratio, n) == expected


@pytest.mark.parametrize(("ratio", "n"), [(0.0, 3), (1.5, 3), (0.5, 0)])
def test_participants_rejects_bad_input(ratio: float, n: int) -> None:
    with pytest.raises(ValueError, match=r"must be"):
        participants(ratio, n)


def test_selection_size_and_uniformity() -> None:
    channel = SimulatedChannel(Federation(participation_ratio=0.4), n_clients=10)
    rng = np.random.default_rng(1)
    counts = np.zeros(10)

    for _ in range(N_ROUNDS):
        chosen = channel.select(rng)
        assert chosen.size == 4
        assert np.unique(chosen).size == 4
        assert np.all(np.diff(chosen) > 0)
        counts[chosen] += 1

    np.testing.assert_allclose(counts / N_ROUNDS, 0.4, atol=0.04)


def test_every_round_selects_round_ratio_times_n() -> None:
    results = _run(Federation(participation_ratio=0.67), n=3, rounds=200)

    assert {len(r.selected) for r in results} == {2}
    assert all(set(r.delivered) <= set(r.selected) for r in results)


@pytest.mark.parametrize(("loss", "paths"), [(0.5, 1), (0.5, 2), (0.8, 3)])
def test_upload_delivery_rate_is_one_minus_loss_to_the_paths(loss: float, paths: int) -> None:
    n = 5
    results = _run(Federation(upload_loss=loss, send_paths=paths), n=n, rounds=N_ROUNDS)

    delivered = sum(len(r.delivered) for r in results) / (N_ROUNDS * n)

    assert delivered == pytest.approx(1 - loss**paths, abs=0.02)


def test_duplicates_removed_match_the_expected_extra_copies() -> None:
    loss, paths, n = 0.5, 3, 5
    results = _run(Federation(upload_loss=loss, send_paths=paths), n=n, rounds=N_ROUNDS)

    per_client = sum(r.duplicates_removed for r in results) / (N_ROUNDS * n)

    # arrived copies k(1-p), minus the one kept when any arrived (1 - p^k)
    assert per_client == pytest.approx(paths * (1 - loss) - (1 - loss**paths), abs=0.03)


def test_lossless_duplicates_are_exact() -> None:
    (result,) = _run(Federation(send_paths=3), n=4, rounds=1)

    assert result.delivered == (0, 1, 2, 3)
    assert result.duplicates_removed == 4 * 2


def test_single_path_has_no_duplicates() -> None:
    results = _run(Federation(upload_loss=0.3), n=4, rounds=100)

    assert all(r.duplicates_removed == 0 for r in results)


def test_download_loss_rate() -> None:
    loss, n = 0.3, 6
    results = _run(Federation(download_loss=loss), n=n, rounds=N_ROUNDS)

    lost = 1 - np.mean([r.received for r in results])

    assert lost == pytest.approx(loss, abs=0.02)


def test_download_goes_to_unselected_uavs_too() -> None:
    (result,) = _run(Federation(participation_ratio=0.34), n=3, rounds=1)

    assert len(result.selected) == 1
    assert result.received.all()


def test_bytes_count_every_copy_transmitted() -> None:
    paths, n = 3, 5
    size = len(encode(_global()))
    results = _run(
        Federation(participation_ratio=0.6, upload_loss=0.5, send_paths=paths), n=n, rounds=50
    )

    for r in results:
        expected_up = np.zeros(n, np.int64)
        expected_up[list(r.selected)] = paths * size  # lost copies were sent all the same
        np.testing.assert_array_equal(r.bytes_up, expected_up)
        expected_down = np.full(n, size if r.new_global is not None else 0, np.int64)
        np.testing.assert_array_equal(r.bytes_down, expected_down)
        assert r.bytes_up.dtype == np.int64 and r.bytes_down.dtype == np.int64


def test_all_lost_round_has_no_new_global_and_nothing_received() -> None:
    results = _run(Federation(upload_loss=1.0, send_paths=4), n=3, rounds=20)

    for r in results:
        assert r.delivered == ()
        assert r.new_global is None
        assert not r.received.any()
        assert not r.bytes_down.any()
        assert r.bytes_up.sum() == 3 * 4 * len(encode(_global()))
        assert r.duplicates_removed == 0


def test_new_global_aggregates_the_delivered_updates() -> None:
    n = 6
    channel = SimulatedChannel(Federation(participation_ratio=0.5), n)
    models, weights = _models(n), [float(i + 1) for i in range(n)]

    result = channel.run_round(0, models, weights, _global(), np.random.default_rng(3))

    assert result.new_global is not None
    expected = fedavg([(models[c], weights[c]) for c in result.delivered])
    np.testing.assert_array_equal(result.new_global["actor.0.bias"], expected["actor.0.bias"])


def test_strategy_comes_from_the_mission() -> None:
    n = 5
    channel = SimulatedChannel(Federation(strategy="median"), n)
    models, weights = _models(n), [1.0, 1.0, 1.0, 1.0, 100.0]

    result = channel.run_round(0, models, weights, _global(), np.random.default_rng(0))

    assert result.new_global is not None
    expected = median([(m, 1.0) for m in models])
    np.testing.assert_array_equal(result.new_global["actor.0.weight"], expected["actor.0.weight"])


def test_uav_that_missed_the_download_keeps_its_model() -> None:
    n = 8
    channel = SimulatedChannel(Federation(download_loss=0.5), n)
    models = _models(n)

    result = channel.run_round(0, models, [1.0] * n, _global(), np.random.default_rng(5))
    after = result.models_after(models)

    assert 0 < result.received.sum() < n
    for i in range(n):
        assert after[i] is (result.new_global if result.received[i] else models[i])


def test_same_seed_same_rounds() -> None:
    cfg = Federation(participation_ratio=0.6, upload_loss=0.4, download_loss=0.2, send_paths=2)

    a, b = _run(cfg, n=5, rounds=50, seed=11), _run(cfg, n=5, rounds=50, seed=11)
    c = _run(cfg, n=5, rounds=50, seed=12)

    for ra, rb in zip(a, b, strict=True):
        assert (ra.selected, ra.delivered, ra.duplicates_removed) == (
            rb.selected,
            rb.delivered,
            rb.duplicates_removed,
        )
        np.testing.assert_array_equal(ra.received, rb.received)
        if ra.new_global is None:
            assert rb.new_global is None
        else:
            assert rb.new_global is not None
            np.testing.assert_array_equal(
                ra.new_global["actor.0.bias"], rb.new_global["actor.0.bias"]
            )
    assert [r.selected for r in a] != [r.selected for r in c]


def test_result_arrays_are_read_only() -> None:
    (result,) = _run(Federation(), n=3, rounds=1)

    with pytest.raises(ValueError, match=r"read-only"):
        result.received[0] = False


def test_wrong_number_of_models_is_rejected() -> None:
    channel = SimulatedChannel(Federation(), 3)

    with pytest.raises(ValueError, match=r"expected 3 local models and weights, got 2 models"):
        channel.run_round(0, _models(2), [1.0, 1.0], _global(), np.random.default_rng(0))


def test_incompatible_local_model_is_rejected() -> None:
    channel = SimulatedChannel(Federation(), 2)
    models = _models(2)
    models[1]["actor.0.bias"] = np.zeros(5, np.float32)

    with pytest.raises(IncompatibleUpdate, match=r"client 1: tensor 'actor.0.bias'"):
        channel.run_round(0, models, [1.0, 1.0], _global(), np.random.default_rng(0))


# -- Byzantine UAVs (the issue "fedserver under attack", item 8) ---------------------------


def _trained(seed: int) -> tuple[NamedArrays, NamedArrays, NamedArrays]:
    """(first global, this round's base, a UAV's model trained from the base)."""
    rng = np.random.default_rng(seed)
    first = {
        "w": rng.normal(size=(8, 8)).astype(np.float32),
        "b": rng.normal(size=8).astype(np.float32),
    }
    base = {k: (v + rng.normal(0, 0.05, v.shape)).astype(np.float32) for k, v in first.items()}
    own = {k: (v + rng.normal(0, 0.01, v.shape)).astype(np.float32) for k, v in base.items()}
    return first, base, own


def _distance(a: NamedArrays, b: NamedArrays) -> float:
    return float(np.sqrt(sum(np.square(a[k].astype(np.float64) - b[k]).sum() for k in a)))


@pytest.mark.parametrize("attack", ["sign_flip", "scaled", "random", "stale"])
@pytest.mark.parametrize("ratio", [1.0, 0.01])
def test_every_attack_passes_the_servers_norm_bound(attack: str, ratio: float) -> None:
    first, base, own = _trained(1)

    sent = adversarial(attack, own=own, base=base, first=first, bound_ratio=ratio,  # type: ignore[arg-type]
                       rng=np.random.default_rng(0))  # fmt: skip

    bound = ratio * _distance(base, {k: np.zeros_like(v) for k, v in base.items()})
    assert _distance(sent, base) <= bound
    assert all(sent[k].dtype == np.float32 and sent[k].shape == base[k].shape for k in base)


def test_the_attacks_are_what_they_say() -> None:
    first, base, own = _trained(2)
    rng = np.random.default_rng(0)
    kw = dict(own=own, base=base, first=first, bound_ratio=1.0, rng=rng)
    norm_base = _distance(base, {k: np.zeros_like(v) for k, v in base.items()})

    flipped = adversarial("sign_flip", **kw)  # type: ignore[arg-type]
    scaled = adversarial("scaled", **kw)  # type: ignore[arg-type]
    stale = adversarial("stale", **kw)  # type: ignore[arg-type]
    random = adversarial("random", **kw)  # type: ignore[arg-type]

    for k in base:
        np.testing.assert_allclose(flipped[k], 2 * base[k] - own[k], atol=1e-6)
        np.testing.assert_array_equal(stale[k], first[k])
    assert _distance(scaled, base) == pytest.approx(0.999 * norm_base, rel=1e-4)
    assert _distance(random, base) == pytest.approx(0.999 * norm_base, rel=1e-4)
    # Scaled is the flipped direction.
    cos = sum(float(((scaled[k] - base[k]) * (flipped[k] - base[k])).sum()) for k in base)
    assert cos > 0


def test_the_last_uavs_attack_and_the_rest_is_unchanged() -> None:
    cfg = Federation(byzantine={"attackers": 1, "attack": "sign_flip"})  # type: ignore[arg-type]
    channel = SimulatedChannel(cfg, 3)
    base = {k: np.ones_like(v) for k, v in _global().items()}  # ||base|| sets the bound
    models = [{k: v + np.float32(0.1 * (i + 1)) for k, v in base.items()} for i in range(3)]

    result = channel.run_round(0, models, [1.0, 1.0, 1.0], base, np.random.default_rng(0))

    assert channel.attackers == (2,)
    assert result.new_global is not None
    # uav3 sent base - 0.3 instead of base + 0.3: the mean is base + (0.1 + 0.2 - 0.3) / 3.
    np.testing.assert_allclose(result.new_global["actor.0.bias"], 1.0, atol=1e-6)
    honest = SimulatedChannel(Federation(), 3).run_round(
        0, models, [1.0, 1.0, 1.0], base, np.random.default_rng(0)
    )
    assert honest.new_global is not None
    np.testing.assert_allclose(honest.new_global["actor.0.bias"], 1.2, atol=1e-6)


def test_more_attackers_than_uavs_is_refused() -> None:
    with pytest.raises(ValueError, match="attackers: 4 of 3 UAVs"):
        SimulatedChannel(Federation(byzantine={"attackers": 4}), 3)  # type: ignore[arg-type]
