"""Checkpoints with the configuration inside: save, load, and rebuild the model from a file alone.

A checkpoint is read with `torch.load(weights_only=True)`: only tensors, containers and plain
values unpickle (PyTorch's allow-list), so a checkpoint from elsewhere cannot run code. Ours hold
nothing else (the configuration is a plain dict).
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import torch

from mcop_edge.runtime.grid import EgoGrid

from .network.config import MCOPConfig
from .network.dmpg import DMPGConfig
from .network.mcop import MCOP

CHECKPOINT_FORMAT = "mcop-edge-checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged or of another format version."""


def config_to_dict(cfg: MCOPConfig) -> dict:
    return dataclasses.asdict(cfg)


# what a field added since a checkpoint was written means there: the behaviour before the field
# (the export's fingerprint leaves a field out at this value, so older models keep theirs)
LEGACY_DEFAULTS = {"depth_bins": 0, "depth_max": 120.0, "depth_attention": True, "depth_prior": False,
                   "ground_gate": False, "image_classes": False, "ray_depth": False, "line_of_sight": False,
                   "first_stride": 8, "head_activation": "softplus", "depth_space": "camera",
                   "tall_vehicles": False, "decoder_refine": False}


def config_from_dict(d: dict) -> MCOPConfig:
    d = {**LEGACY_DEFAULTS, **d}
    g = d.pop("output_grid")
    dmpg = d.pop("dmpg")
    tuples = {f.name for f in dataclasses.fields(MCOPConfig) if str(f.type).startswith("tuple")}
    d = {k: tuple(v) if k in tuples and isinstance(v, list) else v for k, v in d.items()}
    return MCOPConfig(output_grid=EgoGrid(tuple(g["shape"]), tuple(g["voxel_size"])), dmpg=DMPGConfig(**dmpg), **d)


def save_checkpoint(path: str | Path, model: MCOP, **extra) -> None:
    """Write atomically (temporary file, then rename): the model, its config and `extra` state."""
    path = Path(path)
    state = {"format": CHECKPOINT_FORMAT, "config": config_to_dict(model.cfg), "model": model.state_dict(), **extra}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:  # an object outside the allow-list, or not a pickle at all
        raise CheckpointError(f"checkpoint {path} cannot be read safely (weights only): "
                              f"{str(e).splitlines()[0][:300]}") from None
    except Exception as e:  # torch raises several types for a damaged file
        raise CheckpointError(f"checkpoint {path} cannot be read: {e}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint {path} has format {found!r}; this version reads {CHECKPOINT_FORMAT}")
    return state


def load_model(path: str | Path) -> tuple[MCOP, dict]:
    """The model of a checkpoint in eval mode, and the whole checkpoint dict."""
    state = read_checkpoint(path)
    model = MCOP(config_from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.eval(), state
