"""The `mcop-edge` command line: one entry point, a subcommand per job.

Subcommands that need the training side import it inside the handler, so the drone-side install
(`pip install mcop-edge`) never imports torch or numba and says which extra to install instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .cli_util import CliError, _int_at_least, non_negative_int, positive_int
from .cli_util import check_writable_file as _check_writable_file
from .cli_util import write_text as _write_text

PROG = "mcop-edge"


def _need_extra(module: str, extra: str):
    """Import `module`, or explain which extra provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and e.name.split(".")[0] in ("numba", "torch", "onnx", "onnxslim"):
            raise CliError(f"this command needs {e.name}: pip install \"mcop-edge[{extra}]\"") from None
        raise


def cmd_synth(args: argparse.Namespace) -> int:
    gen = _need_extra("mcop_edge.models.data.synth.generate", "synth")
    cfg = gen.SynthConfig(out=args.out, preset=args.preset, scenes=args.scenes, frames=args.frames, uavs=args.uavs,
                          rig=args.rig, seed=args.seed, workers=args.workers, image_format=args.image_format,
                          overwrite=args.overwrite)
    if args.json:
        _check_writable_file(args.json)
    try:
        result = gen.generate(cfg, progress=not args.quiet)
    except gen.SynthError as e:
        raise CliError(str(e)) from None
    index = result["index"]
    splits = " / ".join(f"{n} {s}" for s, n in index["splits"].items())
    print(f"wrote {result['uav_frames']} UAV-frames ({len(index['scenes'])} scenes: {splits}) to {result['out']} "
          f"in {result['seconds']:.1f} s ({result['uav_frames_per_s']:.2f} UAV-frames/s, "
          f"{cfg.workers} worker{'s' if cfg.workers > 1 else ''})")
    if args.preview:
        path = _preview(Path(result["out"]), None, 0, Path(result["out"]) / "preview.png")
        print(f"preview: {path}")
    if args.json:
        figures = {k: result[k] for k in ("out", "seconds", "uav_frames", "uav_frames_per_s", "config")}
        _write_text(args.json, json.dumps(figures, indent=1) + "\n")
    return 0


def _preview(root: Path, scene: str | None, frame: int, out: Path) -> Path:
    from mcop_edge.models.data.reader import DatasetError, SynthDataset
    from mcop_edge.models.data.synth.preview import write_preview

    try:
        ds = SynthDataset(root)
        scene = scene or ds.index["scenes"][0]["name"]
        frames = {s["name"]: s["frames"] for s in ds.index["scenes"]}
        if scene not in frames:
            raise CliError(f"no scene {scene!r} in {root}; it has {', '.join(list(frames)[:5])}"
                           + (" …" if len(frames) > 5 else ""))
        if not 0 <= frame < frames[scene]:
            raise CliError(f"--frame must be in 0..{frames[scene] - 1} for {scene}, got {frame}")
        _check_writable_file(out)
        return write_preview(ds.load(scene, frame), out)
    except DatasetError as e:
        raise CliError(str(e)) from None


def cmd_view(args: argparse.Namespace) -> int:
    if args.stats:
        return _stats(Path(args.data), args.json)
    out = Path(args.out) if args.out else Path(args.data) / "preview.png"
    print(_preview(Path(args.data), args.scene, args.frame, out))
    return 0


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"must be 'on' or 'off', got {text!r}")
    return text == "on"


def _unit_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number between 0 and 1, got {text!r}")
    return v


