"""The onnxruntime engine of one UAV: the three graphs of an exported model folder, checked against
its manifest (files, sha256, input and output names, dtypes, shapes), behind three calls that
mirror the network's stages: `encode` (every frame), `mask` (every frame), `fuse` (to predict).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .manifest import GRAPH_NAMES, GraphSpec, Manifest, ModelError, TensorSpec, read_manifest
from .providers import CPU, ProviderError, SessionSettings, canonical, session_options

_ORT_TYPES = {"tensor(uint8)": "uint8", "tensor(float)": "float32", "tensor(float16)": "float16"}


@dataclass(frozen=True)
class EngineOptions:
    providers: tuple[str, ...] = ("CPUExecutionProvider",)  # cpu | openvino (or onnxruntime's names); CPU last
    intra_op_threads: int = 0  # 0: onnxruntime's default (one per physical core)
    inter_op_threads: int = 1
    allow_spinning: bool = True  # intra-op threads spin after a run (onnxruntime's default)
    openvino_precision: str = "f32"  # the OpenVINO provider's default on AMX CPUs is bf16
    warmup: bool = True  # run each graph once on load, so the first request is not the slowest
    check_sha256: bool = True
    profile_prefix: str | None = None  # onnxruntime's per-node profiler (Chrome trace) under this prefix
    graphs_for: str | None = None  # load the graphs shaped for this provider (default: the first of `providers`)

    @property
    def session(self) -> SessionSettings:
        return SessionSettings(self.intra_op_threads, self.inter_op_threads, self.allow_spinning,
                               self.openvino_precision, self.profile_prefix)


class Engine:
    def __init__(self, model_dir: str | Path, options: EngineOptions = EngineOptions()) -> None:
        self.dir = Path(model_dir)
        self.options = options
        self.manifest: Manifest = read_manifest(self.dir)
        try:
            session_options(options.providers, options.session)  # unknown or missing providers fail here
        except ProviderError as e:
            raise ModelError(str(e)) from None
        self.load_seconds: dict[str, float] = {}  # session creation per graph (the cold start)
        self.load_started: dict[str, float] = {}  # time.perf_counter() when each session began (trace alignment)
        shaped_for = options.graphs_for or (canonical(options.providers[0]) if options.providers else CPU)
        specs = {name: self.manifest.graph_for(name, shaped_for) for name in GRAPH_NAMES}
        self.files = {name: spec.file for name, spec in specs.items()}
        self.sessions = {name: self._load(name, spec) for name, spec in specs.items()}
        self.providers = self.sessions["encoder"].get_providers()  # what onnxruntime actually uses
        if options.warmup:
            self.warmup()

    def _load(self, name: str, spec: GraphSpec) -> ort.InferenceSession:
        path = self.dir / spec.file
        if not path.is_file():
            raise ModelError(f"{name} graph {path} not found")
        start = self.load_started[name] = time.perf_counter()
        data = path.read_bytes()
        if self.options.check_sha256:
            digest = hashlib.sha256(data).hexdigest()
            if digest != spec.sha256:
                raise ModelError(f"{path} has sha256 {digest[:16]}…, the manifest says {spec.sha256[:16]}…: "
                                 f"the file is damaged or from another export")
        so, providers = session_options(self.options.providers, self.options.session)
        if so.enable_profiling:
            so.profile_file_prefix = f"{self.options.profile_prefix}{name}"
        try:
            session = ort.InferenceSession(data, so, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for bad protobufs
            raise ModelError(f"onnxruntime cannot load {path}: {str(e).strip().splitlines()[0]}") from None
        self.load_seconds[name] = time.perf_counter() - start
        _check_io(path, "input", session.get_inputs(), spec.inputs)
        _check_io(path, "output", session.get_outputs(), spec.outputs)
        return session

    # ---- the three stages ----------------------------------------------------------------------
    def encode(self, images: np.ndarray, ego_to_pixel: np.ndarray) -> dict[str, np.ndarray]:
        """images uint8 [N, H, W, 3] RGB at the model size, ego_to_pixel [N, 4, 4] → occ_feat
        [C, Z', Y', X'] and bev_feat [C_bev, Y', X'] (float32)."""
        return self._run("encoder", {"images": images, "ego_to_pixel": ego_to_pixel})

    def mask(self, bev_feat: np.ndarray, altitude: float) -> dict[str, np.ndarray]:
        """bev_feat [C_bev, Y', X'] and the UAV's height above the ground plane (m) → quality
        float32 [Y', X'], support and request bool [Y', X']."""
        if not np.isfinite(altitude) or altitude <= 0:
            raise ValueError(f"altitude must be a positive number of metres, got {altitude}")
        out = self._run("mask", {"bev_feat": bev_feat, "altitude": np.array([altitude], dtype=np.float32)})
        return {"quality": out["quality"], "support": out["support"].astype(bool),
                "request": out["request"].astype(bool)}

    def fuse(self, occ_feat: np.ndarray, received: np.ndarray, received_mask: np.ndarray,
             outputs: tuple[str, ...] = ("labels", "confidence")) -> dict[str, np.ndarray]:
        """occ_feat [C, Z', Y', X'], the aggregated peer features [C_bev, Y', X'] and their cell mask
        [Y', X'] → labels uint8 [X, Y, Z], confidence float32 [X, Y, Z] (and `logits` [classes, Z, Y, X]
        when asked for)."""
        return self._run("fusion", {"occ_feat": occ_feat, "received": received,
                                    "received_mask": np.asarray(received_mask).astype(np.uint8)}, outputs)

    def _run(self, name: str, feeds: dict[str, np.ndarray], outputs: tuple[str, ...] | None = None) -> dict:
        spec = self.manifest.graphs[name]
        ready = {}
        for t in spec.inputs:
            if t.name not in feeds:
                raise ValueError(f"{name}: missing input {t.name!r}")
            ready[t.name] = _conform(name, t, feeds[t.name])
        names = [t.name for t in spec.outputs] if outputs is None else list(outputs)
        unknown = set(names) - {t.name for t in spec.outputs}
        if unknown:
            raise ValueError(f"{name}: no output(s) {sorted(unknown)}; it has {[t.name for t in spec.outputs]}")
        return dict(zip(names, self.sessions[name].run(names, ready)))

    def warmup(self) -> None:
        for name in GRAPH_NAMES:
            spec = self.manifest.graphs[name]
            feeds = {t.name: np.zeros(t.shape, dtype=t.dtype) for t in spec.inputs}
            if name == "encoder":
                feeds["ego_to_pixel"][:] = np.eye(4, dtype=np.float32)
            if name == "mask":
                feeds["altitude"][:] = 50.0
            self.sessions[name].run(None, feeds)


def _conform(graph: str, spec: TensorSpec, value: np.ndarray) -> np.ndarray:
    """The input as the graph wants it: exact shape, cast to its dtype (uint8 inputs must already be uint8)."""
    a = np.asarray(value)
    if tuple(a.shape) != spec.shape:
        raise ValueError(f"{graph}: input {spec.name!r} must have shape {list(spec.shape)}, got {list(a.shape)}")
    if spec.dtype == "uint8" and a.dtype != np.uint8:
        raise ValueError(f"{graph}: input {spec.name!r} must be uint8, got {a.dtype}")
    if spec.dtype != "uint8" and not np.all(np.isfinite(a)):
        raise ValueError(f"{graph}: input {spec.name!r} contains NaN or infinity")
    return np.ascontiguousarray(a, dtype=spec.dtype)


def _check_io(path: Path, kind: str, actual: list, expected: tuple[TensorSpec, ...]) -> None:
    got = [(a.name, _ORT_TYPES.get(a.type, a.type), tuple(a.shape)) for a in actual]
    want = [(t.name, t.dtype, t.shape) for t in expected]
    if got != want:
        raise ModelError(f"{path}: {kind}s {got} do not match the manifest {want}")
