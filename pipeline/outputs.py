"""Output paths of a command, checked before anything starts: a folder that can be created and written, that
holds no earlier run unless ``--force`` (then that run's outputs go first, so none of them is left beside the
new ones), and an output file that does not overwrite one by accident."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from pipeline.errors import UserError

RUN_OUTPUTS = ("mosaic.png", "transforms.jsonl", "summary.json", "recording.mcap", "compare.png", "logs",
               ".state")  # .state: the checkpoints of a run that crashed


def _writable(folder: Path, what: str) -> None:
    """Create ``folder`` (and its parents) and prove a file can be written in it."""
    for parent in (folder, *folder.parents):
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise UserError(f"{what}: {parent} is a file, not a folder; give a folder path")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UserError(f"{what}: cannot write to {folder} ({exc.strerror or exc}); give a folder you may "
                        "write to") from None


def prepare_dir(out: str, force: bool, keep: tuple[Path, ...] = (), outputs: tuple[str, ...] = RUN_OUTPUTS) -> Path:
    """The resolved output folder ``out``, created and writable. A folder that already holds something is
    refused unless ``force``; then the earlier ``outputs`` are removed from it, except ``keep`` (an input
    that lives there, e.g. the recording being replayed)."""
    what = f"-o {out}"
    folder = Path(out).expanduser().resolve()
    if folder.exists() and folder.is_dir() and any(folder.iterdir()):
        if not force:
            raise UserError(f"{what}: the folder is not empty (an earlier run?); give a new folder, or --force "
                            "to replace the run outputs in it")
        kept = {k.resolve() for k in keep}
        for name in outputs:
            path = folder / name
            if path.resolve() in kept:
                continue
            try:
                if name == "logs" and path.is_dir() and not path.is_symlink():  # the runs' logs, not a user's notes
                    for log in path.glob("*.log"):
                        log.unlink()
                    if not any(path.iterdir()):
                        path.rmdir()
                elif path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                elif path.exists() or path.is_symlink():
                    path.unlink()
            except OSError as exc:
                raise UserError(f"{what}: cannot remove the earlier {path} ({exc.strerror or exc})") from None
    _writable(folder, what)
    return folder


def prepare_file(out: str, force: bool) -> Path:
    """The resolved output file ``out``: its folder writable, and no existing file replaced unless ``force``."""
    what = f"-o {out}"
    path = Path(out).expanduser().resolve()
    if path.is_dir():
        raise UserError(f"{what}: {path} is a folder; give a file name (e.g. {path / 'recording.mcap'})")
    if path.exists() and not force:
        raise UserError(f"{what}: {path} exists; give a new file name, or --force to replace it")
    _writable(path.parent, what)
    return path
