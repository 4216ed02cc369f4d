"""`mcop-edge train`, `eval`, `compare`, `calibrate` and `export`: the training side (the train extra,
imported inside the handlers; `eval --models` runs the exported graphs without torch, and `compare`
reads eval JSONs with numpy alone)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mcop_edge.runtime.providers import OPENVINO_PRECISIONS

from .cli_util import (
    PROG,
    CliError,
    check_writable_file,
    need_extra,
    non_negative_int,
    positive_int,
    whole_numbers,
    write_text,
)


def add_parsers(sub) -> None:
    _add_train(sub)
    _add_eval(sub)
    _add_compare(sub)
    _add_calibrate(sub)
    _add_export(sub)


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"must be 'on' or 'off', got {text!r}")
    return text == "on"


def _share(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a share between 0 and 1, got {text!r}")
    return v


def _weight(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a weight of 0 or more, got {text!r}")
    return v


def _unit_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number between 0 and 1, got {text!r}")
    return v


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train MCOP on a benchmark (needs the train extra)",
                       description="Train the MCOP network: AdamW (peak lr: tiny 1e-3, paper 2e-4) with a cosine "
                                   "schedule, augmentation, checkpoints (OUT/last.pt every --save-every steps and "
                                   "each epoch, OUT/model.pt at the end), resume. "
                                   "Multi-GPU: torchrun --nproc-per-node N -m mcop_edge.service.cli train ...")
    p.add_argument("--data", required=True, help="benchmark folder (mcop-edge synth)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--preset", default="tiny", choices=["tiny", "paper"])
    p.add_argument("--collab", type=_on_off, default=True, help="on (default): train with peers; off: alone")
    _add_network_flags(p)
    _add_peer_flags(p)
    _add_loss_flags(p)
    p.add_argument("--amp", type=_on_off, default=False, metavar="on|off",
                   help="bfloat16 autocast in the forward (1.4x faster steps on a CPU with AMX, 5.4x slower on one "
                        "without native bfloat16, which gets a warning; the losses, the anchors' projection and "
                        "the BEV warp stay float32); off (default)")
    p.add_argument("--epochs", type=positive_int, default=6)
    p.add_argument("--lr", type=float, help="peak learning rate (default: tiny 1e-3, paper 2e-4)")
    p.add_argument("--batch-frames", type=positive_int, default=1, help="swarm frames per step")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--max-steps", type=positive_int, help="stop after this many steps (smoke runs)")
    p.add_argument("--save-every", type=non_negative_int, default=100, metavar="STEPS",
                   help="write OUT/last.pt every STEPS steps as well as at each epoch's end, so a killed run "
                        "resumes close to where it stopped (default 100; 0: at epoch ends only)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt")
    p.add_argument("--init", metavar="CHECKPOINT",
                   help="start from a trained checkpoint's weights (a fine-tune: pass the flags of the network it "
                        "holds; --head-activation may differ); the optimizer and the learning-rate schedule start anew")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)


def _add_network_flags(p: argparse.ArgumentParser) -> None:
    """`train`'s flags that choose the network (MCOPConfig)."""
    p.add_argument("--compress", default="aar", choices=["aar", "avg", "conv", "none"])
    p.add_argument("--aar-straight-through", type=_on_off, default=True, metavar="on|off",
                   help="on (default): the task loss also reaches AAR's occupancy logits through the valid "
                        "mask; off: they learn from their BCE alone (the forward is the same either way)")
    p.add_argument("--depth-bins", type=non_negative_int, default=0, metavar="N",
                   help="depth-aware image attention with N depth bins, supervised by the labels' first hit along "
                        "each pixel's ray (docs/MODEL.md, \"Depth\"); 0 (default): off")
    p.add_argument("--depth-attention", type=_on_off, default=True, metavar="on|off",
                   help="with --depth-bins: on (default), the image attention weighs its samples by the depth head; "
                        "off, the depth head is only a training target of the backbone (not exported)")
    p.add_argument("--depth-oracle", type=_on_off, default=False, metavar="on|off",
                   help="with --depth-bins: on, the labels' first-hit depth gates the image attention in place of "
                        "the depth head, the ceiling of depth-aware attention (a diagnostic with ground truth in; "
                        "evaluate it with eval --depth-oracle; docs/MODEL.md, \"Depth\"); off (default)")
    p.add_argument("--depth-prior", type=_on_off, default=False, metavar="on|off",
                   help="with --depth-bins: on, the depth head also reads where each pixel's ray meets the ground "
                        "plane, from the calibration (docs/MODEL.md, \"Depth\"); off (default)")
    p.add_argument("--ground-gate", type=_on_off, default=False, metavar="on|off",
                   help="with --depth-bins and --image-classes on: on, the depth gate takes the ground plane's depth "
                        "on the pixels the image class head calls ground, road or nothing (docs/MODEL.md, "
                        "\"Depth\"); off (default)")
    # the choices repeat network/config.py's DEPTH_SPACES: the CLI must not import torch
    p.add_argument("--depth-space", choices=["camera", "height"], default="camera",
                   help="with --depth-bins: what the depth head's bins measure: camera (default), camera z over "
                        "[0, 120) m; height, the height above the ground of the surface each pixel sees, over the "
                        "grid's height (use --depth-bins 16, the labels' levels; docs/MODEL.md, \"Depth\")")
    p.add_argument("--ray-depth", type=_on_off, default=False, metavar="on|off",
                   help="on: the image attention mixes what each camera's anchors sample with their depth along "
                        "its rays (docs/MODEL.md, \"Depth\"); off (default)")
    p.add_argument("--line-of-sight", type=_on_off, default=False, metavar="on|off",
                   help="on: every voxel of the output grid samples the camera features at its own projection and "
                        "depth, for the decoder (docs/MODEL.md, \"Line of sight\"; not exportable yet); off (default)")
    p.add_argument("--decoder-refine", type=_on_off, default=False, metavar="on|off",
                   help="on: a residual 3x3x3 convolution in the decoder where it reaches the output grid's x-y "
                        "resolution, so that output voxels see their neighbours (docs/MODEL.md, \"CAFI\"); it "
                        "starts as the identity, so a fine-tune (--init) may add it; off (default)")
    p.add_argument("--backbone-width", type=positive_int, metavar="N",
                   help="the ResNet's base width (default: the preset's, tiny 16, paper 64); the encoder's cost "
                        "grows with it (docs/MODEL.md, \"Which lever matters\")")
    p.add_argument("--first-stride", type=int, choices=[4, 8], metavar="4|8",
                   help="the FPN's first stride: 8 (default; the image attention reads strides 8, 16, 32) or 4 "
                        "(4, 8, 16: twice the pixels per car across; stride 32 only enters the FPN's top-down sum; "
                        "docs/MODEL.md, \"Which lever matters\")")
    # the names of models/network/cafi.py's HEAD_ACTIVATIONS (the CLI does not import torch to parse flags)
    p.add_argument("--head-activation", choices=["softplus", "relu", "silu"], metavar="softplus|relu|silu",
                   help="the occupancy head's hidden activation: softplus (default, the paper's), or relu or silu, "
                        "which onnxruntime computes faster (docs/MODEL.md, \"Which lever matters\")")
    p.add_argument("--image-size", type=whole_numbers("W,H", least=32), metavar="W,H",
                   help="the model's camera image size (default: the preset's, tiny 256,128); frames of another "
                        "size are resized to cover it and centre-cropped, the intrinsics with them")
    p.add_argument("--query-downsample", type=whole_numbers("X,Y,Z"), metavar="X,Y,Z",
                   help="output cells per voxel query along x, y, z (default: the preset's, tiny 2,2,4); each must "
                        "divide the output grid. 2,2,2 gives twice the tiny preset's query layers")


