"""The ``flapstitch`` command line."""
from __future__ import annotations

import argparse
import faulthandler
import json
import os
import signal
import sys
import threading
from pathlib import Path

from pipeline.errors import RunFailed, UserError

os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # our own messages say what is wrong, in one line

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
VARIANTS = "abcdefgh"  # flapstitch ab --a ... --h


def _force(p: argparse.ArgumentParser, what: str = "replace the outputs of an earlier run in the folder") -> None:
    p.add_argument("--force", action="store_true", help=what)


def _sets(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="STAGE.NAME=VALUE",
                   help="a stage parameter (repeatable), e.g. --set register.search=diamond")


def _graph_opt(p: argparse.ArgumentParser, default: str = "pipeline/default.toml") -> None:
    p.add_argument("--graph", metavar="FILE.toml", help=f"the dataflow graph: stages and their wiring (default: "
                                                         f"{default})")


def _view_opt(p: argparse.ArgumentParser) -> None:
    p.add_argument("--view", metavar="HOST:PORT", help="start `flapstitch view` alongside, listening there")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="flapstitch", description="Block-matching panorama stitching for "
                                 "micro flapping-wing robot video, as a Zenoh dataflow.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("stitch", help="stitch an image folder or video into a mosaic (embedded router)")
    p.add_argument("source", help="image folder (sorted by name), video file, camera:N, synthetic:[k=v,...] "
                                  "or an MCAP recording")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--run", default="stitch", help="run name in the key space (default: stitch)")
    _graph_opt(p)
    _sets(p)

    p.add_argument("--fps", type=float, help="frame rate that stamps an image folder (capture.fps)")
    p.add_argument("--attitude", metavar="FILE.csv", help="attitude log matched to the frames (capture.attitude)")
    p.add_argument("--record", choices=["full", "lean", "off"], default="full",
                   help="what goes into OUT/recording.mcap: every message (full), all but the images after "
                        "capture (lean: replay regenerates them), or nothing")
    _instances_arg(p)
    _force(p)
    p.add_argument("--rate", default="max",
                   help="pace the source at this factor of its own frame rate (1 = real time), or max (default)")
    p.add_argument("--live", action="store_true",
                   help="behave like a camera: frames the pipeline cannot take in time are dropped in capture, "
                        "counted and recorded")
    _view_opt(p)

    p = sub.add_parser("replay", help="re-run stages on a recording's messages (optionally verify bit for bit)")
    p.add_argument("file", help="recording.mcap")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--from", dest="from_stage",
                   help="first stage to run again (default: the first after the sources, whose recorded frames "
                        "are re-published)")
    _graph_opt(p, "the recording's own graph")
    p.add_argument("--rate", default="max", help="pace by capture stamps at this factor (1 = real time) or max")
    p.add_argument("--verify", action="store_true", help="compare every regenerated message with the recording")
    p.add_argument("--variant", help="which variant of the recording to replay, if it holds several")
    p.add_argument("--record", choices=["full", "lean", "off"], default="full")
    p.add_argument("--allow-partial", action="store_true",
                   help="verify what an incomplete or damaged recording holds instead of failing")
    _instances_arg(p)
    _force(p)
    _sets(p)

    p = sub.add_parser("ab", help="replay a recording into several variants at once and compare them")
    p.add_argument("file", help="recording.mcap")
    p.add_argument("-o", "--out", required=True, help="output folder: report.md, report.json, PNGs, a folder "
                                                      "per variant")
    for v in VARIANTS:
        p.add_argument(f"--{v}", nargs="*", metavar="K=V",
                       help={"a": "variant a: stage.param=value, stage.impl=module:Class, graph=FILE (none: as "
                                  "recorded)",
                             "b": f"variant b, and so on up to --{VARIANTS[-1]}"}.get(v, argparse.SUPPRESS))
    p.add_argument("--sweep", action="append", default=[], metavar="STAGE.PARAM=V1,V2,...",
                   help="one variant per value, e.g. register.search=full,diamond,arps")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds without progress before a variant "
                                                                "is reported stalled (default 300)")
    _force(p)

    p = sub.add_parser("inspect", help="topics, counts, rates, gaps and configs of a recording")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    p = sub.add_parser("record", help="record a running pipeline to MCAP until Ctrl-C")
    p.add_argument("-o", "--out", required=True, help="output .mcap file")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"router endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--key", default="fs/**", help="key expression to record (default fs/**: every run)")
    p.add_argument("--split-mb", type=float, default=0, help="start a new file after this many MB")
    p.add_argument("--split-s", type=float, default=0, help="start a new file after this many seconds")
    _force(p, "replace an existing file")

    p = sub.add_parser("motion", help="block motion of image B against image A: points per block, PSNR")
    p.add_argument("a", help="reference image")
    p.add_argument("b", help="current image")
    p.add_argument("--vectors", action="store_true", help="include the vector field (dy, dx per block)")
    _sets(p)

    p = sub.add_parser("register", help="the register stage's transform of image B against image A")
    p.add_argument("a", help="reference image")
    p.add_argument("b", help="current image")
    _sets(p)

    p = sub.add_parser("fuse", help="register image B onto A and fuse the pair (clarity fusion)")
    p.add_argument("a", help="reference image (the fused result is in its pixels)")
    p.add_argument("b", help="neighbouring image")
    p.add_argument("-o", "--out", required=True, help="fused image file")
    _sets(p)

    p = sub.add_parser("simulate", help="fly the simulated flapping-wing camera and write frames + ground truth")
    p.add_argument("spec", nargs="?", default="synthetic:",
                   help="synthetic:key=value,... (e.g. synthetic:frames=300,map=ortho.tif,seed=2)")
    p.add_argument("-o", "--out", required=True, help="output folder")
    _force(p, "replace an earlier flight in the folder")

    p = sub.add_parser("stage", help="run one stage process connected to a router")
    p.add_argument("name", help="the stage's name in the graph (capture, denoise, register, fuse, mosaic, ...) "
                                "or module:Class")
    p.add_argument("--impl", help="its implementation, module:Class (default: the built-in stage of that name)")
    p.add_argument("--input", action="append", default=[], metavar="PORT=STAGE/OUTPUT",
                   help="what an input port takes (repeatable; default: the default graph's wiring)")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"router endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-config", help="JSON5 Zenoh config file (credentials, TLS, ...)")
    p.add_argument("--run", default="demo")
    p.add_argument("--variant", default="main")
    p.add_argument("--input-variant", help="variant whose outputs this stage consumes (default: its own)")
    p.add_argument("--instance", default=None, help="instance name (default: the index)")
    p.add_argument("--index", type=int, default=0, help="this instance's index among --instances")
    p.add_argument("--instances", type=int, default=1, help="how many instances share this stage's seqs")
    p.add_argument("--wait-for", default="",
                   help="sources: comma-separated stages (any instance) or stage/i to wait for")
    p.add_argument("--resume", action="store_true",
                   help="a restart: rebuild state from the checkpoint or the upstream caches and go on")
    p.add_argument("--linger", action="store_true",
                   help="after the end of stream, stay until stopped: a consumer that restarts late still finds "
                        "this instance's publication caches (launch and stitch stop it when the run has ended)")
    p.add_argument("--state-dir", help="where this instance keeps its checkpoint (stateful stages)")
    p.add_argument("--restarts", type=int, default=0, help="how often this instance was restarted (reported)")
    p.add_argument("--rate", type=float, help="sources: pace by capture stamps at this factor (1 = real time)")
    p.add_argument("--live", action="store_true",
                   help="sources: behave like a camera (drop what the pipeline has no room for, never wait)")
    _sets(p)

    p = sub.add_parser("router", help="run a Zenoh router (what zenohd does)")
    p.add_argument("--config", help="JSON5 router config (also valid for zenohd -c)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (repeatable), default tcp/0.0.0.0:7447")

    p = sub.add_parser("certs", help="make a development CA and the ground, airborne and viewer certificates")
    p.add_argument("dir", help="output folder, e.g. deploy/secure/certs (what deploy/secure/*.json5 name)")
    p.add_argument("--address", action="append", help="IP address the router certificates name (repeatable; "
                   "default 127.0.0.1 and the link test's 10.200.0.1, 10.200.0.2)")
    _force(p, "replace an existing CA and its certificates")

    p = sub.add_parser("launch", help="start and supervise what a launch file lists")
    p.add_argument("file", help="launch file (TOML), e.g. deploy/ground.toml")
    _sets(p)
    _view_opt(p)

    p = sub.add_parser("status", help="stage graph and health of every run on a router (from heartbeats)")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"router endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--run", help="only this run")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--watch", action="store_true", help="print again every second until Ctrl-C")
    p.add_argument("--wait", type=float, default=2.5, help="seconds to listen first (default 2.5: two heartbeats)")

    p = sub.add_parser("view", help="web page with the growing map and the health of a running pipeline")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"router endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--listen", default="127.0.0.1:8080", metavar="HOST:PORT", help="default 127.0.0.1:8080")
    p.add_argument("--run", help="only this run (default: every run, with a picker)")
    p.add_argument("--foxglove", type=int, metavar="PORT", help="also serve the data to Foxglove on this port")
    p.add_argument("--zenoh-config", help="JSON5 Zenoh config file (credentials, TLS, ...)")
    return ap


