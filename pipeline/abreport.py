"""The report of ``flapstitch ab``: per variant, frames placed and failed (by reason), ms per frame per stage
(p50/p95), search points per block, photometric agreement of neighbours (1 and 30 frames apart: zero-mean
NCC of the band-passed overlap the two placements claim, ``stages.register.core.overlap_ncc``), map size and,
for a simulated flight, corner error against the truth; pictures: the mosaics side by side, a difference
view of each variant against the first, and per-frame plots."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.recording import Recording, read
from schemas import DecodeError, FrameTiming, Registration, decode
from stages.geometry import grey
from stages.imagemsg import ImageError, to_array
from stages.mosaic.compare import corner_shift, placement_shifts, side_by_side
from stages.register.core import normalise_pair, overlap_fraction, overlap_ncc

COLOURS = [(200, 80, 0), (0, 140, 255), (60, 170, 60), (180, 0, 180), (0, 0, 220), (120, 120, 0)]


def _placements(folder: Path) -> tuple[dict[int, np.ndarray], dict[str, int], int]:
    """seq -> H (frame pixels -> mosaic.png pixels) of the placed frames; failures by reason; frames."""
    placed, failed, total = {}, {}, 0
    path = folder / "transforms.jsonl"
    if not path.is_file():
        return placed, failed, 0
    for line in path.read_text().splitlines():
        r = json.loads(line)
        total += 1
        if r["H"] is not None:
            placed[r["seq"]] = np.reshape(r["H"], (3, 3))
        else:
            why = r["reason"].split(":")[0].split(";")[0].strip()[:60] or "failed"
            failed[why] = failed.get(why, 0) + 1
    return placed, failed, total


def _frames(rec: Recording, key: str, typ, n: int) -> list[np.ndarray | None]:
    """The grey pixels of the recording's source frames (None where a frame has none)."""
    out: list[np.ndarray | None] = [None] * n
    for m in rec.messages:
        if m.topic == key and m.sequence < n:
            try:
                f = decode(m.data, typ)
                out[m.sequence] = grey(to_array(f.image)) if f.image is not None else None
            except (DecodeError, ImageError):
                continue
    return out


def agreement(H: dict[int, np.ndarray], frames: list[np.ndarray | None], gap: int) -> tuple[float | None, int]:
    """Mean NCC of the band-passed overlaps of frames ``gap`` apart as their placements put them (pairs
    whose placements claim < 15 % overlap left out), and the pairs measured."""
    vals = []
    for i in range(len(frames) - gap):
        if i not in H or i + gap not in H or frames[i] is None or frames[i + gap] is None:
            continue
        rel = np.linalg.inv(H[i]) @ H[i + gap]
        rel = rel / rel[2, 2]
        if not np.isfinite(rel).all() or overlap_fraction(rel, frames[i].shape) < 0.15:
            continue
        x, y = normalise_pair(frames[i], frames[i + gap])
        vals.append(overlap_ncc(x, y, rel)[0])
    return (round(float(np.mean(vals)), 4) if vals else None), len(vals)


def truth_of(rec: Recording, n: int) -> list[np.ndarray] | None:
    """Frame k -> frame 0 pixels of a simulated flight (``synthetic:`` source), or None."""
    spec = rec.metadata.get("run", {}).get("source", "")
    if not spec.startswith("synthetic:"):
        return None
    from stages.capture.simulate import Flight
    from stages.capture.sources import synthetic
    cfg, map_img = synthetic(spec)
    flight = Flight(cfg, map_img)
    G0 = np.linalg.inv(flight.frame_to_map(0))
    return [G0 @ flight.frame_to_map(k) for k in range(n)]


def corner_errors(H: dict[int, np.ndarray], truth: list[np.ndarray], shape: tuple[int, int]) -> list[float | None]:
    if 0 not in H:
        return [None] * len(truth)
    H0 = np.linalg.inv(H[0])
    return [round(corner_shift(H0 @ H[k], truth[k], shape), 3) if k in H else None for k in range(len(truth))]


