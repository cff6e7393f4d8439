"""One federation round over a simulated lossy link (Sections 4.2, 5.4-5.6).

Per round: a share of the UAVs is selected (participation ratio, Section 5.4); each
selected UAV sends its local model over ``send_paths`` independent paths, each copy lost
with probability ``upload_loss`` (Sections 5.5, 5.6); the server removes duplicate copies
(``UploadInbox``), aggregates what arrived with the mission's strategy, and sends the new
global model to every UAV, each download lost with probability ``download_loss``. A UAV
that receives nothing keeps its own model.

When rounds happen (``round_period``) is the trainer's business; the channel runs one.

With ``federation.byzantine.attackers`` = k, the last k UAVs are adversaries: when
selected, each sends an adversarial model in place of its own (``adversarial``), built to
pass the server's norm bound, so that only the aggregation strategy stands in its way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fedserver.codec import encode
from fedserver.inbox import UploadInbox
from fedserver.strategy import aggregate
from fedserver.weights import NamedArrays
from missions.schema import Federation

__all__ = ["RoundResult", "SimulatedChannel", "adversarial", "participants"]

Attack = Literal["sign_flip", "scaled", "random", "stale"]

_INSIDE = 0.999
"""Adversarial models keep this share of the norm bound, so float32 rounding cannot push
them past it."""


def participants(participation_ratio: float, n_clients: int) -> int:
    """Clients selected per round: ``participation_ratio * n_clients`` rounded, at least 1.

    Halves round up (0.5 of 5 UAVs is 3), not to even as Python's ``round`` does, so the
    count never falls as the swarm grows; 0.67 of 3 UAVs (the paper's Fig. 9) is 2.
    """
    if n_clients < 1:
        raise ValueError(f"n_clients must be at least 1, got {n_clients}")
    if not 0.0 < participation_ratio <= 1.0:
        raise ValueError(f"participation_ratio must be in (0, 1], got {participation_ratio}")
    # The tolerance keeps a product like 0.35 * 10 = 3.4999999999999996 a half.
    return max(1, min(n_clients, math.floor(participation_ratio * n_clients + 0.5 + 1e-9)))


@dataclass(frozen=True, eq=False)
class RoundResult:
    """What one simulated round did. Arrays are read-only; per-UAV arrays are (n_clients,)."""

    round_id: int
    selected: tuple[int, ...]
    """Clients chosen to upload this round, increasing."""
    delivered: tuple[int, ...]
    """Selected clients whose update reached the server over at least one path, increasing."""
    duplicates_removed: int
    """Extra copies that arrived and were dropped by the inbox."""
    new_global: NamedArrays | None
    """Aggregate of the delivered updates; None when nothing arrived (the global stays)."""
    received: np.ndarray
    """bool (n_clients,): which UAVs got ``new_global``; all False when it is None."""
    bytes_up: np.ndarray
    """int64 (n_clients,): bytes each UAV transmitted, every copy counted, lost or not."""
    bytes_down: np.ndarray
    """int64 (n_clients,): bytes the server transmitted to each UAV, lost or not."""

    def models_after(self, local_models: Sequence[NamedArrays]) -> list[NamedArrays]:
        """Each UAV's model after the round: the new global if it arrived, else its own."""
        if len(local_models) != self.received.shape[0]:
            raise ValueError(
                f"expected {self.received.shape[0]} local models, got {len(local_models)}"
            )
        if self.new_global is None:
            return list(local_models)
        return [
            self.new_global if got else own
            for own, got in zip(local_models, self.received, strict=True)
        ]


class SimulatedChannel:
    """The link between ``n_clients`` UAVs and the server, as the mission's federation says.

    Randomness comes only from the generator passed to each call, so a run is reproducible
    from one seed.
    """

    def __init__(self, cfg: Federation, n_clients: int) -> None:
        self._n_selected = participants(cfg.participation_ratio, n_clients)
        self.cfg = cfg
        self.n_clients = n_clients
        if cfg.byzantine.attackers > n_clients:
            raise ValueError(
                f"federation.byzantine.attackers: {cfg.byzantine.attackers} of {n_clients} UAVs"
            )
        self.attackers = tuple(range(n_clients - cfg.byzantine.attackers, n_clients))
        """The adversarial UAVs (the last ones)."""
        self._first_global: NamedArrays | None = None

    @property
    def n_selected(self) -> int:
        """Clients selected per round."""
        return self._n_selected

    def select(self, rng: np.random.Generator) -> np.ndarray:
        """int64 (n_selected,): client indices drawn uniformly without replacement, increasing."""
        chosen = rng.choice(self.n_clients, size=self._n_selected, replace=False)
        return np.sort(chosen).astype(np.int64)

    def run_round(
        self,
        round_id: int,
        local_models: Sequence[NamedArrays],
        weights: Sequence[float],
        global_model: NamedArrays,
        rng: np.random.Generator,
    ) -> RoundResult:
        """Select, upload, deduplicate, aggregate and download once.

        ``local_models[i]`` and ``weights[i]`` are UAV i's model and experience weight;
        ``global_model`` is the model the round started from, which every upload must be
        compatible with (``IncompatibleUpdate`` otherwise).
        """
        n = self.n_clients
        if len(local_models) != n or len(weights) != n:
            raise ValueError(
                f"expected {n} local models and weights, got {len(local_models)} models "
                f"and {len(weights)} weights"
            )
        cfg = self.cfg
        # Every model has the global's names, shapes and dtypes, hence the same header and
        # the same encoded size: encode once per round.
        model_bytes = len(encode(global_model))

        if self._first_global is None:
            self._first_global = {k: np.array(v, copy=True) for k, v in global_model.items()}
        selected = self.select(rng)
        arrived = rng.random((selected.size, cfg.send_paths)) >= cfg.upload_loss
        bytes_up = np.zeros(n, dtype=np.int64)
        bytes_up[selected] = cfg.send_paths * model_bytes

        inbox = UploadInbox(round_id, reference=global_model)
        for client, copies in zip(selected.tolist(), arrived, strict=True):
            sent = local_models[client]
            if client in self.attackers:
                sent = adversarial(
                    cfg.byzantine.attack,
                    own=sent,
                    base=global_model,
                    first=self._first_global,
                    bound_ratio=cfg.server.max_update_ratio,
                    rng=rng,
                )
            for _ in range(int(copies.sum())):
                inbox.offer(client, round_id, sent, weights[client])

        new_global: NamedArrays | None = None
        received = np.zeros(n, dtype=bool)
        bytes_down = np.zeros(n, dtype=np.int64)
        if len(inbox) > 0:
            new_global = aggregate(
                cfg.strategy,
                inbox.updates(),
                trim_ratio=cfg.trim_ratio,
                byzantine=cfg.krum_byzantine,
                base=global_model,
            )
            received = rng.random(n) >= cfg.download_loss
            bytes_down[:] = model_bytes

        for arr in (received, bytes_up, bytes_down):
            arr.flags.writeable = False
        return RoundResult(
            round_id=round_id,
            selected=tuple(selected.tolist()),
            delivered=inbox.clients(),
            duplicates_removed=inbox.duplicates,
            new_global=new_global,
            received=received,
            bytes_up=bytes_up,
            bytes_down=bytes_down,
        )


def adversarial(
    attack: Attack,
    *,
    own: NamedArrays,
    base: NamedArrays,
    first: NamedArrays,
    bound_ratio: float,
    rng: np.random.Generator,
) -> NamedArrays:
    """The model an adversarial UAV sends instead of its own trained model ``own``.

    With d = own - base and B = bound_ratio * ||base|| (the server's norm bound):
    ``sign_flip`` sends base - d; ``scaled`` base - d * (B / ||d||), the flipped update as
    long as the bound allows; ``random`` base plus a random direction of length B;
    ``stale`` the first global model (``first``) again. Whatever the attack, the result is
    kept within 0.999 * B of the base (shrunk towards it if needed), so it passes the check.
    """
    delta = {k: own[k].astype(np.float64) - base[k] for k in base}
    bound = _INSIDE * bound_ratio * _norm(base)
    if attack == "sign_flip":
        step = {k: -d for k, d in delta.items()}
    elif attack == "scaled":
        size = _norm(delta)
        step = {k: -d * (bound / size) if size > 0 else d for k, d in delta.items()}
    elif attack == "random":
        noise = {k: rng.standard_normal(v.shape) for k, v in base.items()}
        size = _norm(noise)
        step = {k: r * (bound / size) for k, r in noise.items()}
    elif attack == "stale":
        step = {k: first[k].astype(np.float64) - base[k] for k in base}
    else:
        raise ValueError(f"unknown attack {attack!r}")
    size = _norm(step)
    shrink = min(1.0, bound / size) if size > 0 else 1.0
    return {k: (base[k] + step[k] * shrink).astype(base[k].dtype) for k in base}


def _norm(arrays: NamedArrays) -> float:
    return math.sqrt(sum(float(np.square(a, dtype=np.float64).sum()) for a in arrays.values()))
