"""`mcop-edge synth`: generate the benchmark into a folder, scene by scene, in worker processes.

Output is written into a hidden sibling folder and renamed into place at the end, so an interrupted
or failed run leaves nothing partial behind. The same seed gives byte-identical files whatever the
number of workers (every scene draws from its own seed sequence; no timestamps are written).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime.classes import CLASS_COLORS_RGB, CLASS_NAMES, FREE, NUM_CLASSES

from . import GENERATOR_NAME, GENERATOR_VERSION
from .labels import DepthView, observed, semantics
from .presets import RIGS, SynthPreset, get_preset
from .render import draw_lighting, render
from .swarm import calibrate, rig_cameras, swarm_poses
from .town import Town, TownBuilder

INDEX_FILE = "index.json"
MAX_ATTEMPTS = 8  # redraws of a scene whose labels miss a class
MIN_IMAGE_SIDE, MAX_IMAGE_SIDE = 32, 4096  # pixels of --image-size


class SynthError(ValueError):
    """A bad argument or output location for the generator; the message says what to change."""


@dataclass(frozen=True)
class SynthConfig:
    """One generator run: what to make and where."""

    out: str  # output folder (must not exist, or be empty, or hold an earlier benchmark with overwrite)
    preset: str = "tiny"
    scenes: int | None = None  # default: the preset's
    frames: int | None = None  # default: the preset's
    uavs: int | None = None  # default: 4 (oblique) or 5 (five)
    rig: str = "oblique"
    seed: int = 0
    workers: int = 1
    image_format: str | None = None  # jpg or png; default: the preset's
    overwrite: bool = False
    image_size: tuple[int, int] | None = None  # (width, height) of every camera; default: the preset's for the rig

    def resolved(self) -> "SynthConfig":
        """Validate every field and fill defaults from the preset; raises SynthError."""
        try:
            p = get_preset(self.preset)
        except ValueError as e:
            raise SynthError(str(e)) from None
        if self.rig not in RIGS:
            raise SynthError(f"unknown rig {self.rig!r}; choose one of {list(RIGS)}")
        vals = {"scenes": p.scenes if self.scenes is None else self.scenes,
                "frames": p.frames if self.frames is None else self.frames,
                "uavs": p.default_uavs(self.rig) if self.uavs is None else self.uavs}
        for name, v in vals.items():
            if not isinstance(v, int) or v < 1:
                raise SynthError(f"--{name} must be a positive integer, got {v!r}")
        if vals["uavs"] > 16:
            raise SynthError(f"--uavs must be at most 16, got {vals['uavs']}")
        if vals["frames"] > 10000 or vals["scenes"] > 100000:
            raise SynthError(f"--frames (≤ 10000) or --scenes (≤ 100000) too large: {vals}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise SynthError(f"--workers must be a positive integer, got {self.workers!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise SynthError(f"--seed must be a non-negative integer, got {self.seed!r}")
        fmt = self.image_format or p.image_format
        if fmt not in ("jpg", "png"):
            raise SynthError(f"--image-format must be 'jpg' or 'png', got {fmt!r}")
        size = p.image_size[self.rig] if self.image_size is None else self.image_size
        if not (isinstance(size, (tuple, list)) and len(size) == 2
                and all(isinstance(v, int) and MIN_IMAGE_SIDE <= v <= MAX_IMAGE_SIDE for v in size)):
            raise SynthError(f"--image-size must be two whole numbers W,H of {MIN_IMAGE_SIDE} to {MAX_IMAGE_SIDE} "
                             f"pixels, got {size!r}")
        return SynthConfig(self.out, self.preset, vals["scenes"], vals["frames"], vals["uavs"], self.rig, self.seed,
                           self.workers, fmt, self.overwrite, tuple(size))

    def spec(self) -> SynthPreset:
        """The preset this run renders with: the named one, with --image-size for the run's rig."""
        p = get_preset(self.preset)
        return p if self.image_size is None else replace(p, image_size={**p.image_size, self.rig: self.image_size})


def split_of(scene: int) -> str:
    """Scene-level split: every tenth scene (index 8 mod 10) is val, the next test, the rest train."""
    return {8: "val", 9: "test"}.get(scene % 10, "train")


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed with fixed zip timestamps, so identical arrays give identical bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def _matrix(a: np.ndarray) -> list:
    return [[float(x) for x in row] for row in np.asarray(a)]


def generate_scene(cfg: SynthConfig, scene: int, root: Path) -> dict:
    """Generate scene `scene` into root/scenes/scene_NNNN and return its index entry."""
    preset = cfg.spec()
    for attempt in range(MAX_ATTEMPTS):
        entry = _try_scene(cfg, preset, scene, attempt, root)
        if entry is not None:
            return entry
    raise RuntimeError(f"scene {scene}: no draw in {MAX_ATTEMPTS} attempts had every class in its labels")


