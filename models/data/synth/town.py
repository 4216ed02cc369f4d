"""Procedural towns: roads with lanes, blocks of lots (buildings, parks, parking, plazas, yards),
trees, street furniture and moving vehicles, rasterised into a uint8 material volume.

The world is ENU metres centred on the scene origin; the volume covers [-L/2, L/2]² × [0, H] with
cubic voxels; voxel layer 0 is the ground slab (its top, z = res, is the walkable surface).
Roads run along x or y so walls stay axis-aligned and crisp; UAV yaws are random, so roads still
appear at every angle in the ego frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import materials as M

LANE_WIDTH = 3.5  # metres


@dataclass(frozen=True)
class Road:
    axis: int  # 0: runs along x (centre is a y value), 1: runs along y (centre is an x value)
    centre: float
    lanes_per_direction: int
    sidewalk: float

    @property
    def half_width(self) -> float:
        return self.lanes_per_direction * LANE_WIDTH

    @property
    def half_corridor(self) -> float:
        """Half width of road plus sidewalks."""
        return self.half_width + self.sidewalk


@dataclass
class Vehicle:
    """A box-shaped vehicle (body + optional cabin) moving along a lane or parked."""

    x: float  # centre at t = 0
    y: float
    axis: int  # 0: length along x, 1: along y
    direction: int  # +1 / -1 along `axis`
    length: float
    width: float
    height: float
    body_height: float  # cabin above this (cars); equal to height for vans and buses
    material: int
    speed: float  # m/s, 0 when parked

    def centre_at(self, t: float, half: float) -> tuple[float, float]:
        """Centre at time `t`; moving vehicles wrap around the scene along their road."""
        x, y = self.x, self.y
        if self.speed:
            s = (x, y)[self.axis] + self.direction * self.speed * t
            s = (s + half - self.length) % (2 * (half - self.length)) - half + self.length
            x, y = (s, y) if self.axis == 0 else (x, s)
        return x, y


@dataclass
class Volume:
    """A material volume [nx, ny, nz] with metric box painting."""

    res: float
    half: float  # the volume spans [-half, half] in x and y
    mat: np.ndarray  # uint8 [nx, ny, nz]

    @property
    def lower(self) -> np.ndarray:
        return np.array([-self.half, -self.half, 0.0])

    def span(self, a0: float, a1: float, axis: int) -> slice:
        """Voxels whose centres lie in [a0, a1] along `axis`; at least the voxel holding the midpoint."""
        lo = -self.half if axis < 2 else 0.0
        n = self.mat.shape[axis]
        i0 = int(np.ceil((a0 - lo) / self.res - 0.5))
        i1 = int(np.floor((a1 - lo) / self.res - 0.5)) + 1
        if i1 <= i0:
            i0 = int(np.floor(((a0 + a1) / 2 - lo) / self.res))
            i1 = i0 + 1
        return slice(max(i0, 0), min(max(i1, 0), n))

    def box(self, x0, x1, y0, y1, z0, z1, material: int, only_air: bool = False) -> None:
        sl = (self.span(x0, x1, 0), self.span(y0, y1, 1), self.span(z0, z1, 2))
        if only_air:
            view = self.mat[sl]
            view[view == M.AIR] = material
        else:
            self.mat[sl] = material


@dataclass
class Town:
    """A generated scene: the static volume, its vehicles and where the swarm should look."""

    static: Volume
    vehicles: list[Vehicle]
    roads: list[Road]
    focus: tuple[float, float]  # an intersection near the origin
    counts: dict = field(default_factory=dict)  # objects per kind, for the scene summary

    def volume_at(self, t: float, out: np.ndarray | None = None) -> Volume:
        """The scene at time `t` (vehicles moved); writes into `out` when given."""
        if out is None:
            out = self.static.mat.copy()
        else:
            np.copyto(out, self.static.mat)
        vol = Volume(self.static.res, self.static.half, out)
        for v in self.vehicles:
            paint_vehicle(vol, v, t)
        return vol


def paint_vehicle(vol: Volume, v: Vehicle, t: float) -> None:
    cx, cy = v.centre_at(t, vol.half)
    ground = vol.res
    along, across = v.length / 2, v.width / 2
    hx, hy = (along, across) if v.axis == 0 else (across, along)
    vol.box(cx - hx, cx + hx, cy - hy, cy + hy, ground, ground + v.body_height, v.material)
    if v.height > v.body_height:  # cabin: shorter, slightly narrower, set back from the bonnet
        cl, cw = 0.55 * along, 0.9 * across
        off = -0.1 * v.length * v.direction
        ox, oy = (off, 0.0) if v.axis == 0 else (0.0, off)
        kx, ky = (cl, cw) if v.axis == 0 else (cw, cl)
        vol.box(cx + ox - kx, cx + ox + kx, cy + oy - ky, cy + oy + ky,
                ground + v.body_height, ground + v.height, v.material)


def _road_centres(rng: np.random.Generator, half: float) -> list[float]:
    out, c = [], -half + rng.uniform(15.0, 45.0)
    while c < half - 15.0:
        out.append(float(c))
        c += rng.uniform(50.0, 85.0)
    return out


def _intervals(roads: list[Road], half: float) -> list[tuple[float, float]]:
    """Free intervals between road corridors along one axis."""
    edges, out = [-half], []
    for r in sorted(roads, key=lambda r: r.centre):
        edges += [r.centre - r.half_corridor, r.centre + r.half_corridor]
    edges.append(half)
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a > 4.0:
            out.append((a, b))
    return out


def _split(rng: np.random.Generator, a: float, b: float, min_size: float) -> list[tuple[float, float]]:
    """Cut [a, b] into 1–3 pieces of at least about `min_size`, with jittered cut points."""
    n = int(rng.integers(1, int(np.clip((b - a) // min_size, 1, 3)) + 1))
    pts = [a] + [a + (b - a) * (k + rng.uniform(-0.2, 0.2)) / n for k in range(1, n)] + [b]
    return list(zip(pts[:-1], pts[1:]))


class TownBuilder:
    """Draws one town with a seeded generator; `build()` returns the `Town`."""

    def __init__(self, rng: np.random.Generator, res: float, extent: float) -> None:
        self.rng = rng
        self.res = res
        self.half = extent / 2.0
        n = int(round(extent / res))
        self.xs = -self.half + (np.arange(n) + 0.5) * res  # column centres along x and y
        self.ground = np.full((n, n), M.PAVEMENT, dtype=np.uint8)
        self.columns: list[tuple] = []  # deferred 3D painting: (kind, args)
        self.vehicles: list[Vehicle] = []
        self.counts = {k: 0 for k in ("buildings", "trees", "hedges", "poles", "benches", "containers",
                                      "planters", "bins", "moving_vehicles", "parked_vehicles", "grass_patches")}
        self.top = 0.0  # highest structure, sets the volume height

    def _within(self, a: float, b: float, lo_margin: float, hi_margin: float) -> float:
        """A uniform draw in [a + lo_margin, b - hi_margin], or the middle of [a, b] if that is empty."""
        lo, hi = a + lo_margin, b - hi_margin
        return float(self.rng.uniform(lo, hi)) if hi > lo else (a + b) / 2

    # ---------- 2D ground -------------------------------------------------------------------
    def _rect_mask(self, x0, x1, y0, y1) -> tuple[slice, slice]:
        sx = slice(*np.searchsorted(self.xs, [x0, x1]))
        sy = slice(*np.searchsorted(self.xs, [y0, y1]))
        return sx, sy

    def paint_ground(self, x0, x1, y0, y1, material: int) -> None:
        self.ground[self._rect_mask(x0, x1, y0, y1)] = material

    # ---------- objects (painted into the volume later) --------------------------------------
    def tree(self, x: float, y: float, radius: float, trunk: float) -> None:
        self.columns.append(("tree", (x, y, radius, trunk, int(self.rng.choice(M.CANOPY)),
                                      int(self.rng.integers(1 << 30)))))
        self.top = max(self.top, trunk + 2.4 * radius)
        self.counts["trees"] += 1

    def pole(self, x: float, y: float, height: float, arm: tuple[float, float] | None = None) -> None:
        self.columns.append(("box", (x - 0.2, x + 0.2, y - 0.2, y + 0.2, self.res, self.res + height, M.POLE)))
        if arm is not None:  # a street light's arm, pointing over the road
            ax, ay = arm
            self.columns.append(("box", (min(x, x + ax) - 0.2, max(x, x + ax) + 0.2, min(y, y + ay) - 0.2,
                                         max(y, y + ay) + 0.2, height - 0.3, height + 0.2, M.POLE)))
        self.top = max(self.top, height + 1.0)
        self.counts["poles"] += 1

    def furniture(self, x0, x1, y0, y1, height: float, material: int, kind: str) -> None:
        self.columns.append(("box", (x0, x1, y0, y1, self.res, self.res + height, material)))
        self.top = max(self.top, height + 1.0)
        self.counts[kind] += 1

    def hedge(self, x0, x1, y0, y1) -> None:
        self.columns.append(("box", (x0, x1, y0, y1, self.res, self.res + self.rng.uniform(0.9, 1.6), M.HEDGE)))
        self.counts["hedges"] += 1

    def building(self, x0, x1, y0, y1) -> None:
        rng = self.rng
        height = 5.0 + 35.0 * rng.beta(1.3, 3.0)
        style = int(rng.choice(M.BUILDING_STYLES))
        cut = None
        if rng.random() < 0.4 and min(x1 - x0, y1 - y0) > 14:  # L shape: remove one corner
            fx, fy = rng.uniform(0.3, 0.6, 2)
            cx = x0 if rng.random() < 0.5 else x1 - fx * (x1 - x0)
            cy = y0 if rng.random() < 0.5 else y1 - fy * (y1 - y0)
            cut = (cx, cx + fx * (x1 - x0), cy, cy + fy * (y1 - y0))
        roof = rng.uniform(1.5, 3.5) if height < 18 and rng.random() < 0.5 else 0.0
        along_x = (x1 - x0) >= (y1 - y0)
        self.columns.append(("building", (x0, x1, y0, y1, cut, height, roof, along_x, style)))
        self.top = max(self.top, height + roof + 1.0)
        self.counts["buildings"] += 1

    def parked_car(self, x: float, y: float, axis: int) -> None:
        self.vehicles.append(self._vehicle(x, y, axis, 1 if self.rng.random() < 0.5 else -1, 0.0, kind="car"))
        self.counts["parked_vehicles"] += 1

    def _vehicle(self, x, y, axis, direction, speed, kind: str | None = None) -> Vehicle:
        rng = self.rng
        kind = kind or str(rng.choice(["car", "van", "bus"], p=[0.75, 0.15, 0.10]))
        if kind == "car":
            L, W, H = rng.uniform(4.0, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.6)
            body = 0.6 * H
        elif kind == "van":
            L, W, H = rng.uniform(4.8, 5.8), rng.uniform(1.9, 2.1), rng.uniform(1.9, 2.4)
            body = H
        else:
            L, W, H = rng.uniform(9.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.4)
            body = H
        return Vehicle(x, y, axis, direction, L, W, H, body, int(rng.choice(M.VEHICLE_PAINTS)), speed)

    # ---------- layout ------------------------------------------------------------------------
    def roads(self) -> tuple[list[Road], list[Road]]:
        rng = self.rng
        along_y = [Road(1, c, int(rng.choice([1, 2], p=[0.7, 0.3])), rng.uniform(2.5, 4.0))
                   for c in _road_centres(rng, self.half)]
        along_x = [Road(0, c, int(rng.choice([1, 2], p=[0.7, 0.3])), rng.uniform(2.5, 4.0))
                   for c in _road_centres(rng, self.half)]
        return along_x, along_y

    def draw_roads(self, along_x: list[Road], along_y: list[Road]) -> None:
        xs, res = self.xs, self.res
        corridor_x = np.zeros(len(xs), bool)  # columns (as y) inside an x-running road's corridor
        corridor_y = np.zeros(len(xs), bool)  # columns (as x) inside a y-running road's corridor
        for r in along_x:
            corridor_x |= np.abs(xs - r.centre) < r.half_corridor
        for r in along_y:
            corridor_y |= np.abs(xs - r.centre) < r.half_corridor
        for roads, cross in ((along_y, corridor_x), (along_x, corridor_y)):
            for r in roads:
                d = xs - r.centre  # signed offset across the road
                asphalt = M.ASPHALT if self.rng.random() < 0.7 else M.ASPHALT_WORN
                mark = np.zeros(len(xs), np.uint8)
                line = np.abs(d) < res / 2 + 1e-6
                dashed_centre = r.lanes_per_direction == 1
                for k in range(1, r.lanes_per_direction):
                    mark[np.abs(np.abs(d) - k * LANE_WIDTH) < res / 2] = 1  # dashed white
                mark[line] = 1 if dashed_centre else 2  # dashed white or solid yellow
                mark[np.abs(np.abs(d) - (r.half_width - 0.5)) < res / 2] = 3  # solid white edge
                side = (np.abs(d) < r.half_corridor) & (np.abs(d) >= r.half_width)
                road = np.abs(d) < r.half_width
                dash = ((xs + r.centre) % 9.0) < 4.5  # along the road
                open_road = ~cross  # not inside an intersection
                g = self.ground if r.axis == 1 else self.ground.T  # view indexed [across, along]
                g[side[:, None] & open_road[None, :]] = M.PAVEMENT
                g[road, :] = asphalt
                white = ((mark == 1)[:, None] & (dash & open_road)[None, :]) | ((mark == 3)[:, None] & open_road[None, :])
                g[white] = M.MARK_WHITE
                g[(mark == 2)[:, None] & open_road[None, :]] = M.MARK_YELLOW
                self._crosswalks(g, r, cross, d)
                self._street_objects(r)
                self._traffic(r)

    def _crosswalks(self, g: np.ndarray, r: Road, cross: np.ndarray, d: np.ndarray) -> None:
        """Zebra stripes across the road just before each intersection."""
        xs = self.xs
        edges = np.flatnonzero(np.diff(cross.astype(np.int8)) != 0)
        stripes = (np.floor((d + 100.0) / 1.0) % 2 == 0) & (np.abs(d) < r.half_width - 0.8)
        for e in edges:
            a = xs[e]
            band = (np.abs(xs - a) < 2.0 + 2.5) & (np.abs(xs - a) > 1.5) & ~cross
            g[stripes[:, None] & band[None, :]] = M.MARK_WHITE

    def _street_objects(self, r: Road) -> None:
        rng, half = self.rng, self.half
        for side in (-1, 1):
            off = r.centre + side * (r.half_width + 0.6)
            if rng.random() < 0.75:  # street lights with an arm over the road
                s = -half + rng.uniform(5, 30)
                while s < half - 5:
                    arm = -side * 1.8
                    h = rng.uniform(7.0, 9.0)
                    if r.axis == 1:
                        self.pole(off, s, h, (arm, 0.0))
                    else:
                        self.pole(s, off, h, (0.0, arm))
                    s += rng.uniform(25.0, 38.0)
            if rng.random() < 0.55:  # street trees
                toff = r.centre + side * (r.half_width + r.sidewalk * 0.6)
                s = -half + rng.uniform(3, 15)
                while s < half - 3:
                    x, y = (toff, s) if r.axis == 1 else (s, toff)
                    self.tree(x, y, rng.uniform(1.8, 3.2), rng.uniform(2.0, 3.5))
                    s += rng.uniform(8.0, 15.0)

    def _traffic(self, r: Road) -> None:
        rng, half = self.rng, self.half
        density = rng.uniform(0.3, 1.0)
        for direction in (-1, 1):
            for k in range(r.lanes_per_direction):
                # right-hand traffic: +direction lanes on the right of the road's axis
                off = (k + 0.5) * LANE_WIDTH * direction * (1 if r.axis == 1 else -1)
                n = rng.poisson(2 * half / 45.0 * density)
                last = -np.inf
                for s in np.sort(rng.uniform(-half + 8, half - 8, n)):
                    if s - last < 9.0:
                        continue
                    last = s
                    x, y = (r.centre + off, s) if r.axis == 1 else (s, r.centre + off)
                    self.vehicles.append(self._vehicle(x, y, r.axis, direction, rng.uniform(3.0, 12.0)))
                    self.counts["moving_vehicles"] += 1

    def lot(self, x0, x1, y0, y1) -> None:
        rng = self.rng
        w, h = x1 - x0, y1 - y0
        kind = rng.choice(["building", "park", "parking", "plaza", "yard"], p=[0.55, 0.17, 0.12, 0.08, 0.08])
        if min(w, h) < 9:
            kind = "park"
        if kind == "building":
            self.paint_ground(x0, x1, y0, y1, int(rng.choice([M.PAVEMENT, M.TILES, M.GRASS])))
            m = rng.uniform(1.0, 4.0, 4)
            bx0, bx1, by0, by1 = x0 + m[0], x1 - m[1], y0 + m[2], y1 - m[3]
            self.building(bx0, bx1, by0, by1)
            if rng.random() < 0.5:  # a tree or hedge in the margin
                if m[0] > 3.0:
                    self.tree(x0 + m[0] / 2, self._within(y0, y1, 2, 2), rng.uniform(1.5, 2.5), rng.uniform(1.5, 3))
                else:
                    self.hedge(x0 + 0.2, x1 - 0.2, y0 + 0.2, y0 + 1.0)
        elif kind == "park":
            self.paint_ground(x0, x1, y0, y1, int(rng.choice([M.GRASS, M.GRASS_DRY], p=[0.75, 0.25])))
            self.counts["grass_patches"] += 1
            if w > 12 and h > 12:  # a path across
                if rng.random() < 0.5:
                    c = self._within(y0, y1, 4, 4)
                    self.paint_ground(x0, x1, c - 1.2, c + 1.2, M.DIRT)
                    if rng.random() < 0.7:
                        bx = self._within(x0, x1, 2, 4)
                        self.furniture(bx, bx + 1.8, c + 1.4, c + 2.0, 0.5, M.BENCH, "benches")
                else:
                    c = self._within(x0, x1, 4, 4)
                    self.paint_ground(c - 1.2, c + 1.2, y0, y1, M.TILES)
                    if rng.random() < 0.7:
                        by = self._within(y0, y1, 2, 4)
                        self.furniture(c + 1.4, c + 2.0, by, by + 1.8, 0.5, M.BENCH, "benches")
            for _ in range(rng.poisson(max(1.0, w * h / 160.0))):
                self.tree(self._within(x0, x1, 2, 2), self._within(y0, y1, 2, 2),
                          rng.uniform(1.8, 4.5), rng.uniform(1.5, 4.0))
            if rng.random() < 0.5:
                self.hedge(x0 + 0.3, x0 + 1.2, y0 + 0.3, y1 - 0.3)
        elif kind == "parking":
            self.paint_ground(x0, x1, y0, y1, M.PARKING)
            axis = 1 if w > h else 0  # cars parked across the longer side
            n_rows = max(1, int(((y1 - y0) if axis == 1 else (x1 - x0)) // 12))
            for row in range(n_rows):
                for s in np.arange(x0 + 2.0, x1 - 2.0, 2.8) if axis == 1 else np.arange(y0 + 2.0, y1 - 2.0, 2.8):
                    if rng.random() < 0.6:
                        c = (y0 if axis == 1 else x0) + 4.0 + row * 12
                        self.parked_car(s, c, axis) if axis == 1 else self.parked_car(c, s, axis)
            self.pole(x0 + 1.0, y0 + 1.0, rng.uniform(6, 8))
        elif kind == "plaza":
            self.paint_ground(x0, x1, y0, y1, M.TILES)
            for _ in range(int(rng.integers(2, 6))):
                px, py = self._within(x0, x1, 2, 4), self._within(y0, y1, 2, 4)
                self.furniture(px, px + 2.0, py, py + 2.0, 0.8, M.PLANTER, "planters")
                if rng.random() < 0.6:
                    self.tree(px + 1.0, py + 1.0, rng.uniform(1.5, 2.5), rng.uniform(2.0, 3.0))
            for _ in range(int(rng.integers(1, 4))):
                self.pole(self._within(x0, x1, 1, 1), self._within(y0, y1, 1, 1), rng.uniform(3.0, 5.0))
            bx, by = self._within(x0, x1, 1, 3), self._within(y0, y1, 1, 2)
            self.furniture(bx, bx + 0.7, by, by + 0.7, 1.0, M.BIN, "bins")
        else:  # yard: stacked containers on dirt
            self.paint_ground(x0, x1, y0, y1, int(rng.choice([M.DIRT, M.PARKING])))
            for _ in range(int(rng.integers(2, 8))):
                cx, cy = self._within(x0, x1, 1, 7), self._within(y0, y1, 1, 3)
                along_x = rng.random() < 0.5
                dx, dy = (6.0, 2.4) if along_x else (2.4, 6.0)
                stack = int(rng.integers(1, 3))
                self.furniture(cx, cx + dx, cy, cy + dy, 2.6 * stack, int(rng.choice(M.CONTAINERS)), "containers")

    def build(self) -> Town:
        along_x, along_y = self.roads()
        self.draw_roads(along_x, along_y)
        for x0, x1 in _intervals(along_y, self.half):
            for y0, y1 in _intervals(along_x, self.half):
                for a0, a1 in _split(self.rng, x0, x1, 18.0):
                    for b0, b1 in _split(self.rng, y0, y1, 18.0):
                        self.lot(a0 + 0.5, a1 - 0.5, b0 + 0.5, b1 - 0.5)
        if self.counts["buildings"] == 0:  # every scene has every class
            self.building(-8.0, 8.0, -8.0, 8.0)
        top = max(self.top, max((v.height for v in self.vehicles), default=0.0)) + 2 * self.res
        nz = int(np.ceil(top / self.res)) + 1
        vol = Volume(self.res, self.half, np.zeros((len(self.xs), len(self.xs), nz), dtype=np.uint8))
        vol.mat[:, :, 0] = self.ground
        for kind, args in self.columns:
            if kind == "box":
                vol.box(*args)
            elif kind == "tree":
                _paint_tree(vol, *args)
            else:
                _paint_building(vol, self.xs, *args)
        ax = min(along_y, key=lambda r: abs(r.centre)).centre
        ay = min(along_x, key=lambda r: abs(r.centre)).centre
        return Town(vol, self.vehicles, along_x + along_y, (float(ax), float(ay)), dict(self.counts))


def _paint_tree(vol: Volume, x, y, radius, trunk, canopy, seed) -> None:
    res = vol.res
    vol.box(x - 0.25, x + 0.25, y - 0.25, y + 0.25, res, res + trunk + radius * 0.5, M.TRUNK)
    cz = res + trunk + radius
    rz = radius * 1.1
    sx, sy, sz = vol.span(x - radius * 1.2, x + radius * 1.2, 0), vol.span(y - radius * 1.2, y + radius * 1.2, 1), \
        vol.span(cz - rz * 1.2, cz + rz * 1.2, 2)
    gx = -vol.half + (np.arange(sx.start, sx.stop) + 0.5) * res
    gy = -vol.half + (np.arange(sy.start, sy.stop) + 0.5) * res
    gz = (np.arange(sz.start, sz.stop) + 0.5) * res
    r2 = ((gx[:, None, None] - x) ** 2 + (gy[None, :, None] - y) ** 2) / radius**2 + ((gz[None, None, :] - cz) / rz) ** 2
    lumpy = np.random.default_rng(seed).uniform(-0.25, 0.25, r2.shape)
    view = vol.mat[sx, sy, sz]
    view[(r2 + lumpy < 1.0) & (view == M.AIR)] = canopy


def _paint_building(vol: Volume, xs, x0, x1, y0, y1, cut, height, roof, along_x, style) -> None:
    res = vol.res
    sx, sy = slice(*np.searchsorted(xs, [x0, x1])), slice(*np.searchsorted(xs, [y0, y1]))
    gx, gy = xs[sx][:, None], xs[sy][None, :]
    inside = np.ones((gx.shape[0], gy.shape[1]), bool)
    if cut is not None:
        cx0, cx1, cy0, cy1 = cut
        inside &= ~((gx >= cx0) & (gx < cx1) & (gy >= cy0) & (gy < cy1))
    top = np.full(inside.shape, height)
    if roof > 0:  # gabled roof along the longer side
        if along_x:
            top = top + roof * (1 - np.abs(gy - (y0 + y1) / 2) / ((y1 - y0) / 2))
        else:
            top = top + roof * (1 - np.abs(gx - (x0 + x1) / 2) / ((x1 - x0) / 2))
    layers = np.clip(np.round(top / res).astype(int), 1, vol.mat.shape[2] - 1)
    z = np.arange(vol.mat.shape[2])[None, None, :]
    solid = inside[..., None] & (z >= 1) & (z <= layers[..., None])
    view = vol.mat[sx, sy, :]
    view[solid] = style
