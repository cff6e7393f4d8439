"""Aggregation strategies against hand-computed values, and their input checks."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fedserver import IncompatibleUpdate, NamedArrays, aggregate, fedavg, median, trimmed_mean
from fedserver.strategy import STRATEGIES, UpdateStack, clipped_mean, krum, multi_krum, stack
from fedserver.weights import Layout


def _model(value: float, dtype: type = np.float32) -> NamedArrays:
    return {
        "actor.0.weight": np.full((2, 3), value, dtype=dtype),
        "actor.0.bias": np.full(2, value, dtype=dtype),
    }


def test_fedavg_is_the_experience_weighted_mean() -> None:
    updates = [(_model(0.0), 1.0), (_model(4.0), 3.0)]

    out = fedavg(updates)

    # 0.25 * 0 + 0.75 * 4
    np.testing.assert_array_equal(out["actor.0.weight"], np.full((2, 3), 3.0, np.float32))
    np.testing.assert_array_equal(out["actor.0.bias"], np.full(2, 3.0, np.float32))
    assert out["actor.0.weight"].dtype == np.float32


def test_fedavg_with_equal_weights_is_the_plain_mean() -> None:
    a = {"w": np.array([1.0, 2.0, 3.0], np.float32)}
    b = {"w": np.array([3.0, -2.0, 0.0], np.float32)}

    out = fedavg([(a, 5.0), (b, 5.0)])

    np.testing.assert_array_equal(out["w"], np.array([2.0, 0.0, 1.5], np.float32))


def test_fedavg_depends_on_weight_ratios_only() -> None:
    rng = np.random.default_rng(0)
    models = [{"w": rng.normal(size=8).astype(np.float32)} for _ in range(3)]

    small = fedavg(list(zip(models, [1.0, 2.0, 3.0], strict=True)))
    large = fedavg(list(zip(models, [100.0, 200.0, 300.0], strict=True)))

    np.testing.assert_allclose(small["w"], large["w"], rtol=1e-6)


def test_fedavg_is_not_the_papers_plain_sum() -> None:
    # Eq. 1 of the paper writes W_G = Σ W_i; three identical clients would triple the model.
    model = _model(0.5)
    updates = [(model, 1.0)] * 3

    out = fedavg(updates)

    np.testing.assert_array_equal(out["actor.0.weight"], model["actor.0.weight"])
    plain_sum = sum(m["actor.0.weight"] for m, _ in updates)
    assert not np.allclose(out["actor.0.weight"], plain_sum)


def test_fedavg_keeps_the_input_dtype_and_accumulates_in_float64() -> None:
    updates = [({"w": np.array([1e8], np.float32)}, 1.0)] + [
        ({"w": np.array([1.0], np.float32)}, 1.0)
    ] * 3

    out = fedavg(updates)

    assert out["w"].dtype == np.float32
    np.testing.assert_array_equal(out["w"], np.float32((1e8 + 3.0) / 4))


def _with_outlier() -> list[tuple[NamedArrays, float]]:
    honest = [(_model(v), 1.0) for v in (0.9, 1.0, 1.0, 1.1)]
    return [*honest, (_model(1e6), 1.0)]


def test_median_ignores_one_outlier() -> None:
    out = median(_with_outlier())

    np.testing.assert_array_equal(out["actor.0.weight"], np.full((2, 3), 1.0, np.float32))


def test_median_of_an_even_count_averages_the_middle_two() -> None:
    updates = [({"w": np.array([v], np.float32)}, w) for v, w in ((1, 100), (2, 1), (4, 1), (9, 1))]

    assert median(updates)["w"][0] == 3.0


def test_trimmed_mean_ignores_one_outlier() -> None:
    out = trimmed_mean(_with_outlier(), trim_ratio=0.2)  # floor(0.2 * 5) = 1 from each end

    np.testing.assert_allclose(out["actor.0.bias"], np.full(2, (1.0 + 1.0 + 1.1) / 3), rtol=1e-6)
    assert fedavg(_with_outlier())["actor.0.bias"][0] > 1e5  # the mean does not


def test_trimmed_mean_is_coordinate_wise() -> None:
    updates = [
        ({"w": np.array([0.0, 10.0], np.float32)}, 1.0),
        ({"w": np.array([1.0, 20.0], np.float32)}, 1.0),
        ({"w": np.array([2.0, -50.0], np.float32)}, 1.0),
        ({"w": np.array([100.0, 30.0], np.float32)}, 1.0),
    ]

    out = trimmed_mean(updates, trim_ratio=0.25)  # drops one low and one high per coordinate

    np.testing.assert_array_equal(out["w"], np.array([1.5, 15.0], np.float32))


def test_trimmed_mean_with_zero_ratio_is_the_plain_mean() -> None:
    updates = [(_model(v), 1.0) for v in (1.0, 2.0, 6.0)]

    out = trimmed_mean(updates, trim_ratio=0.0)

    np.testing.assert_array_equal(out["actor.0.bias"], np.full(2, 3.0, np.float32))


def test_trimmed_mean_trim_count_survives_float_rounding() -> None:
    # 0.3 * 10 is 3.0000000000000004: three are dropped from each end, not more.
    updates = [({"w": np.array([float(v)], np.float32)}, 1.0) for v in range(10)]

    out = trimmed_mean(updates, trim_ratio=0.3)

    assert out["w"][0] == 4.5  # mean of 3, 4, 5, 6


@pytest.mark.parametrize("ratio", [-0.1, 0.5, 0.7, float("nan")])
def test_trimmed_mean_rejects_bad_ratio(ratio: float) -> None:
    with pytest.raises(ValueError, match=r"trim_ratio must be in"):
        trimmed_mean([(_model(1.0), 1.0)], trim_ratio=ratio)


@pytest.mark.parametrize("name", ["fedavg", "median", "trimmed_mean"])
def test_aggregate_dispatches_by_name(name: str) -> None:
    updates = [(_model(v), w) for v, w in ((1.0, 1.0), (2.0, 1.0), (3.0, 1.0))]

    out = aggregate(name, updates, trim_ratio=0.34)

    np.testing.assert_array_equal(out["actor.0.bias"], np.full(2, 2.0, np.float32))


def test_aggregate_passes_trim_ratio_to_trimmed_mean() -> None:
    updates = [({"w": np.array([v], np.float32)}, 1.0) for v in (0.0, 1.0, 2.0, 9.0)]

    assert aggregate("trimmed_mean", updates, trim_ratio=0.0)["w"][0] == 3.0
    assert aggregate("trimmed_mean", updates, trim_ratio=0.25)["w"][0] == 1.5


def test_aggregate_rejects_unknown_name() -> None:
    with pytest.raises(ValueError, match=r"unknown strategy 'bulyan'"):
        aggregate("bulyan", [(_model(1.0), 1.0)])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_empty_updates_are_rejected(strategy: str) -> None:
    with pytest.raises(ValueError, match=r"empty list of updates"):
        aggregate(strategy, [])


@pytest.mark.parametrize("weight", [-1.0, float("nan"), float("inf")])
def test_bad_weight_is_rejected(weight: float) -> None:
    with pytest.raises(ValueError, match=r"update 1: weight must be finite and non-negative"):
        fedavg([(_model(1.0), 1.0), (_model(2.0), weight)])


def test_zero_total_weight_is_rejected_by_fedavg() -> None:
    with pytest.raises(ValueError, match=r"positive total weight"):
        fedavg([(_model(1.0), 0.0), (_model(2.0), 0.0)])


def test_zero_weight_client_does_not_count() -> None:
    out = fedavg([(_model(1.0), 2.0), (_model(50.0), 0.0)])

    np.testing.assert_array_equal(out["actor.0.bias"], np.full(2, 1.0, np.float32))


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_mismatched_shape_names_the_tensor(strategy: str) -> None:
    bad = _model(1.0)
    bad["actor.0.bias"] = np.zeros(3, np.float32)

    with pytest.raises(IncompatibleUpdate, match=r"update 1 .*'actor.0.bias' has shape \(3,\)"):
        aggregate(strategy, [(_model(1.0), 1.0), (bad, 1.0)])


def test_mismatched_name_names_the_tensor() -> None:
    bad = _model(1.0)
    bad["critic.0.bias"] = bad.pop("actor.0.bias")

    with pytest.raises(IncompatibleUpdate, match=r"'actor.0.bias' is missing"):
        fedavg([(_model(1.0), 1.0), (bad, 1.0)])


def test_non_finite_update_is_rejected() -> None:
    bad = _model(1.0)
    bad["actor.0.weight"][0, 0] = np.nan

    with pytest.raises(IncompatibleUpdate, match=r"update 0 .*non-finite"):
        median([(bad, 1.0), (_model(1.0), 1.0)])


def test_inputs_are_not_modified() -> None:
    a, b = _model(1.0), _model(3.0)

    fedavg([(a, 1.0), (b, 1.0)])
    trimmed_mean([(a, 1.0), (b, 1.0)], 0.0)

    np.testing.assert_array_equal(a["actor.0.bias"], np.full(2, 1.0, np.float32))
    np.testing.assert_array_equal(b["actor.0.bias"], np.full(2, 3.0, np.float32))


# -- the issue "fedserver under attack": overflow, stacked rows, bit-identical sorts ------


def test_fedavg_with_weights_near_the_float_maximum_is_the_mean() -> None:
    # Σ n_i overflowed to inf and every share became 0: an all-zero model.
    a, b = _model(1.0), _model(3.0)

    out = fedavg([(a, 1e308), (b, 1e308)])
    lopsided = fedavg([(a, 1.7e308), (b, 1e-300)])

    np.testing.assert_array_equal(out["actor.0.weight"], np.full((2, 3), 2.0, np.float32))
    np.testing.assert_array_equal(lopsided["actor.0.bias"], np.full(2, 1.0, np.float32))


def test_fedavg_shares_are_unchanged_by_the_power_of_two_scaling() -> None:
    rng = np.random.default_rng(3)
    models = [{"w": rng.normal(size=1000).astype(np.float64)} for _ in range(7)]
    weights = [float(w) for w in rng.integers(1, 10**6, size=7)]

    out = fedavg(list(zip(models, weights, strict=True)))

    total = sum(weights)
    expected = sum(m["w"] * (w / total) for m, w in zip(models, weights, strict=True))
    # Relative to each element, but an element that the sum cancels to near zero (5e-6 of
    # values about 1) keeps the sum's absolute rounding, about 1e-17: BLAS builds order the
    # dot product's terms differently (one failed at rtol 1e-13 alone by 1.4e-17).
    np.testing.assert_allclose(out["w"], expected, rtol=1e-13, atol=1e-15)


def _random_updates(n: int, dtype: type, seed: int = 0) -> list[tuple[NamedArrays, float]]:
    rng = np.random.default_rng(seed)
    return [
        (
            {
                "a": (rng.normal(size=(40, 30)) * 10.0 ** rng.integers(-3, 4)).astype(dtype),
                "b": rng.normal(size=7).astype(dtype),
                "c": np.array(rng.normal(), dtype),
            },
            float(rng.integers(1, 1000)),
        )
        for _ in range(n)
    ]


@pytest.mark.parametrize("n", [1, 2, 5, 10, 37])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_median_and_trimmed_mean_are_the_textbook_definitions_bit_for_bit(
    n: int, dtype: type
) -> None:
    # float64 inputs make any reordering of the trimmed sum visible.
    updates = _random_updates(n, dtype, seed=n)
    for name in ("a", "b", "c"):
        values = np.stack([u[name].astype(np.float64) for u, _ in updates])
        ordered = np.sort(values, axis=0)
        cut = min(int(0.2 * n + 1e-9), (n - 1) // 2)

        med = median(updates)[name]
        trim = trimmed_mean(updates, 0.2)[name]

        # The kept values summed one after another, smallest first.
        kept_sum = functools.reduce(np.add, ordered[cut : n - cut])
        np.testing.assert_array_equal(med, np.median(values, axis=0).astype(dtype))
        np.testing.assert_array_equal(trim, (kept_sum / (n - 2 * cut)).astype(dtype))
        assert med.shape == updates[0][0][name].shape and med.dtype == dtype


@pytest.mark.parametrize("strategy", ["fedavg", "median", "trimmed_mean"])
def test_a_stack_aggregates_to_the_same_bits_as_its_list(strategy: str) -> None:
    updates = _random_updates(9, np.float32)

    from_list = aggregate(strategy, updates)
    from_stack = aggregate(strategy, stack(updates))

    for name in from_list:
        np.testing.assert_array_equal(from_stack[name], from_list[name])


def test_an_update_stack_fills_slots_in_any_order_and_reads_them_in_slot_order() -> None:
    updates = _random_updates(4, np.float32)
    rows = UpdateStack(Layout.of(updates[0][0]), capacity=5)

    for slot in (3, 0, 2):  # arrival order; slot 1 never arrives, slot 4 is spare
        rows.put(slot, *updates[slot])
    out = fedavg(rows.stacked())

    expected = fedavg([updates[0], updates[2], updates[3]])
    np.testing.assert_array_equal(out["a"], expected["a"])
    assert len(rows) == 3
    rows.clear()
    assert len(rows) == 0


@pytest.mark.parametrize("strategy", ["fedavg", "median", "trimmed_mean"])
def test_a_non_finite_value_in_a_stack_is_refused_naming_it(strategy: str) -> None:
    updates = _random_updates(4, np.float32)
    updates[2][0]["b"][3] = np.inf

    with pytest.raises(IncompatibleUpdate, match=r"update 2 .*'b' has 1 non-finite"):
        aggregate(strategy, stack(updates))


# -- Krum and Multi-Krum (the item 8) ----------------------------------------------


def _cluster_and_outliers() -> list[tuple[NamedArrays, float]]:
    honest = [({"w": np.array([v, v], np.float32)}, 1.0) for v in (1.0, 1.1, 0.9, 1.05)]
    return [*honest, ({"w": np.array([-50.0, 80.0], np.float32)}, 1000.0)]


def test_krum_picks_the_update_closest_to_its_neighbours() -> None:
    # f = 1: two neighbours each. 1.05 is 0.05 from both 1.0 and 1.1 (score 2 * 2 * 0.05^2);
    # 1.0's nearest are 1.05 and 0.9 or 1.1 (2 * (0.05^2 + 0.1^2)).
    out = krum(_cluster_and_outliers(), byzantine=1)

    np.testing.assert_array_equal(out["w"], np.array([1.05, 1.05], np.float32))


def test_krum_returns_an_update_as_it_is() -> None:
    updates = _random_updates(7, np.float32)

    out = krum(updates, byzantine=2)

    assert any(all(np.array_equal(out[k], u[k]) for k in out) for u, _ in updates)
    for k in out:
        assert out[k].dtype == np.float32 and out[k].shape == updates[0][0][k].shape


def test_multi_krum_averages_the_best_n_minus_f_by_their_experience() -> None:
    updates = _cluster_and_outliers()

    out = multi_krum(updates, byzantine=1)

    np.testing.assert_allclose(out["w"], np.full(2, (1.0 + 1.1 + 0.9 + 1.05) / 4), rtol=1e-6)
    assert fedavg(updates)["w"][0] < -40  # the outlier's claimed experience drags FedAvg


@pytest.mark.parametrize("strategy", ["krum", "multi_krum"])
def test_krum_gives_the_same_bits_stacked_or_listed(strategy: str) -> None:
    updates = _random_updates(6, np.float32)

    for name, value in aggregate(strategy, updates, byzantine=1).items():
        np.testing.assert_array_equal(aggregate(strategy, stack(updates), byzantine=1)[name], value)


def test_krum_of_one_update_is_that_update() -> None:
    a = _model(2.0)

    assert np.array_equal(krum([(a, 1.0)], byzantine=0)["actor.0.bias"], a["actor.0.bias"])


def test_krum_refuses_a_non_finite_update() -> None:
    updates = _random_updates(5, np.float32)
    updates[3][0]["a"][0, 0] = np.nan

    with pytest.raises(IncompatibleUpdate, match=r"update 3 .*'a' has 1 non-finite"):
        krum(updates, byzantine=1)


# -- Centred clipping ------------------------------------------------------------------------


def test_clipped_mean_clips_each_delta_to_the_median_norm_then_averages() -> None:
    base = {"w": np.array([1.0, -1.0, 0.5])}
    unit = np.eye(3)
    lengths = [1.0, 2.0, 3.0, 10.0, 100.0]  # median 3: the last two are cut to 3
    directions = [unit[0], unit[1], unit[2], -unit[0], unit[1]]
    updates = [({"w": base["w"] + a * d}, 1.0) for a, d in zip(lengths, directions, strict=True)]

    out = clipped_mean(updates, base)

    clipped = [min(a, 3.0) * d for a, d in zip(lengths, directions, strict=True)]
    np.testing.assert_allclose(out["w"], base["w"] + np.mean(clipped, axis=0), atol=1e-12)
    assert out["w"].dtype == np.float64


def test_clipped_mean_bounds_one_attacker_at_the_norm_bound_where_fedavg_is_destroyed() -> None:
    rng = np.random.default_rng(0)
    base = {"w": rng.normal(size=1000).astype(np.float32)}
    honest_step = rng.normal(size=1000) * 0.01  # each honest UAV moves about the same way
    honest = [
        ({"w": (base["w"] + honest_step + rng.normal(size=1000) * 0.002).astype(np.float32)}, 1.0)
        for _ in range(4)
    ]
    bound = np.linalg.norm(base["w"])  # max_update_ratio 1: the attack stretched to it
    attack = {
        "w": (base["w"] - honest_step / np.linalg.norm(honest_step) * bound).astype(np.float32)
    }
    updates = [*honest, (attack, 1.0)]

    robust = clipped_mean(updates, base)["w"] - base["w"]
    plain = fedavg(updates)["w"] - base["w"]

    median_norm = float(np.median([np.linalg.norm(u["w"] - base["w"]) for u, _ in updates]))
    assert np.linalg.norm(plain) > 10 * np.linalg.norm(honest_step)  # FedAvg is thrown far
    assert np.linalg.norm(robust) <= median_norm * (1 + 1e-6)
    assert float(robust @ honest_step) > 0  # still a step the honest way


def test_clipped_mean_of_deltas_has_a_zero_base_and_the_same_bits_stacked() -> None:
    updates = _random_updates(6, np.float32)
    zero = {name: np.zeros_like(a) for name, a in updates[0][0].items()}

    listed = aggregate("clipped_mean", updates)
    for name, value in listed.items():
        np.testing.assert_array_equal(aggregate("clipped_mean", stack(updates))[name], value)
        np.testing.assert_array_equal(clipped_mean(updates, zero)[name], value)


def test_clipped_mean_refuses_a_base_of_another_model_and_a_non_finite_update() -> None:
    updates = _random_updates(4, np.float32)
    other = {"a": np.zeros((1, 1), np.float32)}

    with pytest.raises(IncompatibleUpdate, match="base model"):
        clipped_mean(updates, other)
    updates[1][0]["a"][0, 0] = np.nan
    with pytest.raises(IncompatibleUpdate, match=r"update 1 .*'a' has 1 non-finite"):
        clipped_mean(updates)
