"""Stage names and their adapters; ``module:Class`` names any other implementation (for A/B tests), and
``path/to/file.py:Class`` one in a file outside any package (a graph resolves it beside the graph file)."""
from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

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


def _module(module: str) -> ModuleType:
    if not module.endswith(".py"):
        return importlib.import_module(module)
    path = Path(module)
    if not path.is_file():
        raise ImportError(f"no file {module}")
    name = f"flapstitch_ext.{path.stem}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def load(name: str) -> tuple[type[Stage], str]:
    """The adapter class for a stage name or a ``module:Class`` reference, and its implementation name."""
    impl = STAGES.get(name, name)
    if ":" not in impl:
        raise UserError(f"unknown stage {name!r}; stages are {', '.join(ORDER)} (or module:Class)")
    module, _, cls_name = impl.rpartition(":")
    try:
        cls = getattr(_module(module), cls_name)
    except (ImportError, AttributeError, SyntaxError) as exc:
        raise UserError(f"cannot load stage implementation {impl}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise UserError(f"{impl} is not a flapstitch Stage class")
    return cls, impl
