"""The loss terms against hand-computed values."""

import pytest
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


def test_lovasz_grad_and_softmax_by_hand():
    from mcop_edge.models.network.losses import lovasz_grad, lovasz_softmax

    # errors of class 1 sorted 0.4, 0.2, 0.1 with ground truth 1, 0, 1: prefix Jaccard losses 1/2, 2/3, 1
    assert lovasz_grad(torch.tensor([1.0, 0.0, 1.0])).tolist() == pytest.approx([0.5, 1 / 6, 1 / 3])
    p1 = torch.tensor([0.9, 0.2, 0.6])
    probs = torch.stack([1 - p1, p1], 1)
    target = torch.tensor([1, 0, 1])
    # class 1: errors sorted 0.4, 0.2, 0.1 with the gradient above
    class1 = 0.4 * 0.5 + 0.2 / 6 + 0.1 / 3
    # class 0: errors 0.1, 0.2, 0.4 with ground truth 0, 1, 0; sorted 0.4 (gt 0), 0.2 (gt 1), 0.1 (gt 0):
    # intersections 1, 0, 0 and unions 2, 2, 3 → prefix losses 1/2, 1, 1 → gradient 1/2, 1/2, 0
    class0 = 0.4 * 0.5 + 0.2 * 0.5 + 0.1 * 0.0
    assert float(lovasz_softmax(probs, target)) == pytest.approx((class0 + class1) / 2, rel=1e-6)


def test_lovasz_softmax_of_hard_predictions_is_one_minus_the_mean_iou_of_the_present_classes():
    from mcop_edge.models.network.losses import lovasz_softmax

    g = torch.Generator().manual_seed(0)
    target = torch.randint(0, 4, (200,), generator=g)
    target[target == 3] = 2  # class 3 absent from the target: not averaged
    pred = torch.where(torch.rand(200, generator=g) < 0.7, target, torch.randint(0, 4, (200,), generator=g))
    probs = torch.nn.functional.one_hot(pred, 4).float()
    ious = [((pred == c) & (target == c)).sum() / ((pred == c) | (target == c)).sum() for c in (0, 1, 2)]
    assert float(lovasz_softmax(probs, target)) == pytest.approx(1 - float(torch.stack(ious).mean()), rel=1e-6)
    assert float(lovasz_softmax(torch.nn.functional.one_hot(target, 4).float(), target)) == 0.0


def test_lovasz_sorts_the_classes_in_one_call_to_each_class_s_own_loss_and_gradient():
    from mcop_edge.models.network.losses import lovasz_grad, lovasz_softmax

    gt = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # rows: the last axis is sorted, as one at a time
    assert torch.equal(lovasz_grad(gt), torch.stack([lovasz_grad(gt[0]), lovasz_grad(gt[1])]))
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(500, 5, generator=g, requires_grad=True)
    target = torch.randint(0, 5, (500,), generator=g)
    target[target == 2] = 4  # class 2 absent: not averaged
    lovasz_softmax(logits.softmax(1), target).backward()
    batched = logits.grad.clone()
    logits.grad = None
    probs = logits.softmax(1)
    per_class = []
    for c in (0, 1, 3, 4):  # one class at a time, the definition
        fg = (target == c).float()
        errors, order = (fg - probs[:, c]).abs().sort(descending=True)
        per_class.append(errors @ lovasz_grad(fg[order]))
    torch.stack(per_class).mean().backward()
    torch.testing.assert_close(batched, logits.grad, rtol=1e-5, atol=1e-7)


def test_image_lovasz_by_hand():
    from mcop_edge.models.network.losses import image_lovasz_loss

    # the three cells of test_lovasz_grad_and_softmax_by_hand as a 1 × 3 image: p(class 1) 0.9, 0.2, 0.6
    p1 = torch.tensor([0.9, 0.2, 0.6])
    logits = torch.stack([torch.zeros(3), torch.log(p1 / (1 - p1))])[None, :, None]  # [1, 2, 1, 3]
    target = torch.tensor([[[1, 0, 1]]])
    class1 = 0.4 * 0.5 + 0.2 / 6 + 0.1 / 3
    class0 = 0.4 * 0.5 + 0.2 * 0.5
    assert float(image_lovasz_loss(logits, target)) == pytest.approx((class0 + class1) / 2, rel=1e-5)