def _add_peer_flags(p: argparse.ArgumentParser) -> None:
    """`train`'s flags for what peers send in training and the wire it goes through."""
    p.add_argument("--threshold", type=_unit_float, default=0.8, help="DMPG support threshold ξ (default 0.8)")
    p.add_argument("--select", default="dmpg", choices=["dmpg", "full"],
                   help="what peers send in training: dmpg (default) or full (every cell; the DMPG ablation)")
    p.add_argument("--wire", type=_on_off, default=True, metavar="on|off",
                   help="on (default): every transmission in training is rounded, sometimes trimmed to a random byte "
                        "budget, sometimes lost, as on the drone (docs/MODEL.md)")
    p.add_argument("--wire-int8", type=_share, default=0.25, metavar="SHARE",
                   help="share of transmissions rounded to int8, the rest to fp16 (default 0.25)")
    p.add_argument("--wire-trim", type=_share, default=0.25, metavar="SHARE",
                   help="share trimmed to a byte budget drawn between an empty and the full blob (default 0.25)")
    p.add_argument("--wire-drop", type=_share, default=0.1, metavar="SHARE",
                   help="share of transmissions that never arrive (default 0.1)")


def _add_loss_flags(p: argparse.ArgumentParser) -> None:
    """`train`'s auxiliary heads and loss weights."""
    p.add_argument("--image-classes", type=_on_off, default=False, metavar="on|off",
                   help="on: an auxiliary head learns each pixel's class from the labels (training only, not "
                        "exported); off (default)")
    p.add_argument("--tall-vehicles", type=_on_off, default=False, metavar="on|off",
                   help="with --image-classes on: on, the image class head also tells the vehicles that reach above "
                        "3.2 m (buses, trucks) from the rest (training only); off (default)")
    p.add_argument("--lovasz", type=_weight, default=0.0, metavar="WEIGHT",
                   help="add Lovász-softmax on the semantics with this weight (docs/MODEL.md); 0 (default): off")
    p.add_argument("--affinity", type=_weight, default=0.0, metavar="WEIGHT",
                   help="add scene-class affinity (each class's precision, recall and specificity, and the same "
                        "for occupancy) with this weight (docs/MODEL.md); 0 (default): off")
    p.add_argument("--height-weights", type=_on_off, default=False, metavar="on|off",
                   help="on: the focal term weighs each class's voxels more at the heights where the class is rare "
                        "(the tops of buses, trees and towers), each class keeping its total weight "
                        "(docs/MODEL.md, \"Losses\"); off (default)")
    p.add_argument("--depth-weight", type=_weight, default=1.0, metavar="WEIGHT",
                   help="weight of the depth head's cross-entropy, with --depth-bins (default 1)")
    p.add_argument("--image-class-weight", type=_weight, default=0.5, metavar="WEIGHT",
                   help="weight of the image class head's cross-entropy, with --image-classes on (default 0.5)")
    p.add_argument("--image-lovasz", type=_weight, default=0.0, metavar="WEIGHT",
                   help="with --image-classes on: add Lovász-softmax on the image class head's pixels with this "
                        "weight, which counts the few vehicle pixels as much as the many ground ones (training "
                        "only; docs/MODEL.md); 0 (default): off")


