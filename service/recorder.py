"""`mcop-edge serve --record DIR`: every frame of a flight as a dataset (docs/DEPLOY.md, "Flight
recording"). DIR is a nuScenes-format swarm of one UAV (docs/DATASET.md): `mcop-edge view`,
`annotate` and the readers open it as they open Air-Co-Pred; `mcop-edge replay` plays it back.

    DIR/mcop-dataset.json            layout (this UAV, its cameras), splits, the recording's identity
    DIR/v1.0-trainval/*.json         scene, sample, sample_data, calibrated_sensor, ego_pose, sensor
    DIR/samples/UAV<N>_<CAMERA>/     the images as uploaded
    DIR/journal/<scene>/<i>.json     one frame: its time and arrival, pose (and its MAVLink time), calibration, the call
    DIR/journal/<scene>/<i>.blobs.json, DIR/blobs/<scene>/   the peers' blobs received for it

**Nothing is lost.** A frame's files are written to temporary names, flushed, and renamed; its
journal entry is renamed last and is the commit point. The tables are derived: they are rebuilt
from the journal's entries (kept in memory, so a build does not read the flight back) every
`FLUSH_EVERY` frames or every tenth of the flight so far, whichever is more (so the cost per frame
stays flat over a long flight), when the daemon stops, and when a recorder opens the folder. That
last step also removes what a SIGKILL or power loss left half-written, so after any stop the
folder is a readable dataset of every committed frame.

Frames are written by a thread of their own, so a slow card never holds up a frame; up to
`QUEUE_FRAMES` wait, and one more is counted as not recorded.

**Space is bounded.** Past `max_bytes`, whole scenes go, oldest first, deleted by the writer thread
(never the scene being recorded; if it alone is over, recording pauses and says so).

A scene is one run of the daemon (`uav<N>-<UTC time of start>`).
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcop_edge.runtime.pose import rotation_to_quaternion

RECORDING_FORMAT = "mcop-edge-recording/1"
VERSION = "v1.0-trainval"
FLUSH_EVERY = 10  # frames between table rebuilds while recording (at least; a tenth of the flight when more)
QUEUE_FRAMES = 8  # frames waiting for the disk; one more is not recorded (and counted)
TMP = ".tmp-"


@dataclass(frozen=True)
class RecordedCamera:
    name: str
    data: bytes  # the upload as it came
    K: np.ndarray  # [3, 3] at the camera's configured size
    size: tuple[int, int]  # (W, H) configured
    body_from_camera: np.ndarray  # [4, 4], OpenCV optical camera frame in the body (FLU)


def write_atomic(path: Path, data: bytes) -> None:
    """`data` at `path` or nothing: a temporary file, flushed to disk, then renamed."""
    tmp = path.with_name(TMP + path.name)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def channel_of(uav_id: int, camera: str) -> str:
    return f"UAV{uav_id}_{camera.upper()}"


class Recorder:
    def __init__(self, folder: str | Path, uav_id: int, camera_names: tuple[str, ...], image_size: tuple[int, int],
                 fingerprint: str, max_bytes: float | None = None, log=print) -> None:
        self.root, self.uav, self.cameras = Path(folder), uav_id, camera_names
        self.image_size, self.fingerprint, self.max_bytes, self.log = image_size, fingerprint, max_bytes, log
        self._lock = threading.Lock()  # count, bytes, paused, freeing: the request thread and the writer
        self._tables_lock = threading.Lock()  # one table build at a time (the writer, or close)
        self.root.mkdir(parents=True, exist_ok=True)
        self._check_owner()
        for sub in ("journal", "blobs", "samples", VERSION):
            (self.root / sub).mkdir(exist_ok=True)
        self.repaired = repair(self.root)
        self._entries = {s: journal_entries(self.root, s) for s in scenes_of(self.root)}  # committed, per scene
        self.scene = f"uav{uav_id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
        while (self.root / "journal" / self.scene).exists():  # two starts within a second
            self.scene += "b"
        (self.root / "journal" / self.scene).mkdir()
        self._entries[self.scene] = []
        (self.root / "blobs" / self.scene).mkdir()
        for c in camera_names:
            (self.root / "samples" / channel_of(uav_id, c)).mkdir(exist_ok=True)
        self.count = 0
        self.paused = False
        self.freeing = False  # older scenes are queued for deletion
        self.built_at = 0  # committed frames of this scene in the last table build
        self.dropped = 0  # frames not recorded because the writer fell behind
        self.bytes = folder_bytes(self.root)
        self.rebuild()
        self._jobs: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._writer.start()

    def _check_owner(self) -> None:
        """A folder of another UAV's or model's recording is refused: a swarm's recordings stay apart."""
        d = self.root / "mcop-dataset.json"
        if not d.is_file():
            if any(self.root.iterdir()):
                raise ValueError(f"--record {self.root}: the folder is not empty and holds no recording")
            return
        rec = json.loads(d.read_text()).get("recording", {})
        if rec.get("uav_id") != self.uav or rec.get("format") != RECORDING_FORMAT:
            raise ValueError(f"--record {self.root} holds the recording of UAV {rec.get('uav_id')} "
                             f"({rec.get('format')}); give this UAV its own folder")

    # ---- from the daemon (queued: the disk never holds up a frame) -------------------------------
    def frame(self, time_us: int, call: dict, cameras: list[RecordedCamera], world_from_body: np.ndarray,
              pose_json: str | None, mavlink: dict | None) -> int | None:
        """Queue one frame for writing; its index, or None (paused for space, or the writer behind)."""
        with self._lock:
            if not self._room():
                return None
            i = self.count
            self.count += 1
        try:
            self._jobs.put_nowait((self._write_frame, (i, time_us, call, cameras, world_from_body, pose_json,
                                                       mavlink, int(time.time() * 1e6))))
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                self.log(f"recording {self.root}: the disk is behind, {self.dropped} frame(s) not recorded")
            return None
        return i

    def blobs(self, index: int | None, received: list[dict]) -> None:
        """Queue the peers' blobs received for frame `index`: each {peer, sender, blob}."""
        if index is not None and received:
            self._jobs.put((self._write_blobs, (index, received)))

    def close(self) -> None:
        """Write what is queued, then the tables (the daemon's shutdown, SIGTERM included)."""
        self._jobs.put(None)
        self._writer.join(timeout=30)
        self.rebuild()

    def _write_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, args = job
            try:
                fn(*args)
            except OSError as e:  # a full or failing disk must not take the daemon down
                self.log(f"recording {self.root}: write failed: {e}")

    # ---- on disk ------------------------------------------------------------------------------------
    def _write_frame(self, i: int, time_us: int, call: dict, cameras: list[RecordedCamera],
                     world_from_body: np.ndarray, pose_json: str | None, mavlink: dict | None,
                     received_us: int) -> None:
        """One frame's images, then its journal entry (the commit point)."""
        stem = f"{self.scene}_{i:06d}"
        files = []
        for c in cameras:
            ext = ".png" if c.data[:8] == b"\x89PNG\r\n\x1a\n" else ".jpg"
            rel = Path("samples") / channel_of(self.uav, c.name) / (stem + ext)
            write_atomic(self.root / rel, c.data)
            files.append({"name": c.name, "file": str(rel), "K": c.K.tolist(), "size": list(c.size),
                          "body_from_camera": c.body_from_camera.tolist()})
        entry = {"format": RECORDING_FORMAT, "uav_id": self.uav, "scene": self.scene, "index": i, "time_us": time_us,
                 "received_us": received_us, "call": call, "world_from_body": world_from_body.tolist(),
                 "pose_json": pose_json, "mavlink": mavlink, "cameras": files}
        write_atomic(self.root / "journal" / self.scene / f"{i:06d}.json", json.dumps(entry).encode())
        with self._lock:
            self._entries[self.scene].append(entry)
        self._grew(sum(len(c.data) for c in cameras) + 2048)
        done = len(self._entries[self.scene])
        if done - self.built_at >= max(FLUSH_EVERY, done // 10):
            self.rebuild()

    def _write_blobs(self, index: int, received: list[dict]) -> None:
        out = []
        for k, r in enumerate(received):
            rel = Path("blobs") / self.scene / f"{index:06d}_{k}.mbev"
            write_atomic(self.root / rel, r["blob"])
            out.append({"peer": r["peer"], "sender": r.get("sender"), "bytes": len(r["blob"]), "file": str(rel)})
        write_atomic(self.root / "journal" / self.scene / f"{index:06d}.blobs.json", json.dumps(out).encode())
        self._grew(sum(x["bytes"] for x in out) + 512)

    # ---- space ------------------------------------------------------------------------------------
    def _grew(self, n: int) -> None:
        with self._lock:
            self.bytes += n

    def _room(self) -> bool:
        """Whether a frame may be recorded (called with the lock, on the request thread: it only decides).
        Over max_bytes with older scenes on disk, the writer is asked to delete them, ahead of this frame."""
        if self.max_bytes is None or self.bytes < self.max_bytes or self.freeing:
            if self.paused:
                self.log(f"recording {self.root}: resumed")
            self.paused = False
            return True
        if any(s != self.scene for s in self._entries):
            self.freeing = True
            self._jobs.put((self._free_space, ()))  # FIFO: deleted before this frame is written
            return True
        if not self.paused:
            self.log(f"recording {self.root}: paused, this flight alone holds {self.bytes / 1e9:.2f} GB "
                     f"(limit {self.max_bytes / 1e9:.2f} GB)")
        self.paused = True
        return False

    def _free_space(self) -> None:
        """On the writer thread: delete the oldest other scenes until the folder is under max_bytes."""
        try:
            for scene in sorted(s for s in self._entries if s != self.scene):
                with self._lock:
                    if self.bytes < self.max_bytes:
                        break
                freed = delete_scene(self.root, scene)
                with self._lock:
                    del self._entries[scene]
                    self.bytes -= freed
                self.log(f"recording {self.root}: deleted scene {scene} for space")
        finally:
            with self._lock:
                self.freeing = False

    # ---- the tables ---------------------------------------------------------------------------------
    def rebuild(self) -> None:
        """Write the descriptor and the six tables from the committed entries (atomically, each)."""
        with self._tables_lock:
            self.built_at = len(self._entries[self.scene])
            with self._lock:
                entries = {s: list(e) for s, e in self._entries.items()}
            build_tables(self.root, self.uav, self.cameras, self.image_size, self.fingerprint, entries)


def scenes_of(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "journal").iterdir() if p.is_dir()) if (root / "journal").is_dir() else []


def folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def delete_scene(root: Path, scene: str) -> int:
    """Remove a scene's journal, blobs and images; the bytes freed."""
    freed = 0
    for entry in journal_entries(root, scene):
        for c in entry["cameras"]:
            p = root / c["file"]
            if p.is_file():
                freed += p.stat().st_size
                p.unlink()
    for sub in ("journal", "blobs"):
        d = root / sub / scene
        if d.is_dir():
            freed += sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
            shutil.rmtree(d)
    return freed


def journal_entries(root: Path, scene: str) -> list[dict]:
    """The committed frames of a scene, in order: entries that parse and whose images exist."""
    out = []
    for p in sorted((root / "journal" / scene).glob("[0-9]*[0-9].json")):
        try:
            entry = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if all((root / c["file"]).is_file() for c in entry.get("cameras", [])):
            out.append(entry)
    return out


def repair(root: Path) -> dict:
    """After a crash or power loss: remove temporary files, journal entries that do not parse, and
    images or blobs that no entry refers to. What it removed, by kind."""
    removed = {"temporary": 0, "entries": 0, "orphans": 0}
    for p in list(root.rglob(TMP + "*")):
        p.unlink()
        removed["temporary"] += 1
    referenced = set()
    for scene in scenes_of(root):
        for p in sorted((root / "journal" / scene).glob("*.json")):
            try:
                entry = json.loads(p.read_text())
            except (OSError, ValueError):
                p.unlink()
                removed["entries"] += 1
                continue
            items = entry if isinstance(entry, list) else entry.get("cameras", [])
            referenced |= {str(root / x["file"]) for x in items}
    for sub in ("samples", "blobs"):
        for p in (root / sub).rglob("*") if (root / sub).is_dir() else []:
            if p.is_file() and str(p) not in referenced:
                p.unlink()
                removed["orphans"] += 1
    return removed