def test_image_lovasz_counts_a_missed_small_class_as_much_as_a_large_one():
    from mcop_edge.models.network.losses import image_class_loss, image_lovasz_loss

    # 99 ground pixels and 1 vehicle pixel, all called ground with certainty (logit margin 20)
    target = torch.zeros(1, 10, 10, dtype=torch.long)
    target[0, 4, 4] = 4
    logits = torch.zeros(1, 7, 10, 10)
    logits[:, 0] = 20.0
    # ground's IoU 99 / 100, vehicle's 0: 1 − (0.99 + 0) / 2, whatever the vehicle's area
    assert float(image_lovasz_loss(logits, target)) == pytest.approx(1 - 0.99 / 2, rel=1e-4)
    assert float(image_class_loss(logits, target, None)) == pytest.approx(20.0 / 100, rel=1e-3)  # the one pixel's
    # logits [2, 7, 1, 1] from two images: their pixels are pooled, not averaged per image
    two = torch.tensor([[[0]], [[4]]])
    hard = torch.nn.functional.one_hot(two, 7).permute(0, 3, 1, 2).float() * 20.0
    assert float(image_lovasz_loss(hard, two)) == pytest.approx(0.0, abs=1e-6)
    assert float(image_lovasz_loss(hard.flip(0), two)) == pytest.approx(1.0, abs=1e-6)


def test_scene_class_affinity_by_hand():
    from math import log

    from mcop_edge.models.network.losses import scene_class_affinity

    target = torch.tensor([0, 1, 1, 2])  # class 0 is free
    probs = torch.tensor([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0], [0.5, 0.0, 0.5], [0.0, 0.0, 1.0]])
    # class 0: hit 0.5 of 1 predicted and 1 true; specificity (1 + 0.5 + 1) / 3
    class0 = -log(0.5) - log(0.5) - log(2.5 / 3)
    # class 1: hit 1 of 1.5 predicted and 2 true; specificity (0.5 + 1) / 2
    class1 = -log(1 / 1.5) - log(1 / 2) - log(0.75)
    # class 2: hit 1 of 1.5 predicted and 1 true; specificity (1 + 1 + 0.5) / 3
    class2 = -log(1 / 1.5) - log(1.0) - log(2.5 / 3)
    # occupied = 1 − p_free = 0.5, 1, 0.5, 1 against 0, 1, 1, 1: hit 2.5 of 3 and 3; specificity 0.5 / 1
    geometric = -log(2.5 / 3) - log(2.5 / 3) - log(0.5)
    sem, geo = scene_class_affinity(probs, target, free=0)
    assert float(sem) == pytest.approx((class0 + class1 + class2) / 3, rel=1e-6)
    assert float(geo) == pytest.approx(geometric, rel=1e-6)


def test_scene_class_affinity_is_zero_when_right_and_punishes_a_class_smeared_into_free_space():
    from math import log

    from mcop_edge.models.network.losses import scene_class_affinity

    target = torch.tensor([0] * 6 + [1] * 2)  # a ray: six free voxels in front of a two-voxel facade
    right = torch.nn.functional.one_hot(target, 3).float()
    assert [float(x) for x in scene_class_affinity(right, target, free=0)] == [0.0, 0.0]
    smeared = right.clone()
    smeared[4:6] = torch.tensor([0.0, 1.0, 0.0])  # the two free voxels before the facade called facade
    sem, geo = scene_class_affinity(smeared, target, free=0)
    # free: recall 4 / 6, precision and specificity 1; class 1: precision 2 / 4, specificity 4 / 6
    assert float(sem) == pytest.approx((-log(4 / 6) - log(2 / 4) - log(4 / 6)) / 2, rel=1e-6)
    assert float(geo) == pytest.approx(-log(2 / 4) - log(4 / 6), rel=1e-6)
    # class 2, absent from the target, is not averaged; its probability still costs the others' recall
    leaked = right * 0.9 + torch.tensor([0.0, 0.0, 0.1])
    assert float(scene_class_affinity(leaked, target, free=0)[0]) == pytest.approx(-log(0.9), rel=1e-5)


