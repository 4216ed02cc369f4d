"""A generated scene's geometry as a labelled surface cloud: what a dense LiDAR scan or a sampled
mesh of that scene gives, the input `mcop-edge annotate` takes (tests and its benchmark)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import materials as M
from .generate import scene_town
from .presets import get_preset


def surface_cloud(bench: Path, scene: str, frame: int | None, per_voxel: int = 2,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points (world, float64 [P, 3]) and our class ids uint8 [P] on the surface of scene `scene` of
    a benchmark at `frame` (None: the static town, without its vehicles, as a town mesh exported
    from a simulator is): `per_voxel` random points inside every solid scene voxel with an air
    6-neighbour (beyond the sides and the top is air, below the volume is ground). Interiors carry
    no points."""
    bench = Path(bench)
    index = json.loads((bench / "index.json").read_text())
    info = json.loads((bench / "scenes" / scene / "scene.json").read_text())
    preset = get_preset(index["preset"])
    town = scene_town(info["seed"], index["preset"])
    vol = town.static if frame is None else town.volume_at(frame * preset.frame_dt)
    solid = vol.mat != 0
    air = ~solid
    exposed = np.zeros_like(solid)
    for axis in range(3):
        for shift in (1, -1):
            neighbour = np.roll(air, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            neighbour[tuple(edge)] = axis != 2 or shift == -1  # wrapped-around layer: air, but ground below z = 0
            exposed |= neighbour
    idx = np.repeat(np.argwhere(solid & exposed), per_voxel, axis=0)
    xyz = vol.lower + (idx + np.random.default_rng(seed).uniform(0.05, 0.95, idx.shape)) * vol.res
    return xyz, M.MATERIAL_CLASS[vol.mat[tuple(idx.T)]]
