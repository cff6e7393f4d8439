"""The paper's Section 5 experiments as resumable sweeps (``companion experiment NAME``).

An experiment is a list of settings (number of UAVs, mode, noise, participation ratio, upload loss,
send paths); every setting is trained once per seed with :func:`companion.offline.train.train`, each
run in its own folder ``DIR/NAME/runs/<setting>-s<seed>``. A run writes ``run.json`` last,
atomically: a folder with a ``run.json`` whose key matches is complete and is not redone when the
sweep is started again. The key is a hash of what decides the result (the resolved mission, mode,
UAVs, episodes, seed, evaluation plan), so the same run asked for by two experiments (FRL with 3
UAVs is in Figs. 5, 7 and 9) is trained once and copied. Runs are independent and seeded, so the
results do not depend on how many worker processes ran them.

Per experiment, ``DIR/NAME/`` gets ``episodes.csv`` (every run's episodes with ``setting``
and ``seed`` columns), ``summary.csv`` and ``summary.md`` (per setting, over seeds) and
``NAME.png``; ``baselines`` also writes ``evaluation.csv``.
"""

from __future__ import annotations

import csv
import hashlib
import importlib
import json
import math
import multiprocessing
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from companion.core.weights import load_checkpoint
from companion.offline.evaluate import evaluate, gradient_policy, model_policy, random_policy
from companion.offline.plots import (
    plot_baselines,
    plot_comm,
    plot_positions_grid,
    plot_sweep,
    read_episodes,
)
from companion.offline.train import CSV_FIELDS, Mode, make_policy, train
from missions import NO_SAFETY, Mission, load_mission

Backend = Literal["local", "ray"]

EXPERIMENTS = (
    "fig5",
    "fig6",
    "fig7",
    "fig8a",
    "fig8b",
    "fig9",
    "fig10",
    "fig11",
    "comm",
    "baselines",
)
EXTRAS = ("byzantine",)
"""Experiments beyond the paper's Section 5 (not part of ``all``)."""
NAMES = (*EXPERIMENTS, *EXTRAS, "all")

BYZANTINE_STRATEGIES = ("fedavg", "median", "trimmed_mean", "krum", "multi_krum")
BYZANTINE_ATTACKS = ("sign_flip", "scaled", "random", "stale")
BYZANTINE_UAVS = 5

DEFAULT_EPISODES = {
    "fig5": 400,
    "fig6": 200,
    "fig7": 400,
    "fig8a": 400,
    "fig8b": 400,
    "fig9": 400,
    "fig10": 400,
    "fig11": 400,
    "comm": 400,
    "baselines": 400,
    "byzantine": 200,
}
"""Episodes per run when ``--episodes`` is not given (the paper trains for 3000)."""

DEFAULT_SEEDS = {name: (1 if name == "fig6" else 3) for name in (*EXPERIMENTS, *EXTRAS)}

EVAL_NOISES = (0.0, 0.1, 0.4)
"""Sensor noise variances the baselines are evaluated at (0.1 is the paper mission's)."""
EVAL_POLICIES = ("FRL model", "gradient", "random")
WIND_MISSION = "wind_plume"
THRESHOLD_FRACTION = 0.8
"""Default score threshold: this share of the most an episode can score (holding at the
source from the first step earns ``arrival_reward`` per step)."""
WINDOW = 100

TITLES = {
    "fig5": "Fig. 5: FRL with 1 to 10 UAVs",
    "fig6": "Fig. 6: final UAV positions every 20 episodes",
    "fig7": "Fig. 7: FRL vs centralized RL vs independent learners (3 UAVs)",
    "fig8a": "Fig. 8(a): sensor noise variance, 3 UAVs",
    "fig8b": "Fig. 8(b): sensor noise x number of UAVs",
    "fig9": "Fig. 9: participation ratio, 3 UAVs",
    "fig10": "Fig. 10: upload loss x number of UAVs",
    "fig11": "Fig. 11: duplicate sending over 2 paths, 3 UAVs",
    "comm": "Bytes each UAV sends: FRL vs centralized RL (3 UAVs)",
    "baselines": "Unseen maps: trained FRL model vs gradient following vs random",
    "byzantine": "FRL with 5 UAVs, 0 to 2 of them adversarial, per aggregation strategy",
}


