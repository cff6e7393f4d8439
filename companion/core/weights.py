"""Checkpoints: named float32 arrays in safetensors with the facts needed to use them.

No pickle anywhere: safetensors holds only tensors and a string-to-string header, so a
checkpoint cannot run code when it is loaded.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from fedserver import NamedArrays, encode
from missions import Mission

FORMAT = "frl-swarm/actor-critic/1"


class CheckpointError(ValueError):
    """A checkpoint file is missing, not safetensors, or not a model of ours."""


def save_checkpoint(path: Path, weights: NamedArrays, mission: Mission, obs_dim: int) -> None:
    """Write weights with their mission, state kind (and the guided state's belief) and
    network shape (atomically)."""
    meta = {
        "format": FORMAT,
        "mission": mission.name,
        "state": mission.learning.state,
        "guided_belief": mission.learning.guided_belief,
        "obs_dim": str(obs_dim),
        "actor_hidden": json.dumps(list(mission.learning.actor_hidden)),
        "critic_hidden": json.dumps(list(mission.learning.critic_hidden)),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(
        {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in weights.items()},
        str(tmp),
        metadata=meta,
    )
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> tuple[NamedArrays, dict[str, str]]:
    """Read a checkpoint written by :func:`save_checkpoint`: (weights, metadata)."""
    try:
        weights = load_file(str(path))
        with open(path, "rb") as fh:
            header_len = int.from_bytes(fh.read(8), "little")
            header = json.loads(fh.read(header_len))
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a safetensors checkpoint ({exc})") from None
    meta = header.get("__metadata__", {}) or {}
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an frl-swarm actor-critic checkpoint")
    return weights, meta


def model_nbytes(weights: NamedArrays) -> int:
    """Bytes of the weights as they travel: the federation codec's safetensors body."""
    return len(encode(weights))
