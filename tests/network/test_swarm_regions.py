"""The regions of mask_swarm by what the peers deliver (`eval --errors`): by hand, against the
exchange's own transmissions, and as a partition of mask_swarm in `evaluate_settings`."""

import numpy as np
import torch

from mcop_edge.models.data.reader import SynthDataset
from mcop_edge.models.evaluate import Setting, encode_frame, evaluate_settings
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.dmpg import DMPGConfig
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.models.swarm_regions import OUTSIDE, REGIONS, RegionMetrics, pillar_delivery, voxel_regions


def test_voxel_regions_by_hand():
    # a 4 × 2 × 2 grid of voxels [X, Y, Z], pillars of 2 × 1 voxels: query grid [Y' 2, X' 2]
    swarm = np.ones((4, 2, 2), bool)
    swarm[3, 1, :] = False  # the pillar (y' 1, x' 1) is half outside mask_swarm
    camera = np.zeros((4, 2, 2), bool)
    camera[0, 0, :] = True  # the ego sees one column of pillar (0, 0)
    requested = np.array([[True, True], [False, True]])  # [Y', X']
    delivered = np.array([[True, False], [False, True]])
    r = voxel_regions(camera, swarm, requested, delivered, (2, 1, 2))
    own, got, unsup, unreq = (REGIONS.index(n) for n in REGIONS)
    assert (r[0, 0] == own).all() and (r[1, 0] == got).all()  # pillar (0, 0): own view first, then delivered
    assert (r[2:, 0] == unsup).all()  # pillar (y' 0, x' 1): requested, nothing came
    assert (r[:2, 1] == unreq).all()  # pillar (y' 1, x' 0): not requested
    assert (r[2, 1] == got).all() and (r[3, 1] == OUTSIDE).all()


def test_delivery_is_what_the_exchange_transmits_to_each_ego(tiny_bench):
    torch.manual_seed(3)
    # ξ 0.65: an untrained model's near half of the grid is supported, the far half requested
    model = MCOP(network_config("tiny", dmpg=DMPGConfig(threshold=0.65))).eval()
    ds = SynthDataset(tiny_bench["out"], split="train")
    f = ds.load(*ds.keys[0])
    with torch.no_grad():
        enc, world, altitude = encode_frame(model, f)
        out = model.exchange(enc, world, altitude)
        requested, delivered = pillar_delivery(out, f.num_uavs)
        own_request = model.dmpg(enc["bev_feat"][0], altitude[0])["request"].numpy()
    K = f.num_uavs
    sent = out["transmitted_cells"][0].numpy()  # [K·(K-1), Y', X'], ego-major
    for k in range(K):
        assert np.array_equal(delivered[k], sent[k * (K - 1):(k + 1) * (K - 1)].any(0)), k
    assert np.array_equal(requested, own_request)
    assert 0 < delivered.sum() < requested.sum()  # some requests are met, not all
    assert not (delivered & ~requested).any()


def test_the_regions_split_mask_swarm_and_score_every_setting_in_the_same_voxels(tiny_bench):
    torch.manual_seed(3)
    model = MCOP(network_config("tiny", dmpg=DMPGConfig(threshold=0.65))).eval()
    ds = SynthDataset(tiny_bench["out"], split="train")
    res = evaluate_settings(model, ds, ds.keys[:1], [Setting("alone", collaborate=False, regions=True),
                                                     Setting("together", regions=True)], progress=False)
    for name in ("alone", "together"):
        regions = res[name]["regions"]
        assert list(regions) == list(REGIONS)
        assert sum(r["voxels"] for r in regions.values()) == res[name]["in_mask_swarm"]["voxels"]  # a partition
        for c in ("ground", "building", "road"):
            assert abs(sum(r["share_of_true"][c] for r in regions.values()) - 1) < 1e-3, (name, c)
        assert regions["own_view"]["voxels"] == res[name]["in_mask_camera"]["voxels"]  # mask_camera ⊂ mask_swarm
    same = [(r["voxels"], r["share_of_true"]) for r in res["alone"]["regions"].values()]
    assert same == [(r["voxels"], r["share_of_true"]) for r in res["together"]["regions"].values()]
    assert res["together"]["regions"]["peers_delivered"]["voxels"] > 0


def test_region_metrics_by_hand():
    m = RegionMetrics()
    gt = np.array([2, 2, 6, 2], np.uint8)  # building, building, free, building
    pred = np.array([2, 6, 2, 2], np.uint8)
    regions = np.array([0, 0, 1, OUTSIDE], np.int8)  # own view: one hit, one miss; delivered: a false positive
    m.update(pred, gt, regions)
    s = m.summary()
    assert s["own_view"]["iou"]["building"] == 0.5 and s["own_view"]["share_of_true"]["building"] == 1.0
    assert s["peers_delivered"]["iou"]["building"] == 0.0 and s["peers_delivered"]["share_of_true"]["building"] == 0
    assert s["peers_unsupported"]["voxels"] == 0 and s["peers_unsupported"]["share_of_true"]["vehicle"] is None
