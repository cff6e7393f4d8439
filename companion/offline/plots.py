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


# ------------------------------------------------------------------ experiment sweeps
# Drawn from arrays that companion.offline.experiment computes from the runs' episodes.csv files.

Curve = tuple[str, np.ndarray, np.ndarray]
"""(label, (seeds, episodes) of one quantity, (seeds, episodes) of another)."""


def _band(ax: plt.Axes, x: np.ndarray, runs: np.ndarray, label: str) -> None:
    """Mean over seeds (rows) with a band of one standard error."""
    mean = runs.mean(axis=0)
    line = ax.plot(x, mean, label=f"{label} ({runs.shape[0]} seeds)", lw=1.4)
    if runs.shape[0] > 1:
        se = runs.std(axis=0, ddof=1) / np.sqrt(runs.shape[0])
        ax.fill_between(x, mean - se, mean + se, color=line[0].get_color(), alpha=0.2, lw=0)


def plot_sweep(
    curves: Sequence[Curve], out: Path, title: str, threshold: float | None = None, dpi: int = 80
) -> Path:
    """Average score over the last 100 episodes and the rolling success rate, per setting:
    the mean over seeds with a band of one standard error (Figs. 5, 7-11)."""
    fig, (ax_s, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    for label, score, success in curves:
        episodes = np.arange(1, score.shape[1] + 1)
        _band(ax_s, episodes, score, label)
        _band(ax_r, episodes, success, label)
    if threshold is not None:
        ax_s.axhline(threshold, color="0.5", ls=":", lw=1, label=f"threshold {threshold:g}")
    ax_s.set(xlabel="episode", ylabel="average score (last 100 episodes)")
    ax_r.set(xlabel="episode", ylabel="success rate (last 100 episodes)", ylim=(0, 1.02))
    for ax in (ax_s, ax_r):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_positions_grid(
    cols: dict[str, np.ndarray],
    bounds: tuple[tuple[float, float], tuple[float, float]],
    out: Path,
    title: str,
    every: int = 20,
    panels: int = 10,
    dpi: int = 80,
) -> Path:
    """Final positions of every UAV on the map after the first episode and then every
    ``every`` episodes, source starred (Fig. 6): small multiples, five to a row."""
    episodes = np.unique(cols["episode"])
    chosen = [episodes[0], *(e for e in episodes[1:] if (e + 1) % every == 0)][:panels]
    ncols = min(5, len(chosen))
    nrows = -(-len(chosen) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.6 * ncols, 2.7 * nrows + 0.4), squeeze=False)
    (e0, e1), (n0, n1) = bounds
    for ax in axes.flat[len(chosen) :]:
        ax.axis("off")
    for ax, e in zip(axes.flat, chosen, strict=False):
        sel = cols["episode"] == e
        ok = cols["success"][sel] > 0
        east, north = cols["final_east"][sel], cols["final_north"][sel]
        ax.scatter(east[~ok], north[~ok], c="tab:red", s=14, label="UAV")
        ax.scatter(east[ok], north[ok], c="tab:green", s=14, label="UAV at source")
        ax.scatter(
            cols["source_east"][sel][:1],
            cols["source_north"][sel][:1],
            marker="*",
            c="gold",
            edgecolors="k",
            s=120,
            label="source",
        )
        ax.set(xlim=(e0, e1), ylim=(n0, n1), aspect="equal")
        ax.set_title(f"episode {int(e) + 1}: {int(ok.sum())}/{ok.size} at source", fontsize=8)
        ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_comm(
    curves: Sequence[Curve], threshold: float, out: Path, title: str, dpi: int = 80
) -> Path:
    """Average score against the bytes each UAV has sent so far, per mode, and the bytes
    sent to reach ``threshold`` (curves: label, bytes per episode, score_avg100)."""
    fig, (ax_c, ax_b) = plt.subplots(1, 2, figsize=(11, 4))
    labels, needed, errs = [], [], []
    for label, sent, score in curves:
        cum = np.cumsum(sent, axis=1).mean(axis=0)
        _band(ax_c, np.maximum(cum, 1.0), score, label)
        reach = []
        for s_row, b_row in zip(score, sent, strict=True):
            hit = np.flatnonzero(s_row >= threshold)
            if hit.size:
                reach.append(float(b_row[: hit[0] + 1].sum()))
        labels.append(f"{label}\n({len(reach)}/{score.shape[0]} reached)")
        needed.append(np.mean(reach) if reach else np.nan)
        errs.append(np.std(reach, ddof=1) / np.sqrt(len(reach)) if len(reach) > 1 else 0.0)
    ax_c.axhline(threshold, color="0.5", ls=":", lw=1, label=f"threshold {threshold:g}")
    ax_c.set(xscale="log", xlabel="bytes sent per UAV so far", ylabel="average score (last 100)")
    ax_c.grid(alpha=0.3)
    ax_c.legend(fontsize=7)
    ax_b.bar(
        labels, needed, yerr=errs, color=["tab:blue", "tab:orange", "tab:green"][: len(labels)]
    )
    ax_b.set(yscale="log", ylabel=f"bytes per UAV to reach score {threshold:g}")
    ax_b.grid(alpha=0.3, axis="y")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_baselines(rows: Sequence[dict[str, object]], out: Path, title: str, dpi: int = 80) -> Path:
    """Success rate (bars, one standard error) and steps to the source (box plots) on unseen
    maps, per plume, noise level and policy. ``rows`` as companion.offline.experiment writes
    them."""
    plumes = list(dict.fromkeys(str(r["plume"]) for r in rows))
    policies = list(dict.fromkeys(str(r["policy"]) for r in rows))
    noises = sorted({float(str(r["noise"])) for r in rows})
    fig, axes = plt.subplots(2, len(plumes), figsize=(5.5 * len(plumes), 7), squeeze=False)
    width = 0.8 / len(policies)
    colors = ["tab:blue", "tab:orange", "tab:gray", "tab:green", "tab:purple", "tab:brown"]
    for col, plume in enumerate(plumes):
        ax_s, ax_b = axes[0][col], axes[1][col]
        for k, policy in enumerate(policies):
            sel = [r for r in rows if r["plume"] == plume and r["policy"] == policy]
            if not sel:
                continue  # a policy this plume's evaluation did not fly
            sel.sort(key=lambda r: float(str(r["noise"])))
            x = np.arange(len(noises)) + (k - (len(policies) - 1) / 2) * width
            succ = [float(str(r["success_rate"])) for r in sel]
            se = [float(str(r["success_se"])) for r in sel]
            se = [0.0 if np.isnan(v) else v for v in se]
            ax_s.bar(x, succ, width, yerr=se, label=policy, color=colors[k % len(colors)])
            data = [np.asarray(r["steps"], dtype=float) for r in sel]
            keep = [(xi, d) for xi, d in zip(x, data, strict=True) if d.size]
            if keep:
                bp = ax_b.boxplot(
                    [d for _, d in keep],
                    positions=[xi for xi, _ in keep],
                    widths=width * 0.9,
                    patch_artist=True,
                    manage_ticks=False,
                    flierprops={"markersize": 2},
                )
                for patch in bp["boxes"]:
                    patch.set_facecolor(colors[k % len(colors)])
        for ax in (ax_s, ax_b):
            ax.set_xticks(np.arange(len(noises)), [f"noise {v:g}" for v in noises])
            ax.grid(alpha=0.3, axis="y")
        ax_s.set(title=f"{plume} plume", ylabel="success rate", ylim=(0, 1.05))
        ax_b.set(ylabel="steps to source (successful UAVs)")
        ax_s.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_episode_maps(
    panels: Sequence[tuple[str, object]], out: Path, title: str, dpi: int = 80
) -> Path:
    """One map per ``(label, EpisodeTrace)``: the plume (mean concentration at the source's
    height, log-spaced contours), towers, the source, every UAV's track and where it first
    detected gas (x), its end (o: success, filled)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 5.4), squeeze=False)
    for ax, (label, trace) in zip(axes[0], panels, strict=True):
        _episode_map(ax, trace)
        ax.set_title(label, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _episode_map(ax: plt.Axes, trace: object) -> None:
    flight = trace.flight  # type: ignore[attr-defined]
    swarm, mission = flight.swarm, flight.mission
    (e0, e1), (n0, n1) = mission.area.bounds
    east, north = np.meshgrid(np.linspace(e0, e1, 141), np.linspace(n0, n1, 141))
    src = swarm.map.sources
    pts = np.stack([east.ravel(), north.ravel(), np.full(east.size, src[0, 2])], axis=1)
    conc = swarm.concentration(pts).reshape(east.shape)
    level = flight.cfg.arrival_concentration
    levels = level * np.logspace(-3, 0, 7)
    top = 2.0 * max(float(conc.max()), level)
    ax.contourf(east, north, conc, levels=[*levels, top], cmap="Oranges", alpha=0.5)
    for centre in swarm.map.towers.centres:
        ax.add_patch(plt.Circle(tuple(centre), swarm.map.towers.radius, color="0.25"))
    ax.plot(src[:, 0], src[:, 1], "r*", markersize=14, zorder=5)
    tracks = trace.tracks  # type: ignore[attr-defined]
    first = trace.first_detection  # type: ignore[attr-defined]
    success = trace.success  # type: ignore[attr-defined]
    for i in range(tracks.shape[1]):
        color = f"C{i}"
        ax.plot(tracks[:, i, 0], tracks[:, i, 1], "-", color=color, linewidth=1.0)
        ax.plot(*tracks[0, i, :2], "s", color=color, markersize=5)
        ax.plot(*tracks[-1, i, :2], "o", color=color, markersize=6,
                fillstyle="full" if success[i] else "none")  # fmt: skip
        if np.isfinite(first[i, 0]):
            ax.plot(*first[i, :2], "x", color=color, markersize=9, mew=2)
    wind = swarm.wind.vector
    if np.hypot(*wind) > 0:
        ax.annotate("", xy=(e0 + 14 + 4 * wind[0], n1 - 8 + 4 * wind[1]), xytext=(e0 + 14, n1 - 8),
                    arrowprops={"arrowstyle": "->", "color": "tab:blue"})  # fmt: skip
        ax.text(e0 + 3, n1 - 5, "wind", color="tab:blue", fontsize=7)
    ax.add_patch(plt.Rectangle((e0, n0), e1 - e0, n1 - n0, fill=False, linewidth=1.0))
    ax.set_xlim(e0 - 2, e1 + 2)
    ax.set_ylim(n0 - 2, n1 + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)", fontsize=8)
    ax.set_ylabel("north (m)", fontsize=8)