@dataclass(frozen=True)
class Setting:
    """One point of a sweep: what is changed from the base mission, and how it is trained."""

    label: str
    overrides: tuple[tuple[str, Any], ...] = ()
    mode: Mode = "frl"
    n_agents: int = 3
    mission: str | None = None
    """A mission other than the sweep's base (the baselines' wind plume)."""
    evaluate: bool = False
    """Also fly unseen maps with the trained model and the baselines (``baselines``)."""


def settings(name: str) -> list[Setting]:
    """The settings of one experiment, in plotting order."""
    if name == "fig5":
        return [Setting(f"n{n}", n_agents=n) for n in (1, 2, 3, 5, 10)]
    if name == "fig6":
        return [Setting("n3")]
    if name == "fig7":
        return [Setting(m, mode=m) for m in ("frl", "central", "independent")]
    if name == "fig8a":
        return [_noise(v, 3) for v in (0.0, 0.2, 0.4, 0.6)]
    if name == "fig8b":
        return [_noise(v, n) for v in (0.0, 0.6) for n in (1, 3, 5)]
    if name == "fig9":
        return [
            Setting(f"p{r}", (("federation.participation_ratio", r),)) for r in (0.33, 0.67, 1.0)
        ]
    if name == "fig10":
        return [
            Setting(f"loss{v}-n{n}", (("federation.upload_loss", v),), n_agents=n)
            for v in (0.0, 0.2, 0.5)
            for n in (3, 5)
        ]
    if name == "fig11":
        return [
            Setting(
                f"deliver{1 - loss:.1f}-paths{k}",
                (("federation.upload_loss", loss), ("federation.send_paths", k)),
            )
            for loss in (0.2, 0.8)
            for k in (1, 2)
        ]
    if name == "comm":
        return [Setting(m, mode=m) for m in ("frl", "central")]
    if name == "baselines":
        return [
            Setting("isotropic", evaluate=True),
            Setting("wind", mission=WIND_MISSION, evaluate=True),
        ]
    if name == "byzantine":
        return [
            _byzantine(strategy, attack, attackers)
            for strategy in BYZANTINE_STRATEGIES
            for attackers, attack in [(0, "none")]
            + [(k, a) for k in (1, 2) for a in BYZANTINE_ATTACKS]
        ]
    raise ValueError(f"unknown experiment {name!r}: expected one of {', '.join(NAMES)}")


def _byzantine(strategy: str, attack: str, attackers: int) -> Setting:
    """FRL with 5 UAVs, ``attackers`` of them sending ``attack`` updates (none: honest).

    The trimmed mean trims 20%: one of five from each end (the mission's 10% trims
    floor(0.5) = none of five, which makes it the plain mean).
    """
    overrides: list[tuple[str, Any]] = [("federation.strategy", strategy)]
    if strategy == "trimmed_mean":
        overrides.append(("federation.trim_ratio", 0.2))
    label = f"{strategy}-none"
    if attackers:
        overrides += [
            ("federation.byzantine.attackers", attackers),
            ("federation.byzantine.attack", attack),
        ]
        label = f"{strategy}-{attack}-a{attackers}"
    return Setting(label, tuple(overrides), n_agents=BYZANTINE_UAVS)


def _noise(variance: float, n: int) -> Setting:
    return Setting(f"noise{variance}-n{n}", (("sensors.noise_variance", variance),), n_agents=n)


@dataclass(frozen=True)
class RunSpec:
    """One run: a setting and a seed, with everything a worker process needs (picklable)."""

    experiment: str
    setting: Setting
    seed: int
    episodes: int
    mission: str
    overrides: tuple[tuple[str, Any], ...]
    folder: str
    key: str
    eval_episodes: int = 0

    @property
    def path(self) -> Path:
        return Path(self.folder)


