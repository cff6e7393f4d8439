"""check_compatible: an update must match the model tensor by tensor."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver import IncompatibleUpdate, NamedArrays, check_compatible


def _model() -> NamedArrays:
    return {
        "actor.0.weight": np.zeros((4, 3), dtype=np.float32),
        "actor.0.bias": np.zeros(4, dtype=np.float32),
    }


def test_matching_model_passes() -> None:
    check_compatible(_model(), _model())


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m.pop("actor.0.bias"), "'actor.0.bias' is missing"),
        (
            lambda m: m.__setitem__("critic.0.bias", np.zeros(1, np.float32)),
            "'critic.0.bias' is not in the model",
        ),
        (
            lambda m: m.__setitem__("actor.0.weight", np.zeros((3, 4), np.float32)),
            r"'actor.0.weight' has shape \(3, 4\), expected \(4, 3\)",
        ),
        (
            lambda m: m.__setitem__("actor.0.bias", np.zeros(4, np.float64)),
            "'actor.0.bias' has dtype float64, expected float32",
        ),
        (
            lambda m: m["actor.0.weight"].__setitem__((1, 2), np.nan),
            "'actor.0.weight' has 1 non-finite values",
        ),
        (
            lambda m: m["actor.0.bias"].__setitem__(0, -np.inf),
            "'actor.0.bias' has 1 non-finite values",
        ),
        (lambda m: m.__setitem__("actor.0.bias", [0.0] * 4), "'actor.0.bias' is a list"),
    ],
)
def test_mismatch_names_the_tensor(change: object, message: str) -> None:
    candidate = _model()
    change(candidate)  # type: ignore[operator]

    with pytest.raises(IncompatibleUpdate, match=message):
        check_compatible(_model(), candidate)


def test_integer_weights_are_rejected() -> None:
    reference = {"w": np.zeros(2, dtype=np.int32)}

    with pytest.raises(IncompatibleUpdate, match=r"'w' .* must be floating point"):
        check_compatible(reference, {"w": np.zeros(2, dtype=np.int32)})


def test_incompatible_update_is_a_value_error() -> None:
    assert issubclass(IncompatibleUpdate, ValueError)
