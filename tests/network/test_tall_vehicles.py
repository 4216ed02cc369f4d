"""The tall-vehicle image class (`--tall-vehicles on`): the target by hand, its loss weight, the training
batch on a generated scene, and the flags that need each other."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mcop_edge.models.data.image_targets import TALL_VEHICLE, first_hit, mark_tall_vehicles
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.losses import image_class_loss
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import FREE, GROUND, NUM_CLASSES, VEHICLE
from mcop_edge.runtime.grid import EgoGrid


def _street() -> tuple[EgoGrid, np.ndarray]:
    """1 m voxels over x, y in [-10, 10], z in [0, 10]: ground, a bus 4 m tall at x in [2, 6), y in [-1, 1),
    and a car 2 m tall at x in [-6, -3), y in [-1, 1)."""
    grid = EgoGrid((20, 20, 10), (1.0, 1.0, 1.0))
    sem = np.full(grid.shape, FREE, np.uint8)
    sem[:, :, 0] = GROUND
    sem[12:16, 9:11, 1:4] = VEHICLE  # the bus: levels 1-3, its top at 4 m (level 3's top, 4 m > 3.2 m)
    sem[4:7, 9:11, 1:2] = VEHICLE  # the car: level 1, its top at 2 m
    return grid, sem


def _looking_down_at(x: float, height: float = 14.0) -> np.ndarray:
    """ego_to_pixel of a 4 × 4 camera with a 10° field of view straight above (x, 0)."""
    ego_from_cam = G.rigid(G.camera_mount(0.0, math.radians(90.0)), np.array([x, 0.0, height]))
    return G.ego_to_pixel(G.intrinsics(4, 4, math.radians(10.0)), G.invert_rigid(ego_from_cam))


def _marked(grid, sem, e2p) -> tuple[np.ndarray, np.ndarray]:
    depth, cls = first_hit(sem, grid, e2p, (1, 1), 4, 60.0)
    return cls, mark_tall_vehicles(sem, grid, e2p, depth, cls, 4)


def test_a_bus_is_tall_from_its_roof_and_its_side_and_a_car_is_not():
    grid, sem = _street()
    cls, marked = _marked(grid, sem, _looking_down_at(4.0))  # the bus's roof
    assert cls[0, 0] == VEHICLE and marked[0, 0] == TALL_VEHICLE == NUM_CLASSES
    cls, marked = _marked(grid, sem, _looking_down_at(-4.5))  # the car's roof
    assert cls[0, 0] == VEHICLE and marked[0, 0] == VEHICLE
    cls, marked = _marked(grid, sem, _looking_down_at(0.0))  # the road between them
    assert cls[0, 0] == GROUND and marked[0, 0] == GROUND
    # level with the bus's lowest vehicle voxel, looking along -x at its front at x = 6: the ray meets level 1,
    # whose own top (2 m) is not tall, in a column whose level 3 is
    ego_from_cam = G.rigid(G.camera_mount(math.pi, 0.0), np.array([9.0, 0.0, 1.5]))
    cls, marked = _marked(grid, sem, G.ego_to_pixel(G.intrinsics(4, 4, math.radians(10.0)),
                                                    G.invert_rigid(ego_from_cam)))
    assert cls[0, 0] == VEHICLE and marked[0, 0] == TALL_VEHICLE


def test_the_tall_level_is_the_first_whose_top_passes_3_2_m():
    # on the benchmark's 1.6 m levels a van reaching 3.2 m (levels 0-1) is not tall and a bus in level 2 is
    grid = EgoGrid((20, 20, 16), (1.0, 1.0, 1.6))
    sem = np.full(grid.shape, FREE, np.uint8)
    sem[:, :, 0] = GROUND
    sem[12:16, 9:11, 1] = VEHICLE  # a van: level 1, 1.6-3.2 m
    cls, marked = _marked(grid, sem, _looking_down_at(4.0, 20.0))
    assert cls[0, 0] == VEHICLE and marked[0, 0] == VEHICLE
    sem[12:16, 9:11, 2] = VEHICLE  # now a bus: level 2, 3.2-4.8 m
    cls, marked = _marked(grid, sem, _looking_down_at(4.0, 20.0))
    assert marked[0, 0] == TALL_VEHICLE


def test_image_class_loss_weighs_tall_vehicles_as_vehicles_by_hand():
    weight = torch.tensor([1.0, 0.5, 2.0, 1.0, 3.0, 1.0, 0.25])
    logits = torch.zeros(1, NUM_CLASSES + 1, 1, 2)
    logits[0, TALL_VEHICLE, 0, 0] = math.log(3.0)  # p(tall) = 3 / 10 at the first cell
    target = torch.tensor([[[TALL_VEHICLE, GROUND]]])
    nll_tall, nll_ground = -math.log(3.0 / 10.0), -math.log(1.0 / 8.0)  # the second cell: 8 equal logits
    expected = (3.0 * nll_tall + 0.5 * nll_ground) / (3.0 + 0.5)  # the tall vehicle takes vehicle's 3
    assert float(image_class_loss(logits, target, weight)) == pytest.approx(expected, rel=1e-6)
    # seven classes: the plain weighted cross-entropy
    seven = logits[:, :NUM_CLASSES]
    target7 = torch.tensor([[[VEHICLE, GROUND]]])
    assert torch.allclose(image_class_loss(seven, target7, weight), F.cross_entropy(seven, target7, weight))


def test_a_training_batch_marks_the_tall_vehicles_of_a_generated_scene(tiny_bench):
    from mcop_edge.models.data.source import ModelInput
    from mcop_edge.models.network.losses import LossConfig
    from mcop_edge.models.train import SwarmTorchDataset, train_step

    model = MCOP(network_config("tiny", image_classes=True, tall_vehicles=True))
    assert model.image_classes.net[3].out_channels == NUM_CLASSES + 1
    fit = ModelInput.of(model.cfg)
    plain = SwarmTorchDataset(tiny_bench["out"], "train", None, 0, fit, model.cfg.depth_max)
    tall = SwarmTorchDataset(tiny_bench["out"], "train", None, 0, fit, model.cfg.depth_max, tall_vehicles=True)
    marked = tall_cells = 0
    for i in range(len(plain)):
        a, b = plain[i]["image_class"], tall[i]["image_class"]
        changed = a != b
        assert (a[changed] == VEHICLE).all() and (b[changed] == TALL_VEHICLE).all()  # only vehicles change
        marked += int(changed.sum())
        tall_cells += int((a == VEHICLE).sum())
    assert 0 < marked < tall_cells  # the generator's buses are tall and its cars are not
    batch = {k: v[None] for k, v in tall[0].items()}
    losses = train_step(model, batch, True, LossConfig())
    losses["loss"].backward()
    assert float(losses["image_class"]) > 0
    assert model.image_classes.net[3].weight.grad[TALL_VEHICLE].abs().sum() > 0


def test_tall_vehicles_need_the_image_class_head():
    from mcop_edge.models.train import SwarmTorchDataset

    with pytest.raises(ValueError, match="it needs image_classes"):
        network_config("tiny", tall_vehicles=True)
    with pytest.raises(ValueError, match="pass depth_max with it"):
        SwarmTorchDataset("unused", "train", None, 0, None, None, tall_vehicles=True)
