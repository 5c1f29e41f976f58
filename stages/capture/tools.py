"""``flapstitch simulate SPEC -o DIR``: a simulated flight written as frames plus ground truth."""
from __future__ import annotations

import dataclasses
import json

import cv2

from pipeline.errors import UserError
from pipeline.outputs import prepare_dir
from pipeline.progress import Progress
from stages.capture import simulate, sources
from stages.geometry import matrix_list


FLIGHT_OUTPUTS = ("frames", "gt.jsonl", "attitude.csv", "map.png", "flight.json")


def write_flight(spec: str, out: str, force: bool = False) -> dict:
    """DIR/frames/NNNNNN.png, DIR/gt.jsonl (per frame: seq, stamp_ns, H frame->map pixels row-major, q
    w,x,y,z), DIR/attitude.csv (t_ns,qw,qx,qy,qz at the log rate), DIR/map.png and DIR/flight.json."""
    try:
        cfg, map_img = sources.synthetic(spec if spec.startswith("synthetic:") else "synthetic:" + spec)
    except sources.SourceError as exc:
        raise UserError(str(exc)) from None
    root = prepare_dir(out, force, outputs=FLIGHT_OUTPUTS)
    frames_dir = root / "frames"
    frames_dir.mkdir()
    flight = simulate.Flight(cfg, map_img)
    progress = Progress("simulate", cfg.frames)
    with open(root / "gt.jsonl", "w") as gt:
        for f in flight.frames():
            if not cv2.imwrite(str(frames_dir / f"{f.seq:06d}.png"), f.image):
                raise UserError(f"cannot write {frames_dir}")
            gt.write(json.dumps({"seq": f.seq, "stamp_ns": f.stamp_ns, "file": f"frames/{f.seq:06d}.png",
                                 "H": matrix_list(f.H, digits=12),
                                 "q": [round(float(v), 12) for v in f.q]}) + "\n")
            progress.update(f.seq + 1)
    progress.close()
    with open(root / "attitude.csv", "w") as fh:
        fh.write("t_ns,qw,qx,qy,qz\n")
        for t, q in flight.attitude_log():
            fh.write(f"{t},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f},{q[3]:.9f}\n")
    cv2.imwrite(str(root / "map.png"), flight.map)
    info = {"spec": spec, "config": dataclasses.asdict(cfg), "K": flight.K.tolist()}
    (root / "flight.json").write_text(json.dumps(info, indent=2) + "\n")
    return info
