"""Helpers for the live-service tests (imported by conftest.py and the tests)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fedserver.local import LocalServer
from fedserver.weights import NamedArrays


def small_model(seed: int = 0) -> NamedArrays:
    rng = np.random.default_rng(seed)
    return {
        "actor.weight": rng.normal(size=(6, 4)).astype(np.float32),
        "actor.bias": rng.normal(size=4).astype(np.float32),
        "critic.weight": rng.normal(size=(6, 1)).astype(np.float32),
    }


def nudged(model: NamedArrays, amount: float) -> NamedArrays:
    """A plausible local update: the model moved a little (well inside the norm bound)."""
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


def token(i: int) -> str:
    return f"secret-token-of-uav-{i}"


ServerFactory = Callable[..., LocalServer]
