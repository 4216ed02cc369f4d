"""MCOP: the three deployable stages (encode → mask → fuse) and the swarm forward used in training,
which is their composition with the warp and selection between every ego and its peers."""

from __future__ import annotations

import torch
from torch import nn

from mcop_edge.runtime.bev_warp import BevGeometry

from . import bev_warp
from .aar import AAR
from .backbone import FIRST_LEVEL_STRIDE, FPN, ResNet
from .cafi import CAFI, OccupancyHead, aggregate
from .config import MCOPConfig
from .depth import DepthHead, depth_prior, first_hit_height, ground_mixed_logits, ground_plane_depth, known_depth_logits
from .dmpg import DMPG
from .image_aux import ImageClassHead
from .line_of_sight import LineOfSight
from .safe import SAFE, SAFEConfig
from .wire import WireConfig, transmit


class MCOP(nn.Module):
    def __init__(self, cfg: MCOPConfig) -> None:
        super().__init__()
        self.cfg = cfg
        q = cfg.query_grid
        self.backbone = ResNet(cfg.backbone_depth, cfg.backbone_width, first_stride=cfg.first_stride)
        if cfg.backbone_weights:
            self.backbone.load_local_weights(cfg.backbone_weights)
        self.fpn = FPN(self.backbone.out_channels, cfg.embed_dims, cfg.num_levels)
        self.safe = SAFE(SAFEConfig(query_grid=q, embed_dims=cfg.embed_dims, num_heads=cfg.num_heads,
                                    num_levels=cfg.num_levels, first_stride=cfg.first_stride, anchors=cfg.anchors,
                                    image_points=cfg.image_points, voxel_points=cfg.voxel_points,
                                    layers=cfg.safe_layers, ffn_dims=cfg.ffn_dims, ray_depth=cfg.ray_depth))
        self.depth = DepthHead(cfg.embed_dims, cfg.depth_bins, cfg.depth_attention,
                               cfg.depth_prior) if cfg.depth_bins else None
        self.image_classes = ImageClassHead(cfg.embed_dims, cfg.num_classes + cfg.tall_vehicles) \
            if cfg.image_classes else None  # with tall_vehicles one more class: image_targets.TALL_VEHICLE
        self.aar = AAR(cfg.embed_dims, q.shape[2], cfg.bev_channels, cfg.compress, cfg.aar_threshold,
                       cfg.aar_straight_through)
        self.bev_geometry = BevGeometry(shape=(q.shape[1], q.shape[0]), cell=(q.voxel_size[1], q.voxel_size[0]))
        self.dmpg = DMPG(self.aar.out_channels, self.bev_geometry, cfg.dmpg)
        scale = (cfg.query_downsample[2], cfg.query_downsample[1], cfg.query_downsample[0])  # (z, y, x)
        self.cafi = CAFI(cfg.embed_dims, self.aar.out_channels, q.shape[2], scale, cfg.lift_channels,
                         cfg.fuse_channels, cfg.decoder_channels, cfg.decoder_refine)
        self.los = LineOfSight(cfg.output_grid, cfg.embed_dims, self.cafi.out_channels) if cfg.line_of_sight else None
        self.head = OccupancyHead(self.cafi.out_channels, cfg.num_classes, cfg.head_hidden, cfg.head_activation)
        self.register_buffer("mean", torch.tensor(cfg.image_mean).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(cfg.image_std).view(1, 3, 1, 1) * 255.0, persistent=False)

    # ---- the three stages (the export cuts exactly here) ------------------------------------------
    def encode(self, images: torch.Tensor, ego_to_pixel: torch.Tensor,
               known_depth: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """images uint8 [B, N, H, W, 3] RGB, ego_to_pixel [B, N, 4, 4] → occ_feat [B, C, Z', Y', X'],
        bev_feat [B, C_bev, Y', X'], occupancy_logits [B, Z', Y', X'], with `line_of_sight` los_feat
        [B, C_dec, Z, Y, X] (the output grid's own samples of the image, for `fuse`), and with their
        heads depth_logits [B, N, bins + 1, h0, w0] and image_class_logits [B, N, classes (+ 1), h0, w0] on
        the stride-8 map (for the training losses; the export keeps only occ_feat and bev_feat).
        known_depth [B, N, h0, w0]: each stride-8 cell's first-hit camera z (m, inf: none) from the
        labels, which then gates the attention in place of the depth head (`depth.known_depth_logits`,
        `train --depth-oracle`: a diagnostic with ground truth in; needs the depth gate)."""
        B, N, H, W, _ = images.shape
        # contiguous: a channels-last-strided input makes torch 2.13's CPU conv backward segfault
        x = images.reshape(B * N, H, W, 3).permute(0, 3, 1, 2).float().contiguous()  # [B·N, 3, H, W]
        x = (x - self.mean) / self.std
        feats = self.fpn(self.backbone(x))
        fine = feats[self.cfg.stride8_level]  # the stride-8 map [B·N, C, H/8, W/8] of the image heads
        depth, image_classes, gate = self._image_heads(fine, ego_to_pixel, known_depth)
        sharpness = 1.0 if gate is None else self.depth.sharpness
        occ = self.safe(feats, ego_to_pixel.float(), (W, H), gate, self.cfg.depth_range, sharpness,
                        self.cfg.depth_space == "height")
        bev, occ_logits = self.aar(occ)
        out = {"occ_feat": occ, "bev_feat": bev, "occupancy_logits": occ_logits}
        if self.los is not None:
            out["los_feat"] = self.los(fine, ego_to_pixel.float(), (W, H))
        if depth is not None:
            out["depth_logits"] = depth.unflatten(0, (B, N))
        if image_classes is not None:
            out["image_class_logits"] = image_classes.unflatten(0, (B, N))
        return out

    def _image_heads(self, fine: torch.Tensor, ego_to_pixel: torch.Tensor, known_depth: torch.Tensor | None
                     ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        """The heads on the stride-8 map fine [B·N, C, h0, w0] (ego_to_pixel [B, N, 4, 4], known_depth as
        in `encode`): depth logits [B·N, bins + 1, h0, w0], image class logits [B·N, classes, h0, w0]
        (None without the head) and the logits that gate the image attention (None: no gate)."""
        prior = None
        if self.cfg.depth_prior or self.cfg.ground_gate:
            ground = ground_plane_depth(ego_to_pixel.flatten(0, 1), fine.shape[-2:], FIRST_LEVEL_STRIDE,
                                        self.cfg.output_grid)  # [B·N, h0, w0]
            prior = depth_prior(ground, self.cfg.depth_bins, self.cfg.depth_max)  # [B·N, bins + 1, h0, w0]
        depth = None if self.depth is None else self.depth(fine, prior if self.cfg.depth_prior else None)
        image_classes = None if self.image_classes is None else self.image_classes(fine)  # [B·N, classes, h0, w0]
        gate = depth if self.cfg.depth_gate else None  # else the depth head only learns (a training target)
        if self.cfg.ground_gate:
            gate = ground_mixed_logits(depth, prior, image_classes)
        if known_depth is not None:
            if not self.cfg.depth_gate:
                raise ValueError("known_depth gates the depth-aware attention: the model needs depth_bins > 0 "
                                 "and depth_attention")
            known = self.depth_target(known_depth.flatten(0, 1).to(depth.dtype), ego_to_pixel.flatten(0, 1))
            gate = known_depth_logits(known, self.cfg.depth_bins, self.cfg.depth_range)  # [B·N, bins + 1, h0, w0]
        return depth, image_classes, gate

    def depth_target(self, depth: torch.Tensor, ego_to_pixel: torch.Tensor) -> torch.Tensor:
        """What the depth head predicts, from the labels' first-hit camera z [M, h0, w0] (inf: none) of cameras
        ego_to_pixel [M, 4, 4]: that depth, or with depth_space "height" the hit's height (`first_hit_height`)."""
        if self.cfg.depth_space == "height":
            return first_hit_height(depth, ego_to_pixel, FIRST_LEVEL_STRIDE)
        return depth

    def mask(self, bev_feat: torch.Tensor, altitude: torch.Tensor) -> dict[str, torch.Tensor]:
        """bev_feat [B, C_bev, Y', X'], altitude [B] m → quality, support, request [B, Y', X']."""
        return self.dmpg(bev_feat, altitude)

    def fuse(self, occ_feat: torch.Tensor, received: torch.Tensor, received_mask: torch.Tensor,
             los_feat: torch.Tensor | None = None) -> torch.Tensor:
        """occ_feat, the aggregated received BEV [B, C_bev, Y', X'] and its cell mask [B, Y', X'] (and
        with `line_of_sight`, `encode`'s los_feat [B, C_dec, Z, Y, X]) → class logits [B, classes, Z, Y, X]."""
        if (los_feat is None) != (self.los is None):
            raise ValueError("fuse takes encode's los_feat exactly when the model has line_of_sight "
                             f"(line_of_sight={self.cfg.line_of_sight})")
        x = self.cafi(occ_feat, received, received_mask)  # [B, C_dec, Z, Y, X]
        return self.head(x if los_feat is None else x + los_feat)

    # ---- training: the whole swarm ----------------------------------------------------------------
    def forward(self, images: torch.Tensor, ego_to_pixel: torch.Tensor, world_from_ego: torch.Tensor,
                altitude: torch.Tensor, collaborate: bool = True,
                wire: WireConfig | None = None, known_depth: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """images [B, K, N, H, W, 3], ego_to_pixel [B, K, N, 4, 4], world_from_ego [B, K, 4, 4],
        altitude [B, K], known_depth [B, K, N, h0, w0] or None (`encode`). Every UAV is an ego whose
        peers are the other K-1 (none without `collaborate`); with `wire` each transmission goes
        through the wire's rounding, trimming and losses (wire.py): training passes one, and the
        export's parity passes `FP16_WIRE`, which rounds as the daemons' default does. Returns logits
        [B, K, classes, Z, Y, X] and the auxiliary outputs."""
        B, K = images.shape[:2]
        enc = self.encode(images.flatten(0, 1), ego_to_pixel.flatten(0, 1),
                          None if known_depth is None else known_depth.flatten(0, 1))
        return self.exchange({k: v.unflatten(0, (B, K)) for k, v in enc.items()}, world_from_ego, altitude,
                             collaborate, wire)

    def exchange(self, enc: dict[str, torch.Tensor], world_from_ego: torch.Tensor, altitude: torch.Tensor,
                 collaborate: bool = True, wire: WireConfig | None = None,
                 dmpg: DMPG | None = None) -> dict[str, torch.Tensor]:
        """Everything after the encoders: masks, selection, transmission and fusion for every ego.
        enc: `encode`'s outputs per UAV [B, K, ...] (a subset of the UAVs is a smaller swarm);
        world_from_ego [B, K, 4, 4]; altitude [B, K]; `dmpg` replaces the model's own (another ξ or
        mode on the same weights, `mcop-edge eval`)."""
        dmpg = self.dmpg if dmpg is None else dmpg
        occ, bev = enc["occ_feat"], enc["bev_feat"]
        B, K = bev.shape[:2]
        masks = {k: v.unflatten(0, (B, K)) for k, v in dmpg(bev.flatten(0, 1), altitude.flatten(0, 1)).items()}
        support, request, quality = masks["support"], masks["request"], masks["quality"]
        received, received_mask, sent, cells_sent = [], [], [], []  # per ego: what reached it, and its cells
        for k in range(K):
            feats, cells = [], []
            for j in range(K) if collaborate else []:
                if j == k:
                    continue
                A = planar_src_from_dst(world_from_ego[:, k], world_from_ego[:, j])
                f, c = dmpg.select(bev[:, j], support[:, j], request[:, k], A)
                if wire is not None:
                    f, c = transmit(f, c, bev_warp.warp_features(quality[:, j, None], self.bev_geometry, A)[:, 0], wire)
                feats.append(f)
                cells.append(c)
            r, m = aggregate(feats, cells, bev[:, k])
            received.append(r)
            received_mask.append(m)
            sent += feats
            cells_sent += cells
        # every ego fused in one batch: [B·K] runs the 3-D convolutions far faster than K calls of B; in
        # training CAFI's batch norms then take their statistics over the K egos (docs/MODEL.md, CAFI)
        los = enc["los_feat"].flatten(0, 1) if "los_feat" in enc else None  # [B·K, C_dec, Z, Y, X]
        logits = self.fuse(occ.flatten(0, 1), torch.stack(received, 1).flatten(0, 1),  # [B·K, C_bev, Y', X']
                           torch.stack(received_mask, 1).flatten(0, 1), los).unflatten(0, (B, K))  # [B·K, Y', X']
        return {"logits": logits,
                "occupancy_logits": enc["occupancy_logits"],
                "perception_logits": masks["perception_logits"],
                **{k: enc[k] for k in ("depth_logits", "image_class_logits") if k in enc},
                "support": support,
                "transmitted": torch.stack(sent, 1) if sent else bev.new_zeros((B, 0) + bev.shape[2:]),
                "transmitted_cells": torch.stack(cells_sent, 1) if cells_sent else request.new_zeros((B, 0) +
                                                                                                    request.shape[2:])}


def planar_src_from_dst(world_from_ego_dst: torch.Tensor, world_from_ego_src: torch.Tensor) -> torch.Tensor:
    """[B, 3, 3] affine from the receiver's ego (x, y) to the sender's (the torch twin of
    `runtime.bev_warp.src_from_dst`)."""
    T = torch.linalg.inv(world_from_ego_src.double()) @ world_from_ego_dst.double()
    A = torch.zeros(T.shape[0], 3, 3, dtype=torch.float64, device=T.device)
    A[:, :2, :2] = T[:, :2, :2]
    A[:, :2, 2] = T[:, :2, 3]
    A[:, 2, 2] = 1.0
    return A.to(world_from_ego_dst.dtype)


def labels_xyz(logits: torch.Tensor) -> torch.Tensor:
    """Class logits [..., classes, Z, Y, X] → uint8 labels [..., X, Y, Z] (the on-disk layout)."""
    return logits.argmax(-4).transpose(-1, -3).to(torch.uint8)
