"""``companion experiment``: every experiment end to end at a tiny budget, resumable, the same
results with any number of workers, and one-line errors. No test asserts a learning result."""

import csv
import json
import sys

import pytest

from companion.cli import main
from companion.offline.experiment import EVAL_NOISES, EVAL_POLICIES, EXPERIMENTS, settings
from companion.offline.train import CSV_FIELDS

TINY = [
    "--mission",
    "quick",
    "--episodes",
    "3",
    "--seeds",
    "1",
    "--eval-episodes",
    "1",
    "--no-progress",
    "--set",
    "learning.actor_hidden=[32]",
    "--set",
    "learning.critic_hidden=[32]",
    # The wind plume's recipe: 2 infotaxis demonstrations, not 120, no validations, and
    # quick's 40 steps an episode, not 120.
    "--set",
    "learning.warm_start_episodes=2",
    "--set",
    "learning.validation_maps=0",
    "--set",
    "episode.max_steps=40",
]


def rows(path):
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    assert main(["experiment", "all", "--out", str(out), "--workers", "2", *TINY]) == 0
    return out


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_writes_its_outputs(sweep, name):
    folder = sweep / name
    labels = [s.label for s in settings(name)]
    episodes = rows(folder / "episodes.csv")
    assert list(episodes[0]) == ["setting", "seed", *CSV_FIELDS]
    assert {r["setting"] for r in episodes} == set(labels)
    assert {r["seed"] for r in episodes} == {"0"}
    summary = rows(folder / "summary.csv")
    assert [r["setting"] for r in summary] == labels
    for key in (
        "seeds",
        "final_score_avg100",
        "final_score_se",
        "success_last100",
        "episodes_to_threshold",
        "score_avg100_at_100",
        "score_std_last100",
        "train_wall_s",
        "bytes_sent_per_uav",
    ):
        assert key in summary[0]
    assert all(r["seeds"] == "1" and r["episodes"] == "3" for r in summary)
    assert "| setting |" in (folder / "summary.md").read_text()
    png = folder / f"{name}.png"
    assert png.is_file() and png.stat().st_size > 1000
    for label in labels:
        assert (folder / "runs" / f"{label}-s0" / "run.json").is_file()


def test_baselines_evaluate_every_policy_at_every_noise(sweep):
    evaluation = rows(sweep / "baselines" / "evaluation.csv")
    assert len(evaluation) == 2 * len(EVAL_NOISES) * len(EVAL_POLICIES)
    assert {r["policy"] for r in evaluation} == set(EVAL_POLICIES)
    assert {r["plume"] for r in evaluation} == {"isotropic", "wind"}


def test_bytes_are_counted_per_mode(sweep):
    summary = {r["setting"]: r for r in rows(sweep / "comm" / "summary.csv")}
    assert int(summary["frl"]["bytes_sent_per_uav"]) > 0
    assert int(summary["central"]["bytes_sent_per_uav"]) > 0
    indep = {r["setting"]: r for r in rows(sweep / "fig7" / "summary.csv")}["independent"]
    assert int(indep["bytes_sent_per_uav"]) == 0


def test_a_restarted_sweep_redoes_no_run(sweep, capsys):
    markers = sorted((sweep / "fig7" / "runs").glob("*/run.json"))
    before = [m.stat().st_mtime_ns for m in markers]
    # A new threshold only re-summarizes: -1000 is reached in the first episode.
    args = ["experiment", "fig7", "--out", str(sweep), "--workers", "1", *TINY]
    assert main([*args, "--threshold", "-1000"]) == 0
    assert "at most 0 to train" in capsys.readouterr().out
    assert [m.stat().st_mtime_ns for m in markers] == before
    summary = rows(sweep / "fig7" / "summary.csv")
    assert all(r["reached_threshold"] == "1/1" for r in summary)
    assert all(float(r["episodes_to_threshold"]) == 1.0 for r in summary)


