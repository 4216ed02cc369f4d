"""MCOP losses: focal loss on semantics inside the supervision mask, L1 on what is transmitted
(λ), BCE on the auxiliary occupancy logit (AAR) and on the perception map (DMPG).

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

from mcop_edge.runtime.classes import FREE


@dataclass(frozen=True)
class LossConfig:
    focal_gamma: float = 2.0
    communication_weight: float = 0.01  # λ of L_com
    occupancy_weight: float = 1.0  # auxiliary occupancy BCE
    perception_weight: float = 0.5  # DMPG perception BCE
    class_weight: tuple[float, ...] | None = None  # per class (see class_weights); None: all 1


def focal_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, gamma: float,
               class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean focal loss over masked voxels; logits [M, classes, ...], target [M, ...] long, mask bool."""
    logp = F.log_softmax(logits, 1)
    logp_t = logp.gather(1, target[:, None])[:, 0]
    loss = -((1 - logp_t.exp()) ** gamma) * logp_t
    if class_weight is not None:
        loss = loss * class_weight[target]
    m = mask.to(loss.dtype)
    return (loss * m).sum() / m.sum().clamp(min=1.0)


def class_weights(counts: list[int] | torch.Tensor) -> tuple[float, ...]:
    """Inverse-log-frequency weights 1 / ln(1.1 + f_c), scaled to mean 1, from voxel counts per class
    (free dominates the supervised voxels about 9 to 1; unweighted, a model first learns "bottom
    layer ground, all else free" and stays there for an epoch and more)."""
    c = torch.as_tensor(counts, dtype=torch.float64)
    w = 1.0 / torch.log(1.1 + c / c.sum().clamp(min=1.0))
    return tuple(float(x) for x in w / w.mean())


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


def mcop_loss(out: dict[str, torch.Tensor], semantics: torch.Tensor, supervision: torch.Tensor,
              mask_camera: torch.Tensor, mask_swarm: torch.Tensor, downsample: tuple[int, int, int],
              cfg: LossConfig) -> dict[str, torch.Tensor]:
    """out: MCOP.forward's dict for B frames × K UAVs; semantics uint8 [B, K, X, Y, Z]; supervision
    bool [B, K, X, Y, Z] (mask_swarm when collaborating, mask_camera alone); mask_camera and
    mask_swarm [B, K, X, Y, Z] for the perception target. Returns the total and each term."""
    logits = out["logits"].flatten(0, 1)  # [M, classes, Z, Y, X]
    sem = semantics.flatten(0, 1).long()
    target = sem.permute(0, 3, 2, 1)  # [M, Z, Y, X]
    mask = supervision.flatten(0, 1).permute(0, 3, 2, 1)
    weight = None if cfg.class_weight is None else torch.tensor(cfg.class_weight, device=logits.device)
    seg = focal_loss(logits, target, mask, cfg.focal_gamma, weight)
    cameras = mask_camera.flatten(0, 1)
    occ_t, known = coarse_occupancy(sem, cameras | supervision.flatten(0, 1), downsample)
    occ_logits = out["occupancy_logits"].flatten(0, 1)
    occ = (F.binary_cross_entropy_with_logits(occ_logits, occ_t.float(), reduction="none") * known).sum() \
        / known.sum().clamp(min=1)
    seen_share = observed_share(cameras, mask_swarm.flatten(0, 1), downsample)
    perception = F.binary_cross_entropy_with_logits(out["perception_logits"].flatten(0, 1), seen_share)
    com = out["transmitted"].abs().mean() if out["transmitted"].numel() else logits.new_zeros(())
    total = seg + cfg.communication_weight * com + cfg.occupancy_weight * occ + cfg.perception_weight * perception
    return {"loss": total, "seg": seg.detach(), "com": com.detach(), "occupancy": occ.detach(),
            "perception": perception.detach()}