@dataclass(frozen=True)
class SweepOptions:
    """What ``companion experiment`` was asked for."""

    out: Path
    seeds: int | None = None
    episodes: int | None = None
    workers: int = 1
    backend: Backend = "local"
    address: str | None = None
    mission: str = "paper_gas_search"
    safety: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)
    eval_episodes: int = 50
    threshold: float | None = None
    progress: bool = True
    reevaluate: bool = False
    """Fly the unseen-map evaluation of complete runs again with their saved models (after
    a change to the evaluation or the safety rules), without retraining."""


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def run_experiments(
    names: Sequence[str], opts: SweepOptions, log: Callable[[str], None] = print
) -> SweepResult:
    """Run the named experiments (``all`` for every one) and write their outputs.

    Every run of every experiment goes to one pool, so the workers stay busy across
    experiments. A run that fails is left out of the outputs and listed in the result.
    """
    for value, what in ((opts.seeds, "seeds"), (opts.episodes, "episodes")):
        if value is not None and value < 1:
            raise ValueError(f"--{what} must be at least 1, got {value}")
    if opts.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {opts.workers}")
    if opts.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be at least 1, got {opts.eval_episodes}")
    chosen: list[str] = []
    for name in names:
        if name not in NAMES:
            raise ValueError(f"unknown experiment {name!r}: expected one of {', '.join(NAMES)}")
        for n in EXPERIMENTS if name == "all" else (name,):
            if n not in chosen:
                chosen.append(n)
    if opts.backend == "ray":
        _ray()  # fail before any work when the extra is missing
        if not opts.address:
            raise ValueError("--backend ray needs --address (a running Ray cluster, or 'auto')")
    specs = {name: plan(name, opts) for name in chosen}
    all_specs = [s for name in chosen for s in specs[name]]
    n_new = len({s.key for s in all_specs if not _complete(s)})
    log(
        f"experiments {', '.join(chosen)}: {len(all_specs)} runs, at most {n_new} to train, "
        f"{opts.workers} worker(s), backend {opts.backend}, safety rules "
        f"{'on' if opts.safety else 'off'}, base mission {opts.mission}"
    )
    t0 = time.perf_counter()
    done_before = {s.key for s in all_specs if _complete(s)}
    execute_all(all_specs, opts)
    if opts.reevaluate:
        again = {s.key: s for s in all_specs if s.setting.evaluate and s.key in done_before}
        for spec in again.values():
            reevaluate(spec)
        log(f"re-evaluated {len(again)} run(s) with their saved models")
    outputs = [write_outputs(name, specs[name], opts) for name in chosen]
    log(f"done in {time.perf_counter() - t0:.0f} s")
    for name, folder in zip(chosen, outputs, strict=True):
        log(f"{name}: {folder / (name + '.png')}  {folder / 'summary.md'}")
    failed = sorted({s.folder for s in all_specs if not _complete(s)})
    for folder_name in failed:
        log(f"failed: {folder_name}: {_failure_text(folder_name)}")
    return SweepResult(outputs, failed)


@dataclass(frozen=True)
class SweepResult:
    outputs: list[Path]
    """One output folder per experiment."""
    failed: list[str]
    """Run folders whose run raised (their failed.json says why); left out of the outputs."""


def _failure_text(folder: str) -> str:
    try:
        return str(json.loads((Path(folder) / "failed.json").read_text())["error"])
    except (OSError, ValueError, KeyError):
        return "no record"


def plan(name: str, opts: SweepOptions) -> list[RunSpec]:
    """Every run of one experiment, validated (a bad override fails here, before any work)."""
    episodes = opts.episodes if opts.episodes is not None else DEFAULT_EPISODES[name]
    n_seeds = opts.seeds if opts.seeds is not None else DEFAULT_SEEDS[name]
    base = {**({} if opts.safety else NO_SAFETY), **opts.overrides}
    runs: list[RunSpec] = []
    for setting in settings(name):
        overrides = {**base, **dict(setting.overrides)}
        mission_name = setting.mission or opts.mission
        mission = load_mission(mission_name, overrides)
        for seed in range(n_seeds):
            eval_episodes = opts.eval_episodes if setting.evaluate else 0
            key = _key(mission, setting, episodes, seed, eval_episodes)
            folder = opts.out / name / "runs" / f"{setting.label}-s{seed}"
            runs.append(
                RunSpec(
                    experiment=name,
                    setting=setting,
                    seed=seed,
                    episodes=episodes,
                    mission=mission_name,
                    overrides=tuple(overrides.items()),
                    folder=str(folder),
                    key=key,
                    eval_episodes=eval_episodes,
                )
            )
    return runs


