"""What each of the paper's Section 5 experiments sweeps, and the runs a sweep is made of.

The experiment names (``EXPERIMENTS``, and the extras beyond the paper), their default
budgets and titles, each experiment's :class:`Setting` list, the options ``companion
experiment`` was given (:class:`SweepOptions`), and :func:`plan`: every run of one
experiment as a :class:`RunSpec` with the key that decides whether it is already done.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion.offline.train import Mode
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
EXTRAS = ("byzantine", "search")
"""Experiments beyond the paper's Section 5 (not part of ``all``)."""
NAMES = (*EXPERIMENTS, *EXTRAS, "all")

BYZANTINE_STRATEGIES = ("fedavg", "median", "trimmed_mean", "krum", "multi_krum", "clipped_mean")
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
    "search": 1000,
}
"""Episodes per run when ``--episodes`` is not given (the paper trains for 3000); the
``search`` experiment takes each plume mission's ``learning.episodes`` instead (300 for
the intermittent plume's recipe, 1000 for the others)."""

DEFAULT_SEEDS = {name: (1 if name == "fig6" else 3) for name in (*EXPERIMENTS, *EXTRAS)}

EVAL_NOISES = (0.0, 0.1, 0.4)
"""Sensor noise variances the baselines are evaluated at (0.1 is the paper mission's)."""
EVAL_POLICIES = ("FRL model", "gradient", "random")
SEARCH_POLICIES = (
    "FRL model",
    "gradient",
    "cast-surge",
    "infotaxis",
    "infotaxis-shared",
    "random",
)
"""The ``search`` experiment's policies: the learned one and every baseline (infotaxis with
each UAV's own belief, and with one belief for the swarm: ``--shared-belief``)."""
SEARCH_MISSIONS = {"wind": "wind_plume", "intermittent": "intermittent_plume"}
SEARCH_STATE = (
    ("learning.state", "search"),
    ("learning.reward", "progress"),
    ("learning.train_arrival", "onboard"),
    ("learning.warm_start", "gradient"),
    ("learning.validation_maps", 20),
    ("learning.validation_period", 100),
)
"""The search state (the wind mission's default until 2026-12-22; both plume missions now
default to the guided state), applied to the isotropic one, with a warm start on gradient
following and the best of 11 validations (docs/results.md: without them the learned
policy took a step more than gradient following)."""


def eval_policies(experiment: str, setting: Setting | None = None) -> tuple[str, ...]:
    """The policies an experiment's unseen-map evaluation flies (for ``setting``: only the
    learned one where the setting leaves the baselines to another on the same maps)."""
    policies = SEARCH_POLICIES if experiment == "search" else EVAL_POLICIES
    if setting is not None and not setting.baselines:
        return policies[:1]
    return policies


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
    "search": "Unseen maps per plume: learned policies vs gradient, cast-and-surge, infotaxis",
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
    baselines: bool = True
    """With ``evaluate``: the baselines too. Off where another setting of the sweep flies
    them on the same maps (the same mission and seeds: they do not depend on training)."""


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
    if name == "search":
        return [
            Setting("isotropic", evaluate=True),
            Setting("isotropic-search", SEARCH_STATE, evaluate=True, baselines=False),
            *(Setting(k, mission=m, evaluate=True) for k, m in SEARCH_MISSIONS.items()),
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
    only: tuple[str, ...] = ()
    """Only the settings of these labels (``--settings``); empty: every setting."""


def plan(name: str, opts: SweepOptions) -> list[RunSpec]:
    """Every run of one experiment, validated (a bad override fails here, before any work)."""
    episodes = opts.episodes if opts.episodes is not None else DEFAULT_EPISODES[name]
    n_seeds = opts.seeds if opts.seeds is not None else DEFAULT_SEEDS[name]
    base = {**({} if opts.safety else NO_SAFETY), **opts.overrides}
    runs: list[RunSpec] = []
    for setting in settings(name):
        if opts.only and setting.label not in opts.only:
            continue
        overrides = {**base, **dict(setting.overrides)}
        mission_name = setting.mission or opts.mission
        mission = load_mission(mission_name, overrides)
        run_episodes = episodes
        if opts.episodes is None and name == "search":
            # Each plume's mission says how long its recipe trains (learning.episodes).
            run_episodes = mission.learning.episodes
        for seed in range(n_seeds):
            eval_episodes = opts.eval_episodes if setting.evaluate else 0
            key = _key(mission, setting, run_episodes, seed, eval_episodes, name)
            folder = opts.out / name / "runs" / f"{setting.label}-s{seed}"
            runs.append(
                RunSpec(
                    experiment=name,
                    setting=setting,
                    seed=seed,
                    episodes=run_episodes,
                    mission=mission_name,
                    overrides=tuple(overrides.items()),
                    folder=str(folder),
                    key=key,
                    eval_episodes=eval_episodes,
                )
            )
    return runs


def _key(
    mission: Mission,
    setting: Setting,
    episodes: int,
    seed: int,
    eval_episodes: int,
    experiment: str = "",
) -> str:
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
    if experiment == "search" and setting.evaluate:
        # Its evaluation flies more policies than the baselines': not the same run.
        what["policies"] = list(eval_policies(experiment, setting))
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
