"""The flags and handler of `mcop-edge profile` (in-process stages, or `--url` load on a daemon)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mcop_edge.runtime.blob_size import VALUE_DTYPES
from mcop_edge.runtime.providers import OPENVINO_PRECISIONS, THREAD_POOLS

from .cli_util import non_negative_int

DEFAULT_MODELS = "models/zoo/tiny"


def _positive(kind):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
        return value

    return parse


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        w = h = 0
    if not (16 <= w <= 16384 and 16 <= h <= 16384):
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels (16..16384), got {text!r}")
    return w, h


def add_parsers(sub) -> None:
    p = sub.add_parser("profile", help="latency per stage and graph, operators, FLOPs, memory, bytes (or --url load)",
                       description="Time every stage of one UAV's frame on this machine for one or more model "
                                   "folders (rounds interleaved), with onnxruntime's operator profile, FLOPs against "
                                   "the measured matmul rate, cold start, memory and bytes per transmission. With "
                                   "--url, load a running daemon's /predict instead.")
    p.add_argument("--models", nargs="+", metavar="DIR", help=f"model folders side by side (default {DEFAULT_MODELS})")
    p.add_argument("--runs", type=_positive(int), default=50, help="timed rounds (default 50)")
    p.add_argument("--warmup", type=non_negative_int, default=5, help="untimed rounds first (default 5)")
    p.add_argument("--threads", type=non_negative_int, default=0,
                   help="onnxruntime intra-op threads (default 0: one per physical core)")
    p.add_argument("--providers", nargs="+", default=["cpu"], metavar="EP",
                   help="cpu or openvino (the openvino extra), or onnxruntime's provider names (default cpu)")
    p.add_argument("--openvino-precision", default="f32", choices=OPENVINO_PRECISIONS,
                   help="OpenVINO inference precision (default f32; OpenVINO's own default is bf16 on AMX CPUs)")
    p.add_argument("--thread-pool", default="shared", choices=THREAD_POOLS,
                   help="one onnxruntime pool for all graphs (default, as the daemon) or one per graph")
    p.add_argument("--no-spinning", action="store_true", help="per-session pools: threads sleep after each run")
    p.add_argument("--peers", type=non_negative_int, default=3, help="peers answering the ego (default 3)")
    p.add_argument("--data", help="benchmark folder for a real frame (default: a synthetic frame)")
    p.add_argument("--scene", help="benchmark scene (default: the first validation scene)")
    p.add_argument("--frame", type=non_negative_int, default=0, help="frame of the scene (default 0)")
    p.add_argument("--camera-size", type=_size, metavar="WxH", help="re-encode the images at a camera's native size")
    p.add_argument("--budget", type=_positive(int), help="byte budget of the ego's requests")
    p.add_argument("--value-dtype", default="fp16", choices=VALUE_DTYPES, help="of the blobs (default fp16)")
    p.add_argument("--format", default="json", choices=["json", "npz", "png"], help="response format (default json)")
    p.add_argument("--op-runs", type=_positive(int), default=10, help="runs under onnxruntime's profiler (default 10)")
    p.add_argument("--top", type=_positive(int), default=8, help="operators and nodes listed per graph (default 8)")
    p.add_argument("--compare-torch", action="store_true",
                   help="time the PyTorch stages on the same frames (needs the train extra and the checkpoint)")
    p.add_argument("--checkpoint", help="for --compare-torch (default: model.pt in the folder, or the export's)")
    p.add_argument("--json", metavar="OUT", help="write the whole report here")
    p.add_argument("--trace", metavar="OUT", help="write a Chrome-trace JSON of one frame (opens in Perfetto)")
    p.add_argument("--plot", metavar="OUT.png", help="draw the p50 of every stage, one bar per model folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    load = p.add_argument_group("load mode (--url)")
    load.add_argument("--url", help="a running daemon, e.g. http://127.0.0.1:8101: load its /predict")
    load.add_argument("--requests", type=_positive(int), default=100, help="at most this many requests (default 100)")
    mode = load.add_mutually_exclusive_group()
    mode.add_argument("--concurrency", type=_positive(int), help="closed loop: this many clients (default 1)")
    mode.add_argument("--rate", type=_positive(float), help="open loop: this many requests per second")
    load.add_argument("--duration", type=_positive(float), default=60.0, help="stop after this many s (default 60)")
    load.add_argument("--timeout", type=_positive(float), default=10.0, help="per request, s (default 10)")
    load.add_argument("--alone", action="store_true", help="ask the daemon not to collaborate")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mcop_edge.runtime.manifest import ModelError
    from mcop_edge.runtime.providers import ProviderError

    from .cli_util import CliError, check_writable_file, write_text
    from .profile_input import InputError

    for path in (args.json, args.trace, args.plot):
        if path:
            check_writable_file(path)
    try:
        if args.url:
            if args.models:
                raise CliError("--url loads a running daemon; --models is for the in-process profile")
            report, text = _load(args)
        else:
            report, text = _profile(args)
    except (ModelError, ProviderError, InputError, ValueError) as e:
        raise CliError(str(e)) from None
    print(text)
    if args.json:
        write_text(args.json, json.dumps(report, indent=1) + "\n")
        print(f"report: {args.json}", file=sys.stderr)
    if args.url:
        return 0
    if args.trace:
        print(f"trace: {args.trace} (open it in https://ui.perfetto.dev)", file=sys.stderr)
    if args.plot:
        from .profile_plot import plot

        plot(report, args.plot)
        print(f"plot: {args.plot}", file=sys.stderr)
    return 0


def _profile(args: argparse.Namespace) -> tuple[dict, str]:
    from .profile import ProfileConfig, run_profile
    from .profile_report import render

    models = tuple(args.models or [DEFAULT_MODELS])
    for m in models:
        if not Path(m).is_dir():
            raise ValueError(f"model folder {m} not found")
    cfg = ProfileConfig(models=models, runs=args.runs, warmup=args.warmup, threads=args.threads,
                        providers=tuple(args.providers), openvino_precision=args.openvino_precision,
                        thread_pool=args.thread_pool, allow_spinning=not args.no_spinning, peers=args.peers,
                        data=args.data, scene=args.scene, frame=args.frame, camera_size=args.camera_size,
                        budget=args.budget, value_dtype=args.value_dtype, response_format=args.format,
                        op_runs=args.op_runs, top=args.top, trace=args.trace, compare_torch=args.compare_torch,
                        checkpoint=args.checkpoint)
    report = run_profile(cfg, progress=not args.quiet)
    return report, render(report)


def _load(args: argparse.Namespace) -> tuple[dict, str]:
    from .load import LoadConfig, daemon_info, render_load, run_load
    from .profile_input import benchmark_input, synthetic_input

    cfg = LoadConfig(url=args.url, requests=args.requests, concurrency=None if args.rate else (args.concurrency or 1),
                     rate=args.rate, duration_s=args.duration, timeout_s=args.timeout, collaborate=not args.alone,
                     response_format=args.format)
    if args.data:
        uav = benchmark_input(args.data, 1, args.scene, args.frame, args.camera_size).uavs[0]
    else:
        info = daemon_info(cfg)["model"]
        uav = synthetic_input(tuple(info["image_size"]), len(info["cameras"]), 1, args.camera_size).uavs[0]
    report = run_load(cfg, uav, progress=not args.quiet)
    return report, render_load(report)
