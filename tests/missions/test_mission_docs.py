"""docs/missions.md stays true to the schema: every field, its default, and working examples."""

from __future__ import annotations

import re
import types
from pathlib import Path
from typing import Any, Union, get_args, get_origin

import pytest
from pydantic import BaseModel

from missions import Mission, bundled_missions, load_mission

DOC = Path(__file__).resolve().parents[2] / "docs" / "missions.md"


def doc_text() -> str:
    return DOC.read_text(encoding="utf-8")


def section_of(annotation: Any) -> tuple[type[BaseModel] | None, bool]:
    """The section model a field holds (or a list of), and whether it is a list."""
    if get_origin(annotation) in (Union, types.UnionType):
        rest = [a for a in get_args(annotation) if a is not type(None)]
        annotation = rest[0] if len(rest) == 1 else annotation
    is_list = False
    if get_origin(annotation) is tuple and get_args(annotation)[-1] is Ellipsis:
        annotation, is_list = get_args(annotation)[0], True
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation, is_list
    return None, False


def schema_rows(model: type[BaseModel], table: str = "(top level)") -> dict[tuple[str, str], Any]:
    """(table heading, field name) -> default, for every field of every section."""
    rows: dict[tuple[str, str], Any] = {}
    prefix = "" if table == "(top level)" else f"{table}."
    for name, info in model.model_fields.items():
        rows[(table, name)] = info.default
        inner, is_list = section_of(info.annotation)
        if inner is not None:
            rows.update(schema_rows(inner, f"{prefix}{name}{'[]' if is_list else ''}"))
    return rows


def doc_rows() -> dict[tuple[str, str], str]:
    """(table heading, field name) -> the Default cell, for every row of the field tables."""
    rows: dict[tuple[str, str], str] = {}
    table = None
    for line in doc_text().splitlines():
        heading = re.fullmatch(r"### `([^`]+)`", line)
        if heading:
            table = heading.group(1)
        elif line.startswith("## "):
            table = None
        elif table and (row := re.match(r"\| `([a-z_]+)` \|", line)):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip("|"))]
            rows[(table, row.group(1))] = cells[2]
    return rows


def as_yaml(value: Any) -> str:
    if isinstance(value, tuple):
        return "[" + ", ".join(as_yaml(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value or '""'
    return repr(value)


def test_doc_tables_list_exactly_the_schema_fields() -> None:
    documented = set(doc_rows())
    in_schema = set(schema_rows(Mission))

    assert in_schema - documented == set(), "fields missing from docs/missions.md"
    assert documented - in_schema == set(), "docs/missions.md lists fields the schema lacks"


def test_doc_defaults_match_the_schema() -> None:
    defaults = schema_rows(Mission)

    for key, cell in doc_rows().items():
        if isinstance(defaults[key], BaseModel | tuple) and not cell.startswith("`"):
            continue  # a section: its table gives the defaults
        assert cell == f"`{as_yaml(defaults[key])}`", key


def test_doc_lists_every_bundled_mission() -> None:
    text = doc_text()

    for name in bundled_missions():
        assert f"| `{name}` |" in text


def yaml_blocks() -> list[str]:
    return re.findall(r"```yaml\n(.*?)```", doc_text(), flags=re.DOTALL)


def test_doc_has_examples() -> None:
    assert len(yaml_blocks()) >= 1


@pytest.mark.parametrize("index", range(len(yaml_blocks())))
def test_every_yaml_example_in_the_doc_loads(tmp_path: Path, index: int) -> None:
    path = tmp_path / f"example_{index}.yaml"
    path.write_text(yaml_blocks()[index], encoding="utf-8")

    mission = load_mission(path)

    assert mission.name != "mission"


def test_doc_error_examples_are_what_the_loader_says(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("swarm:\n  n_uavs: three\n", encoding="utf-8")

    with pytest.raises(ValueError) as caught:
        load_mission(path)

    assert str(caught.value) in doc_text()
