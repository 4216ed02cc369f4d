"""Scene materials: one uint8 id per voxel gives its class, albedo, roof colour and texture kind.

Id 0 is air. Ids are grouped by class so that `MATERIAL_CLASS[id]` is the label of a voxel.
Colours are linear RGB in [0, 1]; several ids per class so appearance varies within a class and
overlaps between classes (grey roofs vs roads, green containers vs trees).
"""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import BUILDING, FREE, GROUND, OTHERS, ROAD, VEGETATION, VEHICLE

# Texture kinds, used by the shader.
PLAIN, GRAIN, FOLIAGE, FACADE, PAINT, MARKING = range(6)

AIR = 0
PAVEMENT, DIRT, TILES, PARKING = 1, 2, 3, 4
ASPHALT, ASPHALT_WORN, MARK_WHITE, MARK_YELLOW = 8, 9, 10, 11
GRASS, GRASS_DRY, HEDGE, TRUNK = 16, 17, 18, 19
CANOPY = tuple(range(20, 28))
BUILDING_STYLES = tuple(range(32, 96))
VEHICLE_PAINTS = tuple(range(96, 128))
POLE, BENCH, BIN, PLANTER = 128, 129, 130, 131
CONTAINERS = tuple(range(132, 140))

MATERIAL_CLASS = np.full(256, FREE, dtype=np.uint8)
ALBEDO = np.zeros((256, 3), dtype=np.float64)  # wall / surface colour
ROOF = np.zeros((256, 3), dtype=np.float64)  # colour of upward faces (buildings only differ)
TEXTURE = np.zeros(256, dtype=np.int64)  # texture kind
TEXTURE_GAIN = np.zeros(256, dtype=np.float64)  # texture contrast


def _srgb(rgb: tuple[int, int, int]) -> np.ndarray:
    return (np.asarray(rgb, dtype=np.float64) / 255.0) ** 2.2


def _define(ids, cls: int, colours, kind: int, gain: float, roofs=None) -> None:
    ids = (ids,) if isinstance(ids, int) else ids
    for n, i in enumerate(ids):
        MATERIAL_CLASS[i] = cls
        ALBEDO[i] = _srgb(colours[n % len(colours)])
        ROOF[i] = _srgb(roofs[n % len(roofs)]) if roofs is not None else ALBEDO[i]
        TEXTURE[i] = kind
        TEXTURE_GAIN[i] = gain


def _palette(seed: int, n: int, base: list[tuple[int, int, int]], spread: float) -> list[tuple[int, int, int]]:
    """`n` colours jittered around `base` colours, fixed by `seed` (the same on every machine)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        c = np.asarray(base[k % len(base)], dtype=np.float64) * rng.uniform(1 - spread, 1 + spread, 3)
        out.append(tuple(int(v) for v in np.clip(c, 0, 255)))
    return out


_define(PAVEMENT, GROUND, [(168, 164, 158)], GRAIN, 0.10)
_define(DIRT, GROUND, [(140, 118, 92)], GRAIN, 0.25)
_define(TILES, GROUND, [(186, 170, 150)], GRAIN, 0.12)
_define(PARKING, GROUND, [(96, 96, 98)], GRAIN, 0.12)
_define(ASPHALT, ROAD, [(78, 78, 82)], GRAIN, 0.10)
_define(ASPHALT_WORN, ROAD, [(104, 102, 100)], GRAIN, 0.15)
_define(MARK_WHITE, ROAD, [(235, 235, 230)], MARKING, 0.05)
_define(MARK_YELLOW, ROAD, [(230, 190, 60)], MARKING, 0.05)
_define(GRASS, VEGETATION, [(92, 140, 60)], GRAIN, 0.30)
_define(GRASS_DRY, VEGETATION, [(150, 150, 80)], GRAIN, 0.30)
_define(HEDGE, VEGETATION, [(50, 100, 45)], FOLIAGE, 0.35)
_define(TRUNK, VEGETATION, [(90, 66, 44)], GRAIN, 0.2)
_define(CANOPY, VEGETATION, _palette(11, len(CANOPY), [(60, 120, 50), (80, 130, 40), (45, 95, 55), (110, 140, 60)], 0.15),
        FOLIAGE, 0.45)
_define(BUILDING_STYLES, BUILDING,
        _palette(12, len(BUILDING_STYLES), [(210, 200, 180), (170, 80, 60), (150, 150, 150), (230, 225, 215),
                                            (190, 160, 120), (120, 130, 140), (200, 180, 150)], 0.12),
        FACADE, 0.12,
        roofs=_palette(13, len(BUILDING_STYLES), [(90, 90, 92), (150, 70, 50), (120, 120, 115), (70, 80, 70),
                                                  (170, 165, 160)], 0.12))
_define(VEHICLE_PAINTS, VEHICLE,
        _palette(14, len(VEHICLE_PAINTS), [(200, 30, 30), (230, 230, 230), (30, 30, 35), (40, 70, 160),
                                           (150, 150, 155), (220, 180, 40), (40, 110, 60)], 0.10),
        PAINT, 0.04)
_define(POLE, OTHERS, [(120, 122, 126)], PLAIN, 0.05)
_define(BENCH, OTHERS, [(120, 85, 50)], GRAIN, 0.15)
_define(BIN, OTHERS, [(60, 90, 70)], PLAIN, 0.05)
_define(PLANTER, OTHERS, [(175, 170, 160)], GRAIN, 0.10)
_define(CONTAINERS, OTHERS, _palette(15, len(CONTAINERS), [(170, 50, 40), (40, 80, 150), (50, 120, 70),
                                                            (210, 130, 40), (130, 130, 130)], 0.1), GRAIN, 0.1)

FAR_GROUND = _srgb((120, 126, 96))  # beyond the scene volume: fields
