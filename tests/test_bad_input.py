"""Bad input: damaged, empty, tiny, huge and fake images are that frame's failure with a reason while the run
goes on; parameters that cannot work and output paths that cannot be written are one line, exit 2, before
anything starts; `inspect | head` is quiet."""
from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import AIRPLANE, ROOT, SAMPLE, need, run_cli
from pipeline.processes import child_env

BAD = {  # file name (sorted between the good frames) -> the reason its frame must fail with
    "f001a.jpg": "damaged JPEG: ",                           # 8 bytes overwritten mid-file: OpenCV decodes it
    "f003a.jpg": "damaged JPEG: Premature end of JPEG file",
    "f006a.jpg": "empty file (0 bytes)",
    "f009a.png": "image 1x1 is too small: frames must be at least 32x32 px",
    "f012a.jpg": "not a decodable image",
    "f015a.jpg": "image 9000x7000 is too large: the limit is 8192x8192 px and 40 megapixels",
}


def one_line_error(r: subprocess.CompletedProcess, words: str) -> str:
    """The one line of a user mistake's error (exit 2, ``words`` in it, no traceback)."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.stderr, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def frames() -> list[bytes]:
    """The first 18 frames of airplane01 as JPEG files' bytes."""
    cap = cv2.VideoCapture(str(need(AIRPLANE)))
    out = []
    for _ in range(18):
        ok, img = cap.read()
        assert ok
        out.append(cv2.imencode(".jpg", img)[1].tobytes())
    return out