def test_height_weights_by_hand():
    from mcop_edge.models.network.losses import height_weights

    # class 0 over three levels (mean 20): 20 / 10, 20 / 40, 20 / 10 = 2, 0.5, 2; Σ n · f = 20 + 20 + 20 = 60 = n
    # class 1 only at level 0: 1 there and where it does not occur; class 2 nowhere: all 1
    f = height_weights([[10, 40, 10], [7, 0, 0], [0, 0, 0]])
    assert f[0] == pytest.approx((2.0, 0.5, 2.0)) and f[1] == (1.0, 1.0, 1.0) and f[2] == (1.0, 1.0, 1.0)
    # clipped to [1/4, 4] first (mean 35: 35 / 1 = 35 → 4, 35 / 69 → 0.507), then scaled so Σ n · f = 70:
    # 1 · 4 + 69 · 35 / 69 = 39, scale 70 / 39
    f = height_weights([[1, 69]])
    assert f[0] == pytest.approx((4 * 70 / 39, 35 / 69 * 70 / 39))
    assert 1 * f[0][0] + 69 * f[0][1] == pytest.approx(70)


def test_focal_loss_with_height_weights_by_hand():
    from math import log

    from mcop_edge.models.network.losses import focal_loss

    # two voxels, one per level ([M, Z, Y, X] = [1, 2, 1, 1]), both class 1 at p = 0.5: focal (γ = 2) 0.25 · ln 2
    logits = torch.zeros(1, 2, 2, 1, 1)
    target = torch.ones(1, 2, 1, 1, dtype=torch.long)
    mask = torch.ones(1, 2, 1, 1, dtype=torch.bool)
    cls = torch.tensor([1.0, 3.0])
    height = torch.tensor([[1.0, 1.0], [0.5, 2.0]])  # class 1: 0.5 at level 0, 2 at level 1
    each = 0.25 * log(2)
    assert float(focal_loss(logits, target, mask, 2.0, cls)) == pytest.approx(3 * each)
    assert float(focal_loss(logits, target, mask, 2.0, cls, height)) == pytest.approx(3 * each * (0.5 + 2.0) / 2)
    mask[0, 1] = False  # only level 0 counts
    assert float(focal_loss(logits, target, mask, 2.0, cls, height)) == pytest.approx(3 * each * 0.5)


def test_supervised_counts_per_level_on_a_generated_scene(tiny_bench):
    import numpy as np

    from mcop_edge.models.data.source import open_dataset
    from mcop_edge.models.network.losses import height_weights
    from mcop_edge.models.train import supervised_counts
    from mcop_edge.runtime.classes import FREE, GROUND

    ds = open_dataset(tiny_bench["out"], split="train")
    counts = supervised_counts(ds, collab=True)  # [7, Z]
    frames = [ds.load(s, f, images=False) for s, f in ds.keys]  # 4 frames: all of them are counted
    z = frames[0].semantics.shape[-1]
    assert counts.shape == (7, z)
    for level in (0, 1, z - 1):
        direct = sum(np.bincount(f.semantics[..., level][f.mask_swarm[..., level]], minlength=7) for f in frames)
        assert counts[:, level].tolist() == direct.tolist()
    assert counts[GROUND, 1:].sum() == 0 and counts[GROUND, 0] > 0 and counts[FREE, 0] == 0  # the ground slab
    alone = supervised_counts(ds, collab=False)
    assert (alone <= counts).all() and alone.sum() < counts.sum()  # mask_camera ⊂ mask_swarm
    factors = np.array(height_weights(counts.tolist()))
    assert (factors * counts).sum(1) == pytest.approx(counts.sum(1))  # each class keeps its total weight