def _key(mission: Mission, setting: Setting, episodes: int, seed: int, eval_episodes: int) -> str:
    what = {
        # Only the fields that differ from the schema's defaults: a field added to the
        # schema later (with a default) must not change the key of every finished run.
        "mission": mission.model_dump(
            mode="json", exclude={"name", "description"}, exclude_defaults=True
        ),
        "mode": setting.mode,
        "n_agents": setting.n_agents,
        "episodes": episodes,
        "seed": seed,
        "evaluation": [eval_episodes, list(EVAL_NOISES)] if setting.evaluate else None,
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def read_record(folder: Path) -> dict[str, Any] | None:
    """The run's completion record, or None when the run is not complete."""
    try:
        record: dict[str, Any] = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return None
    return record


def _complete(spec: RunSpec) -> bool:
    record = read_record(spec.path)
    return record is not None and record.get("key") == spec.key


def execute_all(specs: Sequence[RunSpec], opts: SweepOptions) -> None:
    """Run every incomplete run once, reusing any complete run with the same key."""
    todo: dict[str, RunSpec] = {}
    for spec in specs:
        if not _complete(spec) and spec.key not in todo and not _reuse(spec, opts.out):
            todo[spec.key] = spec
    if todo:
        # Longest first, so that no worker is left with a long run at the end.
        ordered = sorted(todo.values(), key=_cost, reverse=True)
        if opts.backend == "ray":
            _execute_ray(ordered, opts)
        else:
            _execute_local(ordered, opts)
    for spec in specs:
        if not _complete(spec) and not _reuse(spec, opts.out) and read_failure(spec) is None:
            raise RuntimeError(f"{spec.folder}: run did not complete")


def _cost(spec: RunSpec) -> float:
    """Rough relative cost of a run: agent-episodes, plus the evaluation's flights."""
    flights = spec.episodes + 2 * len(EVAL_NOISES) * len(EVAL_POLICIES) * spec.eval_episodes // 5
    return float(flights * (spec.setting.n_agents + 2))


def _bar(total: int, opts: SweepOptions) -> tqdm[Any]:
    return tqdm(total=total, desc="runs", unit="run", disable=not opts.progress)


def _execute_local(todo: list[RunSpec], opts: SweepOptions) -> None:
    with _bar(len(todo), opts) as bar:
        if opts.workers == 1:
            for spec in todo:
                execute(spec)
                bar.update()
            return
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=opts.workers, mp_context=ctx) as pool:
            futures = [pool.submit(execute, spec) for spec in todo]
            try:
                for future in as_completed(futures):
                    future.result()
                    bar.update()
            except BaseException:
                for f in futures:
                    f.cancel()
                raise


def _ray() -> Any:
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise ValueError(
            "--backend ray needs the 'ray' extra (pip install 'frl-swarm[ray]')"
        ) from None


def _execute_ray(todo: list[RunSpec], opts: SweepOptions) -> None:
    """Run on a Ray cluster; the output folder must be on storage every node shares."""
    ray = _ray()
    ray.init(address=opts.address, ignore_reinit_error=True)
    remote = ray.remote(num_cpus=1)(execute)
    pending = [remote.remote(spec) for spec in todo]
    with _bar(len(todo), opts) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ray.get(done)
            bar.update(len(done))


def execute(spec: RunSpec) -> dict[str, Any]:
    """Train one run (and evaluate it, for the baselines); write run.json last.

    Runs in a worker process: everything it needs is in ``spec``. A run that raises writes
    ``failed.json`` (its error) instead, so that one bad run does not stop the sweep; it is
    tried again when the sweep is restarted.
    """
    folder = spec.path
    record = read_record(folder)
    if record is not None and record.get("key") == spec.key:
        return record
    (folder / "run.json").unlink(missing_ok=True)
    (folder / "failed.json").unlink(missing_ok=True)
    try:
        return _execute(spec)
    except Exception as exc:
        folder.mkdir(parents=True, exist_ok=True)
        csv_path = folder / "episodes.csv"
        done = max(0, len(csv_path.read_text().splitlines()) - 1) if csv_path.is_file() else 0
        failure = {
            "key": spec.key,
            "setting": spec.setting.label,
            "seed": spec.seed,
            "error": f"{type(exc).__name__}: {exc}",
            "episode_rows_written": done,
            "traceback": traceback.format_exc(limit=-4),
        }
        _write_json(folder / "failed.json", failure)
        return failure


def read_failure(spec: RunSpec) -> dict[str, Any] | None:
    """The error of this run's last attempt, if it failed."""
    try:
        failure: dict[str, Any] = json.loads((spec.path / "failed.json").read_text())
    except (OSError, ValueError):
        return None
    return failure if failure.get("key") == spec.key else None


