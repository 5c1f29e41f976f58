"""The ``flapstitch`` command line."""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from pipeline.errors import UserError

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _sets(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="STAGE.NAME=VALUE",
                   help="a stage parameter (repeatable), e.g. --set register.search=diamond")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="flapstitch", description="Block-matching panorama stitching for "
                                 "micro flapping-wing robot video, as a Zenoh dataflow.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("stitch", help="stitch an image folder or video into a mosaic (embedded router)")
    p.add_argument("source", help="image folder (sorted by name) or video file")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--run", default="stitch", help="run name in the key space (default: stitch)")
    _sets(p)

    p = sub.add_parser("stage", help="run one stage process connected to a router")
    p.add_argument("name", help="capture, denoise, register, fuse, mosaic, or module:Class")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"router endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-config", help="JSON5 Zenoh config file (credentials, TLS, ...)")
    p.add_argument("--run", default="demo")
    p.add_argument("--variant", default="main")
    p.add_argument("--input-variant", help="variant whose outputs this stage consumes (default: its own)")
    p.add_argument("--instance", default=None, help="instance name (default: the index)")
    p.add_argument("--index", type=int, default=0, help="this instance's index among --instances")
    p.add_argument("--instances", type=int, default=1, help="how many instances share this stage's seqs")
    p.add_argument("--wait-for", default="", help="sources: comma-separated stages to wait for")
    p.add_argument("--resume", action="store_true",
                   help="join a stream already under way: start at the first seq received (restarts)")
    _sets(p)

    p = sub.add_parser("router", help="run a Zenoh router (what zenohd does)")
    p.add_argument("--config", help="JSON5 router config (also valid for zenohd -c)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (repeatable), default tcp/0.0.0.0:7447")

    p = sub.add_parser("launch", help="start and supervise what a launch file lists")
    p.add_argument("file", help="launch file (TOML), e.g. deploy/ground.toml")
    _sets(p)
    return ap


def cmd_stitch(a: argparse.Namespace) -> int:
    from pipeline.stitch import stitch
    summary = stitch(a.source, a.out, a.set, run=a.run)
    out = Path(a.out)
    print(f"placed {summary['frames_placed']}/{summary['frames_in']} frames "
          f"({summary['frames_failed']} failed, {summary['frames_dropped']} dropped) in {summary['wall_s']:.1f} s "
          f"= {summary['fps']:.1f} fps")
    print(f"mosaic: {out / 'mosaic.png'}")
    return 0


def cmd_stage(a: argparse.Namespace) -> int:
    import cv2

    from pipeline.keys import Namespace
    from pipeline.params import parse_sets, resolve
    from pipeline.session import open_session
    from pipeline.stage import StageContext, StageRunner
    from stages.registry import load

    cv2.setNumThreads(1)  # determinism: results must not depend on OpenCV's thread pool
    cls, impl = load(a.name)
    values = parse_sets(a.set, [cls.name])
    params = resolve(cls.name, cls.Params, values.get(cls.name, {}))
    if not 0 <= a.index < a.instances:
        raise UserError(f"--index {a.index} must be in 0..{a.instances - 1}")
    if a.instances > 1 and not cls.shardable:
        raise UserError(f"stage {cls.name} is sequential and cannot run as {a.instances} instances")
    ns = Namespace(a.run, a.variant)
    instance = a.instance or str(a.index)
    ctx = StageContext(ns=ns, input_ns=ns.with_variant(a.input_variant or a.variant), instance=instance,
                       index=a.index, count=a.instances, log_prefix=f"{cls.name}[{instance}]: ")
    session = open_session("client", connect=[a.connect], config_file=a.zenoh_config)
    runner = StageRunner(cls, params, session, ctx, impl=impl,
                         wait_for=[s for s in a.wait_for.split(",") if s], resume=a.resume)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: runner.stop.set())
    try:
        return runner.run()
    finally:
        session.close()


def cmd_router(a: argparse.Namespace) -> int:
    from pipeline.router import serve
    return serve(a.listen, a.config)


def cmd_launch(a: argparse.Namespace) -> int:
    from pipeline.launch import launch
    return launch(a.file, a.set)


COMMANDS = {"stitch": cmd_stitch, "stage": cmd_stage, "router": cmd_router, "launch": cmd_launch}


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        return COMMANDS[a.command](a)
    except UserError as exc:
        print(f"flapstitch {a.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"flapstitch {a.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
