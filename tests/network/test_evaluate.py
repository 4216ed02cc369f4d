"""`evaluate_settings` scores several ways of running the swarm on frames encoded once: each must
give what the model's own forward gives for that setting, run on its own."""

import numpy as np
import torch

from mcop_edge.models.data.reader import SynthDataset
from mcop_edge.models.evaluate import Setting, dmpg_variant, evaluate_settings
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.dmpg import DMPGConfig
from mcop_edge.models.network.mcop import MCOP, labels_xyz
from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.miou import OccupancyMetrics


def _model() -> MCOP:
    torch.manual_seed(3)
    # ξ 0.65: an untrained model's near half of the grid is supported, the far half requested
    return MCOP(network_config("tiny", dmpg=DMPGConfig(threshold=0.65))).eval()


def _forward(model, f, uavs, collaborate):
    args = (torch.from_numpy(f.images[:uavs])[None], torch.from_numpy(f.ego_to_pixel[:uavs]).float()[None],
            torch.from_numpy(f.world_from_ego[:uavs]).float()[None],
            torch.from_numpy(f.altitude[:uavs].astype(np.float32))[None])
    with torch.no_grad():
        return model(*args, collaborate=collaborate)


def test_every_setting_equals_the_forward_run_on_its_own(tiny_bench):
    model = _model()
    ds = SynthDataset(tiny_bench["out"], split="train")
    keys = ds.keys[:1]
    settings = [Setting("alone", collaborate=False), Setting("together"), Setting("three", uavs=3),
                Setting("strict", threshold=0.9), Setting("full", mode="full"), Setting("small", budget=256)]
    res = evaluate_settings(model, ds, keys, settings, progress=False)
    for s, uavs in (("alone", 4), ("together", 4), ("three", 3)):
        swarm = OccupancyMetrics()
        sizes = []
        for key in keys:
            f = ds.load(*key)
            out = _forward(model, f, uavs, s != "alone")
            labels = labels_xyz(out["logits"])[0].numpy()
            for k in range(uavs):
                swarm.update(labels[k], f.semantics[k], f.mask_swarm[k])
            sizes += [blob_bytes(int(c.sum()), 8, 32 * 32) for c in out["transmitted_cells"][0].numpy()]
        assert res[s]["in_mask_swarm"] == swarm.summary(), s
        (scene, counts), = res[s]["per_scene"]["in_mask_swarm"].items()  # one frame: its scene's are the pooled
        assert scene == keys[0][0] and counts == swarm.cm.tolist(), s
        assert res[s]["cv_bytes"]["transmissions"] == len(sizes)
        assert res[s]["cv_bytes"]["mean"] == (float(np.mean(sizes)) if sizes else 0.0)
    assert res["together"]["cv_bytes"]["transmissions"] == 4 * 3 and res["together"]["cv_bytes"]["mean"] > 100
    assert res["three"]["cv_bytes"]["transmissions"] == 3 * 2
    assert res["strict"]["dmpg_threshold"] == 0.9 and res["full"]["dmpg_mode"] == "full"
    assert res["strict"]["cv_bytes"]["mean"] < res["together"]["cv_bytes"]["mean"] < res["full"]["cv_bytes"]["mean"]
    assert res["small"]["cv_bytes"]["p95"] <= 256 < res["together"]["cv_bytes"]["p95"]
    assert model.dmpg.cfg.threshold == 0.65  # the variants left the model's own DMPG alone
    assert dmpg_variant(model, None, None) is model.dmpg


def test_every_ego_scores_each_uav_in_a_swarm_of_itself_and_the_next_ones(tiny_bench):
    from mcop_edge.models.evaluate import swarms_of

    assert swarms_of(Setting("p", uavs=2, every_ego=True), 4) == [([0, 1], [0]), ([1, 2], [0]), ([2, 3], [0]),
                                                                   ([3, 0], [0])]
    assert swarms_of(Setting("p", uavs=3), 4) == [([0, 1, 2], [0, 1, 2])]
    assert swarms_of(Setting("p", every_ego=True), 4) == [([u, (u + 1) % 4, (u + 2) % 4, (u + 3) % 4], [0])
                                                          for u in range(4)]
    model = _model()
    ds = SynthDataset(tiny_bench["out"], split="train")
    key = ds.keys[0]
    res = evaluate_settings(model, ds, [key], [Setting("pairs", uavs=2, every_ego=True)], progress=False)
    f = ds.load(*key)
    swarm, sizes = OccupancyMetrics(), []
    for ego in range(4):
        pick = [ego, (ego + 1) % 4]  # the ego and the UAV after it
        args = (torch.from_numpy(f.images[pick])[None], torch.from_numpy(f.ego_to_pixel[pick]).float()[None],
                torch.from_numpy(f.world_from_ego[pick]).float()[None],
                torch.from_numpy(f.altitude[pick].astype(np.float32))[None])
        with torch.no_grad():
            out = model(*args, collaborate=True)
        swarm.update(labels_xyz(out["logits"])[0, 0].numpy(), f.semantics[ego], f.mask_swarm[ego])
        sizes.append(blob_bytes(int(out["transmitted_cells"][0, 0].sum()), 8, 32 * 32))  # what the peer sent the ego
    assert res["pairs"]["in_mask_swarm"] == swarm.summary()
    assert res["pairs"]["cv_bytes"]["transmissions"] == 4 and res["pairs"]["cv_bytes"]["mean"] == float(np.mean(sizes))


def test_a_setting_collects_errors_only_in_the_masks_it_names(tiny_bench):
    import pytest

    assert Setting("s", errors=["in_mask_swarm"]) == Setting("s", errors=("in_mask_swarm",))  # read back from JSON
    assert Setting("s", errors=False) == Setting("s")  # a cache written when errors was a bool
    with pytest.raises(ValueError, match="unknown masks"):
        Setting("s", errors=("in_mask_sky",))
    ds = SynthDataset(tiny_bench["out"], split="train")
    res = evaluate_settings(_model(), ds, ds.keys[:1], [Setting("together", errors=("in_mask_swarm",)),
                                                        Setting("plain")], progress=False)
    assert set(res["together"]["errors"]) == {"in_mask_swarm"} and "errors" not in res["plain"]


def test_each_scene_keeps_its_own_matrices_and_they_sum_to_the_pooled_ones(tiny_bench):
    ds = SynthDataset(tiny_bench["out"], split="train")
    keys = [next(k for k in ds.keys if k[0] == scene) for scene in sorted({k[0] for k in ds.keys})]  # a frame each
    assert len(keys) == 2
    res = evaluate_settings(_model(), ds, keys, [Setting("alone", collaborate=False)], progress=False)["alone"]
    for mask in ("in_mask_camera", "in_mask_swarm"):
        by_scene = res["per_scene"][mask]  # {scene: [C, C]}
        assert sorted(by_scene) == [k[0] for k in keys], mask
        pooled = res[mask]["confusion"]  # {true: {predicted: voxels}}
        assert sum(np.array(m) for m in by_scene.values()).tolist() == [list(r.values()) for r in pooled.values()]
        assert all(np.array(m).sum() > 0 for m in by_scene.values()), mask
