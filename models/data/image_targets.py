"""Per-pixel targets from 3-D labels: where each pixel's ray first meets an occupied voxel.

The depth head of depth-aware attention (models/network/depth.py) learns the camera z-depth of the
first occupied label voxel along the ray through the centre of each cell of the stride-8 feature
map. The labels are all it needs, so every labelled source supervises it (the benchmark, Occ3D-style
labels, `mcop-edge annotate` output), and the target is, at the labels' resolution, the surface
the occupancy loss asks the model to place.
"""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import FREE, NUM_CLASSES, VEHICLE
from mcop_edge.runtime.grid import EgoGrid

# A vehicle whose voxels reach this height above the grid's floor is a bus or a truck: the benchmark's cars
# top out at 1.9-2.1 m and its vans at 2.4-2.9 m, its buses at 3.5-3.9 m (docs/MODEL.md, "Where the errors lie").
TALL_VEHICLE_HEIGHT = 3.2  # m: the top of the labels' level 1 on the benchmark's 1.6 m levels
TALL_VEHICLE = NUM_CLASSES  # the image class of a cell whose first hit is on such a vehicle (`mark_tall_vehicles`)
RAYS_PER_CHUNK = 4096  # rays sampled together (points in flight: rays × BLOCK_SAMPLES × 3 float64)
BLOCK_SAMPLES = 32  # samples along each ray per block; a ray that has hit is dropped before the next


def cell_centres(cells_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u [h·w], v [h·w]; pixel centres at integers) of the centres of a feature
    map's cells at `stride`, row-major: cell (i, j) covers pixels [j·s, (j+1)·s) × [i·s, (i+1)·s)."""
    h, w = cells_hw
    v, u = np.meshgrid((np.arange(h) + 0.5) * stride - 0.5, (np.arange(w) + 0.5) * stride - 0.5, indexing="ij")
    return u.reshape(-1), v.reshape(-1)


