"""Procedural towns: every seed builds, has every kind of object, and vehicles move."""

import numpy as np
import pytest

from mcop_edge.models.data.synth import materials as M
from mcop_edge.models.data.synth.presets import get_preset
from mcop_edge.models.data.synth.town import TownBuilder
from mcop_edge.runtime.classes import FREE


@pytest.mark.parametrize("seed", range(24))
def test_towns_build_for_many_seeds_with_every_class(seed):
    p = get_preset("tiny")
    town = TownBuilder(np.random.default_rng(seed), p.world_res, p.world_extent).build()
    classes = np.unique(M.MATERIAL_CLASS[np.unique(town.volume_at(0.0).mat)])
    assert set(range(FREE)) <= set(classes.tolist())
    assert town.counts["buildings"] > 0 and town.counts["moving_vehicles"] > 0 and town.counts["poles"] > 0
    assert abs(town.focus[0]) < 45 and abs(town.focus[1]) < 45
    assert (town.static.mat[:, :, 0] != M.AIR).all()  # the ground slab is closed


def test_volume_at_reuses_the_buffer_and_leaves_the_static_scene_alone():
    p = get_preset("tiny")
    town = TownBuilder(np.random.default_rng(3), p.world_res, p.world_extent).build()
    static = town.static.mat.copy()
    buf = np.empty_like(static)
    vol = town.volume_at(2.0, buf)
    assert vol.mat is buf and np.array_equal(town.static.mat, static)
    assert np.isin(M.MATERIAL_CLASS[np.unique(buf[buf != static])], [4, FREE]).all()  # only vehicles differ
