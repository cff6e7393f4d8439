"""Loading missions: bundled names, paths, overrides, frozen results, the paper's defaults."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

import missions
from missions import Mission, MissionError, bundled_missions, load_mission, mission_from_dict
from missions.schema import Learning

BUNDLED_DIR = Path(missions.__file__).parent / "bundled"


def write(tmp_path: Path, text: str, name: str = "mission.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_public_names_are_what_all_says() -> None:
    public = {name for name in dir(missions) if not name.startswith("_")}
    exported = set(missions.__all__)

    assert exported <= public
    assert exported == {
        "Mission",
        "NO_SAFETY",
        "MissionError",
        "bundled_missions",
        "load_mission",
        "mission_from_dict",
        "parse_overrides",
        "parse_value",
    }


def test_bundled_missions_lists_every_shipped_file() -> None:
    on_disk = sorted(p.stem for p in BUNDLED_DIR.glob("*.yaml"))

    names = bundled_missions()

    assert names == on_disk
    assert {"paper_gas_search", "quick", "wind_plume"} <= set(names)


@pytest.mark.parametrize("name", bundled_missions())
def test_every_bundled_mission_loads(name: str) -> None:
    mission = load_mission(name)

    assert isinstance(mission, Mission)
    assert mission.name == name


def test_bundled_name_resolves_to_the_shipped_file() -> None:
    by_name = load_mission("quick")
    by_file_name = load_mission("quick.yaml")
    by_path = load_mission(BUNDLED_DIR / "quick.yaml")

    assert by_name == by_file_name == by_path
    assert by_name.area.box is not None
    assert by_name.area.box.east == (-30.0, 30.0)
    assert by_name.episode.max_steps == 40


def test_a_path_loads_that_file(tmp_path: Path) -> None:
    path = write(tmp_path, "name: mine\nswarm:\n  n_uavs: 5\n", name="quick.yaml")

    by_path = load_mission(path)
    by_str = load_mission(str(path))

    assert by_path.name == by_str.name == "mine"
    assert by_path.swarm.n_uavs == 5


def test_an_empty_file_is_the_default_mission(tmp_path: Path) -> None:
    path = write(tmp_path, "# nothing but a comment\n")

    assert load_mission(path) == Mission()


def test_loaded_mission_is_frozen() -> None:
    mission = load_mission("quick")

    with pytest.raises(ValidationError, match="frozen"):
        mission.swarm.n_uavs = 7
    with pytest.raises(ValidationError, match="frozen"):
        mission.learning = Learning()
    assert mission.swarm.n_uavs == 3


def test_loaded_sequences_are_tuples_so_a_mission_is_hashable() -> None:
    mission = load_mission("wind_plume")

    assert isinstance(mission.learning.actor_hidden, tuple)
    assert isinstance(mission.world.sources, tuple)
    assert mission.world.sources[0].position == (-20.0, 0.0)
    assert hash(mission) == hash(load_mission("wind_plume"))


def test_learning_defaults_are_the_papers_table_3() -> None:
    learning = Mission().learning

    assert learning.actor_hidden == (256, 256, 256)
    assert learning.critic_hidden == (256, 256, 256)
    assert learning.learning_rate == pytest.approx(3e-4)
    assert learning.horizon == 20
    assert learning.minibatch_size == 5
    assert learning.epochs == 4
    assert learning.gamma == pytest.approx(0.99)
    assert learning.gae_lambda == pytest.approx(0.95)
    assert learning.clip_coef == pytest.approx(0.2)
    assert learning.vf_coef == pytest.approx(0.5)


def test_paper_mission_spells_out_the_defaults() -> None:
    # paper_gas_search.yaml writes Table 3 out in full; it must agree with the defaults.
    mission = load_mission("paper_gas_search")

    assert mission.learning == Learning()
    assert mission.world.map_change_period == 20
    assert mission.sensors.layout == "edges12"


def test_world_defaults_follow_the_paper() -> None:
    mission = Mission()

    # Algorithm 2: -2 for a collision, +1 for staying at the source.
    assert mission.learning.collision_reward == -2.0
    assert mission.learning.arrival_reward == 1.0
    # Section 5.3 sweeps the noise variance from 0; the default is noiseless.
    assert mission.sensors.noise_variance == 0.0
    assert mission.sensors.noise_units == "body_spread"
    assert mission.episode.arrival_concentration == "auto"
    assert mission.federation.participation_ratio == 1.0


def test_exponent_floats_without_a_dot_read_as_numbers(tmp_path: Path) -> None:
    # YAML 1.1 (PyYAML) reads 3e-4 as a string; the loader reads it as the number it means.
    path = write(tmp_path, "learning:\n  learning_rate: 3e-4\n  clip_coef: 2E-1\n")

    learning = load_mission(path).learning

    assert learning.learning_rate == pytest.approx(3e-4)
    assert learning.clip_coef == pytest.approx(0.2)


def test_a_yaml_merge_key_is_not_a_duplicate(tmp_path: Path) -> None:
    text = "swarm:\n  <<: {n_uavs: 4, spacing: 5.0}\n  spacing: 6.0\n"
    path = write(tmp_path, text)

    swarm = load_mission(path).swarm

    assert (swarm.n_uavs, swarm.spacing) == (4, 6.0)


def test_polygon_area_holds_a_source_inside_it(tmp_path: Path) -> None:
    text = (
        "area:\n  polygon: [[0, 0], [100, 0], [0, 100]]\n"
        "world:\n  sources:\n    - {position: [10.0, 10.0]}\n"
    )

    mission = load_mission(write(tmp_path, text))

    assert mission.area.surface == pytest.approx(5000.0)
    assert mission.area.contains(10.0, 10.0)
    assert not mission.area.contains(60.0, 60.0)


def test_overrides_set_dotted_paths() -> None:
    mission = load_mission(
        "quick",
        overrides={
            "swarm.n_uavs": 5,
            "learning.learning_rate": 1e-3,
            "world.sources.0.position": [1.0, 2.0],
            "federation.upload_loss": 0.2,
        },
    )

    assert mission.swarm.n_uavs == 5
    assert mission.learning.learning_rate == pytest.approx(1e-3)
    assert mission.world.sources[0].position == (1.0, 2.0)
    assert mission.federation.upload_loss == pytest.approx(0.2)
    # Untouched fields keep the file's values.
    assert mission.swarm.spacing == 6.0
    assert load_mission("quick").swarm.n_uavs == 3


def test_override_creates_a_section_the_file_leaves_out(tmp_path: Path) -> None:
    path = write(tmp_path, "name: bare\n")

    mission = load_mission(path, overrides={"safety.separation_rule": True})

    assert mission.safety.separation_rule is True


def test_override_does_not_change_the_callers_values() -> None:
    section = {"n_uavs": 4}

    load_mission("quick", overrides={"swarm": section, "swarm.spacing": 5.0})

    assert section == {"n_uavs": 4}


def test_mission_from_dict_validates_a_mapping() -> None:
    mission = mission_from_dict({"swarm": {"n_uavs": 2}, "learning": {"actor_hidden": [64, 64]}})

    assert mission.swarm.n_uavs == 2
    assert mission.learning.actor_hidden == (64, 64)


def test_mission_from_dict_names_its_source() -> None:
    with pytest.raises(MissionError) as caught:
        mission_from_dict({"swarm": {"n_uavs": 0}}, source="cli")

    assert caught.value.source == "cli"
    assert str(caught.value).startswith("cli: swarm.n_uavs: ")


def test_parse_overrides_reads_yaml_values_and_names_a_bad_pair() -> None:
    from missions import parse_overrides

    assert parse_overrides(["sensors.noise_variance=0.3", "safety.separation_rule=true"]) == {
        "sensors.noise_variance": 0.3,
        "safety.separation_rule": True,
    }
    with pytest.raises(ValueError, match="FIELD=VALUE, got 'novalue'"):
        parse_overrides(["novalue"])
