"""The graph as data and the small stage contract: graph errors are one line, the runner's contract (in
process, through ``pipeline.testing``), and the README's ``sharpen`` example run from a folder outside the
project through ``stitch`` and ``replay --verify``."""
from __future__ import annotations

import json
import re
import subprocess

import cv2
import msgspec
import numpy as np
import pytest

from conftest import ROOT, SAMPLE, run_cli
from pipeline.errors import UserError
from pipeline.graph import lean_skip, load, parse
from pipeline.testing import run_stage
from schemas import Frame, Image
from stages.denoise.stage import DenoiseStage
from stages.fuse.stage import FuseStage
from stages.imagemsg import from_array
from stages.register.stage import RegisterStage

DEFAULT = {"capture": {}, "denoise": {"frame": "capture/frame"}, "register": {"frame": "denoise/frame"},
           "fuse": {"frame": "denoise/frame", "registration": "register/registration"},
           "mosaic": {"frame": "fuse/frame"}}


LOOP = {"impl": "stages.denoise.stage:DenoiseStage", "frame": "denoise/frame"}


def with_(**changes) -> dict:
    doc = {k: dict(v) for k, v in DEFAULT.items()}
    for name, table in changes.items():
        doc[name] = table
    return doc


def test_the_default_graph_is_the_pipeline_in_topological_order():
    g = load()
    assert g.names == ["capture", "denoise", "register", "fuse", "mosaic"]
    assert [n.name for n in g.sources] == ["capture"] and [n.name for n in g.sinks] == ["mosaic"]
    assert g["fuse"].wiring() == ["frame=denoise/frame", "registration=register/registration"]
    assert lean_skip(g) == ("/denoise/frame", "/fuse/frame")
    # written in any order, the start order is the same; a dump reads back as the same graph
    shuffled = dict(reversed(list(DEFAULT.items())))
    assert parse(shuffled, "t").names == g.names
    import tomllib
    assert parse(tomllib.loads(g.dump()), "t") == parse(tomllib.loads(g.dump()), "t")
    assert parse(tomllib.loads(g.dump()), "t").to_doc() == g.to_doc()


@pytest.mark.parametrize("doc, words", [
    (with_(denoise={"frame": "x/frame"}, x=LOOP), "has a cycle: "),
    (with_(register={"fram": "denoise/frame"}), "register has no input port 'fram' (its ports: frame)"),
    (with_(register={}), "register.frame is not wired"),
    (with_(register={"frame": "denoize/frame"}), "no stage 'denoize' in the graph"),
    (with_(register={"frame": "denoise/frames"}), "denoise has no output 'frames' (its outputs: frame)"),
    (with_(register={"frame": "denoise"}), "give the upstream \"stage/output\""),
    (with_(mosaic={"frame": "denoise/frame"}), "mosaic.frame takes FusedFrame, but denoise/frame is Frame"),
    (with_(sharpen={"frame": "denoise/frame"}), "unknown stage 'sharpen'; built-in stages are"),
    (with_(sharpen={"impl": "nosuch.module:Sharpen"}), "cannot load stage implementation nosuch.module:Sharpen"),
    (with_(sharpen={"impl": "stages.registry:STAGES"}), "is not a flapstitch Stage class"),
    (with_(register="denoise/frame"), "a stage is a table of its input ports"),
])
def test_a_bad_graph_is_a_one_line_error_naming_what_is_wrong(doc, words):
    with pytest.raises(UserError) as exc:
        parse(doc, "g.toml")
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_the_cycle_is_named():
    with pytest.raises(UserError) as exc:
        parse(with_(denoise={"frame": "x/frame"}, x=LOOP), "g")
    assert str(exc.value).endswith("cycle: x -> denoise -> x") or str(exc.value).endswith("cycle: denoise -> x -> denoise")


