"""Running a sweep's runs: each in its own folder, resumable, in worker processes or on Ray.

A run writes ``run.json`` last, atomically (a folder whose ``run.json`` key matches is
complete and is not redone), or ``failed.json`` when it raises; a run whose key matches a
complete run of another experiment is copied instead of trained. Also the per-episode
swarm curves of one run's ``episodes.csv`` (:func:`run_curves`), which its record and the
summaries are computed from.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing
import os
import shutil
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from companion.core.weights import load_checkpoint
from companion.offline.evaluate import (
    evaluate,
    gradient_policy,
    model_policy,
    random_policy,
    search_policy,
)
from companion.offline.experiment_settings import (
    EVAL_NOISES,
    WINDOW,
    RunSpec,
    SweepOptions,
    eval_policies,
)
from companion.offline.plots import read_episodes
from companion.offline.train import make_policy, train
from missions import load_mission


def default_workers() -> int:
    """Worker processes when ``--workers`` is not given: two, or one on a one-CPU machine."""
    return max(1, min(2, os.cpu_count() or 1))


def failure_text(folder: str) -> str:
    """The error a run folder's ``failed.json`` records, or ``no record``."""
    try:
        return str(json.loads((Path(folder) / "failed.json").read_text())["error"])
    except (OSError, ValueError, KeyError):
        return "no record"


def read_record(folder: Path) -> dict[str, Any] | None:
    """The run's completion record, or None when the run is not complete."""
    try:
        record: dict[str, Any] = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return None
    return record


def is_complete(spec: RunSpec) -> bool:
    """Whether the run's folder holds a ``run.json`` with the run's key."""
    record = read_record(spec.path)
    return record is not None and record.get("key") == spec.key


def execute_all(specs: Sequence[RunSpec], opts: SweepOptions) -> None:
    """Run every incomplete run once, reusing any complete run with the same key."""
    todo: dict[str, RunSpec] = {}
    for spec in specs:
        if not is_complete(spec) and spec.key not in todo and not _reuse(spec, opts.out):
            todo[spec.key] = spec
    if todo:
        # Longest first, so that no worker is left with a long run at the end.
        ordered = sorted(todo.values(), key=_cost, reverse=True)
        if opts.backend == "ray":
            _execute_ray(ordered, opts)
        else:
            _execute_local(ordered, opts)
    for spec in specs:
        if not is_complete(spec) and not _reuse(spec, opts.out) and read_failure(spec) is None:
            raise RuntimeError(f"{spec.folder}: run did not complete")


_POLICY_COST = {"infotaxis": 3.0, "infotaxis-shared": 3.0}
"""An infotaxis flight's cost over a learned or rule policy's (its belief and planning)."""


def _cost(spec: RunSpec) -> float:
    """Rough relative cost of a run: its flights (training, the warm start's demonstrations,
    validations and the evaluation), each by its steps, its UAVs and what it plans with.

    Only the order of runs uses it (the longest first, so that no worker is left alone
    with one at the end): on the search experiment the intermittent plume's run is the
    longest, and it came last."""
    mission = load_mission(spec.mission, dict(spec.overrides))
    learning = mission.learning
    planning = 3.0 if learning.state in ("belief", "guided") else 1.0
    flights = spec.episodes * planning
    if learning.warm_start == "infotaxis":
        flights += learning.warm_start_episodes * _POLICY_COST["infotaxis"]
    elif learning.warm_start == "gradient":
        flights += learning.warm_start_episodes
    validations = spec.episodes // learning.validation_period + 2
    flights += learning.validation_maps * validations * planning
    evaluated = {"FRL model": planning}
    for policy in eval_policies(spec.experiment, spec.setting):
        weight = evaluated.get(policy, _POLICY_COST.get(policy, 1.0))
        flights += len(EVAL_NOISES) * spec.eval_episodes * weight
    return float(flights * mission.episode.max_steps * (spec.setting.n_agents + 2))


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


def import_ray() -> Any:
    """The ``ray`` module, or a one-line error naming the extra that installs it."""
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise ValueError(
            "--backend ray needs the 'ray' extra (pip install 'frl-swarm[ray]')"
        ) from None


def _execute_ray(todo: list[RunSpec], opts: SweepOptions) -> None:
    """Run on a Ray cluster; the output folder must be on storage every node shares."""
    ray = import_ray()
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
        deciders = {
            "FRL model": lambda: model_policy(policy),  # noqa: B023 (called in this iteration)
            "gradient": gradient_policy,
            "random": lambda: random_policy(spec.seed),
            "cast-surge": lambda: search_policy("cast-surge", spec.seed),
            "infotaxis": lambda: search_policy("infotaxis", spec.seed),
            "infotaxis-shared": lambda: search_policy("infotaxis", spec.seed, shared=True),
        }
        for label in eval_policies(spec.experiment, spec.setting):
            decide = deciders[label]()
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
                    "never_detected_rate": res.summary.get("never_detected_rate"),
                    "steps_to_source": [int(s) for s in steps if s >= 0],
                    "uavs": int(res.success.size),
                    "max_steps": eval_mission.episode.max_steps,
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