def _instances_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--instances", action="append", default=[], metavar="STAGE=N",
                   help="run N instances of a shardable stage (repeatable), e.g. register=2")


def _instances(items: list[str]) -> dict[str, int]:
    out = {}
    for item in items:
        name, _, n = item.partition("=")
        if not name or not n.isdigit():
            raise UserError(f"--instances {item!r} is not of the form stage=N (e.g. register=2)")
        if int(n) < 1:
            raise UserError(f"--instances {item!r}: a stage runs as at least 1 instance")
        out[name] = int(n)
    return out


def _rate(text: str) -> float | None:
    """``--rate``: a positive factor, or ``max`` (None: as fast as the pipeline takes it)."""
    if text == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = -1.0
    if not 0 < rate < float("inf"):
        raise UserError(f"--rate {text}: give a positive factor (1 = the source's own frame rate) or max")
    return rate


def _failure_reasons(transforms: Path, top: int = 3) -> list[str]:
    """Lines saying why frames failed: the ``top`` most frequent reasons (numbers aside) in the order they first
    occur, each with its count and first frame; none when every frame was placed or there is no
    transforms.jsonl."""
    import collections
    import json
    import re
    try:
        recs = [json.loads(line) for line in transforms.read_text().splitlines()]
    except (OSError, ValueError):
        return []
    kinds: collections.Counter = collections.Counter()
    first: dict[str, dict] = {}
    for r in recs:
        if r.get("status") != "ok":
            kind = re.sub(r"[\d.]+", "N", r.get("reason") or "no reason given")
            kinds[kind] += 1
            first.setdefault(kind, r)
    common = sorted(kinds.most_common(top), key=lambda kn: first[kn[0]]["seq"])  # a cascade's cause first
    lines = [f"  {n} x {first[k].get('reason') or 'no reason given'} (first: frame {first[k]['seq']})"
             for k, n in common]
    if len(kinds) > top:
        lines.append(f"  and {sum(kinds.values()) - sum(n for _, n in kinds.most_common(top))} more; "
                     f"every reason is in {transforms}")
    return ["why frames failed:"] + lines if lines else []


