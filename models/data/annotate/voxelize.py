"""A labelled cloud as world voxels: a sparse accumulation of class votes per voxel (memory grows
with the occupied voxels, not the points), cut per scene into a dense volume that the synthetic
generator's ray caster reads (`mat` uint8, 0 = empty, class + 1 otherwise), and the interiors that a
surface cloud leaves hollow filled."""

from __future__ import annotations

import numpy as np
from numba import njit

from mcop_edge.runtime.classes import FREE

OFFSET = 1 << 20  # voxel indices are stored as i + OFFSET in 21 bits per axis: ±1,048,576 voxels
BITS = 21
# the dense volume's material → class table (ego_semantics' `mat_class`): 0 is air
MAT_CLASS = np.full(256, FREE, np.uint8)
MAT_CLASS[1:FREE + 1] = np.arange(FREE)


class WorldVoxels:
    """Class votes of world voxels of edge `res` on the lattice of multiples of `res`."""

    def __init__(self, res: float) -> None:
        self.res = float(res)
        self.keys = np.zeros(0, np.int64)  # sorted, unique
        self.votes = np.zeros((0, FREE), np.int32)  # [M, 6] points per class
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []  # voxels not in keys yet
        self._pending_n = 0
        self.points = 0

    def add(self, xyz: np.ndarray, labels: np.ndarray) -> None:
        """Points [n, 3] with our class ids [n] (free points are ignored). Votes for voxels already
        known are added in place; new voxels wait in a list merged into the sorted keys from time to time."""
        keep = labels < FREE
        xyz, labels = xyz[keep], labels[keep]
        self.points += len(labels)
        idx = np.floor(xyz / self.res).astype(np.int64)
        if len(idx) and (np.abs(idx).max() >= OFFSET):
            raise ValueError(f"a point lies {np.abs(xyz).max():.0f} m from the origin, beyond the "
                             f"±{OFFSET * self.res:.0f} m this voxel size can index")
        key = ((idx[:, 0] + OFFSET) << (2 * BITS)) | ((idx[:, 1] + OFFSET) << BITS) | (idx[:, 2] + OFFSET)
        del idx
        uniq, inv = np.unique(key, return_inverse=True)
        votes = np.bincount(inv * FREE + labels, minlength=len(uniq) * FREE).reshape(-1, FREE).astype(np.int32)
        pos = np.searchsorted(self.keys, uniq)
        known = pos < len(self.keys)
        known[known] = self.keys[pos[known]] == uniq[known]
        self.votes[pos[known]] += votes[known]
        if not known.all():
            self._pending.append((uniq[~known], votes[~known]))
            self._pending_n += int((~known).sum())
            if self._pending_n > max(len(self.keys) // 4, 1_000_000):
                self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys] + [k for k, _ in self._pending])
        votes = np.concatenate([self.votes] + [v for _, v in self._pending])
        self._pending, self._pending_n = [], 0
        self.keys, inv = np.unique(keys, return_inverse=True)
        if len(self.keys) == len(keys):  # no key twice: a permutation
            self.votes = np.empty_like(votes)
            self.votes[inv] = votes
        else:
            self.votes = np.zeros((len(self.keys), FREE), np.int32)
            np.add.at(self.votes, inv, votes)

    def __len__(self) -> int:
        self._merge()
        return len(self.keys)

    def classes(self) -> tuple[np.ndarray, np.ndarray]:
        """(voxel index int64 [M, 3], class uint8 [M]): each voxel's most voted class (ties to the lower id)."""
        self._merge()
        mask = (1 << BITS) - 1
        ijk = np.stack([(self.keys >> (2 * BITS)) & mask, (self.keys >> BITS) & mask, self.keys & mask], 1) - OFFSET
        return ijk, self.votes.argmax(1).astype(np.uint8)

    def dense(self, lower: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
        """mat uint8 [nx, ny, nz] of the box whose lower corner is `lower` (a lattice point): 0 where no
        point fell, class + 1 elsewhere."""
        ijk, cls = self.classes()
        rel = ijk - np.round(np.asarray(lower) / self.res).astype(np.int64)
        inside = np.all((rel >= 0) & (rel < np.asarray(shape)), axis=1)
        mat = np.zeros(shape, np.uint8)
        mat[tuple(rel[inside].T)] = cls[inside] + 1
        return mat


@njit(cache=True, nogil=True, inline="always")
def _next_to(mask, i, j, k):
    """True when a 6-neighbour of voxel (i, j, k) is set in `mask` [nx, ny, nz]."""
    nx, ny, nz = mask.shape
    return ((i > 0 and mask[i - 1, j, k]) or (i < nx - 1 and mask[i + 1, j, k])
            or (j > 0 and mask[i, j - 1, k]) or (j < ny - 1 and mask[i, j + 1, k])
            or (k > 0 and mask[i, j, k - 1]) or (k < nz - 1 and mask[i, j, k + 1]))


@njit(cache=True, nogil=True)
def _grow(mask, into):
    """mask | (6-neighbours of mask that `into` allows), a new array."""
    nx, ny, nz = mask.shape
    out = mask.copy()
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not mask[i, j, k] and into[i, j, k] and _next_to(mask, i, j, k):
                    out[i, j, k] = True
    return out


@njit(cache=True, nogil=True)
def _flood(free):
    """bool [nx, ny, nz]: voxels of `free` joined (6-neighbours, through `free`) to the top layer, the
    open sky. The sides are not open: a building the box cuts stays closed by the cut. Forward and
    backward sweeps until nothing changes."""
    nx, ny, nz = free.shape
    out = np.zeros(free.shape, np.bool_)
    for i in range(nx):
        for j in range(ny):
            out[i, j, nz - 1] = free[i, j, nz - 1]
    changed = True
    while changed:
        changed = False
        for sweep in range(2):
            for a in range(nx):
                i = a if sweep == 0 else nx - 1 - a
                for b in range(ny):
                    j = b if sweep == 0 else ny - 1 - b
                    for c in range(nz):
                        k = c if sweep == 0 else nz - 1 - c
                        if not out[i, j, k] and free[i, j, k] and _next_to(out, i, j, k):
                            out[i, j, k] = True
                            changed = True
    return out


def outside_air(mat: np.ndarray, close: int = 1) -> np.ndarray:
    """bool [nx, ny, nz]: the empty voxels of `mat` open to the sky. With `close` = n, the flood
    does not pass within n voxels of a solid one, and is then grown back by n into empty voxels:
    so holes up to 2n voxels wide in a sampled surface do not let it in (gaps that narrow between
    solids close too)."""
    empty = mat == 0
    blocked = ~empty
    for _ in range(close):
        blocked = _grow(blocked, np.ones_like(blocked))
    out = _flood(~blocked)
    for _ in range(close):
        out = _grow(out, empty)
    return out


@njit(cache=True, nogil=True)
def _fill_down(mat, outside):
    """Give every enclosed empty voxel the material of the voxel above it, top down; returns how many."""
    nx, ny, nz = mat.shape
    n = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz - 2, -1, -1):
                if mat[i, j, k] == 0 and not outside[i, j, k] and mat[i, j, k + 1] != 0:
                    mat[i, j, k] = mat[i, j, k + 1]
                    n += 1
    return n