def cmd_train(args: argparse.Namespace) -> int:
    tr = _need_extra("mcop_edge.models.train", "train")
    from mcop_edge.models.data.reader import DatasetError

    cfg = tr.TrainConfig(data=args.data, out=args.out, preset=args.preset, collab=args.collab, compress=args.compress,
                         aar_straight_through=args.aar_straight_through, threshold=args.threshold,
                         select=args.select, epochs=args.epochs, lr=args.lr, batch_frames=args.batch_frames,
                         seed=args.seed, augment=not args.no_augment, max_steps=args.max_steps, resume=args.resume)
    if (Path(args.out) / "last.pt").exists() and not args.resume:
        raise CliError(f"{args.out} already holds a run (last.pt); pass --resume to continue it, "
                       "or choose another --out")
    try:
        summary = tr.train(cfg, progress=not args.quiet)
    except (DatasetError, ValueError) as e:
        raise CliError(str(e)) from None
    print(f"trained {summary['steps']} steps in {summary['seconds']:.0f} s on {summary['device']}; "
          f"model: {Path(args.out) / 'model.pt'}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    if (args.checkpoint is None) == (args.models is None):
        raise CliError("give --checkpoint (PyTorch) or --models (the exported graphs under onnxruntime)")
    if args.json:
        _check_writable_file(args.json)
    if args.models:
        r = _eval_graphs(args)
    else:
        ev = _need_extra("mcop_edge.models.evaluate", "train")
        from mcop_edge.models.checkpoint import CheckpointError
        from mcop_edge.models.data.reader import DatasetError

        try:
            r = ev.evaluate(ev.EvalConfig(data=args.data, checkpoint=args.checkpoint, split=args.split,
                                          uavs=args.uavs, threshold=args.threshold, select=args.select,
                                          max_frames=args.max_frames), progress=not args.quiet)
        except (CheckpointError, DatasetError, ValueError) as e:
            raise CliError(str(e)) from None
    for name in ("single_in_mask_camera", "single_in_mask_swarm", "collaborative_in_mask_swarm"):
        s = r[name]
        miou = "n/a" if s["miou"] is None else f"{100 * s['miou']:.2f}"
        geo = "n/a" if s["geometric_iou"] is None else f"{100 * s['geometric_iou']:.2f}"
        print(f"{name:28s} mIoU {miou:>6s}  geometric IoU {geo:>6s}")
    if args.models:
        if args.json:
            _write_text(args.json, json.dumps(r, indent=1) + "\n")
        return 0
    cv = r["cv_bytes"]
    print(f"CV per transmission: mean {cv['mean'] / 1024:.2f} KiB ({cv['mean_MB']:.5f} MB), p95 {cv['p95'] / 1024:.2f} "
          f"KiB; full grid {cv['full_grid_bytes'] / 1024:.2f} KiB")
    if args.json:
        _write_text(args.json, json.dumps(r, indent=1) + "\n")
    return 0


def _eval_graphs(args: argparse.Namespace) -> dict:
    from mcop_edge.runtime.manifest import ModelError
    from mcop_edge.runtime.providers import share_thread_pool
    from mcop_edge.service.eval_graphs import evaluate_graphs
    from mcop_edge.service.profile_input import InputError

    for flag in ("uavs", "threshold", "select"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag} applies to --checkpoint only (the graphs' ξ and selection are fixed at export)")
    share_thread_pool(0)  # the three graphs on one pool (docs/RESULTS.md, "Thread pools")
    try:
        return evaluate_graphs(args.models, args.data, args.split, args.max_frames, progress=not args.quiet)
    except (ModelError, InputError, ValueError) as e:
        raise CliError(str(e)) from None


def cmd_export(args: argparse.Namespace) -> int:
    to_onnx = _need_extra("mcop_edge.export.to_onnx", "train")
    return to_onnx.run(args, f"{PROG} export")


def _floats(n: int, what: str):
    """An argparse type: `n` comma-separated numbers."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            values = ()
        if len(values) != n or not all(abs(v) < float("inf") for v in values):
            raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
        return values

    return parse


def cmd_sim_autopilot(args: argparse.Namespace) -> int:
    from mcop_edge.service import sim_autopilot as sim

    try:
        traj = sim.Trajectory(kind=args.trajectory, center=args.center, altitude=args.altitude, radius=args.radius,
                              speed=args.speed, yaw_deg=args.yaw, pitch_deg=args.pitch, roll_deg=args.roll,
                              length=args.length, spacing=args.spacing,
                              lanes=args.lanes)
    except ValueError as e:
        raise CliError(str(e)) from None
    try:
        return sim.run(args.connect, traj, args.origin, args.system_id, args.rate, args.duration)
    except OSError as e:
        raise CliError(f"cannot use {args.connect}: {e}") from None


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from mcop_edge.runtime.manifest import ModelError
    from mcop_edge.runtime.providers import ProviderError, physical_cores, share_thread_pool
    from mcop_edge.service.app import Daemon, create_app
    from mcop_edge.service.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, models=args.models, uav_id=args.uav_id, host=args.host, port=args.port,
                          mavlink=args.mavlink, origin=args.origin, peers=args.peer, deadline_ms=args.deadline_ms,
                          frame_tolerance_ms=args.frame_tolerance_ms, swarm_key=args.swarm_key,
                          value_dtype=args.value_dtype, byte_budget=args.byte_budget, threads=args.threads,
                          thread_pool=args.thread_pool, spinning=False if args.no_spinning else None,
                          providers=args.providers)
        if cfg.thread_pool == "shared":
            share_thread_pool(cfg.threads)
        daemon = Daemon(cfg)
        daemon.load()
    except (ConfigError, ModelError, ProviderError, ValueError) as e:
        raise CliError(str(e)) from None
    threads = cfg.threads or physical_cores()
    pool = "one shared pool" if cfg.thread_pool == "shared" else "a pool per graph"
    print(f"mcop-edge serve: UAV {cfg.uav_id} on http://{cfg.host}:{cfg.port} (model {cfg.models}, "
          f"{len(cfg.peers)} peer(s), pose from {cfg.mavlink or 'requests'}; {daemon.engine.providers[0]}, "
          f"{threads} thread(s), {pool})", flush=True)
    uvicorn.run(create_app(cfg, daemon), host=cfg.host, port=cfg.port, log_level=args.log_level)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from mcop_edge.service.demo import DemoError, run_demo

    if args.json:
        _check_writable_file(args.json)
    try:
        result = run_demo(args.data, args.models, args.out, args.uavs, args.frames, args.scene, args.port,
                          args.mavlink_port)
    except (DemoError, OSError, ValueError, KeyError) as e:
        raise CliError(str(e)) from None
    if args.json:
        _write_text(args.json, json.dumps(result, indent=1) + "\n")
    return 0


def _stats(root: Path, json_path: str | None) -> int:
    from mcop_edge.models.data.reader import DatasetError, SynthDataset
    from mcop_edge.models.data.stats import dataset_stats

    if json_path:
        _check_writable_file(json_path)
    try:
        stats = dataset_stats(SynthDataset(root))
    except DatasetError as e:
        raise CliError(str(e)) from None
    for split, s in stats.items():
        shares = ", ".join(f"{k} {v:.1%}" for k, v in s["class_share"].items())
        print(f"{split}: {s['uav_frames']} UAV-frames; mask_camera {s['mask_camera_mean']:.1%} of the grid, "
              f"mask_swarm {s['mask_swarm_mean']:.1%}; classes: {shares}")
    if json_path:
        _write_text(json_path, json.dumps(stats, indent=1) + "\n")
    return 0


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="generate the synthetic multi-UAV occupancy benchmark",
                       description="Generate procedural towns seen by a UAV swarm: ray-cast images, Occ3D-style "
                                   "labels and visibility masks, calibrations and poses (docs/DATASET.md).")
    p.add_argument("--out", required=True, help="output folder (created; must be new or empty)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"], help="size preset (default: tiny)")
    p.add_argument("--scenes", type=positive_int, help="number of scenes (default: the preset's, 50 for tiny)")
    p.add_argument("--frames", type=positive_int, help="frames per scene (default: the preset's, 10 for tiny)")
    p.add_argument("--uavs", type=positive_int, help="UAVs per scene (default: 4 oblique, 5 five)")
    p.add_argument("--rig", default="oblique", choices=["oblique", "five"],
                   help="cameras per UAV: one oblique (Air-Co-Pred-like) or five (UAV3D-like)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default: 0)")
    p.add_argument("--workers", type=positive_int, default=min(os.cpu_count() or 1, 8),
                   help="worker processes (default: the number of cores, at most 8)")
    p.add_argument("--image-format", choices=["jpg", "png"], help="image files (default: the preset's, jpg)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing benchmark folder")
    p.add_argument("--preview", action="store_true", help="also write OUT/preview.png (a contact sheet)")
    p.add_argument("--json", metavar="FILE", help="write the timing figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)


def _add_view(sub) -> None:
    p = sub.add_parser("view", help="render a contact sheet PNG of one benchmark frame",
                       description="Write a PNG with each UAV's images beside top-down maps of its labels, "
                                   "mask_camera and mask_swarm.")
    p.add_argument("data", help="benchmark folder written by `mcop-edge synth`")
    p.add_argument("--scene", help="scene name (default: the first)")
    p.add_argument("--frame", type=non_negative_int, default=0, help="frame index (default: 0)")
    p.add_argument("--out", help="PNG to write (default: DATA/preview.png)")
    p.add_argument("--stats", action="store_true",
                   help="instead of a sheet, print class shares and observed shares of the grid per split")
    p.add_argument("--json", metavar="FILE", help="with --stats: also write them as JSON")
    p.set_defaults(func=cmd_view)


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train MCOP on a benchmark (needs the train extra)",
                       description="Train the MCOP network: AdamW (peak lr: tiny 1e-3, paper 2e-4) with a cosine "
                                   "schedule, augmentation, checkpoints (OUT/last.pt each epoch, OUT/model.pt at "
                                   "the end), resume. "
                                   "Multi-GPU: torchrun --nproc-per-node N -m mcop_edge.service.cli train ...")
    p.add_argument("--data", required=True, help="benchmark folder (mcop-edge synth)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    p.add_argument("--collab", type=_on_off, default=True, help="on (default): train with peers; off: alone")
    p.add_argument("--compress", default="aar", choices=["aar", "avg", "conv", "none"])
    p.add_argument("--aar-straight-through", type=_on_off, default=True, metavar="on|off",
                   help="on (default): the task loss also reaches AAR's occupancy logits through the valid "
                        "mask; off: they learn from their BCE alone (the forward is the same either way)")
    p.add_argument("--threshold", type=_unit_float, default=0.8, help="DMPG support threshold ξ (default 0.8)")
    p.add_argument("--select", default="dmpg", choices=["dmpg", "full"],
                   help="what peers send in training: dmpg (default) or full (every cell; the DMPG ablation)")
    p.add_argument("--epochs", type=positive_int, default=6)
    p.add_argument("--lr", type=float, help="peak learning rate (default: tiny 1e-3, paper 2e-4)")
    p.add_argument("--batch-frames", type=positive_int, default=1, help="swarm frames per step")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--max-steps", type=positive_int, help="stop after this many steps (smoke runs)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="single-UAV vs collaborative mIoU and CV of a checkpoint (or exported graphs)")
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", help="a checkpoint, evaluated in PyTorch")
    p.add_argument("--models", help="an exported model folder, evaluated under onnxruntime (no torch)")
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--uavs", type=positive_int, help="use the first N UAVs of each frame")
    p.add_argument("--threshold", type=_unit_float, help="DMPG threshold ξ (default: the checkpoint's)")
    p.add_argument("--select", choices=["dmpg", "full"],
                   help="what peers send: dmpg (requested ∩ supported cells) or full (every cell); "
                        "default: the checkpoint's")
    p.add_argument("--max-frames", type=positive_int)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)


def _add_export(sub) -> None:
    from mcop_edge.export.options import DESCRIPTION, add_arguments

    p = sub.add_parser("export", help="split a checkpoint into encoder/mask/fusion ONNX graphs + manifest",
                       description=DESCRIPTION)
    add_arguments(p)
    p.set_defaults(func=cmd_export)


def _add_sim_autopilot(sub) -> None:
    p = sub.add_parser("sim-autopilot", help="a simulated MAVLink 2 autopilot flying a trajectory",
                       description="Send HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED and GLOBAL_POSITION_INT of a "
                                   "simulated flight; honours MAV_CMD_SET_MESSAGE_INTERVAL.")
    p.add_argument("--connect", default="udpout:127.0.0.1:14551", help="pymavlink connection string")
    p.add_argument("--trajectory", default="hover", choices=["hover", "orbit", "lawnmower"])
    p.add_argument("--origin", type=_floats(3, "--origin"), default=(47.397742, 8.545594, 488.0),
                   help="geodetic origin of the world frame: lat,lon,alt (GLOBAL_POSITION_INT is relative to it)")
    p.add_argument("--center", type=_floats(2, "--center"), default=(0.0, 0.0), help="ENU x,y of the trajectory")
    p.add_argument("--altitude", type=float, default=55.0, help="metres above the origin")
    p.add_argument("--radius", type=float, default=30.0, help="orbit radius, m")
    p.add_argument("--speed", type=float, default=5.0, help="m/s")
    p.add_argument("--yaw", type=float, default=0.0, help="hover heading, degrees counter-clockwise from east")
    p.add_argument("--pitch", type=float, default=0.0, help="hover pitch, degrees nose down")
    p.add_argument("--roll", type=float, default=0.0, help="hover roll, degrees right wing down")
    p.add_argument("--length", type=float, default=80.0, help="lawnmower lane length, m")
    p.add_argument("--spacing", type=float, default=20.0, help="lawnmower lane spacing, m")
    p.add_argument("--lanes", type=positive_int, default=4)
    p.add_argument("--system-id", type=_int_at_least(1, "1..255"), default=1)
    p.add_argument("--rate", type=float, default=10.0, help="default rate of each pose message, Hz")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until killed)")
    p.set_defaults(func=cmd_sim_autopilot)


def _add_serve(sub) -> None:
    p = sub.add_parser("serve", help="the UAV daemon: onnxruntime, MAVLink pose, peer exchange, HTTP API",
                       description="Serve /predict, /v1/frame and /v1/collab/request for one UAV. Every setting can "
                                   "also come from --config FILE.toml or an MCOP_EDGE_<SETTING> environment "
                                   "variable (flags win, then the environment, then the file).")
    p.add_argument("--config", help="TOML file with any of the settings (and [[cameras]])")
    p.add_argument("--models", help="exported model folder (default models/zoo/tiny)")
    p.add_argument("--uav-id", type=_int_at_least(0, "0..65535"))
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=positive_int, help="default 8101")
    p.add_argument("--mavlink", help="pymavlink URL of the autopilot, e.g. udpin:127.0.0.1:14551")
    p.add_argument("--origin", type=_floats(3, "--origin"), help="geodetic world origin lat,lon,alt")
    p.add_argument("--peer", action="append", help="a peer's base URL (repeat for several)")
    p.add_argument("--deadline-ms", type=float, help="wait for peers at most this long (default 150)")
    p.add_argument("--frame-tolerance-ms", type=float, help="answer peers from a frame this close (default 1000)")
    p.add_argument("--swarm-key", help="shared secret: HMAC on collaboration messages")
    p.add_argument("--value-dtype", choices=["fp16", "int8"], help="of the blobs sent (default fp16)")
    p.add_argument("--byte-budget", type=positive_int, help="ask peers for blobs of at most this many bytes")
    p.add_argument("--threads", type=_int_at_least(0, "non-negative"), help="onnxruntime intra-op threads")
    p.add_argument("--thread-pool", choices=["shared", "per_session"],
                   help="one onnxruntime thread pool for the three graphs (default) or one per graph")
    p.add_argument("--no-spinning", action="store_true", help="per_session pools: threads sleep after each run")
    p.add_argument("--providers", nargs="+", metavar="EP", help="cpu (default) or openvino (the openvino extra)")
    p.add_argument("--log-level", default="warning", choices=["critical", "error", "warning", "info", "debug"])
    p.set_defaults(func=cmd_serve)


def _add_profile(sub) -> None:
    from . import profile_cli

    profile_cli.add_parser(sub)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="K daemons + K simulated autopilots on loopback playing a benchmark scene",
                       description="Start one `serve` and one `sim-autopilot` process per UAV, play frames of a "
                                   "benchmark scene through /v1/frame and /predict, print single vs collaborative "
                                   "mIoU, bytes per transmission and latency, write OUT/demo.png, stop everything.")
    p.add_argument("--data", default="data/tiny", help="benchmark folder (mcop-edge synth)")
    p.add_argument("--models", default="models/zoo/tiny", help="exported model folder")
    p.add_argument("--out", default="demo_out", help="folder for the picture, configs and daemon logs")
    p.add_argument("--uavs", type=_int_at_least(2, "at least 2"), help="UAVs (default: all of the scene)")
    p.add_argument("--frames", type=positive_int, default=3)
    p.add_argument("--scene", help="default: the first validation scene")
    p.add_argument("--port", type=positive_int, default=8101, help="first daemon's HTTP port")
    p.add_argument("--mavlink-port", type=positive_int, default=14551, help="first daemon's MAVLink UDP port")
    p.add_argument("--json", metavar="FILE")
    p.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Multi-UAV collaborative 3D occupancy prediction "
                                     "(MCOP) on the edge.")
    from mcop_edge import __version__

    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_synth, _add_view, _add_train, _add_eval, _add_export, _add_sim_autopilot, _add_serve,
                _add_profile, _add_demo):  # one function per command adds its flags
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as e:
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted; nothing partial was left behind", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
