"""Load mission YAML into a frozen :class:`~missions.schema.Mission`.

Every failure is a :class:`MissionError` whose message names the file, the field path and
what was expected, e.g. ``quick.yaml: swarm.n_uavs: expected an integer, got 'three'``.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from missions.schema import Mission

BUNDLED_PACKAGE = "missions.bundled"


class MissionError(ValueError):
    """A mission file could not be read or does not describe a valid mission."""

    def __init__(self, source: str, field: str, message: str) -> None:
        self.source = source
        self.field = field
        self.message = message
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {message}")


def bundled_missions() -> list[str]:
    """Names of the mission files shipped with the package (without .yaml)."""
    root = resources.files(BUNDLED_PACKAGE)
    return sorted(p.name[: -len(".yaml")] for p in root.iterdir() if p.name.endswith(".yaml"))


def resolve(name_or_path: str | Path) -> Path:
    """A path as given if it exists, else the bundled mission of that name."""
    path = Path(name_or_path)
    if path.exists():
        return path
    stem = path.name[: -len(".yaml")] if path.name.endswith(".yaml") else path.name
    candidate = resources.files(BUNDLED_PACKAGE).joinpath(f"{stem}.yaml")
    if candidate.is_file():
        return Path(str(candidate))
    raise MissionError(
        str(name_or_path),
        "",
        f"no such file, and no bundled mission of that name (bundled: "
        f"{', '.join(bundled_missions())})",
    )


def load_mission(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> Mission:
    """Read, validate and freeze a mission; ``overrides`` maps dotted paths to values."""
    path = resolve(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionError(str(path), "", f"cannot read: {exc.strerror}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise MissionError(path.name, "", f"{line}not valid YAML ({problem})") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise MissionError(path.name, "", f"expected a mapping at the top, got {type(data).__name__}")
    for dotted, value in (overrides or {}).items():
        _set_dotted(data, dotted, value)
    return mission_from_dict(data, source=path.name)


def mission_from_dict(data: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate a plain mapping (as YAML gives it) into a Mission."""
    try:
        return Mission.model_validate(_lists_to_tuples(data))
    except ValidationError as exc:
        err = exc.errors()[0]
        field, message = _field_path(err["loc"]), _expected(err)
        # Cross-field checks run on the whole mission and name their field in the message.
        head, sep, rest = message.partition(": ")
        if field == "(top level)" and sep and re.fullmatch(r"[a-z_][a-z_0-9.]*", head):
            field, message = head, rest
        raise MissionError(source, field, message) from None


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    node = data
    *parents, leaf = dotted.split(".")
    for key in parents:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise MissionError("<override>", dotted, f"'{key}' is not a section")
        node = child
    node[leaf] = value


def _lists_to_tuples(value: Any) -> Any:
    # YAML gives lists; the frozen schema holds tuples (hashable, immutable).
    if isinstance(value, dict):
        return {k: _lists_to_tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_lists_to_tuples(v) for v in value)
    return value


def _field_path(loc: tuple[Any, ...]) -> str:
    # pydantic adds union-branch and tagged names to the location; keep only the fields.
    parts = [
        str(p)
        for p in loc
        if not (isinstance(p, str) and ("[" in p or "-" in p or p in _UNION_TAGS))
    ]
    return ".".join(parts) if parts else "(top level)"


_UNION_TAGS = {"float", "int", "str", "bool", "tuple", "literal", "none", "function-after"}


def _expected(err: Any) -> str:
    kind = err["type"]
    got = err.get("input")
    if kind == "extra_forbidden":
        return "unknown key (check the spelling; see docs/missions.md for the schema)"
    if kind == "missing":
        return "required field is missing"
    msg = str(err["msg"])
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    if kind.endswith("_type") or kind.endswith("_parsing") or "greater" in kind or "less" in kind:
        return f"{msg[0].lower()}{msg[1:]}, got {got!r}"
    return msg
