"""The export's command-line options, shared by `python export/to_onnx.py` and `mcop-edge export`
(argparse only, so the drone-side CLI can list them without importing torch)."""

from __future__ import annotations

import argparse

DESCRIPTION = ("Split a trained MCOP checkpoint at the AAR boundary into encoder.onnx, mask.onnx and fusion.onnx "
               "(standard ONNX operators only), write manifest.json, and check onnxruntime against PyTorch.")


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--checkpoint", required=True, help="a checkpoint of mcop-edge train (model.pt)")
    p.add_argument("--out", required=True, help="model folder for the graphs and manifest.json")
    p.add_argument("--data", help="benchmark folder: parity on its val frames; needed by --int8")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset, 17..20 (default 17)")
    p.add_argument("--simplify", action="store_true", help="simplify the graphs with onnxslim")
    prec = p.add_mutually_exclusive_group()
    prec.add_argument("--int8", action="store_true", help="static int8 QDQ of the convolutions, calibrated on --data")
    prec.add_argument("--fp16", action="store_true", help="fp16 weights and activations (for GPU providers)")
    p.add_argument("--parity-frames", type=_count, default=2, help="val swarm frames in the parity report (default 2)")
    p.add_argument("--calibration-frames", type=_count, default=8,
                   help="train swarm frames for int8 calibration (default 8)")
    p.add_argument("--eval-frames", type=_count, default=10,
                   help="val swarm frames for the int8/fp16 mIoU change (default 10)")
    p.add_argument("--json", metavar="FILE", help="also write the manifest (with the parity report) here")
    return p
