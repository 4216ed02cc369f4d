"""A split of a generated benchmark as a nuScenes-format swarm (docs/RESULTS.md, "Real datasets"):
`python -m tests.data.copy_as_nuscenes data/tiny /tmp/acp [--split val] [--image-size 1600x800]`.
Images resized (intrinsics scaled), Occ3D-style labels in source ids with a label map, the ray-cast
mask_swarm kept, a layout of channels UAV_1 … UAV_K in mcop-dataset.json."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .formats import LABEL_MAP, write_nuscenes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.data.copy_as_nuscenes", description=__doc__)
    p.add_argument("bench")
    p.add_argument("out")
    p.add_argument("--split", default="val")
    p.add_argument("--image-size", default="1600x800")
    a = p.parse_args(argv)
    bench, out = Path(a.bench), Path(a.out)
    index = json.loads((bench / "index.json").read_text())
    scenes = [s for s in index["scenes"] if s["split"] == a.split]
    size = tuple(int(v) for v in a.image_size.split("x"))
    uavs = scenes[0]["uavs"]
    for s in scenes:
        write_nuscenes(bench, s["name"], out, tuple(range(uavs)), image_size=size, mask_swarm=True)
    g = index["grid"]
    (out / "gts" / "grid.json").write_text(json.dumps({"shape": g["shape"], "voxel_size": g["voxel_size"]}))
    layout = {"name": "copy", "image_size": list(size),
              "uavs": {f"UAV_{k}": {"front": f"UAV_{k}"} for k in range(1, uavs + 1)}}
    (out / "mcop-dataset.json").write_text(json.dumps({"source": "nuscenes", "layout": layout, "label_map": LABEL_MAP,
                                                       "splits": {a.split: [s["name"] for s in scenes]}}))
    print(f"wrote {len(scenes)} scenes of {bench} to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