def cmd_stitch(a: argparse.Namespace) -> int:
    from pipeline.stitch import stitch
    if a.fps is not None and not Path(a.source).is_dir():
        raise UserError(f"--fps stamps an image folder's photos; {a.source} carries its own timing (use --rate "
                        "to play it faster or slower, or --set capture.fps for a video without a frame rate)")
    sets = list(a.set) + ([f"capture.fps={a.fps}"] if a.fps is not None else []) + \
        ([f"capture.attitude={a.attitude}"] if a.attitude else [])
    summary = stitch(a.source, a.out, sets, run=a.run, record=a.record, instances=_instances(a.instances),
                     force=a.force, rate=_rate(a.rate), live=a.live, view=a.view, graph_file=a.graph)
    out = Path(a.out)
    print(f"placed {summary['frames_placed']}/{summary['frames_in']} frames "
          f"({summary['frames_failed']} failed, {summary['frames_dropped']} dropped) in {summary['wall_s']:.1f} s "
          f"({summary['fps']:.1f} frames in a second)")
    for line in _failure_reasons(out / "transforms.jsonl"):
        print(line)
    outside = sum(st.get("counters", {}).get("attitude_outside_log", 0) for st in summary.get("stages", {}).values())
    if outside:  # a log in another time unit, or on another clock, reaches no frame: said, not only counted
        print(f"note: {outside} of {summary['frames_in']} frames lie outside the attitude log's time span and carry "
              "no attitude; check the log's time unit (t_ns: nanoseconds) and capture.attitude_offset_ms")
    if summary["frames_in"] and not summary["frames_placed"]:
        raise RunFailed(f"no frame of {a.source} could be placed; the reasons are in {out / 'transforms.jsonl'}")
    print(f"mosaic: {out / 'mosaic.png'}")
    return 0


