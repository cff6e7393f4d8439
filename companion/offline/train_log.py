"""The offline trainer's diagnostics: ``updates.csv``, and TensorBoard when asked for.

One ``updates.csv`` row per PPO update and UAV (:data:`UPDATE_FIELDS`): the update's
:class:`companion.core.ppo.Diagnostics` under CleanRL's names without their ``losses/`` prefix,
and the trainer's ``charts/SPS`` as ``sps``. With a TensorBoard folder the same numbers go
to ``torch.utils.tensorboard`` under CleanRL's names (``losses/approx_kl``: the mean over the
UAVs, ``losses/approx_kl/uav0``...: each UAV's), with the episode's score and success rate;
every scalar's step is the trainer's agent-step count, CleanRL's ``global_step``.
TensorBoard is the optional ``tensorboard`` extra, imported only when a folder is given.
"""

from __future__ import annotations

import csv
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from companion.core.ppo import DIAGNOSTIC_NAMES, Diagnostics

__all__ = ["SHARED_MODEL", "UPDATE_FIELDS", "TrainingLog", "require_tensorboard", "summary_writer"]

UPDATE_FIELDS = (
    "update",
    "episode",
    "uav",
    "samples",
    *(name.split("/", 1)[1] for name in DIAGNOSTIC_NAMES.values()),
    "sps",
)
"""``updates.csv``'s columns: the update's number (from 0), the episode it ran in, the UAV
(:data:`SHARED_MODEL` for central's one model), its valid samples, the diagnostics
(``policy_loss`` is ``losses/policy_loss`` and so on; NaN for a UAV with no sample) and
``sps``, agent-steps per second since training started (``charts/SPS``)."""
SHARED_MODEL = -1
"""The ``uav`` of central mode's rows: the one model every UAV's samples trained."""
MISSING_EXTRA = "--tensorboard needs the 'tensorboard' extra (pip install 'frl-swarm[tensorboard]')"


def require_tensorboard() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``; ValueError (one line, naming the extra to
    install) when TensorBoard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ValueError(MISSING_EXTRA) from None
    return SummaryWriter


def summary_writer(log_dir: Path) -> Any:
    """A TensorBoard ``SummaryWriter`` writing its event files into ``log_dir``."""
    return require_tensorboard()(log_dir=str(log_dir))


class TrainingLog:
    """Writes a run's PPO diagnostics (``update``) and episode results (``episode``)."""

    def __init__(
        self, path: Path, n_uavs: int, *, shared: bool = False, tensorboard: Path | None = None
    ) -> None:
        """``shared``: one model trains on every UAV's samples (central mode)."""
        # The writer first: a missing extra fails before any file is made.
        self._tb = summary_writer(tensorboard) if tensorboard is not None else None
        self.path = path
        self.n_uavs = n_uavs
        self.shared = shared
        self._fh = path.open("w", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=UPDATE_FIELDS)
        self._csv.writeheader()
        self.updates = 0

    def update(self, diagnostics: Diagnostics, *, episode: int, env_steps: int, sps: float) -> None:
        """One PPO update: a row per model (per UAV, or the shared model's one row)."""
        m = len(diagnostics.samples)
        uavs = [SHARED_MODEL] * m if self.shared else range(m)
        columns = [(name.split("/", 1)[1], values) for name, values in diagnostics.named()]
        for i, uav in enumerate(uavs):
            row: dict[str, object] = {
                "update": self.updates,
                "episode": episode,
                "uav": uav,
                "samples": int(diagnostics.samples[i]),
                "sps": round(sps, 1),
            }
            row.update((column, f"{float(values[i]):.6g}") for column, values in columns)
            self._csv.writerow(row)
        self.updates += 1
        if self._tb is None:
            return
        for name, values in diagnostics.named():
            _scalars(self._tb, name, values, env_steps, per_uav=not self.shared)
        self._tb.add_scalar("charts/SPS", sps, env_steps)

    def episode(
        self,
        *,
        scores: np.ndarray,
        success: np.ndarray,
        score_avg100: float,
        env_steps: int,
    ) -> None:
        """An episode's (n_uavs,) scores and successes (TensorBoard only: episodes.csv has
        them already)."""
        if self._tb is None:
            return
        _scalars(self._tb, "charts/score", np.asarray(scores, dtype=np.float64), env_steps)
        self._tb.add_scalar("charts/score_avg100", score_avg100, env_steps)
        self._tb.add_scalar("charts/success_rate", float(np.mean(success)), env_steps)

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> TrainingLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _scalars(writer: Any, tag: str, values: np.ndarray, step: int, *, per_uav: bool = True) -> None:
    """``tag``: the mean over the UAVs that have a value; ``tag/uavI``: each one's."""
    finite = np.isfinite(values)
    if finite.any():
        writer.add_scalar(tag, float(np.mean(values[finite])), step)
    if per_uav:
        for i in np.flatnonzero(finite):
            writer.add_scalar(f"{tag}/uav{i}", float(values[i]), step)
