"""Summary figures of a benchmark: class frequencies and how much of the ego grid is observed."""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES, NUM_CLASSES

from .reader import SynthDataset


def dataset_stats(ds: SynthDataset) -> dict:
    """Per split: UAV-frames, class shares of all voxels and of observed voxels, mean observed share
    of the grid for one UAV (`mask_camera`) and for the swarm (`mask_swarm`)."""
    out = {}
    for split in ("train", "val", "test"):
        keys = [k for k in ds.keys if ds.split_of(k[0]) == split]
        if not keys:
            continue
        counts = np.zeros(NUM_CLASSES, np.int64)
        seen = np.zeros(NUM_CLASSES, np.int64)
        cam, swarm = [], []
        for scene, frame in keys:
            f = ds.load(scene, frame, images=False)
            counts += np.bincount(f.semantics.ravel(), minlength=NUM_CLASSES)
            seen += np.bincount(f.semantics[f.mask_camera], minlength=NUM_CLASSES)
            cam.extend(f.mask_camera.reshape(f.num_uavs, -1).mean(1))
            swarm.extend(f.mask_swarm.reshape(f.num_uavs, -1).mean(1))
        out[split] = {
            "uav_frames": len(cam),
            "class_share": {CLASS_NAMES[c]: round(float(counts[c] / counts.sum()), 5) for c in range(NUM_CLASSES)},
            "class_share_in_mask_camera": {CLASS_NAMES[c]: round(float(seen[c] / seen.sum()), 5)
                                           for c in range(NUM_CLASSES)},
            "mask_camera_mean": round(float(np.mean(cam)), 4),
            "mask_swarm_mean": round(float(np.mean(swarm)), 4),
        }
    return out