def _execute(spec: RunSpec) -> dict[str, Any]:
    folder = spec.path
    torch.set_num_threads(1)
    mission = load_mission(spec.mission, dict(spec.overrides))
    setting = spec.setting
    result = train(
        mission,
        mode=setting.mode,
        n_agents=setting.n_agents,
        episodes=spec.episodes,
        seed=spec.seed,
        out_dir=folder,
        progress=False,
    )
    cols = read_episodes(result.csv_path)
    curves = run_curves(cols)
    record = {
        "key": spec.key,
        "experiment": spec.experiment,
        "setting": setting.label,
        "seed": spec.seed,
        "mode": setting.mode,
        "n_agents": setting.n_agents,
        "episodes": spec.episodes,
        "mission": spec.mission,
        "overrides": dict(spec.overrides),
        "wall_time_s": round(result.wall_time_s, 2),
        "env_steps": result.env_steps,
        "final_score_avg100": result.final_score_avg100,
        "success_last100": float(curves["success"][-WINDOW:].mean()),
        "bytes_sent_per_uav": float(curves["bytes_sent"].sum()),
    }
    if setting.evaluate:
        t0 = time.perf_counter()
        record["evaluation"] = _evaluate_run(spec, result.policy.obs_dim, result.global_weights)
        record["eval_wall_time_s"] = round(time.perf_counter() - t0, 2)
    _write_json(folder / "run.json", record)
    return record


