"""Writers of the real formats for tests, from the formats' published layouts (not from our readers):
PLY clouds and meshes, nuScenes tables with Occ3D labels, COLMAP models."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mcop_edge.models.data.synth.generate import scene_town
from mcop_edge.models.data.synth.presets import get_preset
from mcop_edge.models.data.synth.surface import surface_cloud as synth_surface_cloud  # noqa: F401 (re-exported)


def vehicle_boxes(v, t: float, half: float, ground: float) -> list[tuple[list[float], list[float]]]:
    """(centre, [width, length, height]) of a generated vehicle's body and cabin at time t, the boxes
    `synth/town.paint_vehicle` paints (its cabin: 0.55 of the length, 0.9 of the width, set back)."""
    cx, cy = v.centre_at(t, half)
    out = [([cx, cy, ground + v.body_height / 2], [v.width, v.length, v.body_height])]
    if v.height > v.body_height:
        off = -0.1 * v.length * v.direction
        ox, oy = (off, 0.0) if v.axis == 0 else (0.0, off)
        h = v.height - v.body_height
        out.append(([cx + ox, cy + oy, ground + v.body_height + h / 2], [0.9 * v.width, 0.55 * v.length, h]))
    return out


def write_ply(path: Path, xyz: np.ndarray, labels: np.ndarray, fmt: str = "binary_little_endian",
              faces: np.ndarray | None = None, face_labels: np.ndarray | None = None) -> Path:
    """A PLY with float x, y, z and uchar label per vertex, and optionally triangles with a uchar label."""
    n = len(xyz)
    head = ["ply", f"format {fmt} 1.0", "comment written by the mcop-edge tests", f"element vertex {n}",
            "property float x", "property float y", "property float z", "property uchar label"]
    if faces is not None:
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "property uchar label"]
    head.append("end_header")
    order = "<" if fmt != "binary_big_endian" else ">"
    with path.open("wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        if fmt == "ascii":
            for p, lab in zip(xyz, labels):
                fh.write(f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {int(lab)}\n".encode())
            if faces is not None:
                for f, lab in zip(faces, face_labels):
                    fh.write(f"3 {f[0]} {f[1]} {f[2]} {int(lab)}\n".encode())
            return path
        v = np.empty(n, [("x", order + "f4"), ("y", order + "f4"), ("z", order + "f4"), ("label", "u1")])
        v["x"], v["y"], v["z"], v["label"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], labels
        fh.write(v.tobytes())
        if faces is not None:
            f = np.empty(len(faces), [("n", "u1"), ("v", order + "i4", (3,)), ("label", "u1")])
            f["n"], f["v"], f["label"] = 3, faces, face_labels
            fh.write(f.tobytes())
    return path


# --- nuScenes format ---------------------------------------------------------------------------

def quaternion(R: np.ndarray) -> list[float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method), written independently of the readers."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return [float(v) for v in q]


def _meta(bench: Path, scene: str, frame: int, uav: int) -> dict:
    return json.loads((bench / "scenes" / scene / f"frame_{frame:03d}" / f"uav_{uav}" / "meta.json").read_text())


def body_pose(meta: dict) -> np.ndarray:
    """world_from_body [4, 4] of a synthetic UAV: FLU body, yaw·pitch·roll, at its position."""
    p = meta["pose"]
    y, pi, r = p["yaw"], p["pitch"], p["roll"]
    cz, sz, cy, sy, cx, sx = np.cos(y), np.sin(y), np.cos(pi), np.sin(pi), np.cos(r), np.sin(r)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rz @ Ry @ Rx, p["position"]
    return T


def world_from_cam(meta: dict, cam: int = 0) -> np.ndarray:
    return np.array(meta["world_from_ego"]) @ np.linalg.inv(np.array(meta["cameras"][cam]["cam_from_ego"]))


# our class id → an Occ3D-nuScenes-like source id (others → 0 "others", ground → 11 "sidewalk", building
# → 15 "manmade", vegetation → 16, vehicle → 4 "car", road → 11? no: 12 "driveable", free → 17)
SOURCE_IDS = {0: 0, 1: 11, 2: 15, 3: 16, 4: 4, 5: 12, 6: 17}
LABEL_MAP = {"0": "others", "11": "ground", "15": "building", "16": "vegetation", "4": "vehicle", "12": "road",
             "17": "free"}


def write_nuscenes(bench: Path, scene: str, out: Path, uavs: tuple[int, ...], channel: str = "UAV_{n}",
                   uav_name: str = "UAV_{n}", version: str = "v1.0-trainval", labels: bool = True,
                   source_ids: bool = True, image_size: tuple[int, int] | None = None, boxes: bool = False,
                   mask_swarm: bool = False) -> Path:
    """A nuScenes-format copy of one synthetic scene: one sample per frame, each camera of UAV k on
    `channel`.format(n=k + 1, k=k, cam=NAME in capitals) (UAV3D: "CAMERA_{cam}_id_{k}"), the UAV body
    in ego_pose and the camera mount in calibrated_sensor; with `labels`, Occ3D-style
    gts/<scene>/<sample token>/<uav_name>/labels.npz (source class ids). With
    `image_size` (W, H) the images are resized to it and the intrinsics scaled (pixel centres at integers).
    With `boxes`, every vehicle of the town at every frame is a sample_annotation (two boxes for a car:
    its body and its cabin, as the generator paints them), with instance and category tables."""
    index = json.loads((bench / "index.json").read_text())
    frames = next(s["frames"] for s in index["scenes"] if s["name"] == scene)
    tables = {t: [] for t in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")}
    tables["log"].append({"token": "log0", "logfile": "synthetic", "vehicle": "swarm", "date_captured": "2026-12-15",
                          "location": "town"})
    scene_token = f"scene-{scene}"
    sample_tokens = [f"{scene}-s{f:03d}" for f in range(frames)]
    cam_names = [c["name"] for c in _meta(bench, scene, 0, uavs[0])["cameras"]]
    for k in uavs:
        for cam in cam_names:
            tables["sensor"].append({"token": f"sensor{k}-{cam}", "channel": channel.format(n=k + 1, k=k, cam=cam.upper()),
                                     "modality": "camera"})
    if boxes:
        tables.update(sample_annotation=[], instance=[], category=[{"token": "cat-car", "name": "vehicle.car"},
                                                                    {"token": "cat-ped", "name": "human.adult"}])
        info = json.loads((bench / "scenes" / scene / "scene.json").read_text())
        preset = get_preset(index["preset"])
        town = scene_town(info["seed"], index["preset"])
        for n in range(len(town.vehicles)):
            tables["instance"].append({"token": f"{scene}-veh{n}", "category_token": "cat-car", "nbr_annotations": frames})
    for f, token in enumerate(sample_tokens):
        stamp = _meta(bench, scene, f, uavs[0])["timestamp_us"]
        if boxes:
            for n, v in enumerate(town.vehicles):
                for part, (centre, size) in enumerate(vehicle_boxes(v, f * preset.frame_dt, town.static.half,
                                                                    town.static.res)):
                    tables["sample_annotation"].append({
                        "token": f"{token}-veh{n}-{part}", "sample_token": token, "instance_token": f"{scene}-veh{n}",
                        "translation": centre, "size": size,
                        "rotation": [1.0, 0.0, 0.0, 0.0] if v.axis == 0 else [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]})
        tables["sample"].append({"token": token, "timestamp": stamp, "scene_token": scene_token,
                                 "prev": sample_tokens[f - 1] if f else "",
                                 "next": sample_tokens[f + 1] if f + 1 < frames else ""})
        for k in uavs:
            meta = _meta(bench, scene, f, k)
            w_b = body_pose(meta)
            ep = f"{token}-ep{k}"
            tables["ego_pose"].append({"token": ep, "timestamp": stamp, "rotation": quaternion(w_b[:3, :3]),
                                       "translation": w_b[:3, 3].tolist()})
            for c, cam in enumerate(meta["cameras"]):
                ch = channel.format(n=k + 1, k=k, cam=cam["name"].upper())
                b_c = np.linalg.inv(w_b) @ world_from_cam(meta, c)
                cs, sd = f"{token}-cs{k}-{c}", f"{token}-sd{k}-{c}"
                K, (W, H) = np.array(cam["intrinsics"]), (cam["width"], cam["height"])
                data = (bench / "scenes" / scene / f"frame_{f:03d}" / f"uav_{k}" / cam["image"]).read_bytes()
                if image_size is not None:
                    sx, sy = image_size[0] / W, image_size[1] / H
                    K = np.array([[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
                                  [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]])
                    img = cv2.resize(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), image_size)
                    data = cv2.imencode(".jpg", img)[1].tobytes()
                    W, H = image_size
                tables["calibrated_sensor"].append({"token": cs, "sensor_token": f"sensor{k}-{cam['name']}",
                                                    "translation": b_c[:3, 3].tolist(),
                                                    "rotation": quaternion(b_c[:3, :3]), "camera_intrinsic": K.tolist()})
                filename = f"samples/{ch}/{token}__{ch}.jpg"
                (out / filename).parent.mkdir(parents=True, exist_ok=True)
                (out / filename).write_bytes(data)
                tables["sample_data"].append({"token": sd, "sample_token": token, "ego_pose_token": ep,
                                              "calibrated_sensor_token": cs, "timestamp": stamp, "fileformat": "jpg",
                                              "is_key_frame": True, "height": H, "width": W,
                                              "filename": filename, "prev": "", "next": ""})
            if labels:
                with np.load(bench / "scenes" / scene / f"frame_{f:03d}" / f"uav_{k}" / "labels.npz") as z:
                    sem = z["semantics"]
                    lut = np.array([SOURCE_IDS[c] for c in range(7)], np.uint8)
                    gdir = out / "gts" / scene / token / uav_name.format(n=k + 1, k=k)
                    gdir.mkdir(parents=True, exist_ok=True)
                    extra = {"mask_swarm": z["mask_swarm"]} if mask_swarm else {}
                    np.savez_compressed(gdir / "labels.npz", semantics=lut[sem] if source_ids else sem,
                                        mask_camera=z["mask_camera"].astype(np.uint8),
                                        mask_lidar=z["mask_camera"].astype(np.uint8), **extra)
    tables["scene"].append({"token": scene_token, "log_token": "log0", "nbr_samples": frames, "name": scene,
                            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                            "description": "a synthetic town"})
    vdir = out / version
    vdir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        existing = json.loads((vdir / f"{name}.json").read_text()) if (vdir / f"{name}.json").is_file() else []
        keep = {r["token"] for r in rows}
        (vdir / f"{name}.json").write_text(json.dumps([r for r in existing if r["token"] not in keep] + rows))
    return out


# --- COLMAP ------------------------------------------------------------------------------------

def write_colmap(bench: Path, scene: str, out: Path, uavs: tuple[int, ...], binary: bool, scale: float,
                 colmap_from_world: np.ndarray, points: np.ndarray | None = None) -> Path:
    """One synthetic scene as a COLMAP model in out/sparse/0 (PINHOLE cameras, principal points at COLMAP's
    +0.5), the images in out/images/uav_<k>/frame_NNN.jpg, and timestamps.csv. Model coordinates are
    x_c = colmap_from_world · (x / scale): the reader must undo both."""
    index = json.loads((bench / "index.json").read_text())
    frames = next(s["frames"] for s in index["scenes"] if s["name"] == scene)
    cams, imgs, stamps = [], [], []
    for k in uavs:
        meta0 = _meta(bench, scene, 0, k)
        K = np.array(meta0["cameras"][0]["intrinsics"])
        cams.append((k + 1, 1, meta0["cameras"][0]["width"], meta0["cameras"][0]["height"],
                     (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)))
        for f in range(frames):
            meta = _meta(bench, scene, f, k)
            w_c = world_from_cam(meta)
            c_w = colmap_from_world[:3, :3]
            R = (c_w @ w_c[:3, :3]).T  # cam_from_colmap rotation
            centre = c_w @ (w_c[:3, 3] / scale) + colmap_from_world[:3, 3] / scale
            t = -R @ centre
            name = f"uav_{k}/frame_{f:03d}.jpg"
            imgs.append((len(imgs) + 1, quaternion(R), t.tolist(), k + 1, name))
            (out / "images" / name).parent.mkdir(parents=True, exist_ok=True)
            (out / "images" / name).write_bytes(
                (bench / "scenes" / scene / f"frame_{f:03d}" / f"uav_{k}" / meta["cameras"][0]["image"]).read_bytes())
            stamps.append((name, meta["timestamp_us"] + 1000 * k))  # the flights' clocks differ by milliseconds
    pts = np.zeros((0, 3)) if points is None else (points @ colmap_from_world[:3, :3].T + colmap_from_world[:3, 3]) / scale
    model = out / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    if binary:
        import struct

        with (model / "cameras.bin").open("wb") as fh:
            fh.write(struct.pack("<Q", len(cams)))
            for cid, mid, w, h, params in cams:
                fh.write(struct.pack("<iiQQ", cid, mid, w, h) + struct.pack("<4d", *params))
        with (model / "images.bin").open("wb") as fh:
            fh.write(struct.pack("<Q", len(imgs)))
            for iid, q, t, cid, name in imgs:
                fh.write(struct.pack("<i4d3di", iid, *q, *t, cid) + name.encode() + b"\0")
                fh.write(struct.pack("<Q", 2) + struct.pack("<ddq", 10.0, 20.0, -1) + struct.pack("<ddq", 30.0, 5.0, 1))
        with (model / "points3D.bin").open("wb") as fh:
            fh.write(struct.pack("<Q", len(pts)))
            for n, p in enumerate(pts):
                fh.write(struct.pack("<Q3d3BdQ", n + 1, *p, 128, 128, 128, 0.5, 1) + struct.pack("<ii", 1, 1))
    else:
        (model / "cameras.txt").write_text("# Camera list with one line of data per camera:\n"
                                           "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n" +
                                           "".join(f"{cid} PINHOLE {w} {h} {' '.join(repr(float(v)) for v in params)}\n"
                                                   for cid, _, w, h, params in cams))
        (model / "images.txt").write_text("# Image list with two lines of data per image:\n"
                                          "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                                          "#   POINTS2D[] as (X, Y, POINT3D_ID)\n" +
                                          "".join(f"{iid} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)} "
                                                  f"{cid} {name}\n" + ("10.0 20.0 -1 30.0 5.0 1\n" if iid % 2 else "\n")
                                                  for iid, q, t, cid, name in imgs))
        (model / "points3D.txt").write_text("# 3D point list\n" + "".join(
            f"{n + 1} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} 128 128 128 0.5 1 1\n" for n, p in enumerate(pts)))
    (out / "timestamps.csv").write_text("".join(f"{n},{t}\n" for n, t in stamps))
    return out