def first_hit(semantics: np.ndarray, grid: EgoGrid, ego_to_pixel: np.ndarray, cells_hw: tuple[int, int],
              stride: int, depth_max: float, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Along the ray of each cell centre of a stride-`stride` map of `cells_hw` (h, w): the camera
    z-depth float32 [h, w] of the first voxel of `semantics` uint8 [X, Y, Z] (on `grid`) that is
    not free, inf where there is none closer than `depth_max`, and that voxel's class uint8 [h, w]
    (FREE where none). ego_to_pixel [4, 4] = pad(K) · cam_from_ego. The ray is sampled every
    `step` m of camera z (default: a quarter of the smallest voxel side), so the depth is the
    first sample inside the voxel, at most one step (times the ray's slope) past its face.

    Only the samples near the grid's box are looked at, block by block along the rays, and a ray
    stops at its first hit: the same samples decide as in a march over the whole of [step,
    depth_max), at a fraction of the cost (the training loader computes this per camera and step)."""
    step = 0.25 * min(grid.voxel_size) if step is None else step
    inv = np.linalg.inv(np.asarray(ego_to_pixel, np.float64))  # ego = inv · (u·z, v·z, z, 1)
    u, v = cell_centres(cells_hw, stride)
    dirs = (inv[:3, :3] @ np.stack([u, v, np.ones_like(u)])).T  # [R, 3] ego metres per metre of z
    origin = inv[:3, 3]
    t = np.arange(step, depth_max, step)  # [T] camera z of the samples
    first, last = samples_near_box(origin, dirs, grid, step, len(t))  # [R] sample indices, first > last: none
    depth = np.full(len(u), np.inf, np.float32)
    cls = np.full(len(u), FREE, np.uint8)
    pending = np.nonzero(first <= last)[0]  # rays that may still hit
    k0 = int(first[pending].min()) if len(pending) else len(t)
    while len(pending) and k0 < len(t):
        pending = pending[last[pending] >= k0]  # past the box: no hit
        ks = np.arange(k0, min(k0 + BLOCK_SAMPLES, len(t)))  # [S]
        for r0 in range(0, len(pending), RAYS_PER_CHUNK):
            rays = pending[r0:r0 + RAYS_PER_CHUNK]
            idx, inside = grid.index_of(origin + t[ks][None, :, None] * dirs[rays][:, None, :])  # [r, S, 3], [r, S]
            idx = np.where(inside[..., None], idx, 0)
            label = semantics[idx[..., 0], idx[..., 1], idx[..., 2]]  # [r, S]
            occupied = inside & (label != FREE)
            hit = occupied.any(1)
            at = occupied.argmax(1)[hit]
            depth[rays[hit]] = t[ks[at]]
            cls[rays[hit]] = label[hit, at]
        pending = pending[depth[pending] == np.inf]
        k0 += BLOCK_SAMPLES
    h, w = cells_hw
    return depth.reshape(h, w), cls.reshape(h, w)


def samples_near_box(origin: np.ndarray, dirs: np.ndarray, grid: EgoGrid, step: float,
                     samples: int) -> tuple[np.ndarray, np.ndarray]:
    """For rays origin + t · dirs [R, 3] sampled at t = step · (k + 1), k < `samples`: the first and
    last k (int64 [R] each) between which a sample can be inside `grid`'s box (the slab test, widened
    by a sample on each side against rounding); first > last where the ray misses the box."""
    lo, hi = grid.lower, grid.lower + np.asarray(grid.extent)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origin) / dirs, (hi - origin) / dirs  # [R, 3]; ±inf (or nan) along an axis with d = 0
    parallel = dirs == 0
    inside_slab = (origin >= lo) & (origin < hi)  # an axis with d = 0 is inside for every t, or for none
    enter = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t0, t1)).max(1)
    leave = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t0, t1)).min(1)
    first = np.floor(np.clip(enter / step, -1.0, samples + 1.0)).astype(np.int64) - 2
    last = np.ceil(np.clip(leave / step, -1.0, samples + 1.0)).astype(np.int64)
    first, last = np.maximum(first, 0), np.minimum(last, samples - 1)
    return first, np.where(enter <= leave, last, -1)


def feature_cells(image_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """(h, w) of the cells of a stride-`stride` map of a (W, H) image: the ResNet's padded strided
    convolutions round each halving up."""
    W, H = image_size
    h, w = H, W
    for _ in range(int(np.log2(stride))):
        h, w = -(-h // 2), -(-w // 2)
    return h, w


def camera_first_hits(semantics: np.ndarray, grid: EgoGrid, ego_to_pixel: np.ndarray, image_size: tuple[int, int],
                      stride: int, depth_max: float) -> tuple[np.ndarray, np.ndarray]:
    """`first_hit` for every camera of a swarm frame, on the stride-`stride` cells of its (W, H) images:
    semantics uint8 [K, X, Y, Z], ego_to_pixel [K, N, 4, 4] → depth float32 [K, N, h, w] (inf: none)
    and class uint8 [K, N, h, w]."""
    cells = feature_cells(image_size, stride)
    hits = [[first_hit(semantics[k], grid, ego_to_pixel[k, c], cells, stride, depth_max)
             for c in range(ego_to_pixel.shape[1])] for k in range(len(semantics))]
    return (np.asarray([[d for d, _ in row] for row in hits], np.float32),
            np.asarray([[c for _, c in row] for row in hits], np.uint8))


def mark_tall_vehicles(semantics: np.ndarray, grid: EgoGrid, ego_to_pixel: np.ndarray, depth: np.ndarray,
                       cls: np.ndarray, stride: int) -> np.ndarray:
    """The image classes uint8 [h, w] of `first_hit` (depth float32 [h, w] m, cls uint8 [h, w]) with one more
    class: TALL_VEHICLE where the first hit is a vehicle voxel whose column (the voxels above and below
    it) holds vehicle in a voxel whose top is more than TALL_VEHICLE_HEIGHT above the grid's floor
    (on the benchmark: in level 2, 3.2-4.8 m, or higher). The side of a bus is then as tall as its
    roof: the class says which vehicle the pixel shows, not where on it the ray lands. semantics uint8 [X, Y, Z] on `grid`; ego_to_pixel [4, 4] the camera's."""
    h, w = cls.shape
    out = cls.copy()
    hit = np.nonzero((cls.reshape(-1) == VEHICLE) & np.isfinite(depth.reshape(-1)))[0]  # [M] cells
    if len(hit) == 0:
        return out
    u, v = cell_centres((h, w), stride)
    z = depth.reshape(-1)[hit].astype(np.float64) + 1e-3  # a millimetre past the float32 depth: inside the voxel
    inv = np.linalg.inv(np.asarray(ego_to_pixel, np.float64))
    points = (inv @ np.stack([u[hit] * z, v[hit] * z, z, np.ones_like(z)]))[:3].T  # [M, 3] ego
    idx, inside = grid.index_of(points)  # the hit voxel: first_hit's depth is its first sample inside it
    idx, hit = idx[inside], hit[inside]
    first_tall = int(np.floor(TALL_VEHICLE_HEIGHT / grid.voxel_size[2] + 1e-9))  # the lowest level topping it
    columns = semantics[idx[:, 0], idx[:, 1], first_tall:]  # [M, Z - first_tall]
    out.reshape(-1)[hit[(columns == VEHICLE).any(1)]] = TALL_VEHICLE
    return out
