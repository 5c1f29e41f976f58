"""MCAP recording and replay: bit-identical outputs whatever the rate, the scheduling and the instance
count; a changed parameter changes only what depends on it; a recording cut by SIGKILL is readable and
replays; previews decode with the published Foxglove schema."""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

from conftest import AIRPLANE, ROOT, SAMPLE, flapstitch, need, run_cli
from pipeline.recording import read

SHIPPED = ROOT / "recordings" / "airplane01-120.mcap"


def stitch(out: Path, *args: str, source: Path = SAMPLE) -> Path:
    r = run_cli("stitch", str(source), "-o", str(out), *args)
    assert r.returncode == 0, r.stderr
    return out


def replay(rec: Path, out: Path, *args: str) -> tuple[int, str, dict]:
    r = run_cli("replay", str(rec), "-o", str(out), *args)
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, r.stdout, json.loads((out / "summary.json").read_text()) if r.returncode in (0, 1) else {}


def explain(*runs: Path) -> str:
    """What a failed comparison needs: each run's failed frames, losses and the stage logs' complaints."""
    lines = []
    for run in runs:
        failed = [ln for ln in (run / "transforms.jsonl").read_text().splitlines() if '"failed"' in ln] \
            if (run / "transforms.jsonl").exists() else []
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
        losses = {k: {c: v["counters"].get(c, 0) for c in ("missing", "rejected", "duplicates")}
                  for k, v in summary.get("stages", {}).items()}
        complaints = [ln for log in sorted((run / "logs").glob("*.log")) for ln in log.read_text().splitlines()
                      if ln.strip()][:20]
        lines += [f"{run}: failed frames {failed[:5]}", f"  losses {losses}", *[f"  log: {c}" for c in complaints]]
    return "\n".join(lines)


def same_outputs(a: Path, b: Path) -> None:
    assert (a / "transforms.jsonl").read_bytes() == (b / "transforms.jsonl").read_bytes()
    ma, mb = cv2.imread(str(a / "mosaic.png")), cv2.imread(str(b / "mosaic.png"))
    assert ma.shape == mb.shape and np.array_equal(ma, mb)


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory) -> Path:
    return stitch(tmp_path_factory.mktemp("stitch") / "run")


def test_the_recording_holds_every_message_every_stage_published(sample_run):
    summary = json.loads((sample_run / "summary.json").read_text())
    recorded: dict[str, int] = {}
    for m in read(sample_run / "recording.mcap").messages:
        parts = m.topic.split("/")
        if len(parts) == 5:  # fs/run/variant/stage/output: outputs and ends of stream, not statuses
            recorded[parts[3]] = recorded.get(parts[3], 0) + 1
    published = {k.split("/")[0]: v["counters"]["published"] for k, v in summary["stages"].items()}
    assert published["mosaic"] > 120 and recorded == published


def test_replay_verify_reproduces_the_stitch_bit_for_bit(sample_run, tmp_path):
    code, out, summary = replay(sample_run / "recording.mcap", tmp_path / "max", "--verify")
    assert code == 0, out + explain(sample_run, tmp_path / "max")
    assert "all identical" in out and summary["verify"]["compared"] > 400
    same_outputs(sample_run, tmp_path / "max")
    assert summary["stages"]["mosaic/0"]["counters"]["compare_moved"] == 0  # the A/B picture: nothing moved


def test_paced_and_unpaced_replays_give_identical_outputs(sample_run, tmp_path):
    code, _, paced = replay(sample_run / "recording.mcap", tmp_path / "paced", "--rate", "1", "--verify")
    assert code == 0
    assert paced["wall_s"] >= 119 / 25  # really paced by the capture stamps (120 frames at 25 fps)
    same_outputs(sample_run, tmp_path / "paced")


def test_replay_from_register_reuses_the_recorded_denoised_frames(sample_run, tmp_path):
    code, out, summary = replay(sample_run / "recording.mcap", tmp_path / "reg", "--from", "register", "--verify")
    assert code == 0, out
    assert "denoise/0" not in summary["stages"] and "register/0" in summary["stages"]
    same_outputs(sample_run, tmp_path / "reg")


def test_a_changed_parameter_changes_only_what_depends_on_it(sample_run, tmp_path):
    # the blocks' refinement: the photometric one (the default) lands the frames within a pixel of where the
    # recorded run put them whatever the search, so compare.png would outline nothing
    code, out, summary = replay(sample_run / "recording.mcap", tmp_path / "full", "--verify",
                                "--set", "register.search=full", "--set", "mosaic.refine_fit=blocks")
    assert code == 1
    differing = summary["verify"]["differing_topics"]
    assert any(t.endswith("register/registration") for t in differing)
    assert not any("/denoise/" in t for t in differing)
    assert "register/registration seq 1: field .H" in summary["verify"]["first_difference"]
    # compare.png: the recorded run's mosaic beside this one, the frames placed furthest apart outlined
    counters = summary["stages"]["mosaic/0"]["counters"]
    assert counters["compare_moved"] > 0 and counters["compare_max_px"] >= 1 and "compare: " in out
    pic = cv2.imread(str(tmp_path / "full" / "compare.png"))
    assert pic is not None and pic.shape[0] == 720 and pic.shape[1] > 2 * 720


