"""`mcop-edge synth` and `mcop-edge view`: the synthetic benchmark and a look at it (docs/DATASET.md).
Both need the synth extra (numba), imported inside the handlers."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .cli_util import CliError, check_writable_file, need_extra, non_negative_int, positive_int, write_text


def add_parsers(sub) -> None:
    _add_synth(sub)
    _add_view(sub)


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


def cmd_synth(args: argparse.Namespace) -> int:
    gen = need_extra("mcop_edge.models.data.synth.generate", "synth")
    cfg = gen.SynthConfig(out=args.out, preset=args.preset, scenes=args.scenes, frames=args.frames, uavs=args.uavs,
                          rig=args.rig, seed=args.seed, workers=args.workers, image_format=args.image_format,
                          overwrite=args.overwrite)
    if args.json:
        check_writable_file(args.json)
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
        write_text(args.json, json.dumps(figures, indent=1) + "\n")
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
        check_writable_file(out)
        return write_preview(ds.load(scene, frame), out)
    except DatasetError as e:
        raise CliError(str(e)) from None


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


def cmd_view(args: argparse.Namespace) -> int:
    if args.stats:
        return _stats(Path(args.data), args.json)
    out = Path(args.out) if args.out else Path(args.data) / "preview.png"
    print(_preview(Path(args.data), args.scene, args.frame, out))
    return 0


def _stats(root: Path, json_path: str | None) -> int:
    from mcop_edge.models.data.reader import DatasetError, SynthDataset
    from mcop_edge.models.data.stats import dataset_stats

    if json_path:
        check_writable_file(json_path)
    try:
        stats = dataset_stats(SynthDataset(root))
    except DatasetError as e:
        raise CliError(str(e)) from None
    for split, s in stats.items():
        shares = ", ".join(f"{k} {v:.1%}" for k, v in s["class_share"].items())
        print(f"{split}: {s['uav_frames']} UAV-frames; mask_camera {s['mask_camera_mean']:.1%} of the grid, "
              f"mask_swarm {s['mask_swarm_mean']:.1%}; classes: {shares}")
    if json_path:
        write_text(json_path, json.dumps(stats, indent=1) + "\n")
    return 0
