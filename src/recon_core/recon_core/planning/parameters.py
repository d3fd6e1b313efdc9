"""Planner parameters: typed dataclasses filled from name/value pairs (the CLI's
``--param name=value``, a YAML mapping in config/*.yaml or the PlanAcquisition goal's
``parameters_yaml``), with errors that name the bad parameter and list the good ones."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import typing

import yaml

SCALARS = {"float": float, "int": int, "bool": bool, "str": str}


def parse_parameters_text(text: str) -> dict[str, object]:
    """A YAML mapping (``"name: value"`` lines or ``{name: value, ...}``) -> dict; empty text
    is no parameters."""
    if not text or not text.strip():
        return {}
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ValueError(f"planner parameters are not valid YAML: {error}") from None
    if not isinstance(values, dict) or not all(isinstance(k, str) for k in values):
        raise ValueError(f"planner parameters must be a mapping of names to values, got {text!r}")
    return values


def parse_assignments(assignments: list[str]) -> dict[str, object]:
    """``["name=value", ...]`` (the CLI's repeated ``--param``) -> dict, values read as YAML
    scalars (numbers, true/false, strings)."""
    values: dict[str, object] = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"planner parameter {item!r} is not name=value")
        try:
            values[name.strip()] = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as error:
            raise ValueError(f"planner parameter {item!r}: the value is not valid YAML "
                             f"({' '.join(str(error).split())})") from None
    return values


def field_docs(config_type: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (read from its source)."""
    try:
        tree = ast.parse(inspect.getsource(config_type))
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def describe(config_type: type) -> list[str]:
    """One line per parameter: name, type, default, documentation."""
    hints = typing.get_type_hints(config_type)
    docs = field_docs(config_type)
    return [f"{f.name} ({getattr(hints[f.name], '__name__', hints[f.name])}, default "
            f"{f.default!r}): {docs.get(f.name, '')}" for f in dataclasses.fields(config_type)]


def _convert(name: str, kind: type, value: object) -> object:
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"parameter {name!r} must be true or false, got {value!r}")
    if kind is int:
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or not math.isfinite(value) or value != int(value)):
            raise ValueError(f"parameter {name!r} must be an integer, got {value!r}")
        return int(value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"parameter {name!r} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"parameter {name!r} must be finite, got {value!r}")
        return float(value)
    return str(value)


def build_config(config_type: type, values: dict[str, object], base=None, planner: str = ""):
    """``base`` (default: the dataclass defaults) with ``values`` set by name, type-checked;
    then the dataclass's own ``validate()`` if it has one. Raises ValueError."""
    known = {f.name: f for f in dataclasses.fields(config_type)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        owner = f" of planner {planner!r}" if planner else ""
        raise ValueError(f"unknown parameter {unknown[0]!r}{owner}; known: {sorted(known)}")
    hints = typing.get_type_hints(config_type)
    converted = {}
    for name, value in values.items():
        hint = hints[name]
        options = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
        if value is None and type(None) in typing.get_args(hint):
            converted[name] = None
            continue
        converted[name] = _convert(name, options[0], value)
    config = dataclasses.replace(base if base is not None else config_type(), **converted)
    validate = getattr(config, "validate", None)
    if validate is not None:
        validate()
    return config
