"""Which BEV pillars the swarm offers and delivers, by what they contain: the share of the pillars
holding a class that a UAV supports (offers to its peers), and the share of the requested ones
that some peer delivered. A perception map that underrates tall solid pillars shows here as
buildings supported and delivered less often than open ground (docs/MODEL.md, "Perception map")."""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES, SEMANTIC_IDS


def pillar_classes(semantics: np.ndarray, downsample: tuple[int, int, int]) -> np.ndarray:
    """bool [classes, Y', X']: pillar (BEV cell) holds at least one voxel of the class.
    semantics uint8 [X, Y, Z]; downsample (dx, dy, dz) output voxels per BEV cell."""
    dx, dy, _ = downsample
    X, Y, Z = semantics.shape
    onehot = semantics[None] == np.arange(len(CLASS_NAMES), dtype=semantics.dtype)[:, None, None, None]
    return onehot.reshape(len(CLASS_NAMES), X // dx, dx, Y // dy, dy, Z).any((2, 4, 5)).transpose(0, 2, 1)


class PillarCoverage:
    """Counts over UAVs and frames; `summary` gives per class the supported share of its pillars
    and the delivered share of its requested pillars, in %."""

    def __init__(self) -> None:
        n = len(CLASS_NAMES) + 1  # the last row: every pillar
        self.pillars, self.supported = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self.requested, self.delivered = np.zeros(n, np.int64), np.zeros(n, np.int64)

    def update(self, classes: np.ndarray, support: np.ndarray, received: np.ndarray) -> None:
        """classes bool [classes, Y', X'] (pillar_classes); support, received bool [Y', X'] of one
        UAV (request = not support)."""
        classes = np.concatenate([classes, np.ones_like(classes[:1])])
        request = ~support
        self.pillars += classes.sum((1, 2))
        self.supported += (classes & support).sum((1, 2))
        self.requested += (classes & request).sum((1, 2))
        self.delivered += (classes & request & received).sum((1, 2))

    def summary(self) -> dict:
        def pct(a: np.ndarray, b: np.ndarray, c: int) -> float | None:
            return round(100.0 * a[c] / b[c], 2) if b[c] else None

        rows = {CLASS_NAMES[c]: c for c in SEMANTIC_IDS} | {"all pillars": len(CLASS_NAMES)}
        return {name: {"pillars": int(self.pillars[c]), "supported_pct": pct(self.supported, self.pillars, c),
                       "requested_delivered_pct": pct(self.delivered, self.requested, c)} for name, c in rows.items()}
