"""Stage parameters: ``--set stage.name=value`` parsing and validation against each stage's Params Struct."""
from __future__ import annotations

import hashlib
import inspect
import json
import typing
from typing import Any

import msgspec

from pipeline.errors import UserError


def default_of(fn: Any, name: str) -> Any:
    """The default of keyword ``name`` of a core function (or class): a stage parameter that passes it on
    takes its default from there, so there is one default, next to the code it tunes."""
    default = inspect.signature(fn).parameters[name].default
    if default is inspect.Parameter.empty:
        raise TypeError(f"{fn.__qualname__}: {name} has no default")
    return default


def parse_value(text: str) -> Any:
    """JSON scalars and lists as such (``16``, ``true``, ``[1,2]``); anything else stays a string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_sets(items: list[str] | None, stages: list[str]) -> dict[str, dict[str, Any]]:
    """Group ``stage.name=value`` items by stage; unknown stages and malformed items are UserErrors."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        key, sep, value = (part.strip() for part in item.partition("="))
        stage, dot, name = key.partition(".")
        if not sep or not dot or not name:
            raise UserError(f"--set {item!r} is not of the form stage.name=value (e.g. register.block=16)")
        if stage not in stages:
            raise UserError(f"--set {item!r}: unknown stage {stage!r}; stages are {', '.join(stages)}")
        out.setdefault(stage, {})[name] = parse_value(value)
    return out


def resolve(stage: str, params_type: type[msgspec.Struct], values: dict[str, Any]) -> msgspec.Struct:
    """Build the stage's Params from ``values``; an unknown name or a bad value is a one-line UserError."""
    valid = list(params_type.__struct_fields__)
    for name in values:
        if name not in valid:
            raise UserError(f"unknown parameter {stage}.{name}; valid: "
                            + ", ".join(f"{stage}.{v}" for v in valid))
    try:
        return msgspec.convert(values, params_type, strict=False)
    except msgspec.ValidationError as exc:
        text = f"bad value for {stage}: {exc}".replace("`$.", "`" + stage + ".")
        choices = _choices(params_type, str(exc))
        raise UserError(text + (f"; one of {', '.join(choices)}" if choices else "")) from None


def _choices(params_type: type[msgspec.Struct], error: str) -> list[str]:
    """The allowed values of the Literal parameter an enum error names (``... at `$.name```), if any."""
    if "Invalid enum value" not in error or "`$." not in error:
        return []
    name = error.rsplit("`$.", 1)[1].rstrip("`")
    field = next((f for f in msgspec.structs.fields(params_type) if f.name == name), None)
    return [str(v) for v in typing.get_args(field.type)] if field is not None else []


def to_json(params: msgspec.Struct) -> str:
    """Canonical JSON of resolved parameters (sorted keys): what is recorded and hashed."""
    return json.dumps(msgspec.to_builtins(params), sort_keys=True)


def config_hash(stage: str, impl: str, params: msgspec.Struct) -> str:
    return hashlib.sha256(f"{stage}|{impl}|{to_json(params)}".encode()).hexdigest()[:16]
