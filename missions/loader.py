"""Load mission YAML into a frozen :class:`~missions.schema.Mission`.

Every failure is a :class:`MissionError` whose message names the file, the field path and
what was expected, e.g. ``quick.yaml: swarm.n_uavs: input should be a valid integer, got
'three'``.
"""

from __future__ import annotations

import copy
import difflib
import re
import types
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import BaseModel, ValidationError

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
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise MissionError(str(path), "", f"cannot read: {reason}") from exc
    try:
        data = yaml.load(text, Loader=_MissionYamlLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise MissionError(path.name, "", _yaml_problem(exc)) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise MissionError(
            path.name,
            "",
            f"expected a mapping of sections (name, area, swarm, ...) at the top level, "
            f"got a {_yaml_kind(data)}",
        )
    for dotted, value in (overrides or {}).items():
        _set_dotted(data, dotted, value, path.name)
    try:
        return mission_from_dict(data, source=path.name)
    except MissionError as exc:
        overridden = [d for d in overrides or {} if _covers(d, exc.field)]
        if not overridden:
            raise
        raise MissionError(
            exc.source, exc.field, f"{exc.message} (set by override {overridden[0]!r})"
        ) from None


def mission_from_dict(data: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate a plain mapping (as YAML gives it) into a Mission."""
    try:
        return Mission.model_validate(_lists_to_tuples(data))
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = _field_loc(first["loc"])
        if first["type"] == "missing" and loc and isinstance(loc[-1], int):
            # A pair given one number reports its missing second item; name the pair.
            loc = loc[:-1]
        field, message = _field_path(loc), _expected(first, loc)
        # A check over a whole section names its field first: "offsets: ...", or for the
        # cross-section checks of Mission, the full path "swarm.n_uavs: ...".
        head, sep, rest = message.partition(": ")
        if first["type"] == "value_error" and sep and re.fullmatch(r"[a-z_][a-z_0-9.]*", head):
            field, message = (head if not loc else f"{field}.{head}"), rest
        raise MissionError(source, field or "(top level)", message) from None


def parse_value(text: str) -> Any:
    """One YAML value as a mission file would read it (``3e-4`` is a number)."""
    return yaml.load(text, Loader=_MissionYamlLoader)


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``FIELD=VALUE`` strings (the command lines' ``--set``) as ``load_mission`` overrides.

    Raises ``ValueError`` naming a pair without ``=`` or without a field.
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        field, sep, value = pair.partition("=")
        if not sep or not field.strip():
            raise ValueError(f"--set expects FIELD=VALUE, got {pair!r}")
        out[field.strip()] = parse_value(value)
    return out


class _MissionYamlLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys and reads ``3e-4`` as a number.

    PyYAML follows YAML 1.1, where a float needs a dot (``3.0e-4``) and ``3e-4`` is a string;
    and a repeated key silently replaces the first, which would hide a typo.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            # Keys merged in with "<<" may be overridden; only the node's own keys count.
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag.endswith(":merge"):
                continue
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first on line {seen[key]})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


_MissionYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    problem = getattr(exc, "problem", None) or str(exc)
    return f"{where}not valid YAML ({problem})"


def _yaml_kind(value: Any) -> str:
    if isinstance(value, list):
        return "list"
    if isinstance(value, str):
        return "string"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return type(value).__name__


def _set_dotted(data: dict[str, Any], dotted: str, value: Any, source: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise MissionError(
            source, dotted, "override paths are dotted field names, e.g. 'swarm.n_uavs'"
        )
    node: Any = data
    *parents, leaf = parts
    for depth, key in enumerate(parents):
        here = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            node = _list_item(node, key, here, dotted, source)
            continue
        child = node.get(key)
        if child is None:
            child = node[key] = {}
        if not isinstance(child, dict | list):
            raise MissionError(
                source, dotted, f"cannot set: {here} holds {_show(child)}, not a section"
            )
        node = child
    if isinstance(node, list):
        index = _index(node, leaf, dotted, dotted, source)
        node[index] = copy.deepcopy(value)
    else:
        # A copy: a later override into this section must not reach the caller's dict.
        node[leaf] = copy.deepcopy(value)


def _list_item(items: list[Any], key: str, here: str, dotted: str, source: str) -> Any:
    item = items[_index(items, key, here, dotted, source)]
    if not isinstance(item, dict):
        raise MissionError(source, dotted, f"cannot set: {here} holds {_show(item)}, not a section")
    return item


def _index(items: list[Any], key: str, here: str, dotted: str, source: str) -> int:
    if not key.isdigit() or int(key) >= len(items):
        where = here.rpartition(".")[0]
        expected = f"an index 0..{len(items) - 1}" if items else "no index (it is empty)"
        raise MissionError(
            source,
            dotted,
            f"cannot set: {where} is a list of {len(items)}; expected {expected}, got {key!r}",
        )
    return int(key)


def _covers(dotted: str, field: str) -> bool:
    """True when the override at ``dotted`` set ``field`` or a section holding it."""
    return field == dotted or field.startswith(f"{dotted}.")


def _lists_to_tuples(value: Any) -> Any:
    # YAML gives lists; the frozen schema holds tuples (hashable, immutable).
    if isinstance(value, dict):
        return {k: _lists_to_tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_lists_to_tuples(v) for v in value)
    return value


def _show(value: Any) -> str:
    """A value as the user wrote it: lists, not the tuples the schema holds."""
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_show(v)}" for k, v in value.items()) + "}"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _field_loc(loc: tuple[Any, ...]) -> tuple[str | int, ...]:
    # pydantic adds union-branch and validator names to the location; keep only the fields.
    return tuple(
        p for p in loc if not (isinstance(p, str) and ("[" in p or "-" in p or p in _UNION_TAGS))
    )


def _field_path(loc: tuple[str | int, ...]) -> str:
    return ".".join(str(p) for p in loc)


_UNION_TAGS = {"float", "int", "str", "bool", "tuple", "literal", "none", "function-after"}


def _expected(err: Any, loc: tuple[str | int, ...]) -> str:
    kind = err["type"]
    got = _show(err.get("input"))
    if kind == "extra_forbidden":
        return _unknown_key(loc)
    annotation = _annotation_at(loc)
    size = _fixed_tuple_size(annotation)
    if kind in ("missing", "too_long") and size is not None:
        return f"input should be a list of {size} numbers, got {got}"
    if kind == "missing":
        return "required field is missing"
    if _is_union(annotation) and kind != "value_error":
        # Say every form the field takes, not only the first one pydantic tried.
        return f"input should be {_describe(annotation)}, got {got}"
    msg = _lower_first(_strip_prefix(str(err["msg"])))
    msg = msg.replace("valid tuple", "valid list").replace(
        f"valid dictionary or instance of {(err.get('ctx') or {}).get('class_name')}",
        "section (a mapping of keys)",
    )
    if kind == "value_error":
        return msg
    return f"{msg}, got {got}"


def _describe(annotation: Any, constraints: tuple[Any, ...] = ()) -> str:
    """What a schema type accepts, as a noun phrase: "a number greater than 0 or 'auto'"."""
    if get_origin(annotation) is Annotated:
        base, *meta = get_args(annotation)
        inner = [m for info in meta for m in getattr(info, "metadata", [info])]
        return _describe(base, (*constraints, *inner))
    if _is_union(annotation):
        return " or ".join(_describe(a) for a in get_args(annotation))
    if annotation is type(None):
        return "null"
    if get_origin(annotation) is Literal:
        return " or ".join(repr(a) for a in get_args(annotation))
    if annotation is bool:
        return "true or false"
    size = _fixed_tuple_size(annotation)
    if size is not None:
        return f"a list of {size} numbers"
    if get_origin(annotation) is tuple:
        return "a list"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "a section (a mapping of keys)"
    noun = {int: "an integer", float: "a number", str: "a string"}.get(annotation, "a value")
    limits = []
    for c in constraints:
        for attr, words in _LIMIT_WORDS.items():
            if getattr(c, attr, None) is not None:
                limits.append(f"{words} {getattr(c, attr)}")
    return f"{noun} {' and '.join(limits)}" if limits else noun


_LIMIT_WORDS = {"gt": "greater than", "ge": "at least", "lt": "less than", "le": "at most"}


def _unknown_key(loc: tuple[str | int, ...]) -> str:
    section = _annotation_at(loc[:-1])
    section = _strip_optional(section)
    if not (isinstance(section, type) and issubclass(section, BaseModel)):
        return "unknown key (see docs/missions.md for the schema)"
    names = list(section.model_fields)
    where = _field_path(loc[:-1]) or "the top level"
    guess = difflib.get_close_matches(str(loc[-1]), names, n=1)
    elsewhere = [p for p in _all_field_paths(Mission) if p.rpartition(".")[2] == loc[-1]]
    if guess or elsewhere:
        hint = f"did you mean {' or '.join(repr(g) for g in guess or elsewhere)}? "
    else:
        hint = ""
    return f"unknown key; {hint}{where} takes: {', '.join(names)}"


def _all_field_paths(model: type[BaseModel], prefix: str = "") -> list[str]:
    paths = []
    for name, info in model.model_fields.items():
        paths.append(f"{prefix}{name}")
        inner = _strip_optional(info.annotation)
        if get_origin(inner) is tuple and get_args(inner)[-1] is Ellipsis:
            inner, name = _strip_optional(get_args(inner)[0]), f"{name}.N"
        if isinstance(inner, type) and issubclass(inner, BaseModel):
            paths.extend(_all_field_paths(inner, f"{prefix}{name}."))
    return paths


def _annotation_at(loc: tuple[str | int, ...]) -> Any:
    """The type the schema declares at a field path; None when the path leaves the schema."""
    annotation: Any = Mission
    for part in loc:
        annotation = _strip_optional(annotation)
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if not isinstance(part, str) or part not in annotation.model_fields:
                return None
            annotation = annotation.model_fields[part].annotation
        elif get_origin(annotation) is tuple and isinstance(part, int):
            args = get_args(annotation)
            if len(args) == 2 and args[1] is Ellipsis:
                annotation = args[0]
            elif part < len(args):
                annotation = args[part]
            else:
                return None
        else:
            return None
    return annotation


def _strip_optional(annotation: Any) -> Any:
    while get_origin(annotation) is Annotated:
        annotation = get_args(annotation)[0]
    if _is_union(annotation):
        rest = [a for a in get_args(annotation) if a is not type(None)]
        if len(rest) == 1:
            return _strip_optional(rest[0])
    return annotation


def _is_union(annotation: Any) -> bool:
    return get_origin(annotation) in (Union, types.UnionType)


def _accepts_null(annotation: Any) -> bool:
    return _is_union(annotation) and type(None) in get_args(annotation)


def _fixed_tuple_size(annotation: Any) -> int | None:
    annotation = _strip_optional(annotation)
    if get_origin(annotation) is not tuple:
        return None
    args = get_args(annotation)
    if Ellipsis in args or get_origin(args[0]) is Literal:
        return None
    return len(args)


def _strip_prefix(msg: str) -> str:
    return msg[len("Value error, ") :] if msg.startswith("Value error, ") else msg


def _lower_first(msg: str) -> str:
    return msg[:1].lower() + msg[1:]
