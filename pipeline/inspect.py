"""``flapstitch inspect FILE``: what a recording holds, also when it was cut short by a crash."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipeline.errors import UserError
from pipeline.recording import Recorded, read

PER_FRAME = ("/frame", "/attitude", "/registration", "/update")


def _gaps(msgs: list[Recorded]) -> list[int]:
    """Seqs missing below the highest seq of a per-frame stream."""
    seqs = {m.sequence for m in msgs}
    return [s for s in range(max(seqs) + 1) if s not in seqs] if seqs else []


def _span(ranges: list[int]) -> str:
    """[3, 4, 5, 9] -> '3-5, 9'."""
    out, start, prev = [], None, None
    for s in ranges + [None]:
        if start is not None and (s is None or s != prev + 1):
            out.append(f"{start}-{prev}" if prev != start else str(start))
            start = None
        if s is not None and start is None:
            start = s
        prev = s
    return ", ".join(out)


def summary(path: str) -> dict[str, Any]:
    rec = read(path)
    topics: dict[str, Any] = {}
    for topic, msgs in sorted(rec.topics().items()):
        per_frame = topic.endswith(PER_FRAME) and not topic.endswith("/foxglove")
        # a stream's rate is its frames' (capture stamps, the publish time); anything else's, as it was logged
        t = [m.publish_time if per_frame else m.log_time for m in msgs]
        span = (max(t) - min(t)) / 1e9 if len(t) > 1 else 0.0
        info: dict[str, Any] = {"schema": msgs[0].schema, "encoding": msgs[0].encoding, "messages": len(msgs),
                                "bytes": sum(len(m.data) for m in msgs),
                                "rate_hz": round((len(msgs) - 1) / span, 2) if span > 0 else None}
        if per_frame:
            gaps = _gaps(msgs)
            info["seq_range"] = [min(m.sequence for m in msgs), max(m.sequence for m in msgs)]
            info["seq_gaps"] = len(gaps)
            if gaps:
                info["missing"] = _span(gaps)
        topics[topic] = info
    configs = {k.split("/", 1)[1]: v for k, v in rec.metadata.items() if k.startswith("config/")}  # every variant's
    return {"file": str(rec.path), "complete": rec.complete, "stopped": rec.stopped,
            "messages": len(rec.messages), "topics": topics, "configs": configs,
            "metadata": {k: v for k, v in rec.metadata.items() if not k.startswith("config/")}}


def inspect(path: str, as_json: bool = False) -> int:
    if Path(path).is_file() and Path(path).stat().st_size == 0:
        raise UserError(f"{path} is empty (0 bytes): nothing was recorded in it")
    s = summary(path)
    if as_json:
        print(json.dumps(s, indent=2))
        return 0
    state = "complete" if s["complete"] else f"INCOMPLETE ({s['stopped']}); recovered what was readable"
    print(f"{s['file']}: {s['messages']} messages, {state}")
    w = max((len(t) for t in s["topics"]), default=10)
    print(f"{'topic':{w}}  {'messages':>8} {'MB':>8} {'rate Hz':>8}  seqs / gaps  schema")
    for topic, i in s["topics"].items():
        seqs = (f"{i['seq_range'][0]}-{i['seq_range'][1]} / {i['seq_gaps']}" if "seq_range" in i else "-")
        rate = f"{i['rate_hz']:.1f}" if i["rate_hz"] else "-"
        print(f"{topic:{w}}  {i['messages']:8d} {i['bytes'] / 1e6:8.2f} {rate:>8}  {seqs:11}  {i['schema']}")
        if i.get("missing"):
            print(f"{'':{w}}  missing seqs: {i['missing']}")
    for name, c in sorted(s["configs"].items()):
        print(f"config {name}: {c.get('impl', '')} v{c.get('version', '')} {c.get('config', '')}")
    for name, m in sorted(s["metadata"].items()):
        print(f"metadata {name}: {json.dumps(m)}")
    return 0