def build_tables(root: Path, uav: int, cameras: tuple[str, ...], image_size: tuple[int, int],
                 fingerprint: str, entries: dict[str, list[dict]] | None = None) -> None:
    """The nuScenes tables and the descriptor of every committed frame: `entries` per scene, in order
    (None: read from the journal)."""
    tables = {name: [] for name in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")}
    for c in cameras:
        tables["sensor"].append({"token": f"sensor-{channel_of(uav, c)}", "channel": channel_of(uav, c),
                                 "modality": "camera"})
    scene_names = []
    by_scene = entries if entries is not None else {s: journal_entries(root, s) for s in scenes_of(root)}
    for scene in sorted(by_scene):
        entries = by_scene[scene]
        if not entries:
            continue
        scene_names.append(scene)
        tokens = [f"{scene}-{e['index']:06d}" for e in entries]
        tables["scene"].append({"token": scene, "name": scene, "description": f"mcop-edge flight of UAV {uav}",
                                "first_sample_token": tokens[0], "last_sample_token": tokens[-1],
                                "nbr_samples": len(tokens)})
        for j, (e, tok) in enumerate(zip(entries, tokens)):
            tables["sample"].append({"token": tok, "scene_token": scene, "timestamp": e["time_us"],
                                     "prev": tokens[j - 1] if j else "",
                                     "next": tokens[j + 1] if j + 1 < len(tokens) else ""})
            W = np.array(e["world_from_body"])
            tables["ego_pose"].append({"token": tok, "timestamp": e["time_us"], "translation": W[:3, 3].tolist(),
                                       "rotation": rotation_to_quaternion(W[:3, :3]).tolist()})
            for c in e["cameras"]:
                ch = channel_of(uav, c["name"])
                B = np.array(c["body_from_camera"])
                cs = f"{tok}-{ch}"
                tables["calibrated_sensor"].append({"token": cs, "sensor_token": f"sensor-{ch}",
                                                    "translation": B[:3, 3].tolist(),
                                                    "rotation": rotation_to_quaternion(B[:3, :3]).tolist(),
                                                    "camera_intrinsic": c["K"]})
                tables["sample_data"].append({"token": cs, "sample_token": tok, "ego_pose_token": tok,
                                              "calibrated_sensor_token": cs, "filename": c["file"],
                                              "fileformat": Path(c["file"]).suffix[1:], "width": c["size"][0],
                                              "height": c["size"][1], "timestamp": e["time_us"],
                                              "is_key_frame": True, "prev": "", "next": ""})
    for name, rows in tables.items():
        write_atomic(root / VERSION / f"{name}.json", json.dumps(rows).encode())
    descriptor = {"source": "nuscenes", "versions": [VERSION],
                  "layout": {"name": f"mcop-edge-uav{uav}", "image_size": list(image_size),
                             "uavs": {f"uav{uav}": {c: channel_of(uav, c) for c in cameras}}},
                  "splits": {"train": scene_names},
                  "recording": {"format": RECORDING_FORMAT, "uav_id": uav, "model_fingerprint": fingerprint}}
    write_atomic(root / "mcop-dataset.json", json.dumps(descriptor, indent=1).encode())
    _fsync_dir(root)
