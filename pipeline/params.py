"""Stage parameters: ``--set stage.name=value`` parsing and validation against each stage's Params Struct."""
from __future__ import annotations

import hashlib
import json
from typing import Any

import msgspec

from pipeline.errors import UserError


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
        key, sep, value = item.partition("=")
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
        raise UserError(f"bad value for {stage}: {exc}".replace("`$.", "`" + stage + ".")) from None


def to_json(params: msgspec.Struct) -> str:
    """Canonical JSON of resolved parameters (sorted keys): what is recorded and hashed."""
    return json.dumps(msgspec.to_builtins(params), sort_keys=True)


def config_hash(stage: str, impl: str, params: msgspec.Struct) -> str:
    return hashlib.sha256(f"{stage}|{impl}|{to_json(params)}".encode()).hexdigest()[:16]