def fill_enclosed(mat: np.ndarray, close: int = 1) -> int:
    """Fill, in place, the empty voxels that no path of empty voxels joins to the open sky (building
    and vehicle interiors, closed canopies, the ground under a building; `outside_air` for `close`);
    each takes the class above it. Returns the number filled."""
    return int(_fill_down(mat, outside_air(mat, close)))


def paint_boxes(mat: np.ndarray, lower: np.ndarray, res: float, boxes) -> tuple[np.ndarray, np.ndarray]:
    """Set, in place, every voxel whose centre lies inside a box (`frame.Box`, world frame) to its
    class; returns (flat indices, previous values) for `unpaint`. Later boxes win where boxes overlap."""
    touched, before = [], []
    shape = np.asarray(mat.shape)
    for b in boxes:
        half = np.array([b.size[1], b.size[0], b.size[2]]) / 2.0  # length along x, width along y, height along z
        reach = np.abs(b.rotation) @ half  # the box's world-axis half extent
        lo = np.maximum(np.floor((b.centre - reach - lower) / res - 0.5).astype(np.int64), 0)
        hi = np.minimum(np.ceil((b.centre + reach - lower) / res + 0.5).astype(np.int64), shape)
        if np.any(hi <= lo):
            continue
        idx = np.stack(np.meshgrid(*[np.arange(a, c) for a, c in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
        local = (lower + (idx + 0.5) * res - b.centre) @ b.rotation  # [n, 3] in the box frame
        idx = idx[np.all(np.abs(local) <= half, axis=1)]
        flat = np.ravel_multi_index(tuple(idx.T), mat.shape)
        touched.append(flat)
        before.append(mat.reshape(-1)[flat].copy())
        mat.reshape(-1)[flat] = b.label + 1
    if not touched:
        return np.zeros(0, np.int64), np.zeros(0, np.uint8)
    return np.concatenate(touched), np.concatenate(before)


def unpaint(mat: np.ndarray, painted: tuple[np.ndarray, np.ndarray]) -> None:
    """Undo `paint_boxes` (in reverse, so overlapping boxes restore the original value)."""
    flat, before = painted
    mat.reshape(-1)[flat[::-1]] = before[::-1]
