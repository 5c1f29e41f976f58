"""Reading a flapstitch MCAP recording, also one cut short by a crash.

A complete file and a truncated one are read the same way: records streamed from the start (the mcap
stream reader, unsorted, no summary needed), stopping cleanly at the first record that is cut off. What
was readable is returned together with why reading stopped. ``messages`` is that stream, one message at a
time (a source replaying a long flight never holds it in memory); ``read`` keeps them all, for the commands
that go over a recording several times (replay, verify, ab, inspect).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader

from pipeline.errors import UserError


@dataclass(frozen=True)
class Recorded:
    """One recorded message: its key expression (the channel topic) and payload."""

    topic: str
    schema: str
    encoding: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class Recording:
    path: Path
    messages: list[Recorded] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)  # name -> (encoding, data)
    complete: bool = False
    stopped: str = ""
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages, as the file's summary counts them

    def topics(self) -> dict[str, list[Recorded]]:
        out: dict[str, list[Recorded]] = {}
        for m in self.messages:
            out.setdefault(m.topic, []).append(m)
        return out

    def configs(self, variant: str = "main") -> dict[str, dict[str, str]]:
        """The recorded stage configurations of ``variant``, by ``stage/instance`` (named as ``config_name``)."""
        out = {}
        for name, value in self.metadata.items():
            parts = name.split("/")
            if parts[0] == "config" and len(parts) >= 3 and parts[1:-2] == ([] if variant == "main" else [variant]):
                out["/".join(parts[-2:])] = value
        return out


def config_name(variant: str, stage: str, instance: str) -> str:
    """The metadata name of a stage instance's configuration: ``config/<stage>/<instance>`` in the main variant
    (every plain recording), ``config/<variant>/<stage>/<instance>`` in another (an A/B recording holds each
    variant's configurations side by side)."""
    return f"config/{stage}/{instance}" if variant == "main" else f"config/{variant}/{stage}/{instance}"


def messages(path: str | Path, into: Recording | None = None) -> Iterator[Recorded]:
    """The messages of ``path`` in file order, as they are read; stops quietly at the first record a crash cut
    off. ``into`` (if given) gets the schemas and metadata met on the way and, once the stream is exhausted,
    whether the file was complete and why reading stopped."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"recording {path} does not exist")
    size = p.stat().st_size
    if 0 < size < MAGIC_SIZE:  # too short for the opening magic: the parser would name its own buffer
        raise UserError(f"{path} is not an MCAP file ({size} bytes)")
    rec = into if into is not None else Recording(p)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(p, "rb") as fh:
        try:
            for r in StreamReader(fh, validate_crcs=True).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                    rec.schemas[r.name] = (r.encoding, r.data)
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    ch = channels.get(r.channel_id)
                    if ch is not None:
                        sc = schemas.get(ch.schema_id)
                        yield Recorded(ch.topic, sc.name if sc else "", ch.message_encoding, r.log_time,
                                       r.publish_time, r.sequence, r.data)
                elif isinstance(r, Metadata):
                    rec.metadata[r.name] = dict(r.metadata)
                elif isinstance(r, (DataEnd, Footer)):
                    rec.complete = True
        except Exception as exc:  # noqa: BLE001 - a record cut off mid-way raises whatever the parser meets
            if isinstance(exc, InvalidMagic) and not channels:  # the opening magic: no MCAP at all
                raise UserError(f"{path} is not an MCAP file") from None
            rec.stopped = "the file ends mid-record (cut short)" if isinstance(exc, EndOfFile) else \
                f"{type(exc).__name__}: {exc}"
            rec.complete = False
    if not rec.complete and not rec.stopped:
        rec.stopped = "file ends without a footer (the recorder did not close it)"


def read(path: str | Path) -> Recording:
    """Everything readable in ``path``, kept; ``complete`` is False for a file cut short (``stopped`` says why)."""
    rec = Recording(Path(path))
    rec.messages = list(messages(path, rec))
    rec.counts = summary_counts(rec.path)
    return rec


def summary_counts(path: Path) -> dict[str, int]:
    """Messages per topic as the file's summary section counts them (read from the end: it survives damage
    in the middle); empty when there is no readable summary (a file cut short)."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - a damaged or missing summary is just no summary
        return {}
    if summary is None or summary.statistics is None:
        return {}
    return {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()
            if c in summary.channels}