def test_two_register_instances_give_the_same_outputs_as_one(sample_run, tmp_path):
    two = stitch(tmp_path / "two", "--instances", "register=2")
    summary = json.loads((two / "summary.json").read_text())
    assert {"register/0", "register/1"} <= set(summary["stages"])
    assert summary["stages"]["register/0"]["counters"]["processed"] == 60
    same_outputs(sample_run, two)


def test_airplane01_stitch_then_replay_verify(tmp_path):
    run = stitch(tmp_path / "run", "--record", "lean", source=need(AIRPLANE))
    code, out, _ = replay(run / "recording.mcap", tmp_path / "replay", "--verify")
    assert code == 0, out + explain(run, tmp_path / "replay")
    same_outputs(run, tmp_path / "replay")


def test_a_recording_cut_by_sigkill_is_inspected_and_replayed(tmp_path):
    out = tmp_path / "killed"
    proc = flapstitch("stitch", str(SAMPLE), "-o", str(out))
    mcap = out / "recording.mcap"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not mcap.exists() or mcap.stat().st_size < 4_000_000):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # the recorder lives in the stitch process
    proc.wait(10)
    r = run_cli("inspect", str(mcap), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["complete"] is False and info["messages"] > 20
    frames = info["topics"]["fs/stitch/main/capture/frame"]["messages"]
    placed = info["topics"].get("fs/stitch/main/mosaic/update", {"messages": 0})["messages"]
    assert frames > 0 and placed < 120  # killed mid-run (capture may run a window ahead of the mosaic)
    assert info["topics"]["fs/stitch/main/capture/frame"]["rate_hz"] == 25.0  # the clip's, not the recorder's
    assert "fs/stitch/main/mosaic/eos" not in info["topics"]
    human = run_cli("inspect", str(mcap))
    assert "INCOMPLETE" in human.stdout and "recovered" in human.stdout
    code, text, summary = replay(mcap, tmp_path / "replay", "--verify", "--allow-partial")
    assert code == 0, text
    assert 0 < summary["frames_in"] <= frames and summary["frames_placed"] == summary["frames_in"]
    assert summary["recording_complete"] is False


def test_previews_decode_with_the_published_foxglove_schema(sample_run):
    with open(sample_run / "recording.mcap", "rb") as fh:
        reader = make_reader(fh)
        images = [(schema, channel, msg) for schema, channel, msg in reader.iter_messages()
                  if schema is not None and schema.name == "foxglove.CompressedImage"]
    assert len(images) >= 4
    schema, channel, msg = images[-1]
    assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
    fds = FileDescriptorSet.FromString(schema.data)
    assert "foxglove/CompressedImage.proto" in [f.name for f in fds.file]
    img = CompressedImage.FromString(msg.data)
    assert img.format == "jpeg" and img.timestamp.ToNanoseconds() == msg.publish_time
    pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
    assert pixels is not None and pixels.shape[1] > 320


def test_the_shipped_sample_recording_replays(tmp_path):
    info = read(SHIPPED)
    assert info.complete and SHIPPED.stat().st_size < 5_000_000
    code, out, summary = replay(SHIPPED, tmp_path / "replay", "--verify")
    assert code in (0, 1), out  # 1 would mean another CPU computed different floats: reported, not hidden
    assert summary["frames_placed"] == 120 and "verify: " in out


def test_record_command_records_a_running_pipeline_until_ctrl_c(router, tmp_path):
    from pipeline.session import open_session
    from schemas import EndOfStream, encode
    target = tmp_path / "live.mcap"
    rec = flapstitch("record", "-o", str(target), "--connect", router, "--key", "fs/t-record/**")
    try:
        assert "recording fs/t-record/**" in rec.stdout.readline()
        time.sleep(1.0)
        s = open_session("client", connect=[router])
        for i in range(5):
            s.put("fs/t-record/main/capture/eos", encode(EndOfStream(stage="capture", instance="0", count=i)))
            s.put("fs/other/main/capture/eos", encode(EndOfStream(stage="capture", instance="0", count=i)))
        time.sleep(1.0)
        s.close()
    finally:
        rec.send_signal(signal.SIGINT)
        rec.wait(20)
    assert rec.returncode == 0
    got = read(target)
    assert got.complete and [m.topic for m in got.messages] == ["fs/t-record/main/capture/eos"] * 5


def test_a_recorder_that_is_never_closed_leaves_what_it_wrote_up_to_its_last_flush(tmp_path):
    """What a recorder killed mid-run leaves behind: the chunk in progress is closed every ``flush_s`` (mcap's
    Writer.flush), so the file holds every message up to then although the chunk was far from full."""
    from pipeline.recorder import Recorder
    from schemas import EndOfStream, encode
    path = tmp_path / "open.mcap"
    recorder = Recorder(path, chunk_size=64 << 20, flush_s=0.2)
    eos = [encode(EndOfStream(stage="capture", instance="0", count=i)) for i in range(8)]
    for payload in eos[:5]:
        recorder.write("fs/t/main/capture/eos", payload)
    time.sleep(0.3)
    recorder.write("fs/t/main/capture/eos", eos[5])  # the first write after flush_s closes the chunk
    recorder.write("fs/t/main/capture/eos", eos[6])  # in the next chunk, not written out yet
    got = read(path)  # as SIGKILL leaves it: no footer
    assert not got.complete and [m.data for m in got.messages] == eos[:6]
    recorder.close()
    assert [m.data for m in read(path).messages] == eos[:7]
