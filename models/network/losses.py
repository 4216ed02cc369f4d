"""MCOP losses: focal loss on semantics inside the supervision mask (optionally with Lovász-softmax
for the rare classes, and scene-class affinity for each class's precision), L1 on what is
transmitted (λ), BCE on the auxiliary occupancy logit (AAR) and on the perception map (DMPG),
cross-entropy of the depth head (depth.py) when there is one.

The perception map's target is, per BEV pillar, the share of its *observable* voxels (those some
UAV of the swarm sees, `mask_swarm`) that this UAV's cameras see (`mask_camera`). Voxels inside
solids are observable by nobody, so a building pillar whose roof and walls this UAV sees scores 1,
as a ground pillar does; a pillar nobody observes scores 0 (docs/MODEL.md, "Perception map").

L_com is a magnitude penalty on the transmitted values: the bytes on the wire depend on the number
of cells sent, which ξ, the request and the byte budget set, not on the values (docs/MODEL.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mcop_edge.runtime.classes import FREE, VEHICLE

from .depth import depth_loss


@dataclass(frozen=True)
class LossConfig:
    focal_gamma: float = 2.0
    communication_weight: float = 0.01  # λ of L_com
    occupancy_weight: float = 1.0  # auxiliary occupancy BCE
    perception_weight: float = 0.5  # DMPG perception BCE
    class_weight: tuple[float, ...] | None = None  # per class (see class_weights); None: all 1
    height_weight: tuple[tuple[float, ...], ...] | None = None  # [class][level] factor (height_weights); None: 1
    depth_weight: float = 1.0  # cross-entropy of the depth head (depth.py), when the model has one
    image_class_weight: float = 0.5  # cross-entropy of the image-plane class head (image_aux.py), if any
    image_lovasz_weight: float = 0.0  # Lovász-softmax on the image class head's pixels, if any; 0: off
    lovasz_weight: float = 0.0  # Lovász-softmax on the semantics inside the supervision mask; 0: off
    affinity_weight: float = 0.0  # scene-class affinity (semantic + geometric) inside the mask; 0: off


def focal_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, gamma: float,
               class_weight: torch.Tensor | None = None, height_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean focal loss over masked voxels; logits [M, classes, ...], target [M, ...] long, mask bool.
    class_weight [classes] weighs each voxel by its true class; height_weight [classes, Z] (targets
    [M, Z, Y, X]) by its class at its level as well."""
    logp = F.log_softmax(logits, 1)
    logp_t = logp.gather(1, target[:, None])[:, 0]
    loss = -((1 - logp_t.exp()) ** gamma) * logp_t
    if class_weight is not None:
        loss = loss * class_weight[target]
    if height_weight is not None:
        level = torch.arange(target.shape[1], device=target.device)[:, None, None]  # [Z, 1, 1]
        loss = loss * height_weight[target, level]
    m = mask.to(loss.dtype)
    return (loss * m).sum() / m.sum().clamp(min=1.0)


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient [..., P] of the Lovász extension of the Jaccard loss at ground truth sorted by descending
    error along the last axis (gt_sorted float 0/1 [..., P]): the Jaccard loss of each prefix minus
    that of the one before."""
    gts = gt_sorted.sum(-1, keepdim=True)
    intersection = gts - gt_sorted.cumsum(-1)
    union = gts + (1.0 - gt_sorted).cumsum(-1)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[..., :1], jaccard[..., 1:] - jaccard[..., :-1]], -1)


def lovasz_softmax(probs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Lovász-softmax (Berman et al., CVPR 2018) over the classes present in `target`: probs
    [P, classes] (softmax), target [P] long. Per class, the Lovász extension of 1 − IoU at the
    errors |[target = c] − p_c|; for hard (0/1) probabilities it is exactly the mean of 1 − IoU.
    The classes are sorted in one call ([classes present, P]), which spreads them over the threads."""
    present = torch.unique(target)  # [C']
    if present.numel() == 0:
        return probs.sum() * 0.0
    fg = (target[None] == present[:, None]).to(probs.dtype)  # [C', P]
    errors = (fg - probs.t()[present]).abs()
    errors_sorted, order = errors.sort(-1, descending=True)
    return (errors_sorted * lovasz_grad(fg.gather(1, order))).sum(-1).mean()