def test_a_splice_rewires_every_consumer_of_the_edge_and_a_base_adds_to_the_default():
    g = parse({"base": "default", "extra": {"impl": "stages.denoise.stage:DenoiseStage", "splice": "denoise/frame"}},
              "g")
    assert g.names == ["capture", "denoise", "extra", "register", "fuse", "mosaic"]
    assert g["extra"].wiring() == ["frame=denoise/frame"]
    assert g["register"].wiring() == ["frame=extra/frame"]
    assert g["fuse"].wiring() == ["frame=extra/frame", "registration=register/registration"]


def test_the_cli_says_what_is_wrong_with_a_graph_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "default"\nregister.frame = "fuse/frame"\n')
    r = run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "out"), "--graph", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "register.frame takes Frame, but fuse/frame is FusedFrame" in r.stderr
    r = run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "out"), "--graph", str(tmp_path / "none.toml"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr


# ---- the contract, in process --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    cap = cv2.VideoCapture(str(SAMPLE))
    out = []
    for seq in range(8):
        ok, img = cap.read()
        assert ok
        out.append(Frame(stream="cam0", seq=seq, stamp_ns=seq * 40_000_000, source=f"s#{seq}",
                         image=from_array(img, "jpeg")))
    return out


def test_the_runner_fails_a_seq_whose_input_never_came_or_does_not_decode(frames):
    broken = msgspec.structs.replace(frames[3], image=Image(width=frames[3].image.width,
                                                            height=frames[3].image.height, encoding="jpeg",
                                                            data=frames[3].image.data[:200]))
    given = [("frame", f) for f in frames if f.seq != 2] + [("frame", broken)]
    given = [g for g in given if g[1] is not frames[3]]
    out = run_stage(DenoiseStage, {}, given)
    assert [(m.seq, m.status) for m in out.of("frame")] == [(0, "ok"), (1, "ok"), (2, "failed"), (3, "failed"),
                                                             (4, "ok"), (5, "ok"), (6, "ok"), (7, "ok")]
    got = out.of("frame")
    assert got[2].reason == "input frame never arrived" and "jpeg" in got[3].reason
    assert got[3].stream == "cam0" and got[3].source == "s#3" and got[3].stamp_ns == frames[3].stamp_ns
    assert out.counters == {"failed": 2}
    # register pairs past the failed frames; fuse fails the frames register could not use, with their reason
    regs = run_stage(RegisterStage, {}, out)
    assert [r.status for r in regs.of("registration")] == ["ok", "ok", "failed", "failed", "ok", "ok", "ok", "ok"]
    assert regs.of("registration")[4].reference_seq == 1
    fused = run_stage(FuseStage, {}, out + regs)
    assert [f.status for f in fused.of("frame")][2:4] == ["failed", "failed"]
    assert fused.of("frame")[2].reason == "input frame never arrived"


def test_sharded_instances_observe_the_seqs_they_do_not_own_and_give_the_same_outputs(frames):
    denoised = run_stage(DenoiseStage, {}, [("frame", f) for f in frames])
    one = run_stage(RegisterStage, {}, denoised).of("registration")
    shards = [run_stage(RegisterStage, {}, denoised, index=i, count=3).of("registration") for i in range(3)]
    merged = sorted((r for s in shards for r in s), key=lambda r: r.seq)
    assert [msgspec.to_builtins(r) for r in merged] == [msgspec.to_builtins(r) for r in one]
    assert [r.seq for r in shards[1]] == [1, 4, 7]


# ---- the README's sharpen example ------------------------------------------------------------------------
def readme_block(marker: str) -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(rf"<!-- {re.escape(marker)} -->\n```\w+\n(.*?)```", text, re.S)
    assert m, f"README has no {marker} block"
    return m.group(1)


def test_the_readme_sharpen_stage_is_small():
    code = readme_block("sharpen.py")
    adapter = code[code.index("class Sharpen"):].strip().splitlines()
    assert len(adapter) <= 15, adapter
    graph = [line for line in readme_block("sharpen.toml").splitlines() if line and not line.startswith("base")]
    assert len(graph) == 1


def _status() -> str:
    try:
        return subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True,
                              timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def test_the_readme_sharpen_example_runs_through_stitch_and_replay_verify(tmp_path, frames):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "sharpen.py").write_text(readme_block("sharpen.py"))
    (folder / "sharpen.toml").write_text(readme_block("sharpen.toml"))
    before = _status()
    out = tmp_path / "sharp"
    r = run_cli("stitch", str(SAMPLE), "-o", str(out), "--graph", str(folder / "sharpen.toml"),
                "--set", "capture.max_frames=30", "--set", "sharpen.amount=1")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_placed"] == 30 and summary["stages"]["sharpen/0"]["counters"]["processed"] == 30
    from pipeline.recording import read
    rec = read(out / "recording.mcap")
    sharpened = [m for m in rec.messages if m.topic == "fs/stitch/main/sharpen/frame"]
    assert len(sharpened) == 30
    assert json.loads(rec.configs()["sharpen/0"]["config"]) == {"amount": 1.0, "sigma": 2.0}
    # what register took is what sharpen made: its output differs from denoise's
    denoised = {m.sequence: m.data for m in rec.messages if m.topic == "fs/stitch/main/denoise/frame"}
    assert all(m.data != denoised[m.sequence] for m in sharpened)
    for args in ((), ("--graph", str(folder / "sharpen.toml"))):  # the recorded graph, or the file again
        r = run_cli("replay", str(out / "recording.mcap"), "-o", str(tmp_path / f"replay{len(args)}"), "--verify",
                    *args)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "all identical" in r.stdout
    r = run_cli("replay", str(out / "recording.mcap"), "-o", str(tmp_path / "from-sharpen"), "--from", "sharpen",
                "--verify")
    assert r.returncode == 0 and "all identical" in r.stdout, r.stdout + r.stderr
    assert _status() == before  # no file of the project changed
    a = cv2.imread(str(out / "mosaic.png"))
    b = cv2.imread(str(tmp_path / "replay0" / "mosaic.png"))
    assert a is not None and np.array_equal(a, b)


