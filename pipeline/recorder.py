"""MCAP recorder: every message on a key expression, one channel per key, msgpack with the type's JSON Schema.

Publish time is the message's capture stamp and sequence its seq; log time is the arrival time (it paces
``replay --rate 1``). Stage configurations (from their status messages) go into MCAP metadata as soon as
they are seen, and chunks are closed at least every ``flush_s`` seconds so a crash loses about that much.
Chunks are LZ4-compressed: a 640x480 bgr8 frame costs 1.3 ms of CPU to compress (zstd's default level: 5.9
ms, for 2.12x instead of 1.84x), and the recorder shares the machine with the stages.
"""
from __future__ import annotations

import json
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from pipeline import __version__, foxglove
from pipeline.keys import ROOT
from pipeline.recording import config_name
from schemas import MESSAGE_TYPES, DecodeError, MosaicPreview, StageStatus, decode, json_schema, peek

PROFILE = "flapstitch"


class Recorder:
    """Writes messages to an MCAP file; thread-safe (run metadata comes from another thread than the messages)."""

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, flush_s: float = 1.0,
                 skip: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        self.skip = skip  # key suffixes not to record
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.LZ4)
        self._writer.start(profile=PROFILE, library=f"flapstitch {__version__}")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._configs: set[tuple[str, str, str, str]] = set()
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.messages = 0
        self.bytes = 0
        self.undecodable = 0
        self._closed = False

    def _schema_id(self, tag: str) -> int:
        sid = self._schemas.get(tag)
        if sid is None:
            t = MESSAGE_TYPES.get(tag)
            sid = 0 if t is None else self._writer.register_schema(tag, "jsonschema", json_schema(t))
            self._schemas[tag] = sid
        return sid

    def _channel_id(self, key: str, tag: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            cid = self._writer.register_channel(key, "msgpack", self._schema_id(tag), {"type": tag})
            self._channels[key] = cid
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one message; a payload that is not a known message is kept on a schemaless channel."""
        if self.skip and key.endswith(self.skip):
            return
        try:
            head = peek(payload)
            tag = head.type if head.type in MESSAGE_TYPES else ""
        except DecodeError:
            head, tag = None, ""
        with self._lock:
            if self._closed:
                return
            if not tag:
                self.undecodable += 1
            log_time = time.time_ns() if log_time_ns is None else log_time_ns
            cid = self._channel_id(key, tag)
            self._writer.add_message(cid, log_time=log_time, data=payload,
                                     publish_time=head.stamp_ns if head else log_time,
                                     sequence=(head.seq if head else 0) & 0xFFFFFFFF)
            self.messages += 1
            self.bytes += len(payload)
            if tag == StageStatus.__struct_config__.tag:
                self._note_config(key, payload)
            elif tag == MosaicPreview.__struct_config__.tag:
                self._write_foxglove(key, payload, log_time)
            now = time.monotonic()
            if now - self._last_flush >= self._flush_s:
                self._flush_chunk()
                self._last_flush = now

    def _write_foxglove(self, key: str, payload: bytes, log_time: int) -> None:
        try:
            preview = decode(payload, MosaicPreview)
        except DecodeError:
            return
        if preview.image.encoding != "jpeg":
            return
        topic = key + foxglove.TOPIC_SUFFIX
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._writer.register_schema(foxglove.SCHEMA_NAME, "protobuf", foxglove.descriptor_set())
            cid = self._writer.register_channel(topic, "protobuf", sid)
            self._channels[topic] = cid
        self._writer.add_message(cid, log_time=log_time, data=foxglove.compressed_image(preview),
                                 publish_time=preview.stamp_ns, sequence=preview.seq & 0xFFFFFFFF)

    def _note_config(self, key: str, payload: bytes) -> None:
        """A stage instance's configuration from its heartbeat on ``fs/<run>/<variant>/...``, once per variant."""
        try:
            st = decode(payload, StageStatus)
        except DecodeError:
            return
        parts = key.split("/")
        variant = parts[2] if len(parts) > 3 and parts[0] == ROOT else "main"
        ident = (variant, st.stage, st.instance, st.config_hash)
        if ident in self._configs:
            return
        self._configs.add(ident)
        self._writer.add_metadata(config_name(variant, st.stage, st.instance), {
            "stage": st.stage, "instance": st.instance, "impl": st.impl, "version": st.version,
            "config_hash": st.config_hash, "config": st.config})

    def _flush_chunk(self) -> None:
        """Close the chunk in progress and write it out, so a killed recorder leaves it readable."""
        self._writer.flush()  # public since mcap 1.6 (pyproject pins it)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        with self._lock:
            self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._fh.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def record(out: str, connect: str, key: str, *, split_mb: float = 0, split_s: float = 0, force: bool = False) -> int:
    """``flapstitch record``: record ``key`` from a running router until Ctrl-C/SIGTERM, optionally
    splitting into numbered files by size or duration."""
    import math

    from pipeline.errors import UserError
    from pipeline.outputs import prepare_file
    from pipeline.processes import stop_on_signals
    from pipeline.session import declare_barrier, open_session
    from pipeline.tap import Tap

    for name, v in (("--split-mb", split_mb), ("--split-s", split_s)):
        if not 0 <= v < math.inf:
            raise UserError(f"{name} {v}: give a finite number >= 0 (0: no splitting)")
    stop = threading.Event()
    stop_on_signals(stop)
    base = Path(out)
    part = 0

    def path() -> Path:
        return base if not (split_mb or split_s) else base.with_name(f"{base.stem}-{part:03d}{base.suffix}")

    prepare_file(str(path()), force)
    lock = threading.Lock()
    started = time.monotonic()

    def on_message(k: str, payload: bytes) -> None:
        with lock:
            current.write(k, payload)

    def close_current() -> None:
        with lock:
            current.close()

    with ExitStack() as stack:  # closed in reverse: barrier, tap (it hands over all it got), file, session
        session = stack.enter_context(open_session("client", connect=[connect]))
        current = Recorder(path())
        stack.callback(close_current)  # the file of the moment, after the tap has handed over
        stack.enter_context(Tap(session, key, on_message))
        stack.enter_context(declare_barrier(session, "fs/*/*/barrier/record"))  # stages flush to us on exit
        print(f"recording {key} from {connect} to {path()} (Ctrl-C stops)", flush=True)
        while not stop.wait(0.5):
            due = (split_mb and current.bytes >= split_mb * 1e6) or (split_s and time.monotonic() - started >= split_s)
            if due:
                with lock:
                    current.close()
                    part += 1
                    current = Recorder(path())
                    started = time.monotonic()
                print(f"recording continues in {path()}", flush=True)
    print(f"recorded {current.messages} messages to {path()}", flush=True)
    return 0