def _affinity_terms(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """−log precision − log recall − log specificity of soft predictions p [P] against 0/1 truth t [P]
    (each term only where it is defined: something predicted, something true, something not true)."""
    hit = (p * t).sum()
    terms = []
    if p.sum() > 0:
        terms.append(hit / p.sum())
    if t.sum() > 0:
        terms.append(hit / t.sum())
    if (1 - t).sum() > 0:
        terms.append(((1 - p) * (1 - t)).sum() / (1 - t).sum())
    return -torch.log(torch.stack(terms).clamp(min=1e-6)).sum() if terms else p.sum() * 0.0


def scene_class_affinity(probs: torch.Tensor, target: torch.Tensor,
                         free: int = FREE) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene-class affinity (MonoScene, Cao & de Charette, CVPR 2022): probs [P, classes] (softmax),
    target [P] long. Returns (semantic, geometric). Semantic: per class present in `target`, the
    affinity terms of p_c against [target = c], averaged. Geometric: the same for occupied (1 − p_free)
    against [target ≠ free]. Precision is what punishes a class smeared into free space along a ray:
    every free voxel scored building lowers building's precision, whatever the voxel count."""
    present = torch.unique(target).tolist()
    sem = [_affinity_terms(probs[:, c], (target == c).to(probs.dtype)) for c in present]
    semantic = torch.stack(sem).mean() if sem else probs.sum() * 0.0
    geometric = _affinity_terms(1 - probs[:, free], (target != free).to(probs.dtype))
    return semantic, geometric


def class_weights(counts: list[int] | torch.Tensor) -> tuple[float, ...]:
    """Inverse-log-frequency weights 1 / ln(1.1 + f_c), scaled to mean 1, from voxel counts per class
    (free dominates the supervised voxels about 9 to 1; unweighted, a model first learns "bottom
    layer ground, all else free" and stays there for an epoch and more)."""
    c = torch.as_tensor(counts, dtype=torch.float64)
    w = 1.0 / torch.log(1.1 + c / c.sum().clamp(min=1.0))
    return tuple(float(x) for x in w / w.mean())


def height_weights(counts: list[list[int]] | torch.Tensor, clip: float = 4.0) -> tuple[tuple[float, ...], ...]:
    """Per class and height level, a factor on the class weight from voxel counts [classes, Z]: over
    the levels where class c occurs, mean_c / n_cz (a class's voxels weigh more at the heights where it
    is rare: the tops of buses, trees and towers), clipped to [1 / clip, clip] and scaled so that
    Σ_z n_cz · factor_cz = n_c (each class keeps its total weight; it only moves between levels).
    1 where a class does not occur."""
    n = torch.as_tensor(counts, dtype=torch.float64)  # [C, Z]
    present = n > 0
    mean = n.sum(1) / present.sum(1).clamp(min=1)  # [C], over the levels where the class occurs
    raw = torch.where(present, mean[:, None] / n.clamp(min=1.0), torch.ones_like(n)).clamp(1 / clip, clip)
    scale = n.sum(1) / (n * raw).sum(1).clamp(min=1e-12)  # [C]
    f = torch.where(present, raw * scale[:, None], torch.ones_like(n))
    return tuple(tuple(float(x) for x in row) for row in f)


def coarse_occupancy(semantics: torch.Tensor, observed: torch.Tensor,
                     downsample: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """From labels [M, X, Y, Z] and an observation mask [M, X, Y, Z]: occupancy of each voxel query
    [M, Z', Y', X'] (any occupied voxel in its block) and where that is known [M, Z', Y', X']."""
    dx, dy, dz = downsample
    M, X, Y, Z = semantics.shape
    blocks = (M, X // dx, dx, Y // dy, dy, Z // dz, dz)
    occ = (semantics != FREE).view(blocks).any(6).any(4).any(2)
    known = observed.view(blocks).any(6).any(4).any(2)
    return occ.permute(0, 3, 2, 1), known.permute(0, 3, 2, 1)


def observed_share(seen: torch.Tensor, observable: torch.Tensor, downsample: tuple[int, int, int]) -> torch.Tensor:
    """Share of the observable voxels of each BEV cell's pillar that are seen, 0 where none is
    observable: seen, observable bool [M, X, Y, Z] → [M, Y', X'] in [0, 1]."""
    dx, dy, _ = downsample
    M, X, Y, Z = seen.shape
    blocks = (M, X // dx, dx, Y // dy, dy, Z)
    hits = (seen & observable).float().view(blocks).sum((2, 4, 5))  # [M, X', Y']
    total = observable.float().view(blocks).sum((2, 4, 5))
    return (hits / total.clamp(min=1.0)).transpose(1, 2)


def image_class_loss(logits: torch.Tensor, target: torch.Tensor, class_weight: torch.Tensor | None) -> torch.Tensor:
    """Weighted cross-entropy of the image class head: logits [M, classes, h, w] against target [M, h, w]
    (FREE: nothing in the grid), with the voxel classes' weights [7] (or None). A head with one more class
    (`MCOPConfig.tall_vehicles`: image_targets.TALL_VEHICLE last) weighs its tall vehicles as vehicles."""
    if class_weight is not None and logits.shape[1] == len(class_weight) + 1:
        class_weight = torch.cat([class_weight, class_weight[VEHICLE:VEHICLE + 1]])
    return F.cross_entropy(logits, target.long(), class_weight)


def image_lovasz_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Lovász-softmax of the image class head over all its pixels: logits [M, classes, h, w] against
    target [M, h, w] (every pixel has a class; FREE: nothing in the grid). Cross-entropy counts pixels,
    so the few vehicle pixels hardly move it; this term is 1 − IoU per class present, so a class's
    weight does not shrink with its area."""
    probs = logits.softmax(1).movedim(1, -1).reshape(-1, logits.shape[1])  # [M·h·w, classes]
    return lovasz_softmax(probs, target.flatten().long())


def mcop_loss(out: dict[str, torch.Tensor], semantics: torch.Tensor, supervision: torch.Tensor,
              mask_camera: torch.Tensor, mask_swarm: torch.Tensor, downsample: tuple[int, int, int],
              cfg: LossConfig, depth: torch.Tensor | None = None, depth_max: float = 0.0,
              image_class: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """out: MCOP.forward's dict for B frames × K UAVs; semantics uint8 [B, K, X, Y, Z]; supervision
    bool [B, K, X, Y, Z] (mask_swarm when collaborating, mask_camera alone); mask_camera and
    mask_swarm [B, K, X, Y, Z] for the perception target; depth [B, K, N, h, w] camera z of each
    stride-8 cell's first hit (inf: none) for a model with a depth head, image_class [B, K, N, h, w]
    its class (FREE: none; image_targets.TALL_VEHICLE with `tall_vehicles`) for one with an image class
    head. Returns the total and each term."""
    logits = out["logits"].flatten(0, 1)  # [M, classes, Z, Y, X]
    sem = semantics.flatten(0, 1).long()
    target = sem.permute(0, 3, 2, 1)  # [M, Z, Y, X]
    mask = supervision.flatten(0, 1).permute(0, 3, 2, 1)
    weight = None if cfg.class_weight is None else torch.tensor(cfg.class_weight, device=logits.device)
    height = None if cfg.height_weight is None else torch.tensor(cfg.height_weight, device=logits.device)
    if height is not None and height.shape != (logits.shape[1], target.shape[1]):
        raise ValueError(f"height weights of shape {tuple(height.shape)} for {logits.shape[1]} classes and "
                         f"{target.shape[1]} levels")
    seg = focal_loss(logits, target, mask, cfg.focal_gamma, weight, height)
    lovasz = affinity = None
    if cfg.lovasz_weight or cfg.affinity_weight:
        picked = mask.flatten()
        probs = logits.softmax(1).movedim(1, -1).reshape(-1, logits.shape[1])[picked]  # [P, classes]
        picked_target = target.flatten()[picked]  # [P]
        if cfg.lovasz_weight:
            lovasz = lovasz_softmax(probs, picked_target)
        if cfg.affinity_weight:
            affinity = torch.stack(scene_class_affinity(probs, picked_target)).sum()
    cameras = mask_camera.flatten(0, 1)
    occ_t, known = coarse_occupancy(sem, cameras | supervision.flatten(0, 1), downsample)
    occ_logits = out["occupancy_logits"].flatten(0, 1)
    occ = (F.binary_cross_entropy_with_logits(occ_logits, occ_t.float(), reduction="none") * known).sum() \
        / known.sum().clamp(min=1)
    seen_share = observed_share(cameras, mask_swarm.flatten(0, 1), downsample)
    perception = F.binary_cross_entropy_with_logits(out["perception_logits"].flatten(0, 1), seen_share)
    com = out["transmitted"].abs().mean() if out["transmitted"].numel() else logits.new_zeros(())
    total = seg + cfg.communication_weight * com + cfg.occupancy_weight * occ + cfg.perception_weight * perception
    terms = {"seg": seg.detach(), "com": com.detach(), "occupancy": occ.detach(), "perception": perception.detach()}
    if lovasz is not None:
        total = total + cfg.lovasz_weight * lovasz
        terms["lovasz"] = lovasz.detach()
    if affinity is not None:
        total = total + cfg.affinity_weight * affinity
        terms["affinity"] = affinity.detach()
    if "depth_logits" in out:
        if depth is None:
            raise ValueError("the model has a depth head: pass the depth targets (SwarmTorchDataset(depth_max=...))")
        logits_d = out["depth_logits"].flatten(0, 2)  # [B·K·N, bins + 1, h, w]
        if logits_d.shape[-2:] != depth.shape[-2:]:
            raise ValueError(f"depth targets of {tuple(depth.shape[-2:])} cells for a depth map of "
                             f"{tuple(logits_d.shape[-2:])}")
        d = depth_loss(logits_d, depth.flatten(0, 2), depth_max)
        total = total + cfg.depth_weight * d
        terms["depth"] = d.detach()
    if "image_class_logits" in out:
        if image_class is None:
            raise ValueError("the model has an image class head: pass the image class targets")
        logits_c = out["image_class_logits"].flatten(0, 2)  # [B·K·N, classes, h, w]
        target_c = image_class.flatten(0, 2)  # [B·K·N, h, w]
        ic = image_class_loss(logits_c, target_c, weight)
        total = total + cfg.image_class_weight * ic
        terms["image_class"] = ic.detach()
        if cfg.image_lovasz_weight:
            il = image_lovasz_loss(logits_c, target_c)
            total = total + cfg.image_lovasz_weight * il
            terms["image_lovasz"] = il.detach()
    return {"loss": total, **terms}
