"""`manifest.json`, the contract between an exported model folder and the runtime (docs/ARCHITECTURE.md §4):
the three graphs with their inputs and outputs, the grids, classes, cameras and DMPG parameters.
The exporter writes it (export/to_onnx.py); the engine reads and checks it (runtime/engine.py).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .bev_warp import BevGeometry
from .grid import EgoGrid

MANIFEST_FORMAT = "mcop-edge-manifest/1"
MANIFEST_FILE = "manifest.json"
GRAPH_NAMES = ("encoder", "mask", "fusion")
DTYPES = ("uint8", "float16", "float32")


class ModelError(ValueError):
    """A model folder that is missing, damaged, or does not match its manifest."""


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str  # one of DTYPES
    shape: tuple[int, ...]

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    file: str
    sha256: str
    bytes: int
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def input(self, name: str) -> TensorSpec:
        return next(t for t in self.inputs if t.name == name)

    def output(self, name: str) -> TensorSpec:
        return next(t for t in self.outputs if t.name == name)


@dataclass(frozen=True)
class QualityParams:
    """DMPG: quality = α·h/√(h²+d²) + β·|G|/ε, support = quality > ξ (`threshold`)."""

    alpha: float
    beta: float
    epsilon: float
    threshold: float
    mode: str  # dmpg | full


@dataclass(frozen=True)
class Manifest:
    preset: str
    fingerprint: str  # sha256 of the network's config and weights: peers must share it
    precision: str  # fp32 | fp16 | int8
    grid: EgoGrid  # output labels [X, Y, Z]
    bev: BevGeometry  # transmitted BEV [C, Y, X]
    bev_channels: int
    camera_names: tuple[str, ...]
    image_size: tuple[int, int]  # (W, H)
    class_names: tuple[str, ...]
    quality: QualityParams
    graphs: dict[str, GraphSpec]
    raw: dict  # the whole file, parity report included
    # graphs shaped for one execution provider (same inputs, outputs and function), by provider
    provider_graphs: dict[str, dict[str, GraphSpec]] = field(default_factory=dict)

    @property
    def num_cameras(self) -> int:
        return len(self.camera_names)

    def graph_for(self, name: str, provider: str) -> GraphSpec:
        """The graph `name` to run on `provider`: its own form if the export wrote one."""
        return self.provider_graphs.get(provider, {}).get(name, self.graphs[name])


def read_manifest(model_dir: str | Path) -> Manifest:
    path = Path(model_dir) / MANIFEST_FILE
    if not Path(model_dir).is_dir():
        raise ModelError(f"model folder {model_dir} not found")
    if not path.is_file():
        raise ModelError(f"{path} not found: export a model with `mcop-edge export` first")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{path} is not valid JSON: {e}") from None
    return parse_manifest(raw, str(path))


def parse_manifest(raw: dict, source: str = MANIFEST_FILE) -> Manifest:
    """Validate a manifest dict; ModelError names the first bad field."""
    if not isinstance(raw, dict):
        raise ModelError(f"{source}: expected a JSON object")
    if raw.get("format") != MANIFEST_FORMAT:
        raise ModelError(f"{source}: format {raw.get('format')!r}; this version reads {MANIFEST_FORMAT}")
    try:
        g, b, cams, q = raw["grid"], raw["bev"], raw["cameras"], raw["quality"]
        graphs = {name: _graph(raw["graphs"][name], f"graphs.{name}") for name in GRAPH_NAMES}
        provider_graphs = {}
        for provider, specs in raw.get("provider_graphs", {}).items():
            provider_graphs[str(provider)] = {name: _graph(spec, f"provider_graphs.{provider}.{name}")
                                              for name, spec in specs.items()}
            unknown = set(specs) - set(GRAPH_NAMES)
            if unknown:
                raise ModelError(f"{source}: provider_graphs.{provider} has unknown graphs {sorted(unknown)}")
            for name, spec in provider_graphs[str(provider)].items():
                if (spec.inputs, spec.outputs) != (graphs[name].inputs, graphs[name].outputs):
                    raise ModelError(f"{source}: provider_graphs.{provider}.{name} differs from graphs.{name} "
                                     "in its inputs or outputs")
        m = Manifest(preset=str(raw["preset"]), fingerprint=str(raw["model_fingerprint"]),
                     precision=str(raw["precision"]),
                     grid=EgoGrid(tuple(int(v) for v in g["shape"]), tuple(float(v) for v in g["voxel_size"])),
                     bev=BevGeometry(tuple(int(v) for v in b["shape"]), tuple(float(v) for v in b["cell"])),
                     bev_channels=int(b["channels"]), camera_names=tuple(str(c) for c in cams["names"]),
                     image_size=(int(cams["image_size"][0]), int(cams["image_size"][1])),
                     class_names=tuple(str(c["name"]) for c in raw["classes"]),
                     quality=QualityParams(float(q["alpha"]), float(q["beta"]), float(q["epsilon"]),
                                           float(q["threshold"]), str(q["mode"])),
                     graphs=graphs, raw=raw, provider_graphs=provider_graphs)
    except KeyError as e:
        raise ModelError(f"{source}: missing field {e}") from None
    except (TypeError, ValueError, IndexError) as e:
        raise ModelError(f"{source}: malformed field: {e}") from None
    if not m.camera_names:
        raise ModelError(f"{source}: no cameras")
    return m


def _graph(spec: dict, where: str) -> GraphSpec:
    file = str(spec["file"])
    if "/" in file or "\\" in file or file in ("", ".", "..") or file.startswith("~"):
        raise ModelError(f"{where}: graph file {file!r} must be a plain file name inside the model folder")
    return GraphSpec(file=file, sha256=str(spec["sha256"]), bytes=int(spec["bytes"]),
                     inputs=tuple(_tensor(t, f"{where}.inputs") for t in spec["inputs"]),
                     outputs=tuple(_tensor(t, f"{where}.outputs") for t in spec["outputs"]))


def _tensor(t: dict, where: str) -> TensorSpec:
    if t.get("dtype") not in DTYPES:
        raise ModelError(f"{where}: tensor {t.get('name')!r} has dtype {t.get('dtype')!r}; expected one of {DTYPES}")
    return TensorSpec(str(t["name"]), str(t["dtype"]), tuple(int(v) for v in t["shape"]))
