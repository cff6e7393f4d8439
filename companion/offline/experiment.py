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

This module runs the named experiments end to end; what each one sweeps is in
:mod:`~companion.offline.experiment_settings`, running the runs in
:mod:`~companion.offline.experiment_runs`, the tables and figures in
:mod:`~companion.offline.experiment_outputs`. Their public names are importable from here too.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from companion.offline.experiment_outputs import rolling_mean, threshold_for, write_outputs
from companion.offline.experiment_runs import (
    default_workers,
    execute,
    execute_all,
    failure_text,
    import_ray,
    is_complete,
    read_failure,
    read_record,
    reevaluate,
    run_curves,
)
from companion.offline.experiment_settings import (
    BYZANTINE_ATTACKS,
    BYZANTINE_STRATEGIES,
    BYZANTINE_UAVS,
    DEFAULT_EPISODES,
    DEFAULT_SEEDS,
    EVAL_NOISES,
    EVAL_POLICIES,
    EXPERIMENTS,
    EXTRAS,
    NAMES,
    SEARCH_POLICIES,
    THRESHOLD_FRACTION,
    TITLES,
    WIND_MISSION,
    WINDOW,
    Backend,
    RunSpec,
    Setting,
    SweepOptions,
    plan,
    settings,
)

__all__ = [
    "BYZANTINE_ATTACKS",
    "BYZANTINE_STRATEGIES",
    "BYZANTINE_UAVS",
    "DEFAULT_EPISODES",
    "DEFAULT_SEEDS",
    "EVAL_NOISES",
    "EVAL_POLICIES",
    "EXPERIMENTS",
    "EXTRAS",
    "NAMES",
    "SEARCH_POLICIES",
    "THRESHOLD_FRACTION",
    "TITLES",
    "WINDOW",
    "WIND_MISSION",
    "Backend",
    "RunSpec",
    "Setting",
    "SweepOptions",
    "SweepResult",
    "default_workers",
    "execute",
    "execute_all",
    "plan",
    "read_failure",
    "read_record",
    "reevaluate",
    "rolling_mean",
    "run_curves",
    "run_experiments",
    "settings",
    "threshold_for",
    "write_outputs",
]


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
    labels = {s.label for n in chosen for s in settings(n)}
    unknown = [label for label in opts.only if label not in labels]
    if unknown:
        raise ValueError(
            f"--settings: no setting {unknown[0]!r} in {', '.join(chosen)} "
            f"(its settings: {', '.join(sorted(labels))})"
        )
    if opts.backend == "ray":
        import_ray()  # fail before any work when the extra is missing
        if not opts.address:
            raise ValueError("--backend ray needs --address (a running Ray cluster, or 'auto')")
    specs = {name: plan(name, opts) for name in chosen}
    chosen = [name for name in chosen if specs[name]]  # --settings may leave one none
    all_specs = [s for name in chosen for s in specs[name]]
    n_new = len({s.key for s in all_specs if not is_complete(s)})
    log(
        f"experiments {', '.join(chosen)}: {len(all_specs)} runs, at most {n_new} to train, "
        f"{opts.workers} worker(s), backend {opts.backend}, safety rules "
        f"{'on' if opts.safety else 'off'}, base mission {opts.mission}"
    )
    t0 = time.perf_counter()
    done_before = {s.key for s in all_specs if is_complete(s)}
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
    failed = sorted({s.folder for s in all_specs if not is_complete(s)})
    for folder_name in failed:
        log(f"failed: {folder_name}: {failure_text(folder_name)}")
    return SweepResult(outputs, failed)


@dataclass(frozen=True)
class SweepResult:
    outputs: list[Path]
    """One output folder per experiment."""
    failed: list[str]
    """Run folders whose run raised (their failed.json says why); left out of the outputs."""
