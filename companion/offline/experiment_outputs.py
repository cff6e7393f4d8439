"""One experiment's outputs from its complete runs: episodes.csv, summary.csv and summary.md
(per setting, over seeds), evaluation.csv (``baselines``) and the figures.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.step import load_policy
from companion.offline.evaluate import model_policy, trace_episode
from companion.offline.experiment_runs import failure_text, is_complete, read_record, run_curves
from companion.offline.experiment_settings import (
    BYZANTINE_ATTACKS,
    BYZANTINE_STRATEGIES,
    EVAL_NOISES,
    THRESHOLD_FRACTION,
    TITLES,
    WINDOW,
    RunSpec,
    SweepOptions,
    eval_policies,
)
from companion.offline.plots import (
    Curve,
    plot_baselines,
    plot_comm,
    plot_episode_maps,
    plot_positions_grid,
    plot_sweep,
    read_episodes,
)
from companion.offline.train import CSV_FIELDS
from missions import load_mission


def rolling_mean(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Mean over the last ``window`` values (fewer at the start)."""
    csum = np.cumsum(np.insert(x.astype(float), 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    return np.asarray((csum[idx] - csum[lo]) / (idx - lo))


def threshold_for(opts: SweepOptions, specs: Sequence[RunSpec]) -> float:
    """The score an avg-100 curve must reach: ``--threshold``, else a share of the most."""
    if opts.threshold is not None:
        return opts.threshold
    mission = load_mission(specs[0].mission, dict(specs[0].overrides))
    return round(
        THRESHOLD_FRACTION * mission.episode.max_steps * mission.learning.arrival_reward, 2
    )


def _mean_se(values: Iterable[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")
    return float(v.mean()), se


Curves = dict[str, list[dict[str, np.ndarray]]]
"""Per setting label (in plotting order), each seed's :func:`run_curves`."""
Records = dict[str, list[dict[str, Any]]]
"""Per setting label, each seed's ``run.json`` record."""


def write_outputs(name: str, specs: Sequence[RunSpec], opts: SweepOptions) -> Path:
    """episodes.csv, summary.csv, summary.md and NAME.png of one experiment."""
    folder = opts.out / name
    folder.mkdir(parents=True, exist_ok=True)
    threshold = threshold_for(opts, specs)
    failed = [s for s in specs if not is_complete(s)]
    specs = [s for s in specs if is_complete(s)]
    labels = list(dict.fromkeys(s.setting.label for s in specs))
    if not specs:
        raise RuntimeError(f"{name}: every run failed, e.g. {failed[0].folder}")
    curves, records = _merge_episodes(folder, specs, labels)

    rows = [_summary_row(label, curves[label], records[label], threshold) for label in labels]
    _write_csv(folder / "summary.csv", rows)
    md = [
        f"# {TITLES[name]}",
        "",
        f"Base mission {specs[0].mission if name not in _EVALUATED else opts.mission}, "
        f"safety rules {'on' if opts.safety else 'off'}, {specs[0].episodes} episodes per run, "
        f"score threshold {threshold:g} (average score over the last {WINDOW} episodes).",
        "",
        *_markdown(rows),
    ]
    if failed:
        md += ["", "Runs that failed (left out above; tried again when the sweep restarts):", ""]
        md += [f"- {s.setting.label} seed {s.seed}: {failure_text(s.folder)}" for s in failed]
    if name in _EVALUATED:
        md += _write_baselines(folder, name, specs[0].eval_episodes, records)
    if name == "search":
        md += _episode_maps(folder, name, specs)
    else:
        _plot_curves(folder, name, specs[0], curves, threshold)
    if name == "byzantine":
        md += ["", *_byzantine_table(rows)]
        _plot_byzantine(folder, name, curves, threshold)
    (folder / "summary.md").write_text("\n".join(md) + "\n")
    return folder


def _merge_episodes(
    folder: Path, specs: Sequence[RunSpec], labels: list[str]
) -> tuple[Curves, Records]:
    """Every run's episodes into one ``episodes.csv`` (``setting`` and ``seed`` columns in
    front); each run's curves and record, per setting."""
    curves: Curves = {label: [] for label in labels}
    records: Records = {label: [] for label in labels}
    fields = ["setting", "seed", *CSV_FIELDS]
    tmp = folder / ".episodes.csv.tmp"
    with tmp.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(fields)
        for spec in specs:
            with (spec.path / "episodes.csv").open(newline="") as src:
                reader = csv.reader(src)
                next(reader)
                for row in reader:
                    writer.writerow([spec.setting.label, spec.seed, *row])
            curves[spec.setting.label].append(run_curves(read_episodes(spec.path / "episodes.csv")))
            record = read_record(spec.path)
            assert record is not None
            records[spec.setting.label].append(record)
    os.replace(tmp, folder / "episodes.csv")
    return curves, records


_EVALUATED = ("baselines", "search")
"""The experiments that also fly unseen maps with the trained model and the baselines."""


def _write_baselines(folder: Path, name: str, eval_episodes: int, records: Records) -> list[str]:
    """evaluation.csv and the figure of the unseen-map evaluation; its lines of summary.md."""
    eval_rows = _evaluation_rows(records, eval_policies(name), eval_episodes)
    _write_csv(
        folder / "evaluation.csv",
        [{k: v for k, v in r.items() if k != "steps"} for r in eval_rows],
    )
    md = ["", f"Unseen maps ({eval_episodes} episodes per seed and noise level):", ""]
    md += _markdown([{k: v for k, v in r.items() if k != "steps"} for r in eval_rows])
    plot_baselines(eval_rows, folder / f"{name}.png", TITLES[name])
    return md


def _episode_maps(folder: Path, name: str, specs: Sequence[RunSpec]) -> list[str]:
    """NAME_episodes.png: the first unseen map of each plume, flown by its first seed's
    model; its line of summary.md."""
    panels: list[tuple[str, object]] = []
    for spec in specs:
        if spec.seed != min(s.seed for s in specs if s.setting == spec.setting):
            continue
        mission = load_mission(spec.mission, dict(spec.overrides))
        policy, mission = load_policy(spec.path / "model.safetensors", mission)
        trace = trace_episode(mission, model_policy(policy), seed=spec.seed)
        panels.append((f"{spec.setting.label} (seed {spec.seed})", trace))
    plot_episode_maps(panels, folder / f"{name}_episodes.png", TITLES[name])
    return ["", f"One unseen map per plume, flown by the learned model: {name}_episodes.png."]


def _plot_curves(folder: Path, name: str, first: RunSpec, curves: Curves, threshold: float) -> None:
    """NAME.png: fig6's final positions (of its first run), comm's score against bytes sent,
    and every other experiment's score and success curves per setting."""
    if name == "fig6":
        plot_positions_grid(
            read_episodes(first.path / "episodes.csv"),
            load_mission(first.mission, dict(first.overrides)).area.bounds,
            folder / f"{name}.png",
            f"{TITLES[name]} ({first.setting.label}, seed {first.seed})",
        )
    elif name == "comm":
        plot_comm(
            [
                (label, _stack(curves[label], "bytes_sent"), _stack(curves[label], "score_avg100"))
                for label in curves
            ],
            threshold,
            folder / f"{name}.png",
            TITLES[name],
        )
    else:
        plot_sweep(
            _sweep_curves(curves, list(curves)), folder / f"{name}.png", TITLES[name], threshold
        )


def _plot_byzantine(folder: Path, name: str, curves: Curves, threshold: float) -> None:
    """One figure per strategy: its honest run against each attack."""
    for strategy in BYZANTINE_STRATEGIES:
        mine = [label for label in curves if label.startswith(f"{strategy}-")]
        if mine:
            plot_sweep(
                _sweep_curves(curves, mine),
                folder / f"{name}-{strategy}.png",
                f"{TITLES[name]}: {strategy}",
                threshold,
            )


def _sweep_curves(curves: Curves, labels: list[str]) -> list[Curve]:
    """:func:`plot_sweep`'s curves: per setting, the avg-100 score and the rolling success
    rate of every seed."""
    return [
        (
            label,
            _stack(curves[label], "score_avg100"),
            np.stack([rolling_mean(c["success"]) for c in curves[label]]),
        )
        for label in labels
    ]


def _byzantine_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Success over the last 100 episodes (mean ± standard error over seeds) by strategy and
    attack, and its change from the strategy's own run with no attacker, in points."""
    by_label = {r["setting"]: r for r in rows}
    columns = [(k, a) for k in (1, 2) for a in BYZANTINE_ATTACKS]
    out = [
        "Success over the last 100 episodes (mean ± s.e. over seeds; in brackets, points "
        "from the same strategy with no attacker):",
        "",
        "| strategy | no attacker | " + " | ".join(f"{a}, {k} of 5" for k, a in columns) + " |",
        "|---" * (2 + len(columns)) + "|",
    ]
    for strategy in BYZANTINE_STRATEGIES:
        honest = by_label.get(f"{strategy}-none")
        cells = [_success_cell(honest, None)]
        for k, a in columns:
            cells.append(_success_cell(by_label.get(f"{strategy}-{a}-a{k}"), honest))
        out.append(f"| {strategy} | " + " | ".join(cells) + " |")
    return out


def _success_cell(row: dict[str, Any] | None, honest: dict[str, Any] | None) -> str:
    if row is None:
        return ""
    se = row["success_se"]
    text = f"{row['success_last100']:.3f}" + ("" if math.isnan(se) else f" ± {se:.3f}")
    if honest is not None:
        text += f" ({100 * (row['success_last100'] - honest['success_last100']):+.1f})"
    return text


def _stack(runs: list[dict[str, np.ndarray]], key: str) -> np.ndarray:
    length = min(c[key].size for c in runs)
    return np.stack([c[key][:length] for c in runs])


def _summary_row(
    label: str, curves: list[dict[str, np.ndarray]], records: list[dict[str, Any]], threshold: float
) -> dict[str, Any]:
    finals = [float(c["score_avg100"][-1]) for c in curves]
    success = [float(c["success"][-WINDOW:].mean()) for c in curves]
    # Early learning: the average score after 100 episodes; fluctuation: the spread of the
    # swarm's mean episode score over the last 100 episodes.
    early = [float(c["score_avg100"][min(WINDOW, c["score_avg100"].size) - 1]) for c in curves]
    spread = [float(c["score"][-WINDOW:].std()) for c in curves]
    reach: list[float] = []
    reach_bytes: list[float] = []
    for c in curves:
        hit = np.flatnonzero(c["score_avg100"] >= threshold)
        if hit.size:
            reach.append(float(hit[0] + 1))
            reach_bytes.append(float(c["bytes_sent"][: hit[0] + 1].sum()))
    score_m, score_se = _mean_se(finals)
    succ_m, succ_se = _mean_se(success)
    return {
        "setting": label,
        "seeds": len(curves),
        "episodes": int(curves[0]["episode"].size),
        "final_score_avg100": round(score_m, 2),
        "final_score_se": round(score_se, 2),
        "success_last100": round(succ_m, 3),
        "success_se": round(succ_se, 3),
        "score_avg100_at_100": round(_mean_se(early)[0], 2),
        "score_std_last100": round(_mean_se(spread)[0], 2),
        "reached_threshold": f"{len(reach)}/{len(curves)}",
        "episodes_to_threshold": round(float(np.mean(reach)), 1) if reach else float("nan"),
        "train_wall_s": round(float(np.mean([r["wall_time_s"] for r in records])), 1),
        "bytes_sent_per_uav": int(np.mean([c["bytes_sent"].sum() for c in curves])),
        "bytes_to_threshold_per_uav": int(np.mean(reach_bytes)) if reach_bytes else float("nan"),
    }


def _evaluation_rows(
    records: dict[str, list[dict[str, Any]]], policies: Sequence[str], eval_episodes: int
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for label, recs in records.items():
        for noise in EVAL_NOISES:
            for policy in policies:
                runs = [
                    (r, e)
                    for r in recs
                    for e in r["evaluation"]
                    if e["policy"] == policy and math.isclose(e["noise"], noise)
                ]
                if not runs:
                    continue  # a setting that leaves the baselines to another
                found = [e for _, e in runs]
                steps = [s for e in found for s in e["steps_to_source"]]
                all_steps = [s for r, e in runs for s in _steps_or_limit(e, r, eval_episodes)]
                succ_m, succ_se = _mean_se(e["success_rate"] for e in found)
                coll_m, _ = _mean_se(e["collision_rate"] for e in found)
                never = [
                    e["never_detected_rate"]
                    for e in found
                    if e.get("never_detected_rate") is not None
                ]
                rows.append(
                    {
                        "plume": label,
                        "noise": noise,
                        "policy": policy,
                        "seeds": len(found),
                        "success_rate": round(succ_m, 3),
                        "success_se": round(succ_se, 3),
                        "collision_rate": round(coll_m, 3),
                        "never_detected": round(float(np.mean(never)), 3)
                        if never
                        else float("nan"),
                        "median_steps": float(np.median(steps)) if steps else float("nan"),
                        "steps_q25": float(np.quantile(steps, 0.25)) if steps else float("nan"),
                        "steps_q75": float(np.quantile(steps, 0.75)) if steps else float("nan"),
                        "median_steps_all": float(np.median(all_steps)),
                        "steps": steps,
                    }
                )
    return rows


def _steps_or_limit(
    entry: dict[str, Any], record: dict[str, Any], eval_episodes: int
) -> list[float]:
    """One evaluation's UAVs: the successful ones' steps to the source, the others at the
    episode's ``max_steps`` (records from before evaluations kept ``uavs`` and
    ``max_steps``: the run's plan and mission say them)."""
    uavs = int(entry.get("uavs", eval_episodes * int(record["n_agents"])))
    limit = entry.get("max_steps")
    if limit is None:
        limit = _max_steps(record["mission"], json.dumps(record["overrides"], sort_keys=True))
    found = [float(s) for s in entry["steps_to_source"]]
    return found + [float(limit)] * (uavs - len(found))


@functools.lru_cache(maxsize=64)
def _max_steps(mission: str, overrides: str) -> int:
    return load_mission(mission, json.loads(overrides)).episode.max_steps


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:g}"
    return str(value)


def _markdown(rows: list[dict[str, Any]]) -> list[str]:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(_fmt(r[k]) for k in keys) + " |" for r in rows]
    return lines
