"""`mcop-edge synth`, `mcop-edge annotate` and `mcop-edge view`: the synthetic benchmark, labels for
real data, and a look at any dataset source (docs/DATASET.md). The handlers import the training
side (numba for synth and annotate) inside."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .cli_util import (
    CliError,
    check_writable_file,
    need_extra,
    non_negative_int,
    positive_int,
    whole_numbers,
    write_text,
)


def add_parsers(sub) -> None:
    _add_synth(sub)
    _add_annotate(sub)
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
    p.add_argument("--image-size", type=whole_numbers("W,H", least=32), metavar="W,H",
                   help="every camera's image size in pixels, 32 to 4096 a side (default: the preset's, tiny 256,128 "
                        "oblique and 256,144 five); the field of view stays, so a larger image sees the same scene "
                        "finer. The semantics stay the seed's; the visibility masks are cast from the finer depth")
    p.add_argument("--overwrite", action="store_true", help="replace an existing benchmark folder")
    p.add_argument("--preview", action="store_true", help="also write OUT/preview.png (a contact sheet)")
    p.add_argument("--json", metavar="FILE", help="write the timing figures as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)


def cmd_synth(args: argparse.Namespace) -> int:
    gen = need_extra("mcop_edge.models.data.synth.generate", "synth")
    cfg = gen.SynthConfig(out=args.out, preset=args.preset, scenes=args.scenes, frames=args.frames, uavs=args.uavs,
                          rig=args.rig, seed=args.seed, workers=args.workers, image_format=args.image_format,
                          overwrite=args.overwrite, image_size=args.image_size)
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
    from mcop_edge.models.data.reader import DatasetError
    from mcop_edge.models.data.source import open_dataset
    from mcop_edge.models.data.synth.preview import write_preview

    try:
        ds = open_dataset(root)
        frames = ds.scene_frames()
        scene = scene or next(iter(frames))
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
    p = sub.add_parser("view", help="render a contact sheet PNG of one frame of any dataset",
                       description="Write a PNG with each UAV's images beside top-down maps of its labels, "
                                   "mask_camera and mask_swarm. Reads every source: the synthetic benchmark, "
                                   "nuScenes-format swarms and COLMAP models (docs/DATASET.md).")
    p.add_argument("data", help="dataset folder (or its mcop-dataset.json)")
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
    data = Path(args.data)
    out = Path(args.out) if args.out else (data.parent if data.is_file() else data) / "preview.png"
    print(_preview(Path(args.data), args.scene, args.frame, out))
    return 0


def _stats(root: Path, json_path: str | None) -> int:
    from mcop_edge.models.data.reader import DatasetError
    from mcop_edge.models.data.source import open_dataset
    from mcop_edge.models.data.stats import dataset_stats

    if json_path:
        check_writable_file(json_path)
    try:
        stats = dataset_stats(open_dataset(root))
    except DatasetError as e:
        raise CliError(str(e)) from None
    for split, s in stats.items():
        shares = ", ".join(f"{k} {v:.1%}" for k, v in s["class_share"].items())
        print(f"{split}: {s['uav_frames']} UAV-frames; mask_camera {s['mask_camera_mean']:.1%} of the grid, "
              f"mask_swarm {s['mask_swarm_mean']:.1%}; classes: {shares}")
    if json_path:
        write_text(json_path, json.dumps(stats, indent=1) + "\n")
    return 0


def _add_annotate(sub) -> None:
    p = sub.add_parser("annotate", help="occupancy labels for a dataset from a labelled point cloud or mesh",
                       description="Voxelise a labelled cloud or mesh (PLY or NPZ, in the dataset's world frame) into "
                                   "every UAV's ego grid, ray-cast mask_camera and mask_swarm from the dataset's "
                                   "cameras, and write Occ3D-style labels.npz files. Resumes after the last finished "
                                   "scene (docs/DATASET.md).")
    p.add_argument("data", help="dataset folder (or its mcop-dataset.json) whose cameras and poses are labelled")
    p.add_argument("--cloud", required=True, help="labelled point cloud or triangle mesh: .ply or .npz")
    p.add_argument("--preset", default="air-co-pred", choices=["air-co-pred", "uav3d", "gauuscene", "tiny"],
                   help="label grid: air-co-pred 250×250×64 of 0.4 m, uav3d 280×280×64 of 0.4 m, gauuscene "
                        "250×250×40 of 2 m, tiny 64×64×16 of 1.5625×1.5625×1.6 m (default: air-co-pred)")
    p.add_argument("--grid", metavar="X,Y,Z", help="label grid cells instead of the preset's (with --voxel)")
    p.add_argument("--voxel", metavar="S[,SY,SZ]", help="label voxel size in metres instead of the preset's")
    p.add_argument("--world-res", type=float, metavar="M",
                   help="world voxel edge the cloud is binned into (default: the smallest label voxel / 2); "
                        "no finer than the cloud's point spacing")
    p.add_argument("--out", help="label folder (default: the dataset's own, DATA/gts)")
    p.add_argument("--label-map", metavar="JSON", help="the cloud's class ids to ours: {\"id\": \"building\", …} "
                                                        "(default: the cloud uses our ids 0..6)")
    p.add_argument("--label-field", help="PLY property holding the label (default: label, class, semantic, …)")
    p.add_argument("--scenes", metavar="A,B", help="only these scenes (default: all)")
    p.add_argument("--no-fill", action="store_true", help="do not fill the interiors a surface cloud leaves hollow")
    p.add_argument("--no-boxes", action="store_true",
                   help="do not paint the dataset's annotated boxes (nuScenes sample_annotation: vehicles in traffic) "
                        "into each frame")
    p.add_argument("--close-holes", type=non_negative_int, default=1, metavar="N",
                   help="the fill's flood keeps N world voxels off surfaces, so holes up to 2N voxels wide in a "
                        "sampled surface stay shut (and gaps that narrow between solids are filled; default: 1)")
    p.add_argument("--max-image-width", type=positive_int, default=1600,
                   help="cast depth at most this many pixels wide, intrinsics scaled (default: 1600)")
    p.add_argument("--chunk", type=positive_int, default=1_000_000, help="points read at a time (default: 1000000)")
    p.add_argument("--overwrite", action="store_true", help="redo scenes annotated with other settings")
    p.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_annotate)


def _numbers(text: str | None, n: int, kind, what: str) -> tuple | None:
    if text is None:
        return None
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) == 1 and n == 3 and kind is float:
        values = values * 3
    if len(values) != n or not all(v > 0 for v in values):
        raise CliError(f"{what} must be {n} positive numbers separated by commas, got {text!r}")
    return values


def cmd_annotate(args: argparse.Namespace) -> int:
    ann = need_extra("mcop_edge.models.data.annotate.annotate", "synth")
    from mcop_edge.models.data.annotate.cloud import CloudError
    from mcop_edge.models.data.reader import DatasetError
    from mcop_edge.runtime.grid import EgoGrid

    grid = ann.GRID_PRESETS[args.preset]
    shape, voxel = _numbers(args.grid, 3, int, "--grid"), _numbers(args.voxel, 3, float, "--voxel")
    grid = EgoGrid(shape or grid.shape, voxel or grid.voxel_size)
    if args.world_res is not None and not args.world_res > 0:
        raise CliError(f"--world-res must be positive, got {args.world_res}")
    if args.json:
        check_writable_file(args.json)
    cfg = ann.AnnotateConfig(data=args.data, cloud=args.cloud, out=args.out, grid=grid, world_res=args.world_res,
                             label_map=args.label_map, label_field=args.label_field,
                             scenes=tuple(s for s in (args.scenes or "").split(",") if s), fill=not args.no_fill,
                             close_holes=args.close_holes, boxes=not args.no_boxes,
                             max_image_width=args.max_image_width, chunk=args.chunk, overwrite=args.overwrite)
    try:
        summary = ann.annotate(cfg, progress=not args.quiet)
    except (DatasetError, CloudError, ann.AnnotateError) as e:
        raise CliError(str(e)) from None
    except OSError as e:  # a label folder that cannot be written, a disk that fills up
        raise CliError(f"{e.filename or cfg.out or args.data}: {e.strerror or e}") from None
    done, skipped = summary["scenes_done"], summary["scenes_skipped"]
    line = f"labelled {summary['uav_frames']} UAV-frames of {len(done)} scene{'s' if len(done) != 1 else ''} " \
           f"into {summary['out']}"
    if done:
        line += (f" ({summary['points']:,} points → {summary['world_voxels']:,} world voxels of "
                 f"{summary['world_res']} m in {summary['voxelize_seconds']} s; labels in "
                 f"{summary['label_seconds']} s)")
    if summary.get("boxes"):
        line += f"; {summary['boxes']:,} annotated boxes painted"
    if skipped:
        line += f"; {len(skipped)} scene{'s' if len(skipped) != 1 else ''} already done with these settings"
    print(line)
    if args.json:
        write_text(args.json, json.dumps(summary, indent=1) + "\n")
    return 0
