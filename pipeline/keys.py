"""Key expressions: ``fs/<run>/<variant>/<stage>/<output>`` and per-instance keys under them."""
from __future__ import annotations

import re
from dataclasses import dataclass

from pipeline.errors import UserError

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
ROOT = "fs"


def check_chunk(what: str, value: str) -> str:
    """A key chunk must be plain (no '/', '*', '$', '#', '?'), so namespaces can never overlap."""
    if not _CHUNK.match(value):
        raise UserError(f"{what} {value!r} may only contain letters, digits, '_', '-' and '.'")
    return value


@dataclass(frozen=True)
class Namespace:
    """One pipeline's key space: a run (vehicle/flight) and a variant (for A/B runs)."""

    run: str = "demo"
    variant: str = "main"

    def __post_init__(self) -> None:
        check_chunk("run", self.run)
        check_chunk("variant", self.variant)

    def key(self, stage: str, output: str) -> str:
        return f"{ROOT}/{self.run}/{self.variant}/{stage}/{output}"

    def instance_key(self, stage: str, instance: str, what: str = "") -> str:
        base = f"{ROOT}/{self.run}/{self.variant}/{stage}/{instance}"
        return f"{base}/{what}" if what else base

    def liveliness_key(self, stage: str, instance: str) -> str:
        return f"{ROOT}/{self.run}/{self.variant}/alive/{stage}/{instance}"

    def barrier_key(self, who: str) -> str:
        """Where a session of this pipeline answers delivery barriers (``pipeline.session.flush``)."""
        return f"{ROOT}/{self.run}/{self.variant}/barrier/{who}"

    @property
    def all(self) -> str:
        return f"{ROOT}/{self.run}/{self.variant}/**"

    def with_variant(self, variant: str) -> "Namespace":
        return Namespace(self.run, variant)


def barrier_wildcard(run: str) -> str:
    """Every barrier of one run, all variants (a consumer may be another variant's A/B stage)."""
    return f"{ROOT}/{check_chunk('run', run)}/*/barrier/**"


def run_wildcard(run: str) -> str:
    """Everything of one run, all variants: what the recorder subscribes to."""
    return f"{ROOT}/{check_chunk('run', run)}/**"