def write_bad(folder: Path, good: bytes, names: list[str]) -> None:
    mid = len(good) // 2
    data = {"f001a.jpg": good[:mid] + bytes(range(8)) + good[mid + 8:],
            "f003a.jpg": good[: len(good) * 2 // 3], "f006a.jpg": b"",
            "f009a.png": cv2.imencode(".png", np.full((1, 1, 3), 128, np.uint8))[1].tobytes(),
            "f012a.jpg": b"this is a text file, not a JPEG\n"}
    big = np.zeros((7000, 9000, 3), np.uint8)
    big[::40] = 255
    data["f015a.jpg"] = cv2.imencode(".jpg", big)[1].tobytes()
    for name, target in zip(BAD, names):
        (folder / target).write_bytes(data[name])


def transforms(out: Path) -> dict[str, dict]:
    return {r["source"]: r for r in map(json.loads, (out / "transforms.jsonl").read_text().splitlines())}


def stitch_folder(folder: Path, out: Path) -> dict[str, dict]:
    r = run_cli("stitch", str(folder), "-o", str(out), "--record", "off")
    assert r.returncode == 0, r.stderr
    return transforms(out)


def test_damaged_images_fail_with_their_reason_and_good_frames_are_placed_as_without_them(tmp_path, frames):
    """Bit for bit wherever the bad files sort: before every good frame, between them, after them. A bad file
    shifts the seqs of the good frames after it, so nothing a good frame gets (RANSAC draws, in register and
    in the mosaic's refinement) may come from its seq: the seeds come from its file name."""
    layouts = {"clean": [], "first": ["a" + n for n in BAD], "between": list(BAD), "after": ["z" + n for n in BAD]}
    for name, targets in layouts.items():
        folder = tmp_path / name
        folder.mkdir()
        for i, data in enumerate(frames):
            (folder / f"f{i:03d}.jpg").write_bytes(data)
        if targets:
            write_bad(folder, frames[10], targets)
    assert sorted(p.name for p in (tmp_path / "first").iterdir())[: len(BAD)] == layouts["first"]
    base = stitch_folder(tmp_path / "clean", tmp_path / "out-clean")
    assert len(base) == len(frames) and all(r["status"] == "ok" for r in base.values())
    for name, targets in layouts.items():
        if not targets:
            continue
        got = stitch_folder(tmp_path / name, tmp_path / f"out-{name}")
        summary = json.loads((tmp_path / f"out-{name}" / "summary.json").read_text())
        assert summary["frames_in"] == 24 and summary["frames_placed"] == 18 and summary["frames_unreadable"] == 6
        for bad, target in zip(BAD, targets):
            r = got[target]
            assert r["status"] == "failed" and r["H"] is None, r
            assert r["reason"].startswith(f"{target}: {BAD[bad]}"), r
        differ = [n for n in base if (got[n]["status"], got[n]["H"]) != ("ok", base[n]["H"])]
        assert not differ, (name, differ)


@pytest.mark.parametrize("damage, words", [
    (lambda d: d[: len(d) // 2], "Premature end of JPEG file"),
    (lambda d: d[:-2], "Premature end of JPEG file"),                             # no end-of-image marker
    (lambda d: d[: len(d) // 2] + b"\x12" * 8 + d[len(d) // 2 + 8:], "damaged JPEG: "),  # 8 bytes overwritten
    (lambda d: d[: len(d) // 2] + b"\xff\x01" + d[len(d) // 2 + 2:], "damaged JPEG: "),  # a corrupt marker
])
def test_libjpeg_warnings_make_a_jpeg_unreadable(sample_frames, damage, words):
    from stages.capture.sources import decode_image
    good = cv2.imencode(".jpg", sample_frames[5])[1].tobytes()
    assert decode_image(good)[0] is not None
    img, reason = decode_image(damage(good))
    assert img is None and words in reason


def sample_jpegs(n: int) -> list[bytes]:
    """The first ``n`` JPEGs of the bundled MJPEG sample, split at their start markers."""
    data = SAMPLE.read_bytes()
    starts = [m.start() for m in re.finditer(rb"\xff\xd8\xff", data)][: n + 1]
    return [data[a:b] for a, b in zip(starts, starts[1:])]


def test_damaged_and_cut_mjpeg_frames_are_unreadable_and_the_stream_goes_on(tmp_path):
    """A video's frames are checked as a folder's photos are: a JPEG libjpeg warns about (300 bytes zeroed, as a
    radio drop-out leaves it; a fake marker written into its scan) and the last frame of a stream cut mid-frame
    are unreadable with their reason; each frame keeps its index, name and stamp, and the others come with
    the very pixels FFmpeg decodes from the undamaged file."""
    jpegs = sample_jpegs(16)
    damaged = list(jpegs)
    for i, patch in ((5, bytes(300)), (9, b"\xff\xc4\x00\x01\x12\x34")):
        mid = len(jpegs[i]) // 2
        damaged[i] = jpegs[i][:mid] + patch + jpegs[i][mid + len(patch):]
    damaged[15] = jpegs[15][: len(jpegs[15]) // 2]
    (tmp_path / "clean.mjpeg").write_bytes(b"".join(jpegs))
    (tmp_path / "a.mjpeg").write_bytes(b"".join(damaged))
    from stages.capture import sources
    cap = cv2.VideoCapture(str(tmp_path / "clean.mjpeg"))
    decoded = [cap.read()[1] for _ in jpegs]
    got = list(sources.frames(str(tmp_path / "a.mjpeg"), 25.0))
    assert [(f.source, f.stamp_ns) for f in got] == [(f"a.mjpeg#{i}", i * 40_000_000) for i in range(16)]
    bad = {i: f.reason for i, f in enumerate(got) if f.image is None}
    assert sorted(bad) == [5, 9, 15], bad
    assert bad[5].startswith("a.mjpeg#5: damaged JPEG: Corrupt JPEG data") and "damaged JPEG: " in bad[9], bad
    assert bad[15] == "a.mjpeg#15: damaged JPEG: Premature end of JPEG file"
    assert all(np.array_equal(f.image, decoded[i]) for i, f in enumerate(got) if i not in bad)
    assert sources.count(str(tmp_path / "a.mjpeg")) == 16
    r = run_cli("stitch", str(tmp_path / "a.mjpeg"), "-o", str(tmp_path / "out"), "--record", "off")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (summary["frames_in"], summary["frames_placed"], summary["frames_unreadable"]) == (16, 13, 3), summary
    got = transforms(tmp_path / "out")
    assert {n: (r["status"], r["reason"]) for n, r in got.items() if r["status"] != "ok"} == \
        {f"a.mjpeg#{i}": ("failed", reason) for i, reason in bad.items()}


@pytest.mark.parametrize("args, words", [
    (["--set", "capture.fps=0"], "capture.fps=0: the frame rate must be a finite number > 0"),
    (["--set", "capture.fps=nan"], "capture.fps=nan: the frame rate must be a finite number > 0"),
    (["--set", "capture.fps=inf"], "capture.fps=inf: the frame rate must be a finite number > 0"),
    (["--set", "capture.max_frames=-1"], "capture.max_frames=-1: give a count >= 0"),
    (["--set", "register.focal_px=-5"], "register.focal_px=-5: give the camera's focal length in pixels"),
    (["--set", "register.work_width=10"], "register.work_width=10 is too narrow for them: give a larger one"),
    (["--set", "register.block=100000"], "register.block=100000 leaves 0 blocks in the source's 320x240 frames"),
    (["--set", "register.range=200"], "register.range=200 with register.block=16 searches beyond"),
    (["--set", "mosaic.scale=0.00001"], "mosaic.scale=1e-05 draws the 320x240 frames"),
    (["--set", "register.threshold=nan"], "register.threshold=nan: give a finite number"),
    (["--set", "register.iterations=0"], "register.iterations=0: give a number > 0"),
    (["--set", "register.min_inlier_ratio=2"], "register.min_inlier_ratio=2.0: give a fraction from 0 to 1"),
    (["--set", "register.min_overlap=5"], "register.min_overlap=5.0: give a fraction from 0 to 1"),
    (["--set", "mosaic.key_overlap=3"], "mosaic.key_overlap=3.0: give a fraction from 0 to 1"),
    (["--set", "mosaic.max_correction=-5"], "mosaic.max_correction=-5.0: give a number > 0"),
    (["--set", "mosaic.key_turn=200"], "mosaic.key_turn must be in [0, 180] degrees"),
    (["--instances", "mosaic=2"], "mosaic is sequential"),
    (["--set", "capture.max_side=100"], "capture.max_side=100: give a long side of at least 256 px"),
    (["--set", "denoise.sigma=0"], "denoise.sigma, denoise.sigma_color, denoise.sigma_space and denoise.h must be > 0"),
    (["--set", "denoise.method=median", "--set", "denoise.ksize=4"], "denoise.ksize must be odd and >= 3"),
])
def test_parameters_that_cannot_work_are_one_line_before_anything_starts(tmp_path, args, words):
    r = run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "out"), *args, timeout=60)
    one_line_error(r, words)
    assert not (tmp_path / "out").exists()


def test_the_block_limit_is_the_largest_block_that_works(tmp_path):
    r = run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "a"), "--set", "register.block=81", timeout=60)
    one_line_error(r, "give a block of at most 80")
    r = run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "b"), "--set", "register.block=80",
                "--set", "capture.max_frames=3", "--record", "off")
    assert r.returncode == 0, r.stderr


def test_pair_commands_refuse_tiny_and_damaged_images_in_one_line(tmp_path, sample_frames):
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((1, 1), np.uint8))
    cut = tmp_path / "cut.jpg"
    data = cv2.imencode(".jpg", sample_frames[0])[1].tobytes()
    cut.write_bytes(data[: len(data) // 2])
    one_line_error(run_cli("register", str(tiny), str(tiny)), "too small")
    one_line_error(run_cli("motion", str(cut), str(cut)), "Premature end of JPEG file")
    good = tmp_path / "a.png"
    cv2.imwrite(str(good), sample_frames[0])
    one_line_error(run_cli("register", str(good), str(good), "--set", "register.block=100000"), "at most 80")
    assert run_cli("register", str(good), str(good)).returncode == 0  # the same pair with a block that fits


def test_fuse_method_none_fuses_nothing(tmp_path, sample_frames):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), cv2.cvtColor(sample_frames[10], cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(b), cv2.cvtColor(sample_frames[11], cv2.COLOR_GRAY2BGR))
    r = run_cli("fuse", str(a), str(b), "-o", str(tmp_path / "f.png"), "--set", "fuse.method=none")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["method"] == "none"
    assert np.array_equal(cv2.imread(str(tmp_path / "f.png")), cv2.imread(str(a)))


def test_a_folder_without_images_names_the_folder_inside_that_has_them(tmp_path, sample_frames):
    """A survey is often shipped as ``flight/images/*.JPG``: pointing at ``flight`` says where the photos are."""
    (tmp_path / "flight" / "notes").mkdir(parents=True)
    (tmp_path / "flight" / "images").mkdir()
    cv2.imwrite(str(tmp_path / "flight" / "images" / "a.jpg"), sample_frames[0])
    line = one_line_error(run_cli("stitch", str(tmp_path / "flight"), "-o", str(tmp_path / "out"), timeout=60),
                          "holds no images (.bmp, .jpeg, .jpg, .pgm, .png, .ppm, .tif, .tiff, .webp)")
    assert line.endswith(f"; its folder images/ does: pass {tmp_path / 'flight' / 'images'}"), line
    line = one_line_error(run_cli("stitch", str(tmp_path / "flight" / "notes"), "-o", str(tmp_path / "out"),
                                  timeout=60), "holds no images")
    assert "its folder" not in line, line  # nothing inside holds images: no hint
    assert not (tmp_path / "out" / "mosaic.png").exists()  # refused before anything started


def read_only_folder(tmp_path: Path) -> Path:
    """A folder no file can be created in: root writes through permission bits, not into /sys."""
    if os.geteuid() == 0:
        return Path("/sys")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro


@pytest.mark.parametrize("command", ["stitch", "replay", "simulate", "record"])
def test_output_paths_that_cannot_be_written_are_one_line(tmp_path, command):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    used = tmp_path / "used"
    used.mkdir()
    (used / "mosaic.png").write_bytes(b"old")
    source = {"stitch": [str(SAMPLE)], "replay": [str(ROOT / "recordings" / "airplane01-120.mcap")],
              "simulate": ["synthetic:frames=3"], "record": ["--connect", "tcp/127.0.0.1:9"]}[command]
    cases = [(read_only_folder(tmp_path) / "out", "cannot write to"), (a_file / "out", "is a file, not a folder")]
    if command == "record":
        cases += [(a_file, "exists; give a new file name, or --force"), (tmp_path, "is a folder")]
    else:
        cases += [(a_file, "is a file, not a folder"), (used, "the folder is not empty")]
    for out, words in cases:
        one_line_error(run_cli(command, *source, "-o", str(out), timeout=60), words)
    assert (used / "mosaic.png").read_bytes() == b"old"


def test_force_replaces_the_earlier_runs_outputs(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mosaic.png").write_bytes(b"an earlier run's mosaic")
    (out / "notes.txt").write_text("mine")
    (out / "logs").mkdir()
    (out / "logs" / "flight-notes.txt").write_text("mine too")
    (out / "logs" / "mosaic-0.log").write_text("an earlier run's log")
    r = run_cli("stitch", str(SAMPLE), "-o", str(out), "--force", "--set", "capture.max_frames=3",
                "--set", "register.block=100000")  # fails in preflight: nothing is touched
    assert r.returncode == 2 and (out / "mosaic.png").read_bytes() == b"an earlier run's mosaic"
    with socket.socket() as busy:  # a typo in --view, or its port taken: refused before anything is touched
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        for view, words in (("127.0.0.1:notaport", "give HOST:PORT"),
                            (f"127.0.0.1:{busy.getsockname()[1]}", "cannot listen there")):
            one_line_error(run_cli("stitch", str(SAMPLE), "-o", str(out), "--force", "--view", view), words)
            one_line_error(run_cli("launch", str(ROOT / "deploy" / "ground.toml"), "--view", view, timeout=60), words)
    assert (out / "mosaic.png").read_bytes() == b"an earlier run's mosaic" and sorted(os.listdir(out)) == \
        ["logs", "mosaic.png", "notes.txt"]
    recording = out / "recording.mcap"  # replayed into its own folder: it would record over what it reads
    shutil.copy(ROOT / "recordings" / "airplane01-120.mcap", recording)
    one_line_error(run_cli("replay", str(recording), "-o", str(out), "--force"), "would record over")
    assert recording.read_bytes() == (ROOT / "recordings" / "airplane01-120.mcap").read_bytes()
    recording.unlink()
    r = run_cli("stitch", str(SAMPLE), "-o", str(out), "--force", "--set", "capture.max_frames=3")
    assert r.returncode == 0, r.stderr
    assert cv2.imread(str(out / "mosaic.png")) is not None and (out / "notes.txt").read_text() == "mine"
    assert (out / "logs" / "flight-notes.txt").read_text() == "mine too"
    assert (out / "logs" / "mosaic-0.log").read_text() != "an earlier run's log"


def test_sources_without_frames_and_bad_endpoints_are_one_line(tmp_path):
    """An empty or junk video or recording is no run of 0 frames that exits 0; an endpoint that is no
    <protocol>/<address> is no traceback."""
    (tmp_path / "zero.mjpeg").write_bytes(b"")
    (tmp_path / "text.mjpeg").write_text("not a video\n" * 20)
    (tmp_path / "zero.mcap").write_bytes(b"")
    for name in ("zero.mjpeg", "text.mjpeg", "zero.mcap"):
        one_line_error(run_cli("stitch", str(tmp_path / name), "-o", str(tmp_path / f"out-{name}")), "holds no frames")
        assert not (tmp_path / f"out-{name}").exists()
    one_line_error(run_cli("router", "--listen", "bogus", timeout=60), "give <protocol>/<address>")
    one_line_error(run_cli("status", "--connect", "garbage", timeout=60), "give <protocol>/<address>")


def test_inspect_of_an_empty_or_tiny_file_says_what_it_is(tmp_path):
    """A file with no recording in it is one line and exit 2, in words, not the parser's."""
    (tmp_path / "zero.mcap").write_bytes(b"")
    (tmp_path / "five.mcap").write_bytes(b"abcde")
    zero = one_line_error(run_cli("inspect", str(tmp_path / "zero.mcap"), timeout=60), "is empty (0 bytes)")
    five = one_line_error(run_cli("inspect", str(tmp_path / "five.mcap"), timeout=60), "is not an MCAP file (5 bytes)")
    assert "zero.mcap" in zero and "five.mcap" in five and "buffer" not in five


def test_inspect_into_a_closed_pipe_is_quiet(tmp_path):
    from pipeline.recorder import Recorder
    from schemas import EndOfStream, encode
    rec = Recorder(tmp_path / "many.mcap")
    for i in range(2000):  # 2000 topics: far more output than a pipe holds
        rec.write(f"fs/t/main/s{i}/eos", encode(EndOfStream(stage=f"s{i}", instance="0", count=i)))
    rec.close()
    proc = subprocess.Popen(f"{sys.executable} -m pipeline.cli inspect {tmp_path / 'many.mcap'} | head -1",
                            shell=True, cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    out, err = proc.communicate(timeout=60)
    assert out.startswith(str(tmp_path / "many.mcap")) and err == "", err


def test_a_failed_pair_and_a_run_that_places_nothing_exit_1(tmp_path, sample_frames):
    """A script must not take a failed registration or an empty map for success: exit 1, the reason given."""
    good, flat = tmp_path / "a.png", tmp_path / "flat.png"
    cv2.imwrite(str(good), sample_frames[0])
    cv2.imwrite(str(flat), np.full_like(sample_frames[0], 128))
    r = run_cli("register", str(good), str(flat))
    assert r.returncode == 1 and json.loads(r.stdout)["status"] == "failed", (r.stdout, r.stderr)
    assert "could not be registered onto" in r.stderr and "Traceback" not in r.stderr
    narrow = tmp_path / "narrow"
    narrow.mkdir()
    for i in range(3):  # every frame narrower than a frame may be: each fails, so nothing is placed
        cv2.imwrite(str(narrow / f"f{i}.png"), sample_frames[i][:, :10])
    r = run_cli("stitch", str(narrow), "-o", str(tmp_path / "out"), "--record", "off")
    assert r.returncode == 1 and "placed 0/3 frames" in r.stdout, (r.stdout, r.stderr)
    assert "no frame of" in r.stderr and "Traceback" not in r.stderr
    # and why, counted, from the first frame it happened to
    why = r.stdout.splitlines()[r.stdout.splitlines().index("why frames failed:") + 1]
    assert why.startswith("  3 x ") and why.endswith("(first: frame 0)") and "10x240" in why, r.stdout


def test_settings_a_command_would_ignore_are_refused(tmp_path):
    """--fps on a video, --set of what the command sets itself, and --set of a stage a replay does not run
    again would each be silently ignored: one line instead, before anything starts."""
    other = tmp_path / "other.mjpeg"
    one_line_error(run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "a"), "--fps", "5"), "carries its own timing")
    one_line_error(run_cli("stitch", str(SAMPLE), "-o", str(tmp_path / "b"), "--set", f"capture.source={other}"),
                   "the command sets it itself")
    rec = ROOT / "recordings" / "airplane01-120.mcap"
    one_line_error(run_cli("replay", str(rec), "-o", str(tmp_path / "c"), "--set", "capture.max_frames=10"),
                   "to change capture, stitch the source again")
    one_line_error(run_cli("replay", str(rec), "-o", str(tmp_path / "d"), "--from", "mosaic",
                           "--set", "register.search=full"), "replay --from register")
    for name in "abcd":
        assert not (tmp_path / name).exists()
    from pipeline.params import parse_sets
    assert parse_sets(["register.block = 8"], ["register"]) == {"register": {"block": 8}}
