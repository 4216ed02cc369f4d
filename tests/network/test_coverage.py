"""Pillar coverage (models/coverage.py) on hand-built grids."""

import numpy as np

from mcop_edge.models.coverage import PillarCoverage, pillar_classes
from mcop_edge.runtime.classes import BUILDING, FREE, GROUND


def test_pillar_classes_and_the_shares_by_class():
    sem = np.full((4, 2, 4), FREE, np.uint8)  # [X, Y, Z]; pillars of 2 × 2 × 4 voxels: a 1 × 2 BEV (Y', X')
    sem[0, 0, 0] = GROUND  # pillar x'=0: ground only
    sem[2:, :, 0] = GROUND
    sem[3, 1, :3] = BUILDING  # pillar x'=1: ground and a building
    classes = pillar_classes(sem, (2, 2, 4))
    assert classes.shape == (7, 1, 2)
    assert classes[GROUND].tolist() == [[True, True]] and classes[BUILDING].tolist() == [[False, True]]
    assert classes[FREE].all()
    cov = PillarCoverage()
    cov.update(classes, support=np.array([[True, False]]), received=np.array([[False, True]]))
    cov.update(classes, support=np.array([[False, False]]), received=np.array([[False, False]]))
    s = cov.summary()
    assert s["building"] == {"pillars": 2, "supported_pct": 0.0, "requested_delivered_pct": 50.0}
    assert s["ground"] == {"pillars": 4, "supported_pct": 25.0, "requested_delivered_pct": 33.33}
    assert s["all pillars"]["pillars"] == 4 and s["vehicle"]["supported_pct"] is None