def cmd_stage(a: argparse.Namespace) -> int:
    import cv2

    import zenoh

    from pipeline.graph import node_of
    from pipeline.keys import Namespace
    from pipeline.params import parse_sets, resolve
    from pipeline.processes import stop_on_signals
    from pipeline.session import open_when_up
    from pipeline.stage import StageContext, StageRunner

    cv2.setNumThreads(1)  # determinism: results must not depend on OpenCV's thread pool
    zenoh.init_log_from_env_or("warn")  # lost links and leases belong in the stage's log
    node = node_of(a.name, a.impl, a.input)
    cls, impl, name = node.cls, node.impl, node.name
    values = parse_sets(a.set, [name])
    params = resolve(name, cls.Params, values.get(name, {}))
    if not 0 <= a.index < a.instances:
        raise UserError(f"--index {a.index} must be in 0..{a.instances - 1}")
    if a.instances > 1 and not cls.shardable:
        raise UserError(f"stage {name} is sequential and cannot run as {a.instances} instances")
    ns = Namespace(a.run, a.variant)
    instance = a.instance or str(a.index)
    ctx = StageContext(ns=ns, input_ns=ns.with_variant(a.input_variant or a.variant), instance=instance,
                       index=a.index, count=a.instances, log_prefix=f"{name}[{instance}]: ")
    stop = threading.Event()
    stop_on_signals(stop)
    session = open_when_up("client", [a.connect], ctx.log, stop, config_file=a.zenoh_config)
    if session is None:
        return 0
    runner = StageRunner(cls, params, session, ctx, impl=impl, name=name, inputs=node.inputs, wait_for=[s for s in a.wait_for.split(",") if s],
                         resume=a.resume, state_dir=a.state_dir, restarts=a.restarts, rate=a.rate, live=a.live,
                         linger=a.linger)
    runner.stop = stop
    with session:
        return runner.run()


def cmd_replay(a: argparse.Namespace) -> int:
    from pipeline.replay import replay
    summary, code = replay(a.file, a.out, from_stage=a.from_stage, rate=a.rate, sets=a.set,
                           verify=a.verify, variant=a.variant, record=a.record, force=a.force,
                           instances=_instances(a.instances), allow_partial=a.allow_partial, graph_file=a.graph)
    print(f"replayed {summary['frames_in']} frames from {a.file}: placed {summary['frames_placed']} "
          f"({summary['frames_failed']} failed) in {summary['wall_s']:.1f} s")
    print(f"mosaic: {Path(a.out) / 'mosaic.png'}")
    mosaic = next((v["counters"] for v in summary["stages"].values() if "compare_moved" in v["counters"]), {})
    if (Path(a.out) / "compare.png").is_file() and "compare_moved" in mosaic:
        print(f"compare: {Path(a.out) / 'compare.png'} ({mosaic['compare_moved']} frames placed more than 1 px "
              f"from the recorded run, at most {mosaic['compare_max_px']} px)")
    if a.verify and summary["partial"] and not a.allow_partial:
        print(f"verify: FAILED: {summary['partial']}; --allow-partial verifies what it holds")
    elif a.verify:
        v = summary["verify"]
        if not v["first_difference"]:
            print(f"verify: {v['compared']} messages compared, all identical")
        else:
            print(f"verify: {v['compared']} messages compared; differing: "
                  + ", ".join(f"{t} ({c})" for t, c in sorted(v["differing_topics"].items())))
            print(f"verify: first difference: {v['first_difference']}")
    return code


