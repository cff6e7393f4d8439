"""The swarm run's map: terrain contours, towers, the plume's contours at the source's
height, each UAV's track of the last episode (coloured by its gas readings) and the source.
Drawn from ``truth.jsonl``'s last map (what the simulator generated) and the tracks the
companions reported."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from missions import Mission
from swarm_common.plume import make_plume

if TYPE_CHECKING:
    from companion.swarm.state import SwarmState


def plot_swarm_map(mission: Mission, state: SwarmState, out: Path, dpi: int = 90) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    status = state.status(0.0)
    truth = state.truth or {}
    (e0, e1), (n0, n1) = mission.area.bounds
    east, north = np.meshgrid(np.linspace(e0, e1, 161), np.linspace(n0, n1, 161))
    fig, ax = plt.subplots(figsize=(7.0, 6.2))
    terrain = truth.get("terrain")
    if terrain and terrain.get("centres"):
        c = np.asarray(terrain["centres"], dtype=float)
        s = np.asarray(terrain["sigmas"], dtype=float)
        h = np.asarray(terrain["heights"], dtype=float)
        d2 = (east[..., None] - c[:, 0]) ** 2 + (north[..., None] - c[:, 1]) ** 2
        ground = (h * np.exp(-d2 / (2 * s**2))).sum(axis=-1)
        cs = ax.contour(east, north, ground, levels=6, colors="0.6", linewidths=0.6)
        ax.clabel(cs, fmt="%.0f m", fontsize=6)
    sources = truth.get("sources")
    if sources:
        src = np.asarray(sources, dtype=float)
        plume = make_plume(mission.world.plume, src, truth.get("strengths") or np.ones(len(src)))
        pts = np.stack([east.ravel(), north.ravel(), np.full(east.size, src[0, 2])], axis=1)
        conc = plume.concentration(pts).reshape(east.shape)
        ax.contourf(east, north, conc, levels=8, cmap="Oranges", alpha=0.45)
        ax.plot(src[:, 0], src[:, 1], "r*", markersize=16, label="source")
    for tower in status.map.towers:
        ax.add_patch(plt.Circle((tower.east, tower.north), tower.radius, color="0.25"))
    for uav in status.uavs:
        if not uav.track:
            continue
        e = [p.east for p in uav.track]
        n = [p.north for p in uav.track]
        gas = [np.nan if p.gas is None else p.gas for p in uav.track]
        ax.plot(e, n, "-", color="0.35", linewidth=0.7)
        sc = ax.scatter(e, n, c=gas, cmap="viridis", s=9, zorder=3)
        ax.annotate(f"uav{uav.id}", (e[-1], n[-1]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")  # fmt: skip
    if any(u.track for u in status.uavs):
        fig.colorbar(sc, ax=ax, label="mean gas reading")
    ax.add_patch(plt.Rectangle((e0, n0), e1 - e0, n1 - n0, fill=False, linewidth=1.2))
    ax.set_xlim(e0 - 2, e1 + 2)
    ax.set_ylim(n0 - 2, n1 + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{mission.name}: episode {status.episode + 1}, {len(status.uavs)} UAVs")
    if sources:
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