def _scene_rngs(seed: int, scene: int, attempt: int) -> list[np.random.Generator]:
    """Independent streams for the town, the swarm, the lighting and the cameras of one scene draw."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence([seed, scene, attempt]).spawn(4)]


def scene_town(scene_seed: list[int], preset: str) -> Town:
    """Rebuild the town of a generated scene from the `seed` recorded in its scene.json."""
    p = get_preset(preset)
    return TownBuilder(_scene_rngs(*scene_seed)[0], p.world_res, p.world_extent).build()


def _try_scene(cfg, preset, scene: int, attempt: int, root: Path) -> dict | None:
    """One draw of a scene, written frame by frame; None (and nothing left) if a class is missing."""
    town_rng, swarm_rng, light_rng, cam_rng = _scene_rngs(cfg.seed, scene, attempt)
    name = f"scene_{scene:04d}"
    sdir = root / "scenes" / name
    town = TownBuilder(town_rng, preset.world_res, preset.world_extent).build()
    cams = [rig_cameras(cfg.rig, preset, swarm_rng) for _ in range(cfg.uavs)]
    poses = swarm_poses(swarm_rng, town.focus, cfg.uavs, cfg.frames, cfg.rig, preset)
    light = draw_lighting(light_rng)
    class_voxels = np.zeros(NUM_CLASSES, np.int64)
    buf = np.empty_like(town.static.mat)
    for f in range(cfg.frames):
        t = f * preset.frame_dt
        stamp = 1_000_000 * (scene + 1) + int(round(t * 1e6))  # µs; distinct per scene
        vol = town.volume_at(t, buf)
        shots = [[(cam, calibrate(poses[k][f], cam)) for cam in cams[k]] for k in range(cfg.uavs)]
        images, views = [], []
        for per_uav in shots:
            rendered = [render(vol, calib, cam, light, cam_rng, preset.supersample, preset.blur_sigma)
                        for cam, calib in per_uav]
            images.append([img for img, _ in rendered])
            views.append([DepthView(calib.world_from_cam, calib.K, depth)
                          for (_, calib), (_, depth) in zip(per_uav, rendered)])
        for k in range(cfg.uavs):
            pose = poses[k][f]
            w_e = pose.world_from_ego()
            sem = semantics(vol, preset.grid, w_e)
            class_voxels += np.bincount(sem.ravel(), minlength=NUM_CLASSES)
            mask_camera = observed(preset.grid, w_e, views[k])
            peers = [v for j, per_uav in enumerate(views) if j != k for v in per_uav]
            labels = {"semantics": sem, "mask_camera": mask_camera,
                      "mask_swarm": observed(preset.grid, w_e, peers, already=mask_camera)}
            _write_uav_frame(sdir / f"frame_{f:03d}" / f"uav_{k}", cfg, preset, name, f, k, stamp, pose, w_e,
                             shots[k], images[k], labels)
    if np.any(class_voxels[:FREE] == 0):
        shutil.rmtree(sdir, ignore_errors=True)
        return None
    summary = {"name": name, "split": split_of(scene), "seed": [cfg.seed, scene, attempt],
               "frames": cfg.frames, "uavs": cfg.uavs, "focus": list(town.focus),
               "sun_dir": [float(x) for x in light.sun_dir], "objects": town.counts,
               "label_voxels": {CLASS_NAMES[c]: int(class_voxels[c]) for c in range(NUM_CLASSES)}}
    _write_json(sdir / "scene.json", summary)
    return {k: summary[k] for k in ("name", "split", "frames", "uavs")}


def _write_uav_frame(udir: Path, cfg, preset, scene: str, frame: int, uav: int, stamp: int, pose, w_e, shots,
                     images, labels) -> None:
    udir.mkdir(parents=True, exist_ok=True)
    cam_meta = []
    for (cam, calib), image in zip(shots, images):
        fname = f"{cam.name}.{cfg.image_format}"
        params = [cv2.IMWRITE_JPEG_QUALITY, preset.jpeg_quality] if cfg.image_format == "jpg" else []
        ok, data = cv2.imencode(f".{cfg.image_format}", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise RuntimeError(f"could not encode {udir / fname}")
        (udir / fname).write_bytes(data.tobytes())
        cam_meta.append({"name": cam.name, "image": fname, "width": cam.width, "height": cam.height,
                         "mount_yaw": cam.mount_yaw, "mount_pitch_down": cam.pitch_down,
                         "intrinsics": _matrix(calib.K), "cam_from_ego": _matrix(calib.cam_from_ego),
                         "ego_to_pixel": _matrix(calib.ego_to_pixel)})
    save_npz(udir / "labels.npz", **labels)
    _write_json(udir / "meta.json", {
        "scene": scene, "frame": frame, "uav": uav, "timestamp_us": stamp,
        "pose": {"position": list(pose.position), "yaw": pose.yaw, "pitch": pose.pitch, "roll": pose.roll},
        "altitude": pose.altitude, "world_from_ego": _matrix(w_e), "cameras": cam_meta})


def _check_output(cfg: SynthConfig) -> Path:
    out = Path(cfg.out).expanduser().resolve()
    if out.exists():
        if not out.is_dir():
            raise SynthError(f"output {out} exists and is not a folder")
        if any(out.iterdir()):
            if not (cfg.overwrite and (out / INDEX_FILE).is_file()):
                hint = "pass --overwrite to replace it" if (out / INDEX_FILE).is_file() else \
                    "choose a new or empty folder (it does not hold a benchmark, so it is never replaced)"
                raise SynthError(f"output {out} is not empty; {hint}")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise SynthError(f"cannot write to {out}: {parent} is not a writable folder")
    return out


def _make_parents(out: Path) -> list[Path]:
    """Create the missing parents of `out`; returns them (deepest first) so a failure can remove them."""
    missing = [p for p in out.parents if not p.exists()]
    for p in reversed(missing):
        try:
            p.mkdir()
        except OSError as e:
            _remove_empty(missing)
            raise SynthError(f"cannot write to {out}: {e.strerror or e} ({p})") from None
    return missing


def _remove_empty(dirs: list[Path]) -> None:
    for p in dirs:  # deepest first
        try:
            p.rmdir()
        except OSError:
            pass


def _warm_up() -> None:
    """Compile (or load from numba's cache) the kernels once, before any worker starts."""
    from mcop_edge.runtime.grid import EgoGrid

    from .labels import DepthView
    from .raycast import cast
    from .town import Volume

    mat = np.zeros((2, 2, 2), np.uint8)
    mat[0, 0, 0] = 1
    cast(mat, np.zeros(3), 1.0, np.array([[0.5, 0.5, 3.0]]), np.array([[0.0, 0.0, -1.0]]))
    grid = EgoGrid((1, 1, 1), (1.0, 1.0, 1.0))
    semantics(Volume(1.0, 1.0, mat), grid, np.eye(4))
    observed(grid, np.eye(4), [DepthView(np.eye(4), np.eye(3), np.zeros((1, 1)))])


def generate(cfg: SynthConfig, progress: bool = True) -> dict:
    """Run the generator; returns the index written to OUT/index.json plus timing figures."""
    cfg = cfg.resolved()
    out = _check_output(cfg)
    preset = cfg.spec()
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    start = time.perf_counter()
    _warm_up()
    created = _make_parents(out)
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        try:
            tmp.mkdir()
        except OSError as e:
            raise SynthError(f"cannot write to {out}: {e.strerror or e}") from None
        entries = _run_scenes(cfg, tmp, progress)
        index = {
            "generator": GENERATOR_NAME, "version": GENERATOR_VERSION, "preset": preset.name, "rig": cfg.rig,
            "seed": cfg.seed, "uavs": cfg.uavs, "frames_per_scene": cfg.frames, "frame_dt": preset.frame_dt,
            "image_format": cfg.image_format,
            "cameras": [c.name for c in rig_cameras(cfg.rig, preset, np.random.default_rng(0))],
            "image_size": list(preset.image_size[cfg.rig]),
            "grid": {"shape": list(preset.grid.shape), "voxel_size": list(preset.grid.voxel_size),
                     "lower": [float(x) for x in preset.grid.lower]},
            "classes": list(CLASS_NAMES), "colors": [list(c) for c in CLASS_COLORS_RGB],
            "splits": {s: sum(e["split"] == s for e in entries) for s in ("train", "val", "test")},
            "scenes": entries,
        }
        _write_json(tmp / INDEX_FILE, index)
        if out.exists():
            shutil.rmtree(out) if any(out.iterdir()) else out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise
    seconds = time.perf_counter() - start
    uav_frames = cfg.scenes * cfg.frames * cfg.uavs
    return {"out": str(out), "index": index, "seconds": seconds, "uav_frames": uav_frames,
            "uav_frames_per_s": uav_frames / seconds, "config": asdict(cfg)}


@contextmanager
def _single_threaded_children():
    """Workers inherit one BLAS/OpenMP thread each: with several per worker, idle BLAS threads spin
    on the cores the other workers need (measured: 2 workers ran no faster than 1)."""
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {n: os.environ.get(n) for n in names}
    os.environ.update({n: "1" for n in names})
    try:
        yield
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def _run_scenes(cfg: SynthConfig, root: Path, progress: bool) -> list[dict]:
    from tqdm import tqdm

    total = cfg.scenes * cfg.frames * cfg.uavs
    bar = tqdm(total=total, unit="uav-frame", desc=f"synth {cfg.preset}", disable=not progress, smoothing=0.1)
    entries: list[dict | None] = [None] * cfg.scenes
    try:
        if cfg.workers == 1:
            for s in range(cfg.scenes):
                entries[s] = generate_scene(cfg, s, root)
                bar.update(cfg.frames * cfg.uavs)
        else:
            with _single_threaded_children(), \
                    ProcessPoolExecutor(max_workers=cfg.workers, mp_context=get_context("spawn")) as pool:
                futures = {pool.submit(generate_scene, cfg, s, root): s for s in range(cfg.scenes)}
                try:
                    for fut in as_completed(futures):
                        entries[futures[fut]] = fut.result()
                        bar.update(cfg.frames * cfg.uavs)
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    return entries  # type: ignore[return-value]
