"""What onnxruntime's own profiler says about a graph, read without the onnx package (the drone has
only onnxruntime): the per-node records of its Chrome-trace JSON, the operators by share of time,
the FLOPs of the graph that actually ran (computed from each node's tensor shapes), and this
machine's measured matrix-multiply rate, so that the gap to the hardware limit is a number.

FLOPs: a multiply-add is 2. Conv, ConvTranspose, MatMul and Gemm (and onnxruntime's fused forms of
them) are the dense work; GridSample counts 4 multiply-adds per output element (bilinear); every
other operator counts 1 per output element.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from .providers import CPU, SessionSettings, session_options

DENSE_CONV = {"Conv", "FusedConv", "NhwcConv", "QLinearConv", "ConvInteger", "NhwcFusedConv"}
DENSE_TRANSPOSED = {"ConvTranspose"}
DENSE_MATMUL = {"MatMul", "FusedMatMul", "Gemm", "FusedGemm", "MatMulInteger", "QGemm", "QLinearMatMul",
                "MatMulIntegerToFloat", "DynamicQuantizeMatMul"}


@dataclass(frozen=True)
class NodeRecord:
    name: str
    op: str
    us: float  # kernel time of one run
    inputs: tuple[tuple[int, ...], ...]
    outputs: tuple[tuple[int, ...], ...]
    provider: str


def read_records(trace_path: str | Path) -> list[NodeRecord]:
    """The node kernel records of an onnxruntime profile (every run, in order)."""
    events = json.loads(Path(trace_path).read_text())
    out = []
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        args = e.get("args", {})
        out.append(NodeRecord(e["name"][: -len("_kernel_time")], args.get("op_name", "?"), float(e.get("dur", 0)),
                              _shapes(args.get("input_type_shape", [])), _shapes(args.get("output_type_shape", [])),
                              args.get("provider", "?")))
    return out


def _shapes(items: list) -> tuple[tuple[int, ...], ...]:
    shapes = []
    for d in items:
        dims = next(iter(d.values()), []) if isinstance(d, dict) else []
        shapes.append(tuple(int(v) for v in dims))
    return tuple(shapes)


def node_flops(r: NodeRecord) -> tuple[float, float]:
    """(dense FLOPs, other FLOPs) of one node run, from its tensor shapes."""
    out = float(sum(math.prod(s) for s in r.outputs))
    if r.op in DENSE_CONV and len(r.inputs) >= 2:
        return 2.0 * math.prod(r.outputs[0]) * math.prod(r.inputs[1][1:]), 0.0
    if r.op in DENSE_TRANSPOSED and len(r.inputs) >= 2:
        return 2.0 * math.prod(r.inputs[0]) * math.prod(r.inputs[1][1:]), 0.0
    if r.op in DENSE_MATMUL and len(r.inputs) >= 2 and r.outputs and len(r.outputs[0]) >= 2:
        o, a = r.outputs[0], r.inputs[0]
        k = a[0] if len(a) == 1 else math.prod(a[-2:]) / o[-2]  # A's last two dims are M and K, in either order
        return 2.0 * math.prod(o) * k, 0.0
    if r.op == "GridSample":
        return 0.0, 8.0 * out
    return 0.0, out


@dataclass(frozen=True)
class GraphProfile:
    runs: int
    ms_per_run: float  # sum of kernel times
    dense_gflop: float
    other_gflop: float
    ops: list[dict]  # by share of time: op, ms per run, share, nodes
    nodes: list[dict]  # the slowest nodes: name, op, ms per run, input shapes
    providers: dict[str, float]  # kernel time share by provider


def summarise(records: list[NodeRecord], runs: int, top: int = 8) -> GraphProfile:
    """Operators and nodes of `runs` profiled runs by share of kernel time, and the FLOPs per run."""
    if runs < 1:
        raise ValueError("runs must be at least 1")
    total = sum(r.us for r in records) or 1.0
    by_op: dict[str, float] = defaultdict(float)
    op_nodes: dict[str, set] = defaultdict(set)
    by_node: dict[str, float] = defaultdict(float)
    by_provider: dict[str, float] = defaultdict(float)
    shapes = {}
    dense = other = 0.0
    for r in records:
        by_op[r.op] += r.us
        op_nodes[r.op].add(r.name)
        by_node[r.name] += r.us
        by_provider[r.provider] += r.us
        shapes[r.name] = (r.op, [list(s) for s in r.inputs])
        d, o = node_flops(r)
        dense += d
        other += o
    ops = [{"op": op, "ms": us / runs / 1e3, "share": us / total, "nodes": len(op_nodes[op])}
           for op, us in sorted(by_op.items(), key=lambda kv: -kv[1])]
    nodes = [{"node": n, "op": shapes[n][0], "ms": us / runs / 1e3, "share": us / total, "inputs": shapes[n][1]}
             for n, us in sorted(by_node.items(), key=lambda kv: -kv[1])[:top]]
    return GraphProfile(runs, total / runs / 1e3, dense / runs / 1e9, other / runs / 1e9, ops, nodes,
                        {p: us / total for p, us in by_provider.items()})


# ---- the machine's matrix-multiply rate ----------------------------------------------------------
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, payload: bytes | int | str) -> bytes:
    """One protobuf field: an int is a varint (wire type 0), bytes and str are length-delimited (2)."""
    if isinstance(payload, int):
        return _varint(number << 3) + _varint(payload)
    data = payload.encode() if isinstance(payload, str) else payload
    return _varint(number << 3 | 2) + _varint(len(data)) + data


def matmul_model(opset: int = 17) -> bytes:
    """A serialised ONNX model Y = MatMul(A, B) over float32 inputs of any size (written by hand:
    the onnx package is not a drone dependency)."""

    def value(name: str, dims: tuple[str, str]) -> bytes:
        shape = b"".join(_field(1, _field(2, d)) for d in dims)  # TensorShapeProto.dim with dim_param
        tensor = _field(1, 1) + _field(2, shape)  # elem_type FLOAT, shape
        return _field(1, name) + _field(2, _field(1, tensor))  # ValueInfoProto: name, TypeProto.tensor_type

    node = _field(1, "A") + _field(1, "B") + _field(2, "Y") + _field(3, "matmul") + _field(4, "MatMul")
    graph = (_field(1, node) + _field(2, "matmul_rate") + _field(11, value("A", ("M", "K")))
             + _field(11, value("B", ("K", "N"))) + _field(12, value("Y", ("M", "N"))))
    return _field(1, 8) + _field(2, "mcop-edge") + _field(7, graph) + _field(8, _field(1, "") + _field(2, opset))


def matmul_gflops(threads: int, size: int = 1024, seconds: float = 1.0) -> float:
    """This machine's fp32 matrix-multiply rate (GFLOP/s, best of repeated size³ products) through
    onnxruntime's CPU provider with `threads` intra-op threads."""
    so, providers = session_options((CPU,), SessionSettings(intra_op_threads=threads))
    session = ort.InferenceSession(matmul_model(), so, providers=providers)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    session.run(None, {"A": a, "B": b})
    best, start = float("inf"), time.perf_counter()
    while time.perf_counter() - start < seconds:
        t = time.perf_counter()
        session.run(None, {"A": a, "B": b})
        best = min(best, time.perf_counter() - t)
    return 2.0 * size**3 / best / 1e9


def merge_traces(parts: list[tuple[str, list[dict]]], out: str | Path) -> None:
    """One Chrome-trace JSON (Perfetto, chrome://tracing) from (process name, events) pairs: each
    part becomes its own process row."""
    merged = []
    for pid, (name, events) in enumerate(parts, start=1):
        merged.append({"name": "process_name", "ph": "M", "pid": pid, "tid": 0, "args": {"name": name}})
        for e in events:
            merged.append({**e, "pid": pid})
    Path(out).write_text(json.dumps({"traceEvents": merged, "displayTimeUnit": "ms"}))
