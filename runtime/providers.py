"""Execution providers and session settings for the engine: onnxruntime's CPU provider, and the
OpenVINO provider when the `openvino` extra (`onnxruntime-ep-openvino`, a plugin library) is
installed. Short names (`cpu`, `openvino`) and onnxruntime's full names are both accepted.

OpenVINO runs bf16 by default on CPUs with AMX, which changes the numbers (0.5 relative error on
F_occ here): the engine pins f32 unless asked otherwise.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass

import onnxruntime as ort

CPU = "CPUExecutionProvider"
OPENVINO = "OpenVINOExecutionProvider"
ALIASES = {"cpu": CPU, "openvino": OPENVINO, "ov": OPENVINO}
OPENVINO_PRECISIONS = ("f32", "bf16", "f16")
THREAD_POOLS = ("shared", "per_session")
_registered: dict[str, object] = {}
_lock = threading.Lock()
_shared_pool: list[int] = []  # the intra-op size of this process's shared thread pool, once made


class ProviderError(ValueError):
    """An execution provider that is unknown or not installed; the message says what to install."""


@dataclass(frozen=True)
class SessionSettings:
    intra_op_threads: int = 0  # 0: onnxruntime's default (one per physical core)
    inter_op_threads: int = 1
    allow_spinning: bool = True  # intra-op threads spin after each run (onnxruntime's default)
    openvino_precision: str = "f32"  # INFERENCE_PRECISION_HINT of the OpenVINO CPU device
    profile_prefix: str | None = None  # write onnxruntime's Chrome-trace profile under this prefix


def share_thread_pool(threads: int) -> None:
    """Run every later onnxruntime session of this process on one shared intra-op pool of
    `threads` (0: one per physical core). Each session otherwise has its own pool, and the three
    graphs' pools spin on the cores while the next graph runs: 1.3–2× slower frames on 2 cores
    (docs/RESULTS.md). Once made, the pool cannot change size; sessions cannot opt out."""
    import onnxruntime.capi._pybind_state as C

    with _lock:
        if _shared_pool:
            if _shared_pool[0] != threads:
                have, want = _shared_pool[0] or "default", threads or "default"
                raise ProviderError(f"this process already shares an onnxruntime pool of {have} threads; "
                                    f"it cannot change to {want}")
            return
        C.set_global_thread_pool_sizes(threads, 1)
        _shared_pool.append(threads)


def shared_thread_pool() -> int | None:
    """The shared pool's size setting (0: onnxruntime's default), None without one."""
    return _shared_pool[0] if _shared_pool else None


def canonical(name: str) -> str:
    """onnxruntime's name of a provider given by its short or full name."""
    full = ALIASES.get(name.lower(), name)
    if full in (CPU, OPENVINO) or full in ort.get_available_providers():
        return full
    raise ProviderError(f"unknown execution provider {name!r}; choose cpu, openvino or one of "
                        f"{ort.get_available_providers()}")


def session_options(providers: tuple[str, ...], settings: SessionSettings) -> tuple[ort.SessionOptions, list | None]:
    """(SessionOptions, the `providers` argument of InferenceSession) for `providers` in order of
    preference; the CPU provider always comes last, for what the others cannot run."""
    so = ort.SessionOptions()
    so.log_severity_level = 3
    shared = shared_thread_pool()
    if shared is None:
        so.intra_op_num_threads = settings.intra_op_threads
        so.inter_op_num_threads = settings.inter_op_threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if settings.allow_spinning else "0")
    elif settings.intra_op_threads not in (0, shared):
        raise ProviderError(f"this process shares an onnxruntime pool of {shared or 'default'} threads; "
                            f"a session cannot have {settings.intra_op_threads}")
    else:
        so.use_per_session_threads = False
    if settings.profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = settings.profile_prefix
    names = list(dict.fromkeys([canonical(p) for p in providers] + [CPU]))
    if OPENVINO not in names:
        missing = [p for p in names if p not in ort.get_available_providers()]
        if missing:
            raise ProviderError(f"execution provider(s) {missing} not available; this onnxruntime has "
                                f"{ort.get_available_providers()}")
        return so, names
    if names[0] != OPENVINO or len(names) > 2:
        raise ProviderError("the OpenVINO provider is a plugin: use it alone (the CPU provider runs what it cannot)")
    if settings.openvino_precision not in OPENVINO_PRECISIONS:
        raise ProviderError(f"OpenVINO precision must be one of {OPENVINO_PRECISIONS}, "
                            f"got {settings.openvino_precision!r}")
    cpu_config = {"INFERENCE_PRECISION_HINT": settings.openvino_precision}
    if settings.intra_op_threads:
        cpu_config["INFERENCE_NUM_THREADS"] = str(settings.intra_op_threads)
    so.add_provider_for_devices(_openvino_devices(), {"load_config": json.dumps({"CPU": cpu_config})})
    return so, None


def _openvino_devices() -> list:
    """The OpenVINO plugin's CPU device, registering the plugin library once per process."""
    with _lock:
        if OPENVINO not in _registered:
            try:
                import onnxruntime_ep_openvino as plugin
            except ImportError:
                raise ProviderError("the OpenVINO provider needs its plugin: pip install \"mcop-edge[openvino]\"") \
                    from None
            if not hasattr(ort, "register_execution_provider_library"):
                raise ProviderError(f"onnxruntime {ort.__version__} cannot load provider plugins (1.23 or newer can)")
            try:
                ort.register_execution_provider_library("mcop_openvino", plugin.get_library_path())
            except Exception as e:  # onnxruntime raises its own types for a library that does not load
                raise ProviderError(f"the OpenVINO plugin does not load: {str(e).strip().splitlines()[0]}") from None
            _registered[OPENVINO] = plugin.get_ep_name()
    devices = [d for d in ort.get_ep_devices()
               if d.ep_name == _registered[OPENVINO] and d.ep_metadata.get("ov_device") == "CPU"]
    if not devices:
        raise ProviderError("the OpenVINO plugin loaded but offers no CPU device")
    return devices[:1]


def openvino_unavailable() -> str | None:
    """Why the OpenVINO provider cannot run on this machine (no plugin, or a plugin that offers no
    CPU device, as on an AMD EPYC on 2026-12-19), or None when it can."""
    try:
        _openvino_devices()
    except ProviderError as e:
        return str(e)
    return None


def physical_cores() -> int:
    """Physical cores this process may run on (onnxruntime's default thread count)."""
    try:
        cpus = os.sched_getaffinity(0)
    except AttributeError:
        return os.cpu_count() or 1
    cores = set()
    for cpu in cpus:
        try:
            with open(f"/sys/devices/system/cpu/cpu{cpu}/topology/core_id") as f, \
                    open(f"/sys/devices/system/cpu/cpu{cpu}/topology/physical_package_id") as g:
                cores.add((g.read().strip(), f.read().strip()))
        except OSError:
            cores.add(("?", str(cpu)))
    return max(1, len(cores))