def cmd_train(args: argparse.Namespace) -> int:
    if not args.depth_attention and not args.depth_bins:
        raise CliError("--depth-attention off is about the depth head: pass --depth-bins N with it")
    if args.depth_prior and not args.depth_bins:
        raise CliError("--depth-prior on is an input of the depth head: pass --depth-bins N with it")
    if args.ground_gate and not (args.depth_bins and args.depth_attention and args.image_classes):
        raise CliError("--ground-gate on mixes the ground plane into the depth gate where the image class head sees "
                       "ground: pass --depth-bins N and --image-classes on with it (and not --depth-attention off)")
    if args.tall_vehicles and not args.image_classes:
        raise CliError("--tall-vehicles on is a class of the image class head: pass --image-classes on with it")
    if args.depth_space == "height" and not args.depth_bins:
        raise CliError("--depth-space height bins the depth head by height: pass --depth-bins N with it (16, the "
                       "labels' levels)")
    if args.depth_space == "height" and (args.depth_prior or args.ground_gate):
        raise CliError("--depth-space height does not take --depth-prior or --ground-gate: the ground plane's "
                       "depth is in camera z")
    tr = need_extra("mcop_edge.models.train", "train")
    from mcop_edge.models.data.reader import DatasetError

    cfg = tr.TrainConfig(data=args.data, out=args.out, preset=args.preset, collab=args.collab, compress=args.compress,
                         aar_straight_through=args.aar_straight_through, depth_bins=args.depth_bins, amp=args.amp,
                         depth_attention=args.depth_attention, depth_oracle=args.depth_oracle,
                         depth_prior=args.depth_prior, ground_gate=args.ground_gate, depth_space=args.depth_space,
                         ray_depth=args.ray_depth, line_of_sight=args.line_of_sight,
                         decoder_refine=args.decoder_refine,
                         backbone_width=args.backbone_width, first_stride=args.first_stride,
                         head_activation=args.head_activation, query_downsample=args.query_downsample,
                         image_size=args.image_size, lovasz=args.lovasz,
                         affinity=args.affinity, height_weights=args.height_weights,
                         image_classes=args.image_classes, tall_vehicles=args.tall_vehicles,
                         depth_weight=args.depth_weight,
                         image_class_weight=args.image_class_weight, image_lovasz=args.image_lovasz,
                         save_every=args.save_every,
                         threshold=args.threshold,
                         select=args.select, wire=args.wire, wire_int8_share=args.wire_int8,
                         wire_trim_share=args.wire_trim, wire_drop_share=args.wire_drop, epochs=args.epochs,
                         lr=args.lr, batch_frames=args.batch_frames,
                         seed=args.seed, augment=not args.no_augment, max_steps=args.max_steps, resume=args.resume,
                         init=args.init)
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


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="single-UAV vs collaborative mIoU and CV of a checkpoint (or exported graphs)")
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", help="a checkpoint, evaluated in PyTorch")
    p.add_argument("--models", help="an exported model folder, evaluated under onnxruntime (no torch)")
    p.add_argument("--split", default="val", choices=["train", "val", "test"])
    p.add_argument("--uavs", type=positive_int, help="use the first N UAVs of each frame")
    p.add_argument("--every-ego", action="store_true",
                   help="score every UAV of each frame, each in a swarm of itself and the N-1 UAVs after it "
                        "(cyclically), so that runs with different --uavs score the same egos")
    p.add_argument("--threshold", type=_unit_float, help="DMPG threshold ξ (default: the checkpoint's)")
    p.add_argument("--select", choices=["dmpg", "full"],
                   help="what peers send: dmpg (requested ∩ supported cells) or full (every cell); "
                        "default: the checkpoint's")
    p.add_argument("--max-frames", type=positive_int)
    p.add_argument("--errors", action="store_true",
                   help="also say where the errors lie, alone inside mask_camera, and alone and with peers inside "
                        "mask_swarm: per class, the false positives' distance to the nearest true voxel, the share "
                        "on a camera ray in front of one, and "
                        "precision and recall per height level; and mask_swarm's metrics in the UAV's own view and "
                        "where only peers see, split by whether a peer delivered the pillar (docs/MODEL.md, "
                        "\"Where the errors lie\")")
    p.add_argument("--depth-oracle", action="store_true",
                   help="with --checkpoint, for a model trained with --depth-oracle on: the labels' first-hit depth "
                        "gates its image attention, as in its training")
    p.add_argument("--providers", nargs="+", metavar="EP", help="with --models: cpu (default) or openvino")
    p.add_argument("--openvino-precision", choices=OPENVINO_PRECISIONS,
                   help="with --providers openvino: the CPU device's inference precision (default f32)")
    p.add_argument("--value-dtype", choices=["fp16", "int8"],
                   help="with --models: the blobs' value type, as the daemons' value_dtype (default fp16)")
    p.add_argument("--budget", type=positive_int, metavar="BYTES",
                   help="with --models: every ego asks for at most BYTES per blob, as the daemons' byte_budget")
    p.add_argument("--drop", type=_share, metavar="SHARE",
                   help="with --models: the share of peer answers lost, drawn per ego–peer pair (seed --seed)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="with --drop: the losses' seed (default 0)")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    if (args.checkpoint is None) == (args.models is None):
        raise CliError("give --checkpoint (PyTorch) or --models (the exported graphs under onnxruntime)")
    link = [f"--{k.replace('_', '-')}" for k in ("providers", "openvino_precision", "value_dtype", "budget", "drop")
            if getattr(args, k) is not None]
    if args.checkpoint and link:
        raise CliError(f"{', '.join(link)} apply to --models only")
    if args.models and (args.errors or args.depth_oracle):
        raise CliError(f"{'--errors' if args.errors else '--depth-oracle'} applies to --checkpoint only")
    if args.json:
        check_writable_file(args.json)
    if args.models:
        r = _eval_graphs(args)
    else:
        ev = need_extra("mcop_edge.models.evaluate", "train")
        from mcop_edge.models.checkpoint import CheckpointError
        from mcop_edge.models.data.reader import DatasetError

        try:
            r = ev.evaluate(ev.EvalConfig(data=args.data, checkpoint=args.checkpoint, split=args.split,
                                          uavs=args.uavs, every_ego=args.every_ego, threshold=args.threshold,
                                          select=args.select, max_frames=args.max_frames, errors=args.errors,
                                          depth_oracle=args.depth_oracle),
                            progress=not args.quiet)
        except (CheckpointError, DatasetError, ValueError) as e:
            raise CliError(str(e)) from None
    for name in ("single_in_mask_camera", "single_in_mask_swarm", "collaborative_in_mask_swarm"):
        s = r[name]
        miou = "n/a" if s["miou"] is None else f"{100 * s['miou']:.2f}"
        geo = "n/a" if s["geometric_iou"] is None else f"{100 * s['geometric_iou']:.2f}"
        print(f"{name:28s} mIoU {miou:>6s}  geometric IoU {geo:>6s}")
    if args.models:
        b = r["blob_bytes"]
        print(f"blobs received: {b['received']}, mean {b['mean']:.0f} B, largest {b['max']} B")
        if args.json:
            write_text(args.json, json.dumps(r, indent=1) + "\n")
        return 0
    if args.errors:
        for key in ("errors_alone_in_mask_camera", "errors_alone_in_mask_swarm", "errors_collaborative_in_mask_swarm"):
            _print_errors(key.removeprefix("errors_").replace("_in_", " in ").replace("collaborative", "with peers"),
                          r[key])
        _print_regions(r["regions_alone_in_mask_swarm"], r["regions_collaborative_in_mask_swarm"])
    cv = r["cv_bytes"]
    print(f"CV per transmission: mean {cv['mean'] / 1024:.2f} KiB ({cv['mean_MB']:.5f} MB), p95 {cv['p95'] / 1024:.2f} "
          f"KiB; full grid {cv['full_grid_bytes'] / 1024:.2f} KiB")
    if args.json:
        write_text(args.json, json.dumps(r, indent=1) + "\n")
    return 0


def _print_errors(where: str, errors: dict) -> None:
    print(f"false positives {where}: count, share within 1 / 3 / 7 voxels of a true voxel of the class, share in "
          "front of one on a camera ray")
    for name, e in errors.items():
        shares = [e[k] for k in ("within_1", "within_3", "within_7", "in_front_on_ray")]
        cells = "  ".join("   n/a" if v is None else f"{100 * v:5.1f}%" for v in shares)
        print(f"  {name:11s} {e['false_positives']:>9d}  {cells}")


def _print_regions(alone: dict, together: dict) -> None:
    def pct(v):
        return "  n/a" if v is None else f"{100 * v:5.1f}"

    print("inside mask_swarm by region (docs/MODEL.md, \"Where the errors lie\"): building's and vehicle's share "
          "of their true voxels, then mIoU / building IoU / vehicle IoU alone → with peers")
    for name in alone:
        share, a, t = alone[name]["share_of_true"], alone[name], together[name]
        print(f"  {name:17s} {pct(share['building'])}% {pct(share['vehicle'])}%   "
              + "   ".join(f"{pct(x)} → {pct(y)}" for x, y in ((a["miou"], t["miou"]),
                                                               (a["iou"]["building"], t["iou"]["building"]),
                                                               (a["iou"]["vehicle"], t["iou"]["vehicle"]))))


def _add_compare(sub) -> None:
    p = sub.add_parser("compare", help="the difference between two models' eval figures, with its spread over "
                                       "the split's scenes (a paired bootstrap of `eval --json` files)",
                       description="Each side is one or more `mcop-edge eval … --json` files on the "
                                   "same split (several: seeds, compared by their mean). The split's scenes are "
                                   "resampled with replacement, the same draws for both sides, and each figure "
                                   "pooled again: the interval says how much the choice of scenes moves the "
                                   "difference. Where a side has several runs, a second interval also draws the "
                                   "runs with replacement: the seeds' spread joined to the scenes'.")
    p.add_argument("--base", nargs="+", required=True, metavar="JSON", help="the eval JSONs of the reference model")
    p.add_argument("--other", nargs="+", required=True, metavar="JSON", help="the eval JSONs of the model compared")
    p.add_argument("--resamples", type=positive_int, default=2000, help="bootstrap draws of the scenes (default 2000)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the draws' seed (default 0)")
    p.add_argument("--level", type=_unit_float, default=0.95, help="the intervals' coverage (default 0.95)")
    p.add_argument("--json", metavar="FILE")
    p.set_defaults(func=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> int:
    from mcop_edge.models import scene_bootstrap as sb

    if args.json:
        check_writable_file(args.json)
    sides = []
    for paths in (args.base, args.other):
        results = []
        for path in paths:
            try:
                results.append(json.loads(Path(path).read_text()))
            except OSError as e:
                raise CliError(f"cannot read {path}: {e.strerror or e}") from None
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise CliError(f"{path} is not an eval JSON: {e}") from None
            if not isinstance(results[-1], dict):
                raise CliError(f"{path} is not an eval JSON: it holds a {type(results[-1]).__name__}")
        sides.append(results)
    try:
        r = sb.compare(sides[0], sides[1], list(args.base), list(args.other), resamples=args.resamples,
                       seed=args.seed, level=args.level)
    except sb.SceneBootstrapError as e:
        raise CliError(str(e)) from None

    def pt(v):
        return "   n/a" if v is None else f"{v:6.2f}"

    def span(iv, sign=""):
        return f"{'n/a':^16s}" if iv[0] is None else f"[{iv[0]:{sign}6.2f}, {iv[1]:{sign}6.2f}]"

    def pct(share):
        return f"{'n/a' if share is None else f'{100 * share:.0f} %':>6s}"

    runs = r["runs_resampled"]
    print(f"{len(r['scenes'])} scenes, {r['resamples']} resamples, {100 * r['level']:.0f} % intervals over scenes; "
          f"base: {len(args.base)} run(s), other: {len(args.other)} (each side's mean)"
          + ("; last columns: the runs drawn with replacement too (seeds and scenes)" if runs else ""))
    print(f"  {'figure':34s} {'base':>6s} {'its interval':16s} {'other':>6s} {'other − base':>12s}  "
          f"{'its interval':16s}  higher" + (f"  {'with runs':16s}  higher" if runs else ""))
    for row in r["figures"]:
        d = row["difference"]
        print(f"  {row['figure']:34s} {pt(row['base'])} {span(row['base_interval'])} {pt(row['other'])} "
              f"{'n/a' if d is None else f'{d:+.2f}':>12s}  {span(row['difference_interval'], '+')}  "
              f"{pct(row['other_higher'])}"
              + (f"  {span(row['difference_interval_with_runs'], '+')}  {pct(row['other_higher_with_runs'])}"
                 if runs else ""))
    if args.json:
        write_text(args.json, json.dumps(r, indent=1) + "\n")
    return 0


def _add_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="fit per-class logit offsets on training frames into a new checkpoint",
                       description="Fit one offset per class on the head's logits (free held at 0) by coordinate "
                                   "ascent on the mean of mIoU alone in mask_camera and with peers in mask_swarm, "
                                   "on frames of --split, and write a checkpoint with them folded into the head's "
                                   "last bias (docs/MODEL.md, \"Calibration\"). Export it as any checkpoint.")
    p.add_argument("--checkpoint", required=True, help="the trained checkpoint (left as it is)")
    p.add_argument("--data", required=True, help="a dataset of any source (docs/DATASET.md)")
    p.add_argument("--out", required=True, help="the calibrated checkpoint to write")
    p.add_argument("--split", default="train", choices=["train", "val", "test"],
                   help="the frames to fit on (default train: the validation split stays held out)")
    p.add_argument("--max-frames", type=positive_int, default=25, help="the split's first N frames (default 25)")
    p.add_argument("--json", metavar="FILE", help="write the report (offsets, mIoU before and after) here too")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    cal = need_extra("mcop_edge.models.calibrate", "train")
    from mcop_edge.models.checkpoint import CheckpointError
    from mcop_edge.models.data.reader import DatasetError

    check_writable_file(args.out)
    if args.json:
        check_writable_file(args.json)
    try:
        r = cal.calibrate(cal.CalibrateConfig(data=args.data, checkpoint=args.checkpoint, out=args.out,
                                              split=args.split, max_frames=args.max_frames),
                          progress=not args.quiet)
    except (CheckpointError, DatasetError, ValueError) as e:
        raise CliError(str(e)) from None
    print("offsets: " + ", ".join(f"{k} {v:+.2f}" for k, v in r["offsets"].items()))
    for name in ("alone", "together"):
        print(f"{name:9s} mIoU on {r['frames']} {r['split']} frames of {r['scenes']} scenes: "
              f"{r['miou_before'][name]:.2f} -> {r['miou_after'][name]:.2f}")
    print(f"wrote {args.out}")
    if args.json:
        write_text(args.json, json.dumps(r, indent=1) + "\n")
    return 0


def _eval_graphs(args: argparse.Namespace) -> dict:
    from mcop_edge.runtime.manifest import ModelError
    from mcop_edge.runtime.providers import ProviderError, share_thread_pool
    from mcop_edge.service.eval_graphs import evaluate_graphs
    from mcop_edge.service.profile_input import InputError

    given = [f for f in ("uavs", "threshold", "select") if getattr(args, f) is not None] + \
        (["every-ego"] if args.every_ego else [])
    if given:
        raise CliError(f"--{given[0]} applies to --checkpoint only (the graphs' ξ and selection are fixed at export, "
                       "and they run every UAV of a frame)")
    share_thread_pool(0)  # the three graphs on one pool (docs/RESULTS.md, "Thread pools")
    try:
        return evaluate_graphs(args.models, args.data, args.split, args.max_frames, tuple(args.providers or ("cpu",)),
                               args.openvino_precision or "f32", progress=not args.quiet,
                               value_dtype=args.value_dtype or "fp16", byte_budget=args.budget, drop=args.drop or 0.0,
                               seed=args.seed)
    except (ModelError, ProviderError, InputError, ValueError) as e:
        raise CliError(str(e)) from None


def _add_export(sub) -> None:
    # the flags belong to export/options.py; they are parsed there, so that listing this command
    # imports nothing of the training side (`mcop-edge export --help` shows them)
    p = sub.add_parser("export", help="split a checkpoint into encoder/mask/fusion ONNX graphs + manifest",
                       add_help=False, description="Same as python export/to_onnx.py; see --help.")
    p.set_defaults(func=cmd_export, passthrough=True)


def cmd_export(args: argparse.Namespace) -> int:
    to_onnx = need_extra("mcop_edge.export.to_onnx", "train")
    return to_onnx.main(args.rest, prog=f"{PROG} export")
