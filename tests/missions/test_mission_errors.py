"""Each kind of mistake in a mission gives one MissionError naming file, field, expectation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from missions import MissionError, bundled_missions, load_mission


def error_for(
    tmp_path: Path,
    text: str,
    overrides: dict[str, Any] | None = None,
    name: str = "bad.yaml",
) -> MissionError:
    """The error that loading ``text`` from ``tmp_path/name`` raises."""
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MissionError) as caught:
        load_mission(path, overrides=overrides)
    err = caught.value
    assert type(err) is MissionError
    assert isinstance(err, ValueError)
    return err


def assert_names(err: MissionError, field: str, *expected: str) -> None:
    """The message reads 'bad.yaml: <field>: <message>' and says what was expected."""
    assert err.source == "bad.yaml"
    assert err.field == field
    assert str(err) == f"bad.yaml: {field}: {err.message}"
    for phrase in expected:
        assert phrase in err.message


# (id, YAML text, dotted field, phrases the message must hold)
SCHEMA_MISTAKES = [
    (
        "unknown key at the top",
        "name: x\nswarmm:\n  n_uavs: 3\n",
        "swarmm",
        ("unknown key", "did you mean 'swarm'?", "name, description, area, swarm"),
    ),
    (
        "unknown key nested",
        "swarm:\n  n_uav: 3\n",
        "swarm.n_uav",
        ("unknown key", "did you mean 'n_uavs'?", "swarm takes: n_uavs, spacing"),
    ),
    (
        "unknown key in a list item",
        "world:\n  sources:\n    - {strenght: 2.0}\n",
        "world.sources.0.strenght",
        ("unknown key", "did you mean 'strength'?"),
    ),
    (
        "key in the wrong section",
        "plume:\n  model: gaussian\n",
        "plume",
        ("unknown key", "did you mean 'world.plume'?"),
    ),
    (
        "string for an integer",
        "swarm:\n  n_uavs: three\n",
        "swarm.n_uavs",
        ("input should be a valid integer", "got 'three'"),
    ),
    (
        "fraction for an integer",
        "learning:\n  horizon: 2.5\n",
        "learning.horizon",
        ("valid integer", "got 2.5"),
    ),
    (
        "list for a float",
        "learning:\n  learning_rate: [0.1, 0.2]\n",
        "learning.learning_rate",
        ("input should be a valid number", "got [0.1, 0.2]"),
    ),
    (
        "string for a bool",
        "safety:\n  separation_rule: maybe\n",
        "safety.separation_rule",
        ("valid boolean", "got 'maybe'"),
    ),
    (
        "scalar for a section",
        "swarm: 3\n",
        "swarm",
        ("section (a mapping of keys)", "got 3"),
    ),
    (
        "wrong length for a pair",
        "world:\n  sources:\n    - {position: [1.0, 2.0, 3.0]}\n",
        "world.sources.0.position",
        ("a list of 2 numbers", "got [1.0, 2.0, 3.0]"),
    ),
    (
        "too short for a pair",
        "area:\n  box: {east: [1.0]}\n",
        "area.box.east",
        ("a list of 2 numbers", "got [1.0]"),
    ),
    (
        "word not in a choice",
        "world:\n  plume: {model: laminar}\n",
        "world.plume.model",
        ("'isotropic', 'gaussian' or 'intermittent'", "got 'laminar'"),
    ),
    (
        "union of a number and auto",
        "episode:\n  arrival_concentration: high\n",
        "episode.arrival_concentration",
        ("a number greater than 0 or 'auto'", "got 'high'"),
    ),
    (
        "union, number out of range",
        "episode:\n  arrival_concentration: -1.0\n",
        "episode.arrival_concentration",
        ("a number greater than 0 or 'auto'", "got -1.0"),
    ),
    (
        "nullable number",
        "learning:\n  max_grad_norm: none\n",
        "learning.max_grad_norm",
        ("a number greater than 0 or null", "got 'none'"),
    ),
    (
        "negative spacing",
        "swarm:\n  spacing: -1.0\n",
        "swarm.spacing",
        ("greater than 0", "got -1.0"),
    ),
    (
        "negative count",
        "world:\n  obstacles: {count: -2}\n",
        "world.obstacles.count",
        ("greater than or equal to 0", "got -2"),
    ),
    (
        "probability above 1",
        "federation:\n  upload_loss: 1.5\n",
        "federation.upload_loss",
        ("less than or equal to 1", "got 1.5"),
    ),
    (
        "not a number",
        "swarm:\n  spacing: .nan\n",
        "swarm.spacing",
        ("finite number", "got nan"),
    ),
    (
        "source outside the box",
        "world:\n  sources:\n    - {position: [80.0, 0.0]}\n",
        "world.sources.0.position",
        ("[80.0, 0.0] is outside the search area", "east -50.0..50.0"),
    ),
    (
        # (60, 60) lies in the triangle's bounding box but not in the triangle.
        "source outside the polygon",
        "area:\n  polygon: [[0, 0], [100, 0], [0, 100]]\n"
        "world:\n  sources:\n    - {position: [60.0, 60.0]}\n",
        "world.sources.0.position",
        ("[60.0, 60.0] is outside the search area",),
    ),
    (
        "source above the altitude band",
        "world:\n  sources:\n    - {height: 100.0}\n",
        "world.sources.0.height",
        ("100.0 is outside the altitude band [5.0, 40.0]",),
    ),
    (
        "second source below the altitude band",
        "area:\n  altitude: {min: 8.0, max: 30.0}\n"
        "world:\n  sources:\n    - {height: 12.0}\n    - {height: 2.0}\n",
        "world.sources.1.height",
        ("2.0 is outside the altitude band [8.0, 30.0]",),
    ),
    (
        "start altitude outside the band",
        "swarm:\n  start_altitude: 45.0\n",
        "swarm.start_altitude",
        ("45.0 is outside the altitude band [5.0, 40.0]",),
    ),
    (
        "more UAVs than fit",
        "swarm:\n  n_uavs: 200\n",
        "swarm.n_uavs",
        ("200 UAVs do not fit", "about 112 UAVs at spacing 8.0 m"),
    ),
    (
        "altitude band min above max",
        "area:\n  altitude: {min: 30.0, max: 20.0}\n",
        "area.altitude",
        ("expected min < max", "min=30.0, max=20.0"),
    ),
    (
        "box min above max",
        "area:\n  box: {east: [10.0, -10.0]}\n",
        "area.box.east",
        ("expected (min, max) with min < max", "got [10.0, -10.0]"),
    ),
    (
        "hill sigma min above max",
        "world:\n  terrain: {hill_sigma: [20.0, 8.0]}\n",
        "world.terrain.hill_sigma",
        ("0 < min <= max", "got [20.0, 8.0]"),
    ),
    (
        "no box and no polygon",
        "area:\n  box: null\n",
        "area.box",
        ("a box or a polygon",),
    ),
    (
        "polygon of two vertices",
        "area:\n  polygon: [[0, 0], [10, 10]]\n",
        "area.polygon",
        ("at least 3 vertices", "got 2"),
    ),
    (
        "custom sensor layout without offsets",
        "sensors:\n  layout: custom\n",
        "sensors.offsets",
        ("layout custom needs at least 4 sensor offsets", "got none"),
    ),
    (
        "offsets without the custom layout",
        "sensors:\n  offsets: [[0.5, 0, 0], [-0.5, 0, 0], [0, 0.5, 0], [0, -0.5, 0]]\n",
        "sensors.offsets",
        ("only read with layout custom", "layout is edges12"),
    ),
    (
        "gaussian plume without wind",
        "world:\n  plume: {model: gaussian, wind: [0.0, 0.0]}\n",
        "world.plume.wind",
        ("non-zero wind",),
    ),
    (
        "minibatch larger than the horizon",
        "learning:\n  minibatch_size: 32\n",
        "learning.minibatch_size",
        ("32 exceeds horizon 20",),
    ),
    (
        "move speed above the safety limit",
        "episode:\n  speed: 9.0\n",
        "episode.speed",
        ("9.0 exceeds safety.max_speed 5.0",),
    ),
    (
        "no on-board arrival test left",
        "episode:\n  concentration_arrival: false\n",
        "episode.concentration_arrival",
        ("leaves no on-board arrival test", "episode.arrival_likelihood"),
    ),
    (
        "the swarm's readings without the likelihood test",
        "episode:\n  arrival_likelihood_readings: swarm\n",
        "episode.arrival_likelihood_readings",
        ("needs the likelihood arrival test on",),
    ),
    (
        "the posterior's approach without the likelihood test",
        "episode:\n  likelihood_approach: true\n",
        "episode.likelihood_approach",
        ("needs the likelihood arrival test on",),
    ),
    (
        "empty layer widths",
        "learning:\n  actor_hidden: []\n",
        "learning.actor_hidden",
        ("one or more positive layer widths", "got []"),
    ),
]


@pytest.mark.parametrize(
    ("text", "field", "expected"),
    [
        pytest.param(text, field, expected, id=case)
        for case, text, field, expected in SCHEMA_MISTAKES
    ],
)
def test_schema_mistake_names_file_field_and_expectation(
    tmp_path: Path, text: str, field: str, expected: tuple[str, ...]
) -> None:
    err = error_for(tmp_path, text)

    assert_names(err, field, *expected)


def test_wrong_type_message_reads_as_one_line(tmp_path: Path) -> None:
    err = error_for(tmp_path, "swarm:\n  n_uavs: three\n")

    assert str(err) == "bad.yaml: swarm.n_uavs: input should be a valid integer, got 'three'"


def test_error_does_not_chain_the_pydantic_traceback(tmp_path: Path) -> None:
    err = error_for(tmp_path, "swarm:\n  n_uavs: three\n")

    assert err.__cause__ is None
    assert err.__suppress_context__


@pytest.mark.parametrize(
    ("text", "line"),
    [
        pytest.param("name: x\nswarm:\n  n_uavs: 3\n   spacing: 2\n", 4, id="bad indent"),
        pytest.param("name: x\nswarm: {n_uavs: 3\n", 3, id="unclosed brace"),
        pytest.param("name: x\n\tswarm: {}\n", 2, id="tab"),
    ],
)
def test_invalid_yaml_names_the_line(tmp_path: Path, text: str, line: int) -> None:
    err = error_for(tmp_path, text)

    assert err.source == "bad.yaml"
    assert err.field == ""
    assert err.message.startswith(f"line {line}, column ")
    assert "not valid YAML" in err.message
    assert str(err).startswith(f"bad.yaml: line {line}, ")


def test_duplicate_key_is_an_error_with_both_lines(tmp_path: Path) -> None:
    text = "swarm:\n  n_uavs: 3\nname: x\nswarm:\n  n_uavs: 4\n"

    err = error_for(tmp_path, text)

    assert err.message.startswith("line 4, column 1: ")
    assert "duplicate key 'swarm' (first on line 1)" in err.message


@pytest.mark.parametrize(
    ("text", "kind"),
    [
        pytest.param("- name: x\n- name: y\n", "list", id="list"),
        pytest.param("just a word\n", "string", id="string"),
        pytest.param("42\n", "number", id="number"),
    ],
)
def test_top_level_must_be_a_mapping(tmp_path: Path, text: str, kind: str) -> None:
    err = error_for(tmp_path, text)

    assert err.field == ""
    assert str(err) == (
        f"bad.yaml: expected a mapping of sections (name, area, swarm, ...) at the top "
        f"level, got a {kind}"
    )


def test_missing_file_lists_the_bundled_missions(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.yaml"

    with pytest.raises(MissionError) as caught:
        load_mission(missing)

    err = caught.value
    assert err.source == str(missing)
    assert "no such file" in err.message
    for name in bundled_missions():
        assert name in err.message


def test_unknown_bundled_name_lists_the_bundled_missions() -> None:
    with pytest.raises(MissionError, match=r"^qiuck: no such file.*quick") as caught:
        load_mission("qiuck")

    assert caught.value.field == ""


def test_file_that_is_not_text_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_bytes(b"name: \xff\xfe\n")

    with pytest.raises(MissionError, match="cannot read: not UTF-8 text"):
        load_mission(path)


def test_bad_override_value_names_the_field_and_the_override() -> None:
    with pytest.raises(MissionError) as caught:
        load_mission("quick", overrides={"swarm.n_uavs": "three"})

    err = caught.value
    assert err.source == "quick.yaml"
    assert err.field == "swarm.n_uavs"
    assert err.message == (
        "input should be a valid integer, got 'three' (set by override 'swarm.n_uavs')"
    )


def test_override_of_an_unknown_key_is_an_error() -> None:
    with pytest.raises(MissionError) as caught:
        load_mission("quick", overrides={"learning.lr": 1e-3})

    assert caught.value.field == "learning.lr"
    assert "unknown key" in caught.value.message
    assert "set by override 'learning.lr'" in caught.value.message


def test_override_that_breaks_a_cross_field_check() -> None:
    with pytest.raises(MissionError) as caught:
        load_mission("quick", overrides={"world.sources.0.height": 50.0})

    assert caught.value.field == "world.sources.0.height"
    assert "outside the altitude band [5.0, 25.0]" in caught.value.message


@pytest.mark.parametrize(
    ("dotted", "expected"),
    [
        pytest.param("swarm.n_uavs.x", "swarm.n_uavs holds 3, not a section", id="through a value"),
        pytest.param("world.sources.4.height", "expected an index 0..0, got '4'", id="index"),
        pytest.param("swarm..n_uavs", "dotted field names", id="empty part"),
    ],
)
def test_override_path_that_cannot_be_set(dotted: str, expected: str) -> None:
    with pytest.raises(MissionError) as caught:
        load_mission("quick", overrides={dotted: 1})

    assert caught.value.source == "quick.yaml"
    assert caught.value.field == dotted
    assert expected in caught.value.message