def _plot(series: dict[str, list[float | None]], title: str, unit: str, size: tuple[int, int] = (900, 300)
          ) -> np.ndarray:
    """A line plot of per-frame values, one colour per variant (gaps where a value is missing)."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    vals = [v for s in series.values() for v in s if v is not None and np.isfinite(v)]
    top = max(vals, default=1.0) or 1.0
    n = max((len(s) for s in series.values()), default=1)
    x0, y0, x1, y1 = 60, 30, w - 10, h - 30
    cv2.rectangle(img, (x0, y0), (x1, y1), (180, 180, 180), 1)
    cv2.putText(img, f"{title} ({unit}; max {top:.3g})", (x0, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, (name, s) in enumerate(series.items()):
        c = COLOURS[i % len(COLOURS)]
        pts = [(int(x0 + (x1 - x0) * k / max(1, n - 1)), int(y1 - (y1 - y0) * v / top)) if v is not None else None
               for k, v in enumerate(s)]
        for a, b in zip(pts, pts[1:]):
            if a and b:
                cv2.line(img, a, b, c, 1, cv2.LINE_AA)
        cv2.putText(img, name, (x0 + 8 + 90 * i, y1 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, c, 1, cv2.LINE_AA)
    return img


def frame_times(rec: Recording, run: str, variant: str, stages: list[str], n: int
                ) -> dict[str, list[float | None]]:
    """Per stage instance (``stage/instance``) of ``variant``: ms spent on each seq (None where it said
    nothing), from its FrameTiming messages (``<stage>/<instance>/timing``); a seq done twice (a restart) keeps
    its last time."""
    prefix = f"fs/{run}/{variant}/"
    out: dict[str, list[float | None]] = {}
    for m in rec.messages:
        parts = m.topic[len(prefix):].split("/") if m.topic.startswith(prefix) else []
        if len(parts) != 3 or parts[2] != "timing" or parts[0] not in stages:
            continue
        try:
            t = decode(m.data, FrameTiming)
        except DecodeError:
            continue
        if t.seq < n:
            out.setdefault(f"{t.stage}/{t.instance}", [None] * n)[t.seq] = t.ms
    return dict(sorted(out.items()))


def _percentiles(xs: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in xs if x is not None], float)
    if not len(v):
        return {"ms_p50": None, "ms_p95": None, "frames": 0}
    p50, p95 = np.percentile(v, [50, 95])
    return {"ms_p50": round(float(p50), 3), "ms_p95": round(float(p95), 3), "frames": int(len(v))}


def _stats(xs: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in xs if x is not None], float)
    if not len(v):
        return {"median": None, "p95": None, "end": None}
    return {"median": round(float(np.median(v)), 3), "p95": round(float(np.percentile(v, 95)), 3),
            "end": xs[-1]}


def write_report(out: Path, rec: Recording, ns, variants, upstream: list[str], n: int, wall: float,
                 partial: str | None = None) -> dict[str, Any]:
    """report.md and its pictures; ``partial``: why the recording covers less than its run (None: all of it)."""
    new = read(out / "recording.mcap")
    source = next(nd for nd in variants[0].graph.sources)
    frames = _frames(rec, ns.key(source.name, source.cls.stream_output),
                     source.cls.outputs[source.cls.stream_output], n)
    shape = next((f.shape[:2] for f in frames if f is not None), (1, 1))
    truth = truth_of(rec, n)
    doc: dict[str, Any] = {"recording": str(rec.path), "frames": n, "replayed_from": variants[0].stages[:1],
                           "upstream_replayed": upstream, "wall_s": round(wall, 1), "partial": partial,
                           "variants": {}}
    placements, mosaics, errors, times = {}, {}, {}, {}
    for v in variants:
        H, failed, total = _placements(out / v.name)
        placements[v.name] = H
        img = cv2.imread(str(out / v.name / "mosaic.png"))
        mosaics[v.name] = img
        times[v.name] = frame_times(new, ns.run, v.name, v.stages, n)
        timing = {k: _percentiles(t) for k, t in times[v.name].items()}
        points = []
        for stage in v.stages:
            for output, typ in v.graph[stage].cls.outputs.items():
                if typ is Registration:
                    key = f"fs/{ns.run}/{v.name}/{stage}/{output}"
                    points += [decode(m.data, Registration).search_points for m in new.messages if m.topic == key]
        entry = {"label": v.label, "outcome": v.outcome, "stages": v.stages, "frames_placed": len(H),
                 "frames_failed": total - len(H) if total else None, "failed_by_reason": failed,
                 "ms_per_frame": timing,
                 "search_points_per_block": round(float(np.mean(points)), 2) if points else None,
                 "ncc_neighbours": agreement(H, frames, 1)[0], "ncc_gap30": agreement(H, frames, 30)[0],
                 "map_size": [int(img.shape[1]), int(img.shape[0])] if img is not None else None}
        if truth is not None:
            errors[v.name] = corner_errors(H, truth, shape)
            entry["corner_error_px"] = _stats(errors[v.name])
        doc["variants"][v.name] = entry
    _pictures(out, variants, placements, mosaics, errors, shape, doc)
    _time_plots(out, times, variants[0].graph.names, doc)
    (out / "report.md").write_text(_markdown(doc))
    return doc


def _pictures(out: Path, variants, placements, mosaics, errors, shape, doc) -> None:
    names = [v.name for v in variants]
    panels = []
    for v in variants:
        img = mosaics[v.name]
        if img is None:
            img = np.full((480, 480, 3), 230, np.uint8)
            cv2.putText(img, v.outcome[:40], (10, 240), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 200), 1, cv2.LINE_AA)
        k = 480 / img.shape[0]
        p = cv2.resize(img, (max(1, round(img.shape[1] * k)), 480), interpolation=cv2.INTER_AREA)
        cv2.rectangle(p, (0, 0), (p.shape[1], 26), (0, 0, 0), -1)
        cv2.putText(p, f"{v.name}: {v.label}"[:60], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        panels += [p, np.full((480, 8, 3), 255, np.uint8)]
    cv2.imwrite(str(out / "mosaics.png"), np.hstack(panels[:-1]))
    pictures = ["mosaics.png"]
    a = names[0]
    shifts = {}
    for b in names[1:]:
        if mosaics[a] is None or mosaics[b] is None:
            continue
        d = placement_shifts(placements[a], placements[b], shape)
        shifts[b] = [round(d[k], 3) if k in d else None for k in range(doc["frames"])]
        worst = sorted((s for s in d if d[s] > 1.0), key=lambda s: -d[s])[:5]
        pic = side_by_side(mosaics[a], mosaics[b], placements[a], placements[b], shape, worst,
                           (f"{a}: {doc['variants'][a]['label']}", f"{b}: {doc['variants'][b]['label']}; "
                            f"{sum(x > 1.0 for x in d.values())} frames > 1 px apart"))
        cv2.imwrite(str(out / f"diff_{a}_{b}.png"), pic)
        pictures.append(f"diff_{a}_{b}.png")
        doc["variants"][b][f"placement_shift_vs_{a}_px"] = _stats(shifts[b])
    plots = []
    if shifts:
        plots.append(_plot(shifts, f"placement difference to {a}, per frame", "px"))
    if errors:
        plots.append(_plot(errors, "corner error against the truth, per frame", "px"))
    if plots:
        cv2.imwrite(str(out / "frames.png"), np.vstack(plots))
        pictures.append("frames.png")
    doc["pictures"] = pictures


def _time_plots(out: Path, times: dict[str, dict[str, list[float | None]]], order: list[str],
                doc: dict[str, Any]) -> None:
    """times.png: ms per frame, one plot per stage instance (in the graph's order), one line per variant (the
    series ms_per_frame's percentiles are taken from)."""
    rank = {s: i for i, s in enumerate(order)}
    keys = sorted({k for t in times.values() for k in t}, key=lambda k: (rank.get(k.split("/")[0], len(rank)), k))
    plots = [_plot({v: t[k] for v, t in times.items() if k in t}, f"{k}: processing time per frame", "ms")
             for k in keys]
    if plots:
        cv2.imwrite(str(out / "times.png"), np.vstack(plots))
        doc["pictures"].append("times.png")


def _cell(value: float | None) -> str:
    return "-" if value is None else str(value)  # no pair that far apart was placed


def _markdown(doc: dict[str, Any]) -> str:
    vs = doc["variants"]
    lines = [f"# A/B: {doc['recording']}", "",
             f"{doc['frames']} frames; recorded outputs of {', '.join(doc['upstream_replayed'])} re-published into "
             f"every variant; wall {doc['wall_s']} s (all variants at once).", ""]
    if doc["partial"]:
        lines += [f"**Incomplete**: {doc['partial']}; the comparison covers what it holds.", ""]
    lines += ["| variant | settings | outcome | placed | failed (by reason) | search points/block | NCC neighbours | "
              "NCC gap 30 | map | corner error median / p95 / end px |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, e in vs.items():
        failed = ", ".join(f"{k}: {c}" for k, c in e["failed_by_reason"].items()) or "0"
        ce = e.get("corner_error_px")
        err = f"{ce['median']} / {ce['p95']} / {ce['end']}" if ce else "(no ground truth)"
        size = "x".join(map(str, e["map_size"])) if e["map_size"] else "-"
        lines.append(f"| {name} | {e['label']} | {e['outcome']} | {e['frames_placed']} | {failed} | "
                     f"{e['search_points_per_block']} | {_cell(e['ncc_neighbours'])} | {_cell(e['ncc_gap30'])} | "
                     f"{size} | {err} |")
    lines += ["", "ms per frame (p50 / p95), per stage instance:", "", "| variant | " + " | ".join(
        sorted({k for e in vs.values() for k in e["ms_per_frame"]})) + " |"]
    cols = sorted({k for e in vs.values() for k in e["ms_per_frame"]})
    lines.append("|---" * (len(cols) + 1) + "|")
    for name, e in vs.items():
        cells = [f"{e['ms_per_frame'][c]['ms_p50']} / {e['ms_per_frame'][c]['ms_p95']}" if c in e["ms_per_frame"]
                 else "-" for c in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [""] + [f"![{p}]({p})" for p in doc.get("pictures", [])]
    return "\n".join(lines) + "\n"
