"""The wire in training: what happens to a transmission between two UAVs on the drone, applied to
the selection `DMPG.select` makes, so that the model trains on what the daemons run.

- **Rounding** of the values to fp16, or to int8 with one scale per channel (max |value| / 127 over
  the blob's cells), as runtime/codec.py writes them; the backward passes straight through.
- **Trimming** to a byte budget drawn uniformly between an empty blob and the untrimmed one; the
  cells kept are the highest-quality ones that fit, as runtime/collab.py `apply_budget` keeps them.
- **Dropped peers**: a transmission that never arrives (lost, late past the deadline, peer down).
- A **fixed budget** (`budget`) trims every transmission the same way: the byte-budget curve of
  `mcop-edge eval` uses it on the checkpoint, where `eval --models` runs the daemons' own code.

A frame that arrives late but in time is not simulated: the sender warps it with the pose of its own
frame, so the static scene stays registered; only what moved in between differs (docs/MODEL.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mcop_edge.runtime.blob_size import blob_bytes, cells_within

FP16_MAX = 65504.0


@dataclass(frozen=True)
class WireConfig:
    int8_share: float = 0.25  # transmissions rounded to int8; the others to fp16 (the daemon's default)
    trim_share: float = 0.25  # transmissions trimmed to a random byte budget
    drop_share: float = 0.1  # transmissions that never arrive
    budget: int | None = None  # every transmission trimmed to this many bytes (`mcop-edge eval`'s byte budgets)

    def __post_init__(self) -> None:
        for name in ("int8_share", "trim_share", "drop_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"wire {name} must be in [0, 1], got {getattr(self, name)}")
        if self.budget is not None and self.budget < 0:
            raise ValueError(f"wire budget must be 0 or more bytes, got {self.budget}")


FP16_WIRE = WireConfig(int8_share=0.0, trim_share=0.0, drop_share=0.0)  # every blob fp16, whole, delivered


def straight_through(x: torch.Tensor, rounded: torch.Tensor) -> torch.Tensor:
    """`rounded` in the forward, the identity's gradient in the backward."""
    return x + (rounded - x).detach()


def round_fp16(x: torch.Tensor) -> torch.Tensor:
    """Values as fp16 carries them (the codec bounds them to ±65,504), straight-through."""
    return straight_through(x, x.detach().clamp(-FP16_MAX, FP16_MAX).half().to(x.dtype))


def round_int8(x: torch.Tensor) -> torch.Tensor:
    """x [C, Y, X], zero outside the sent cells → the values int8 with a per-channel scale carries,
    straight-through."""
    v = x.detach()
    scale = v.abs().amax((1, 2), keepdim=True) / 127.0  # [C, 1, 1]
    safe = torch.where(scale > 0, scale, torch.ones_like(scale))
    return straight_through(x, (v / safe).round().clamp(-127, 127) * scale)


def keep_best(cells: torch.Tensor, quality: torch.Tensor, k: int) -> torch.Tensor:
    """The `k` highest-quality cells of `cells` (bool [Y, X], quality [Y, X]) as a bool mask."""
    score = torch.where(cells, quality, torch.full_like(quality, -torch.inf)).flatten()
    keep = torch.zeros_like(score, dtype=torch.bool)
    keep[torch.topk(score, k).indices] = True
    return keep.view(cells.shape) & cells


def transmit(feats: torch.Tensor, cells: torch.Tensor, quality: torch.Tensor,
             cfg: WireConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """One transmission per batch element, as the receiver gets it: feats [B, C, Y, X] (zero outside
    the cells), cells bool [B, Y, X], and the sender's quality warped into the same grid [B, Y, X]
    → (feats, cells). Draws from torch's global generator."""
    B, C, Y, X = feats.shape
    out_feats, out_cells = [], []
    for b in range(B):
        f, c = feats[b], cells[b]
        dtype = "int8" if torch.rand(()) < cfg.int8_share else "fp16"
        trim, drop = torch.rand(()) < cfg.trim_share, torch.rand(()) < cfg.drop_share
        if drop:
            c = torch.zeros_like(c)
        elif cfg.budget is not None:
            c = keep_best(c, quality[b], cells_within(cfg.budget, C, Y * X, dtype))
        elif trim:
            n = int(c.sum())
            lo, hi = blob_bytes(0, C, Y * X, dtype), blob_bytes(n, C, Y * X, dtype)
            budget = int(torch.randint(lo, hi + 1, ()))
            c = keep_best(c, quality[b], cells_within(budget, C, Y * X, dtype))
        f = f * c.to(f.dtype)[None]
        out_feats.append(round_int8(f) if dtype == "int8" else round_fp16(f))
        out_cells.append(c)
    return torch.stack(out_feats), torch.stack(out_cells)
