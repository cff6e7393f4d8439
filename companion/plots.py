"""Plots from the training CSV: score curves like the paper's Fig. 5, final positions like
Fig. 6. Read-only over episodes.csv files; matplotlib with the file-only Agg backend.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def read_episodes(path: Path) -> dict[str, np.ndarray]:
    """episodes.csv as columns of floats."""
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path}: no episodes recorded")
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def per_episode(cols: dict[str, np.ndarray], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(episodes, mean over agents of ``key``) for each episode."""
    episodes = np.unique(cols["episode"])
    means = np.array([cols[key][cols["episode"] == e].mean() for e in episodes])
    return episodes, means


def plot_scores(runs: Sequence[tuple[str, Path]], out: Path, window: int = 100) -> Path:
    """Average score over the last ``window`` episodes and success rate, per run."""
    fig, (ax_s, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    for label, path in runs:
        cols = read_episodes(path)
        ep, score = per_episode(cols, "score")
        _, success = per_episode(cols, "success")
        ax_s.plot(ep, _trailing_mean(score, window), label=label)
        ax_r.plot(ep, _trailing_mean(success, window), label=label)
    ax_s.set(xlabel="episode", ylabel=f"average score (last {window} episodes)")
    ax_r.set(xlabel="episode", ylabel=f"success rate (last {window} episodes)", ylim=(0, 1.02))
    for ax in (ax_s, ax_r):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_final_positions(path: Path, out: Path, every: int = 20, panels: int = 6) -> Path:
    """Final UAV positions relative to the source, every ``every`` episodes (Fig. 6)."""
    cols = read_episodes(path)
    episodes = np.unique(cols["episode"])
    chosen = [e for e in episodes if (e + 1) % every == 0][:panels] or list(episodes[-1:])
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 3.4), squeeze=False)
    for ax, e in zip(axes[0], chosen, strict=True):
        sel = cols["episode"] == e
        de = cols["final_east"][sel] - cols["source_east"][sel]
        dn = cols["final_north"][sel] - cols["source_north"][sel]
        ok = cols["success"][sel] > 0
        ax.scatter(de[~ok], dn[~ok], c="tab:red", s=18, label="UAV")
        ax.scatter(de[ok], dn[ok], c="tab:green", s=18, label="UAV at source")
        ax.scatter([0], [0], marker="*", c="gold", edgecolors="k", s=160, label="source")
        lim = max(10.0, float(np.abs(np.concatenate([de, dn])).max()) * 1.1)
        ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", title=f"episode {int(e) + 1}")
        ax.set_xlabel("east of source (m)")
    axes[0][0].set_ylabel("north of source (m)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _trailing_mean(x: np.ndarray, window: int) -> np.ndarray:
    csum = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    return (csum[idx] - csum[lo]) / (idx - lo)