def test_same_results_with_one_worker(sweep, tmp_path):
    # Runs shared between experiments are trained once: fig7's frl is fig5's n3, copied.
    assert "reused_from" in (sweep / "fig7" / "runs" / "frl-s0" / "run.json").read_text()
    args = ["experiment", "fig7", "--out", str(tmp_path), "--workers", "1", *TINY]
    assert main(args) == 0
    alone = (tmp_path / "fig7" / "episodes.csv").read_text()
    assert alone == (sweep / "fig7" / "episodes.csv").read_text()


def test_a_changed_budget_redoes_the_run(tmp_path, capsys):
    args = ["experiment", "fig6", "--out", str(tmp_path), "--workers", "1", *TINY]
    assert main(args) == 0
    assert main([*args, "--episodes", "2"]) == 0
    assert "at most 1 to train" in capsys.readouterr().out
    assert {r["episodes"] for r in rows(tmp_path / "fig6" / "summary.csv")} == {"2"}


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["nope"], "unknown experiment 'nope'"),
        (["fig5", "--seeds", "0"], "--seeds must be at least 1"),
        (["fig5", "--episodes", "0"], "--episodes must be at least 1"),
        (["fig5", "--workers", "0"], "--workers must be at least 1"),
        (["fig5", "--set", "sensors.noise_variance=-1"], "sensors.noise_variance"),
        (["search", "--settings", "wind,nope"], "--settings: no setting 'nope' in search"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    assert main(["experiment", *extra, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("companion: error: ")
    assert message in err
    assert not (tmp_path / "fig5").exists()


def test_ray_backend_without_the_extra_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed, even where it is
    args = ["experiment", "fig5", "--out", str(tmp_path), "--backend", "ray", "--address", "auto"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err == (
        "companion: error: --backend ray needs the 'ray' extra (pip install 'frl-swarm[ray]')\n"
    )


def test_several_names_in_one_call(tmp_path):
    args = ["experiment", "fig6", "comm", "--out", str(tmp_path), "--workers", "1", *TINY]
    assert main(args) == 0
    assert (tmp_path / "fig6" / "fig6.png").is_file() and (tmp_path / "comm" / "comm.png").is_file()


def test_a_failing_run_does_not_stop_the_sweep(tmp_path, monkeypatch, capsys):
    import companion.offline.experiment_runs as runs

    real_train = runs.train

    def flaky(mission, *, mode, **kw):
        if mode == "central":
            raise RuntimeError("probability tensor contains nan")
        return real_train(mission, mode=mode, **kw)

    monkeypatch.setattr(runs, "train", flaky)
    args = ["experiment", "fig7", "--out", str(tmp_path), "--workers", "1", *TINY]
    assert main(args) == 1
    assert "failed:" in capsys.readouterr().out
    folder = tmp_path / "fig7"
    assert "nan" in (folder / "runs" / "central-s0" / "failed.json").read_text()
    assert [r["setting"] for r in rows(folder / "summary.csv")] == ["frl", "independent"]
    assert "central seed 0: RuntimeError" in (folder / "summary.md").read_text()
    monkeypatch.setattr(runs, "train", real_train)
    assert main(args) == 0  # tried again on restart
    assert [r["setting"] for r in rows(folder / "summary.csv")] == ["frl", "central", "independent"]


def test_reevaluate_flies_the_evaluation_again_from_the_saved_models(sweep, capsys):
    # Prepare: spoil one run's recorded evaluation, as a stale rule would have left it.
    import json

    record_path = sweep / "baselines" / "runs" / "isotropic-s0" / "run.json"
    record = json.loads(record_path.read_text())
    true_rates = [e["success_rate"] for e in record["evaluation"]]
    for e in record["evaluation"]:
        e["success_rate"] = 0.123
    record_path.write_text(json.dumps(record))
    model = record_path.parent / "model.safetensors"
    model_mtime = model.stat().st_mtime_ns

    # Execute: the same sweep again with --reevaluate.
    args = ["experiment", "baselines", "--out", str(sweep), "--workers", "1", *TINY]
    assert main([*args, "--reevaluate"]) == 0

    # Assert: the evaluation is flown again (the same seeds give the same rates), the
    # model is not retrained, and the outputs are rewritten from the new records.
    again = json.loads(record_path.read_text())
    assert [e["success_rate"] for e in again["evaluation"]] == true_rates
    assert "reevaluated" in again and model.stat().st_mtime_ns == model_mtime
    assert "re-evaluated 2 run(s)" in capsys.readouterr().out
    assert "0.123" not in (sweep / "baselines" / "evaluation.csv").read_text()


def test_byzantine_crosses_every_strategy_with_no_one_two_attackers():
    from companion.offline.experiment import BYZANTINE_ATTACKS, BYZANTINE_STRATEGIES, NAMES

    specs = settings("byzantine")

    assert "byzantine" in NAMES and "byzantine" not in EXPERIMENTS  # not part of "all"
    assert len(specs) == len(BYZANTINE_STRATEGIES) * (1 + 2 * len(BYZANTINE_ATTACKS))
    assert all(s.n_agents == 5 and s.mode == "frl" for s in specs)
    for strategy in BYZANTINE_STRATEGIES:
        mine = {s.label: dict(s.overrides) for s in specs if s.label.startswith(f"{strategy}-")}
        trim = {"federation.trim_ratio": 0.2} if strategy == "trimmed_mean" else {}
        assert mine[f"{strategy}-none"] == {"federation.strategy": strategy, **trim}
        assert mine[f"{strategy}-scaled-a2"] == {
            "federation.strategy": strategy,
            **trim,
            "federation.byzantine.attackers": 2,
            "federation.byzantine.attack": "scaled",
        }


def test_byzantine_runs_end_to_end(tmp_path):
    from companion.offline.experiment import SweepOptions, execute_all, plan, write_outputs

    opts = SweepOptions(
        out=tmp_path, seeds=1, episodes=2, mission="quick", progress=False,
        overrides={"learning.actor_hidden": [32], "learning.critic_hidden": [32]},
    )  # fmt: skip
    chosen = {"fedavg-none", "krum-sign_flip-a1", "median-stale-a2", "clipped_mean-scaled-a1"}
    specs = [s for s in plan("byzantine", opts) if s.setting.label in chosen]

    execute_all(specs, opts)
    folder = write_outputs("byzantine", specs, opts)

    summary = rows(folder / "summary.csv")
    assert {r["setting"] for r in summary} == chosen
    assert all(r["success_last100"] != "" for r in summary)
    assert len({s.key for s in specs}) == 4  # the attack is part of what decides a run
    table = (folder / "summary.md").read_text()
    assert "| strategy | no attacker | sign_flip, 1 of 5 |" in table
    assert "| krum |" in table and "| multi_krum |" in table
    for strategy in ("fedavg", "krum", "median", "clipped_mean"):
        assert (folder / f"byzantine-{strategy}.png").stat().st_size > 1000


def test_the_search_experiment_flies_every_baseline_on_every_plume(tmp_path, capsys):
    from companion.offline.experiment import SEARCH_POLICIES

    args = ["experiment", "search", "--out", str(tmp_path), "--workers", "1", *TINY]
    # The intermittent plume's warm start flies 2 infotaxis episodes, not its 60,
    sets = ["--set", "episode.max_steps=8", "--set", "learning.warm_start_episodes=2"]
    sets += ["--set", "learning.validation_maps=1"]  # and validates on 1 map, not 20
    assert main([*args, *sets]) == 0

    evaluation = rows(tmp_path / "search" / "evaluation.csv")
    plumes = {"isotropic", "wind", "intermittent"}
    assert {r["plume"] for r in evaluation} == {*plumes, "isotropic-search"}
    assert {r["policy"] for r in evaluation} == set(SEARCH_POLICIES)
    assert "infotaxis-shared" in SEARCH_POLICIES
    # isotropic-search flies the isotropic maps again with its own model only: the
    # baselines do not depend on training, and "isotropic" flies them there.
    learned = [r for r in evaluation if r["plume"] == "isotropic-search"]
    assert {r["policy"] for r in learned} == {"FRL model"}
    assert len(learned) == len(EVAL_NOISES)
    assert len(evaluation) == (len(plumes) * len(SEARCH_POLICIES) + 1) * len(EVAL_NOISES)
    shares = [float(r["never_detected"]) for r in evaluation]
    assert all(0.0 <= v <= 1.0 for v in shares)
    for r in evaluation:  # failures count at the limit (episode.max_steps=8 here)
        whole = float(r["median_steps_all"])
        if float(r["success_rate"]) == 0.0:
            assert whole == 8.0
        else:
            assert float(r["median_steps"]) <= whole <= 8.0
    for png in (tmp_path / "search" / "search.png", tmp_path / "search" / "search_episodes.png"):
        assert png.is_file() and png.stat().st_size > 1000

    # Records written before evaluations kept "uavs" and "max_steps" give the same table:
    # the run's plan and mission say them.
    for record_path in (tmp_path / "search" / "runs").glob("*/run.json"):
        record = json.loads(record_path.read_text())
        for entry in record.get("evaluation", []):
            del entry["uavs"], entry["max_steps"]
        record_path.write_text(json.dumps(record))
    assert main([*args, *sets]) == 0
    assert rows(tmp_path / "search" / "evaluation.csv") == evaluation

    # --settings wind: its finished run is reused, and the outputs hold the wind plume only.
    capsys.readouterr()
    assert main([*args, *sets, "--settings", "wind"]) == 0
    assert "1 runs, at most 0 to train" in capsys.readouterr().out
    wind = [r for r in evaluation if r["plume"] == "wind"]
    assert rows(tmp_path / "search" / "evaluation.csv") == wind


def test_the_search_experiment_trains_each_plume_for_its_missions_episodes(tmp_path):
    from companion.offline.experiment import SweepOptions, plan

    by_plume = {s.setting.label: s.episodes for s in plan("search", SweepOptions(out=tmp_path))}
    # The guided recipe (intermittent and wind) trains 300 episodes (learning.episodes), the
    # isotropic ones 1000.
    assert by_plume["intermittent"] == by_plume["wind"] == 300
    assert by_plume["isotropic"] == by_plume["isotropic-search"] == 1000
    asked = plan("search", SweepOptions(out=tmp_path, episodes=7))
    assert {s.episodes for s in asked} == {7}


def test_settings_picks_runs_that_are_the_full_experiments_own(tmp_path):
    from companion.offline.experiment import SweepOptions, plan

    full = plan("search", SweepOptions(out=tmp_path))
    some = plan("search", SweepOptions(out=tmp_path, only=("wind", "intermittent")))
    assert {s.setting.label for s in some} == {"wind", "intermittent"}
    assert len(some) == 6  # 3 seeds each
    # The same keys and folders: runs finished by either are the other's.
    picked = {(s.key, s.folder) for s in full if s.setting.label in ("wind", "intermittent")}
    assert {(s.key, s.folder) for s in some} == picked


def test_the_search_experiment_starts_its_longest_run_first(tmp_path):
    # The intermittent plume's run (120 infotaxis demonstrations, 8 validations, the guided
    # state's planning, infotaxis twice in the evaluation) is the longest: started last,
    # it left one worker alone with it at the end.
    from companion.offline.experiment import SweepOptions, plan
    from companion.offline.experiment_runs import _cost

    order = sorted(plan("search", SweepOptions(out=tmp_path, seeds=1)), key=_cost, reverse=True)
    assert order[0].setting.label == "intermittent"
    assert order[-1].setting.label == "isotropic-search"  # it flies only its own model
