"""The loss terms against hand-computed values."""

import torch

from mcop_edge.models.network.losses import observed_share


def test_perception_target_is_the_seen_share_of_the_observable_voxels():
    # one UAV, a 2 × 1 × 4 grid in pillars of 1 × 1 × 4 voxels: two BEV cells
    seen = torch.zeros(1, 2, 1, 4, dtype=torch.bool)
    observable = torch.zeros_like(seen)
    # pillar x=0: a building; only its roof voxel (z=3) and the air above are observable, both seen
    observable[0, 0, 0, 3] = True
    seen[0, 0, 0, 3] = True
    # pillar x=1: open ground, all 4 voxels observable, 1 of them seen by this UAV
    observable[0, 1, 0, :] = True
    seen[0, 1, 0, 0] = True
    share = observed_share(seen, observable, (1, 1, 4))  # [M, Y', X']
    assert share.shape == (1, 1, 2)
    assert torch.equal(share, torch.tensor([[[1.0, 0.25]]]))


def test_unobservable_pillars_score_zero_and_voxels_only_seen_do_not_count():
    seen = torch.ones(1, 2, 2, 2, dtype=torch.bool)
    observable = torch.zeros_like(seen)
    observable[0, 1, 1, 0] = True
    share = observed_share(seen, observable, (1, 1, 2))
    assert torch.equal(share, torch.tensor([[[0.0, 0.0], [0.0, 1.0]]]))  # [y, x]: only (y=1, x=1)
    share = observed_share(torch.zeros_like(seen), observable, (2, 2, 2))
    assert torch.equal(share, torch.zeros(1, 1, 1))
