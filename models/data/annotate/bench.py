"""Benchmark of `mcop-edge annotate` on the synthetic benchmark (docs/RESULTS.md, "Real datasets"):

- accuracy: per scene of a split, a surface cloud of frame 0 (`synth/surface.py`) is annotated with
  the real command and compared with the generator's labels of frame 0: occupied-voxel IoU, class
  agreement on occupied voxels, `mask_camera` and `mask_swarm` agreement;
- memory: a cloud of `--big-points` points (the scene's surface cloud, jittered copies) written as a
  binary PLY and annotated in a child process; its peak RSS against the size of the points.

python -m mcop_edge.models.data.annotate.bench --data data/tiny --split val [--world-res 0.5]
       [--big-points 2000000,20000000,100000000] [--no-accuracy] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mcop_edge.runtime.classes import FREE

from ..reader import SynthDataset
from ..synth.surface import surface_cloud

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]


def write_ply(path: Path, xyz: np.ndarray, labels: np.ndarray) -> None:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar label\nend_header\n")
    rec = np.empty(len(xyz), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
    rec["x"], rec["y"], rec["z"], rec["label"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], labels
    with path.open("wb") as fh:
        fh.write(head.encode())
        fh.write(rec.tobytes())


def annotate(data: str, cloud: Path, out: Path, scene: str, world_res: float | None) -> tuple[float, float]:
    """(seconds, peak RSS MiB) of one `mcop-edge annotate` run in a child process."""
    args = [*CLI, "annotate", data, "--cloud", str(cloud), "--preset", "tiny", "--out", str(out), "--scenes", scene,
            "--quiet"]
    if world_res is not None:
        args += ["--world-res", str(world_res)]
    start = time.perf_counter()
    child = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err = child.stderr.read()
    _, status, usage = os.wait4(child.pid, 0)  # this child's own peak, not the largest of all children
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise SystemExit(err)
    return time.perf_counter() - start, usage.ru_maxrss / 1024


def compare(out: Path, truth, scene: str) -> list[dict]:
    rows = []
    for k in range(truth.num_uavs):
        with np.load(out / scene / "frame_000" / f"uav_{k}" / "labels.npz") as z:
            sem, cam, swarm = z["semantics"], z["mask_camera"], z["mask_swarm"]
        a, b = sem != FREE, truth.semantics[k] != FREE
        rows.append({"iou_occupied": float((a & b).sum() / (a | b).sum()),
                     "class_agreement_occupied": float((sem == truth.semantics[k])[a | b].mean()),
                     "mask_camera_agreement": float((cam == truth.mask_camera[k]).mean()),
                     "mask_swarm_agreement": float((swarm == truth.mask_swarm[k]).mean())})
    return rows


def big_run(a, scene: str, target: int, ds: SynthDataset, tmp: Path) -> dict:
    """Annotate a cloud of about `target` points (jittered copies of the scene's surface cloud) written
    as a binary PLY, copy by copy so that this process holds one copy at a time."""
    xyz, labels = surface_cloud(Path(a.data), scene, 0)
    copies = int(np.ceil(target / len(xyz)))
    rng = np.random.default_rng(0)
    big = tmp / "big.ply"
    with big.open("wb") as fh:
        fh.write((f"ply\nformat binary_little_endian 1.0\nelement vertex {copies * len(xyz)}\nproperty float x\n"
                  "property float y\nproperty float z\nproperty uchar label\nend_header\n").encode())
        for _ in range(copies):
            rec = np.empty(len(xyz), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
            jitter = xyz + rng.uniform(-0.04, 0.04, xyz.shape)
            rec["x"], rec["y"], rec["z"], rec["label"] = jitter[:, 0], jitter[:, 1], jitter[:, 2], labels
            fh.write(rec.tobytes())
    n = copies * len(xyz)
    out = tmp / f"gts_big_{n}"
    seconds, rss = annotate(a.data, big, out, scene, a.world_res)
    size = big.stat().st_size
    big.unlink()
    return {"points": n, "file_MiB": round(size / 2**20), "points_as_float64_MiB": round(n * 4 * 8 / 2**20),
            "seconds": round(seconds, 1), "peak_rss_MiB": round(rss),
            "min_of": compare(out, ds.load(scene, 0, images=False), scene)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mcop_edge.models.data.annotate.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--world-res", type=float)
    p.add_argument("--big-points", default="", help="comma-separated cloud sizes for the memory runs, e.g. 20000000")
    p.add_argument("--no-accuracy", action="store_true", help="only the memory runs")
    p.add_argument("--json")
    a = p.parse_args(argv)
    ds = SynthDataset(a.data, split=a.split)
    scenes = sorted({s for s, _ in ds.keys})
    report = {"data": a.data, "split": a.split, "world_res": a.world_res, "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for scene in [] if a.no_accuracy else scenes:
            xyz, labels = surface_cloud(Path(a.data), scene, 0)
            write_ply(tmp / f"{scene}.ply", xyz, labels)
            seconds, rss = annotate(a.data, tmp / f"{scene}.ply", tmp / "gts", scene, a.world_res)
            rows = compare(tmp / "gts", ds.load(scene, 0, images=False), scene)
            report["scenes"][scene] = {"points": len(xyz), "seconds": round(seconds, 1), "peak_rss_MiB": round(rss),
                                       "uav_frames": len(ds.poses(scene, 0).uav_names) * ds.scene_frames()[scene],
                                       **{k: round(min(r[k] for r in rows), 4) for k in rows[0]}}
            print(scene, report["scenes"][scene], flush=True)
        report["big"] = []
        for target in [int(v) for v in a.big_points.split(",") if v]:
            report["big"].append(big_run(a, scenes[0], target, ds, tmp))
            print("big", {k: v for k, v in report["big"][-1].items() if k != "min_of"}, flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
