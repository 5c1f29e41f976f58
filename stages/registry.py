"""Stage names and their adapters; ``module:Class`` names any other implementation (for A/B tests)."""
from __future__ import annotations

import importlib

from pipeline.errors import UserError
from pipeline.stage import Stage

STAGES: dict[str, str] = {
    "capture": "stages.capture.stage:CaptureStage",
    "denoise": "stages.denoise.stage:DenoiseStage",
    "register": "stages.register.stage:RegisterStage",
    "fuse": "stages.fuse.stage:FuseStage",
    "mosaic": "stages.mosaic.stage:MosaicStage",
}
ORDER = list(STAGES)


def load(name: str) -> tuple[type[Stage], str]:
    """The adapter class for a stage name or a ``module:Class`` reference, and its implementation name."""
    impl = STAGES.get(name, name)
    if ":" not in impl:
        raise UserError(f"unknown stage {name!r}; stages are {', '.join(ORDER)} (or module:Class)")
    module, _, cls_name = impl.partition(":")
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"cannot load stage implementation {impl}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise UserError(f"{impl} is not a flapstitch Stage class")
    return cls, impl