def reevaluate(spec: RunSpec) -> dict[str, Any]:
    """Evaluate a complete run again from its saved model; its record is rewritten."""
    record = read_record(spec.path)
    if record is None or record.get("key") != spec.key:
        raise ValueError(f"{spec.folder}: not a complete run, nothing to re-evaluate")
    torch.set_num_threads(1)
    weights, meta = load_checkpoint(spec.path / "model.safetensors")
    t0 = time.perf_counter()
    record["evaluation"] = _evaluate_run(spec, int(meta["obs_dim"]), weights)
    record["eval_wall_time_s"] = round(time.perf_counter() - t0, 2)
    record["reevaluated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    _write_json(spec.path / "run.json", record)
    return record


def _evaluate_run(
    spec: RunSpec, obs_dim: int, weights: dict[str, np.ndarray]
) -> list[dict[str, Any]]:
    """The trained model and the baselines on unseen maps at every evaluation noise level."""
    rows: list[dict[str, Any]] = []
    for noise in EVAL_NOISES:
        eval_mission = load_mission(
            spec.mission, {**dict(spec.overrides), "sensors.noise_variance": noise}
        )
        policy = make_policy(eval_mission, 1, obs_dim, seed=0)
        policy.set_weights(0, weights)
        for label, decide in zip(
            EVAL_POLICIES,
            (model_policy(policy), gradient_policy(), random_policy(spec.seed)),
            strict=True,
        ):
            res = evaluate(
                eval_mission,
                decide,
                episodes=spec.eval_episodes,
                seed=spec.seed,
                n_agents=spec.setting.n_agents,
            )
            steps = res.steps_to_source[res.success]
            rows.append(
                {
                    "policy": label,
                    "noise": noise,
                    "success_rate": res.summary["success_rate"],
                    "collision_rate": res.summary["collision_rate"],
                    "steps_to_source": [int(s) for s in steps if s >= 0],
                }
            )
    return rows


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _reuse(spec: RunSpec, out: Path) -> bool:
    """Copy a complete run with the same key from another experiment's folder, if any."""
    for other in out.glob("*/runs/*/run.json"):
        source = other.parent
        if source == spec.path:
            continue
        record = read_record(source)
        if record is None or record.get("key") != spec.key or "reused_from" in record:
            continue
        tmp = spec.path.with_name(f".{spec.path.name}.copy")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(source, tmp)
        record = {
            **record,
            "experiment": spec.experiment,
            "setting": spec.setting.label,
            "reused_from": str(source),
        }
        _write_json(tmp / "run.json", record)
        shutil.rmtree(spec.path, ignore_errors=True)
        os.replace(tmp, spec.path)
        return True
    return False


# ----------------------------------------------------------------------------- outputs


def run_curves(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-episode swarm means of one run's episodes.csv columns (rows: episode x agent)."""
    n = int(cols["agent"].max()) + 1
    episodes = cols["episode"].size // n

    def per_ep(key: str) -> np.ndarray:
        return np.asarray(cols[key][: episodes * n].reshape(episodes, n).mean(axis=1))

    return {
        "episode": cols["episode"][::n][:episodes],
        "score": per_ep("score"),
        "score_avg100": per_ep("score_avg100"),
        "success": per_ep("success"),
        "bytes_sent": per_ep("bytes_sent"),
    }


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


def write_outputs(name: str, specs: Sequence[RunSpec], opts: SweepOptions) -> Path:
    """episodes.csv, summary.csv, summary.md and NAME.png of one experiment."""
    folder = opts.out / name
    folder.mkdir(parents=True, exist_ok=True)
    threshold = threshold_for(opts, specs)
    failed = [s for s in specs if not _complete(s)]
    specs = [s for s in specs if _complete(s)]
    labels = list(dict.fromkeys(s.setting.label for s in specs))
    if not specs:
        raise RuntimeError(f"{name}: every run failed, e.g. {failed[0].folder}")
    curves: dict[str, list[dict[str, np.ndarray]]] = {label: [] for label in labels}
    records: dict[str, list[dict[str, Any]]] = {label: [] for label in labels}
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

    rows = [_summary_row(label, curves[label], records[label], threshold) for label in labels]
    _write_csv(folder / "summary.csv", rows)
    md = [
        f"# {TITLES[name]}",
        "",
        f"Base mission {specs[0].mission if name != 'baselines' else opts.mission}, "
        f"safety rules {'on' if opts.safety else 'off'}, {specs[0].episodes} episodes per run, "
        f"score threshold {threshold:g} (average score over the last {WINDOW} episodes).",
        "",
        *_markdown(rows),
    ]
    if failed:
        md += ["", "Runs that failed (left out above; tried again when the sweep restarts):", ""]
        md += [f"- {s.setting.label} seed {s.seed}: {_failure_text(s.folder)}" for s in failed]
    if name == "baselines":
        eval_rows = _evaluation_rows(records)
        _write_csv(
            folder / "evaluation.csv",
            [{k: v for k, v in r.items() if k != "steps"} for r in eval_rows],
        )
        md += ["", f"Unseen maps ({specs[0].eval_episodes} episodes per seed and noise level):", ""]
        md += _markdown([{k: v for k, v in r.items() if k != "steps"} for r in eval_rows])
        plot_baselines(eval_rows, folder / f"{name}.png", TITLES[name])
    elif name == "fig6":
        first = specs[0]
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
                for label in labels
            ],
            threshold,
            folder / f"{name}.png",
            TITLES[name],
        )
    else:
        plot_sweep(
            [
                (
                    label,
                    _stack(curves[label], "score_avg100"),
                    np.stack([rolling_mean(c["success"]) for c in curves[label]]),
                )
                for label in labels
            ],
            folder / f"{name}.png",
            TITLES[name],
            threshold,
        )
    if name == "byzantine":
        md += ["", *_byzantine_table(rows)]
        # One figure per strategy: its honest run against each attack.
        for strategy in BYZANTINE_STRATEGIES:
            mine = [label for label in labels if label.startswith(f"{strategy}-")]
            if mine:
                plot_sweep(
                    [
                        (
                            label,
                            _stack(curves[label], "score_avg100"),
                            np.stack([rolling_mean(c["success"]) for c in curves[label]]),
                        )
                        for label in mine
                    ],
                    folder / f"{name}-{strategy}.png",
                    f"{TITLES[name]}: {strategy}",
                    threshold,
                )
    (folder / "summary.md").write_text("\n".join(md) + "\n")
    return folder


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


def _evaluation_rows(records: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for label, recs in records.items():
        for noise in EVAL_NOISES:
            for policy in EVAL_POLICIES:
                found = [
                    e
                    for r in recs
                    for e in r["evaluation"]
                    if e["policy"] == policy and math.isclose(e["noise"], noise)
                ]
                steps = [s for e in found for s in e["steps_to_source"]]
                succ_m, succ_se = _mean_se(e["success_rate"] for e in found)
                coll_m, _ = _mean_se(e["collision_rate"] for e in found)
                rows.append(
                    {
                        "plume": label,
                        "noise": noise,
                        "policy": policy,
                        "seeds": len(found),
                        "success_rate": round(succ_m, 3),
                        "success_se": round(succ_se, 3),
                        "collision_rate": round(coll_m, 3),
                        "median_steps": float(np.median(steps)) if steps else float("nan"),
                        "steps_q25": float(np.quantile(steps, 0.25)) if steps else float("nan"),
                        "steps_q75": float(np.quantile(steps, 0.75)) if steps else float("nan"),
                        "steps": steps,
                    }
                )
    return rows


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
