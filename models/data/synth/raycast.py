"""Numba kernels: ray casting through the material volume (3-D DDA) and voxel-exact ego labels.

The volume is uint8 [nx, ny, nz] of cubic voxels of side `res` whose lower corner is `lower` [3].
"""

from __future__ import annotations

import numpy as np
from numba import njit

MISS = np.inf


@njit(cache=True, nogil=True)
def cast_rays(mat, lower, res, origins, dirs, t_out, mat_out, face_out, voxel_out):
    """For rays origins/dirs float64 [N, 3] (dirs unit length) write the first solid voxel hit:
    distance t_out [N] (inf on a miss), material mat_out [N] (0 on a miss), the hit face as a signed
    axis face_out [N] (±1 x, ±2 y, ±3 z, the face's outward normal; 0 if the ray starts inside) and
    the voxel index voxel_out [N, 3]."""
    nx, ny, nz = mat.shape
    dims = (nx, ny, nz)
    for k in range(origins.shape[0]):
        t_out[k] = MISS
        mat_out[k] = 0
        face_out[k] = 0
        # slab test against the volume's box
        t0, t1, entry = 0.0, np.inf, -1
        ok = True
        for a in range(3):
            o, d = origins[k, a], dirs[k, a]
            lo, hi = lower[a], lower[a] + res * dims[a]
            if abs(d) < 1e-12:
                if o < lo or o > hi:
                    ok = False
            else:
                ta, tb = (lo - o) / d, (hi - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                if ta > t0:
                    t0, entry = ta, a
                if tb < t1:
                    t1 = tb
        if not ok or t0 > t1:
            continue
        idx = np.empty(3, np.int64)
        step = np.empty(3, np.int64)
        tmax = np.empty(3, np.float64)
        tdelta = np.empty(3, np.float64)
        for a in range(3):
            o, d = origins[k, a], dirs[k, a]
            p = o + d * t0
            i = int(np.floor((p - lower[a]) / res))
            idx[a] = min(max(i, 0), dims[a] - 1)
            if d > 0:
                step[a] = 1
                tmax[a] = (lower[a] + (idx[a] + 1) * res - o) / d
                tdelta[a] = res / d
            elif d < 0:
                step[a] = -1
                tmax[a] = (lower[a] + idx[a] * res - o) / d
                tdelta[a] = -res / d
            else:
                step[a] = 0
                tmax[a] = np.inf
                tdelta[a] = np.inf
        t = t0
        face = 0
        if entry >= 0:
            face = -(entry + 1) if dirs[k, entry] > 0 else entry + 1
        while True:
            m = mat[idx[0], idx[1], idx[2]]
            if m != 0:
                t_out[k] = t
                mat_out[k] = m
                face_out[k] = face
                voxel_out[k, 0] = idx[0]
                voxel_out[k, 1] = idx[1]
                voxel_out[k, 2] = idx[2]
                break
            a = 0
            if tmax[1] < tmax[a]:
                a = 1
            if tmax[2] < tmax[a]:
                a = 2
            t = tmax[a]
            if t > t1:
                break
            idx[a] += step[a]
            if idx[a] < 0 or idx[a] >= dims[a]:
                break
            tmax[a] += tdelta[a]
            face = -(a + 1) * step[a]


@njit(cache=True, nogil=True)
def ego_semantics(mat, mat_class, lower, res, world_from_ego, grid_shape, voxel_size, grid_lower, sub, free_id,
                  out):
    """Label every ego voxel from `sub`³ sample points inside it: free when no sample is solid, else
    the most frequent class among the solid samples (ties to the lower id). out uint8 [X, Y, Z]."""
    nx, ny, nz = mat.shape
    counts = np.zeros(free_id, np.int64)
    R = world_from_ego
    for i in range(grid_shape[0]):
        for j in range(grid_shape[1]):
            for k in range(grid_shape[2]):
                counts[:] = 0
                solid = 0
                for a in range(sub):
                    ex = grid_lower[0] + (i + (a + 0.5) / sub) * voxel_size[0]
                    for b in range(sub):
                        ey = grid_lower[1] + (j + (b + 0.5) / sub) * voxel_size[1]
                        wx = R[0, 0] * ex + R[0, 1] * ey + R[0, 3]
                        wy = R[1, 0] * ex + R[1, 1] * ey + R[1, 3]
                        ix = int(np.floor((wx - lower[0]) / res))
                        iy = int(np.floor((wy - lower[1]) / res))
                        if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
                            continue
                        for c in range(sub):
                            ez = grid_lower[2] + (k + (c + 0.5) / sub) * voxel_size[2]
                            iz = int(np.floor((ez + R[2, 3] - lower[2]) / res))
                            if iz < 0 or iz >= nz:
                                continue
                            m = mat[ix, iy, iz]
                            if m != 0:
                                counts[mat_class[m]] += 1
                                solid += 1
                if solid == 0:
                    out[i, j, k] = free_id
                else:
                    best = 0
                    for c in range(1, free_id):
                        if counts[c] > counts[best]:
                            best = c
                    out[i, j, k] = best


def cast(mat: np.ndarray, lower: np.ndarray, res: float, origins: np.ndarray, dirs: np.ndarray):
    """Python front of `cast_rays`: returns (t [N], material [N], face [N], voxel [N, 3])."""
    n = origins.shape[0]
    t = np.empty(n, np.float64)
    m = np.empty(n, np.uint8)
    face = np.empty(n, np.int8)
    vox = np.zeros((n, 3), np.int64)
    cast_rays(mat, np.ascontiguousarray(lower, np.float64), float(res), np.ascontiguousarray(origins, np.float64),
              np.ascontiguousarray(dirs, np.float64), t, m, face, vox)
    return t, m, face, vox


@njit(cache=True, nogil=True)
def _mat3_vec(M, x, y, z, out):
    for r in range(3):
        out[r] = M[r, 0] * x + M[r, 1] * y + M[r, 2] * z


@njit(cache=True, nogil=True)
def observe_voxels(centres, half, cam_from_ego, K, K_inv, depth, seen):
    """Mark in seen [V] the voxels (centres [V, 3] and half sizes [3], ego frame) that one camera
    observes: the unit ray through the pixel nearest to the centre's projection enters the voxel's
    box no farther than depth[v, u], the distance to the first surface along that pixel's ray."""
    H, W = depth.shape
    R = np.ascontiguousarray(cam_from_ego[:3, :3])
    Rt = np.ascontiguousarray(R.T)
    t = cam_from_ego[:3, 3]
    origin = np.empty(3)
    _mat3_vec(Rt, -t[0], -t[1], -t[2], origin)  # camera centre in the ego frame
    pc, h, dc, d = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for n in range(centres.shape[0]):
        if seen[n]:
            continue
        c = centres[n]
        _mat3_vec(R, c[0], c[1], c[2], pc)
        pc += t
        if pc[2] <= 1e-6:
            continue
        _mat3_vec(K, pc[0], pc[1], pc[2], h)
        ui = int(np.floor(h[0] / h[2] + 0.5))
        vi = int(np.floor(h[1] / h[2] + 0.5))
        if ui < 0 or vi < 0 or ui >= W or vi >= H:
            continue
        _mat3_vec(K_inv, float(ui), float(vi), 1.0, dc)
        dc /= np.sqrt(dc[0] ** 2 + dc[1] ** 2 + dc[2] ** 2)
        _mat3_vec(Rt, dc[0], dc[1], dc[2], d)
        t0, t1 = 0.0, np.inf
        for a in range(3):
            lo, hi = c[a] - half[a], c[a] + half[a]
            if abs(d[a]) < 1e-12:
                if origin[a] < lo or origin[a] > hi:
                    t0 = np.inf
            else:
                ta, tb = (lo - origin[a]) / d[a], (hi - origin[a]) / d[a]
                if ta > tb:
                    ta, tb = tb, ta
                t0 = max(t0, ta)
                t1 = min(t1, tb)
        if t0 <= t1 and t0 <= depth[vi, ui]:
            seen[n] = True
