"""The seven occupancy classes of docs/ARCHITECTURE.md §2: ids, names and display colours."""

from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = ("others", "ground", "building", "vegetation", "vehicle", "road", "free")
CLASS_COLORS_RGB: tuple[tuple[int, int, int], ...] = (
    (139, 137, 137),  # 0 others
    (200, 200, 200),  # 1 ground
    (128, 128, 255),  # 2 building
    (0, 175, 0),  # 3 vegetation
    (255, 150, 0),  # 4 vehicle
    (213, 213, 213),  # 5 road
    (255, 255, 255),  # 6 free (never drawn)
)
NUM_CLASSES = len(CLASS_NAMES)
FREE = 6
OTHERS, GROUND, BUILDING, VEGETATION, VEHICLE, ROAD = range(6)
SEMANTIC_IDS: tuple[int, ...] = tuple(range(6))  # ids averaged by mIoU (free excluded)


def colorize(labels: np.ndarray, free_rgb: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """Map an integer label array [...] to RGB uint8 [..., 3]; free gets `free_rgb`."""
    lut = np.array(CLASS_COLORS_RGB, dtype=np.uint8)
    lut[FREE] = free_rgb
    if labels.min(initial=0) < 0 or labels.max(initial=0) >= NUM_CLASSES:
        raise ValueError(f"labels must be in 0..{NUM_CLASSES - 1}, got {labels.min()}..{labels.max()}")
    return lut[labels]