def test_a_launch_file_takes_the_same_graph_format(tmp_path):
    from pipeline.launch import load_plan
    (tmp_path / "sharpen.py").write_text(readme_block("sharpen.py"))
    launch = tmp_path / "ground.toml"
    launch.write_text('[pipeline]\nrun = "t"\n\n[stages.sharpen]\nset = { amount = 1 }\n\n[stages.register]\n\n'
                      '[graph]\n' + readme_block("sharpen.toml"))
    plan = load_plan(str(launch), [])
    cmds = {c.name: c.cmd for c in plan.stages}
    assert list(cmds) == ["sharpen/0", "register/0"]
    sharpen = cmds["sharpen/0"]
    assert sharpen[sharpen.index("--impl") + 1] == f"{tmp_path / 'sharpen.py'}:Sharpen"
    assert sharpen[sharpen.index("--input") + 1] == "frame=denoise/frame"
    assert cmds["register/0"][cmds["register/0"].index("--input") + 1] == "frame=sharpen/frame"
    launch.write_text('[pipeline]\nrun = "t"\n\n[stages.sharpen]\n')
    with pytest.raises(UserError, match="unknown key stages.sharpen"):
        load_plan(str(launch), [])


@pytest.mark.parametrize("args, words", [
    (["stage", "register", "--input", "fram=denoise/frame"], "register has no input port 'fram'"),
    (["stage", "fuse", "--input", "frame=denoise/frame"], "input port registration is not wired"),
    (["stage", "sharpen"], "unknown stage 'sharpen'"),
    (["stage", "x", "--impl", "stages.denoise.stage:DenoiseStage"], "wire its input ports with --input"),
])
def test_a_stage_process_says_what_is_wrong_with_its_wiring(args, words):
    r = run_cli(*args, "--connect", "tcp/127.0.0.1:1")
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