def cmd_ab(a: argparse.Namespace) -> int:
    from pipeline.ab import ab
    report = ab(a.file, a.out, {v: getattr(a, v) for v in VARIANTS}, a.sweep, force=a.force, timeout_s=a.timeout)
    for name, v in report["variants"].items():
        print(f"{name}: {v['label']}: {v['outcome']}, placed {v['frames_placed']}/{report['frames']}, "
              f"NCC neighbours {v['ncc_neighbours']}")
    if report["partial"]:
        print(f"note: {report['partial']}; the comparison covers what it holds")
    print(f"report: {Path(a.out) / 'report.md'}")
    return 0 if all(v["outcome"] == "complete" for v in report["variants"].values()) else 1


def cmd_inspect(a: argparse.Namespace) -> int:
    from pipeline.inspect import inspect
    return inspect(a.file, a.json)


def cmd_record(a: argparse.Namespace) -> int:
    from pipeline.recorder import record
    return record(a.out, a.connect, a.key, split_mb=a.split_mb, split_s=a.split_s, force=a.force)


def _register_values(items: list[str]) -> dict:
    from pipeline.params import parse_sets
    return parse_sets(items, ["register"]).get("register", {})


def cmd_motion(a: argparse.Namespace) -> int:
    from stages.register.tools import motion
    print(json.dumps(motion(a.a, a.b, _register_values(a.set), a.vectors)))
    return 0


def cmd_register(a: argparse.Namespace) -> int:
    from stages.register.tools import register
    res = register(a.a, a.b, _register_values(a.set))
    print(json.dumps(res))
    if res["status"] == "failed":  # a script must not take a failed pair for a transform
        raise RunFailed(f"{a.b} could not be registered onto {a.a}: {res['reason']}")
    return 0


def cmd_fuse(a: argparse.Namespace) -> int:
    from pipeline.params import parse_sets
    from stages.fuse.tools import fuse_pair
    values = parse_sets(a.set, ["fuse", "register"])
    print(json.dumps(fuse_pair(a.a, a.b, a.out, values.get("fuse", {}), values.get("register", {}))))
    return 0


def cmd_simulate(a: argparse.Namespace) -> int:
    from stages.capture.tools import write_flight
    info = write_flight(a.spec, a.out, force=a.force)
    print(f"wrote {info['config']['frames']} frames, gt.jsonl, attitude.csv and map.png to {a.out}")
    return 0


def cmd_router(a: argparse.Namespace) -> int:
    from pipeline.router import serve
    return serve(a.listen, a.config)


def cmd_certs(a: argparse.Namespace) -> int:
    from pipeline.certs import make_certs
    files = make_certs(a.dir, a.address, force=a.force)
    print(f"wrote {', '.join(f.name for f in files)} to {a.dir}")
    return 0


def cmd_launch(a: argparse.Namespace) -> int:
    from pipeline.launch import launch
    return launch(a.file, a.set, view=a.view)


def cmd_status(a: argparse.Namespace) -> int:
    from pipeline.health import status
    return status(a.connect, run=a.run, as_json=a.json, watch=a.watch, wait_s=a.wait)


def cmd_view(a: argparse.Namespace) -> int:
    from pipeline.view import serve
    return serve(a.connect, a.listen, a.run, a.foxglove, a.zenoh_config)


COMMANDS = {"stitch": cmd_stitch, "replay": cmd_replay, "ab": cmd_ab, "inspect": cmd_inspect, "record": cmd_record,
            "motion": cmd_motion, "register": cmd_register, "simulate": cmd_simulate, "fuse": cmd_fuse,
            "stage": cmd_stage, "router": cmd_router, "launch": cmd_launch, "status": cmd_status, "view": cmd_view,
            "certs": cmd_certs}


def main(argv: list[str] | None = None) -> int:
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every thread's stack to stderr
    # ffmpeg's own complaints about a cut or junk video would precede the one-line error; what cannot be
    # read is reported (a frame's reason, or that error) anyway
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    a = build_parser().parse_args(argv)
    try:
        return COMMANDS[a.command](a)
    except UserError as exc:
        print(f"flapstitch {a.command}: error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"flapstitch {a.command}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"flapstitch {a.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `flapstitch inspect ... | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as exc:
        if exc.filename is None:
            raise
        print(f"flapstitch {a.command}: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
