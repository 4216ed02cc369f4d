"""Camera images by ray casting the material volume: textured materials, sun shading with cast
shadows, sky, haze, exposure and white-balance variation, vignetting and sensor noise."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from mcop_edge.runtime import geometry as G

from . import materials as M
from .raycast import cast
from .swarm import CameraCalib, CameraSpec
from .town import Volume


@dataclass(frozen=True)
class Lighting:
    """Sun, sky and camera response of one scene (drawn once per scene, jittered per image)."""

    sun_dir: np.ndarray  # unit vector towards the sun [3]
    sun_rgb: np.ndarray  # [3]
    sky_rgb: np.ndarray  # ambient sky light [3]
    zenith_rgb: np.ndarray  # sky colour overhead [3]
    horizon_rgb: np.ndarray  # sky and haze colour at the horizon [3]
    haze_distance: float  # metres at which 63 % of the colour is haze


def draw_lighting(rng: np.random.Generator) -> Lighting:
    az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(30.0, 70.0))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    warm = rng.uniform(0.0, 0.15)
    return Lighting(
        sun_dir=sun,
        sun_rgb=np.array([1.0 + warm, 0.97, 0.92 - warm]) * rng.uniform(2.2, 3.0),
        sky_rgb=np.array([0.55, 0.65, 0.85]) * rng.uniform(0.6, 0.9),
        zenith_rgb=np.array([0.18, 0.32, 0.65]) * rng.uniform(0.8, 1.2),
        horizon_rgb=np.array([0.65, 0.72, 0.8]) * rng.uniform(0.8, 1.1),
        haze_distance=float(rng.uniform(500.0, 1500.0)),
    )


@lru_cache(maxsize=1)
def noise_texture(size: int = 256) -> np.ndarray:
    """Tileable multi-octave value noise in [0, 1], float64 [size, size], the same everywhere."""
    rng = np.random.default_rng(1234)
    out = np.zeros((size, size))
    for octave, amp in ((8, 0.5), (16, 0.25), (32, 0.15), (64, 0.1)):
        coarse = rng.random((octave, octave))
        idx = np.arange(size) * octave / size
        i0 = np.floor(idx).astype(int)
        f = idx - i0
        f = f * f * (3 - 2 * f)
        i1 = (i0 + 1) % octave
        rows = coarse[i0] * (1 - f)[:, None] + coarse[i1] * f[:, None]
        out += amp * (rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :])
    return (out - out.min()) / (out.max() - out.min())


def _texture(a: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
    T = noise_texture()
    n = T.shape[0]
    return T[np.floor(a * scale).astype(np.int64) % n, np.floor(b * scale).astype(np.int64) % n]


def _voxel_hash(vox: np.ndarray) -> np.ndarray:
    h = (vox[:, 0] * 73856093) ^ (vox[:, 1] * 19349663) ^ (vox[:, 2] * 83492791)
    return ((h >> 3) & 1023) / 1023.0


def _albedo(mat, face, pos, vox) -> np.ndarray:
    """Textured surface colour [N, 3] of hits with materials `mat`, faces `face`, positions `pos`."""
    axis = np.abs(face) - 1
    up = face == 3
    albedo = np.where(up[:, None], M.ROOF[mat], M.ALBEDO[mat])
    kind, gain = M.TEXTURE[mat], M.TEXTURE_GAIN[mat]
    # texture coordinates on the hit face: (x, y) on horizontal faces, (along wall, z) on walls
    a = np.where(axis == 0, pos[:, 1], pos[:, 0])
    b = np.where(axis == 2, pos[:, 1], pos[:, 2])
    tex = 0.6 * _texture(a, b, 3.0) + 0.4 * _texture(b + 37.0, a, 21.0)
    shade = 1.0 + 2.0 * gain * (tex - 0.5)
    foliage = kind == M.FOLIAGE
    shade = np.where(foliage, shade * (0.65 + 0.7 * _voxel_hash(vox)), shade)
    albedo = albedo * shade[:, None]
    facade = (kind == M.FACADE) & (axis < 2)
    if facade.any():  # windows: rows per storey, columns per bay, spacing by building style
        bay = 2.4 + (mat % 5) * 0.35
        storey = 3.0 + (mat % 3) * 0.3
        wz = (pos[:, 2] % storey) / storey
        wa = (a % bay) / bay
        window = facade & (pos[:, 2] > 1.5) & (wz > 0.35) & (wz < 0.8) & (wa > 0.2) & (wa < 0.8)
        glass = np.array([0.03, 0.045, 0.07]) * (0.7 + 0.9 * _texture(a, b, 0.7))[:, None]
        albedo = np.where(window[:, None], glass, albedo)
    return np.clip(albedo, 0.0, 1.0)


def _normals(face: np.ndarray) -> np.ndarray:
    n = np.zeros((face.shape[0], 3))
    rows = np.flatnonzero(face != 0)
    n[rows, np.abs(face[rows]) - 1] = np.sign(face[rows])
    n[face == 0, 2] = 1.0
    return n


def render(vol: Volume, calib: CameraCalib, cam: CameraSpec, light: Lighting, rng: np.random.Generator,
           supersample: int, blur_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """RGB image uint8 [H, W, 3] and depth float64 [H, W]: distance along the ray through each pixel
    centre to the first solid voxel (inf where the ray leaves the volume)."""
    W, H, s = cam.width, cam.height, supersample
    R, origin = calib.world_from_cam[:3, :3], calib.world_from_cam[:3, 3]
    lower, res = vol.lower, vol.res
    dirs = (G.pixel_rays(calib.K, W, H, s) @ R.T).reshape(-1, 3)  # [H·s·W·s, 3] world
    origins = np.broadcast_to(origin, dirs.shape)
    t, mat, face, vox = cast(vol.mat, lower, res, origins, dirs)
    hit = np.isfinite(t)
    ground_far = ~hit & (dirs[:, 2] < -1e-6)  # beyond the volume: open fields at the ground surface
    t_far = np.where(ground_far, (res - origin[2]) / np.minimum(dirs[:, 2], -1e-6), np.inf)
    surface = hit | ground_far
    t_surf = np.where(hit, t, t_far)
    pos = origin + dirs * np.where(surface, t_surf, 0.0)[:, None]
    face = np.where(ground_far, 3, face).astype(np.int64)
    normal = _normals(face)

    rgb = np.zeros(dirs.shape)
    idx = np.flatnonzero(hit)
    rgb[idx] = _albedo(mat[idx].astype(np.int64), face[idx], pos[idx], vox[idx])
    far = np.flatnonzero(ground_far)
    rgb[far] = M.FAR_GROUND * (0.8 + 0.4 * _texture(pos[far, 0], pos[far, 1], 0.8))[:, None]

    lit = np.ones(dirs.shape[0])
    if idx.size:  # cast shadows: a ray from each hit towards the sun
        s_org = pos[idx] + normal[idx] * (1e-3 * res)
        t_sh, *_ = cast(vol.mat, lower, res, s_org, np.broadcast_to(light.sun_dir, s_org.shape))
        lit[idx] = ~np.isfinite(t_sh)
    cos_sun = np.clip(normal @ light.sun_dir, 0.0, None) * lit
    ambient = light.sky_rgb[None, :] * (0.55 + 0.45 * normal[:, 2:3])
    radiance = rgb * (ambient + light.sun_rgb[None, :] * cos_sun[:, None])

    elevation = np.clip(dirs[:, 2], 0.0, 1.0) ** 0.6
    sky = light.horizon_rgb * (1 - elevation[:, None]) + light.zenith_rgb * elevation[:, None]
    sky = sky + light.sun_rgb * 0.3 * np.clip(dirs @ light.sun_dir, 0, 1)[:, None] ** 300
    haze = 1.0 - np.exp(-np.where(surface, t_surf, np.inf) / light.haze_distance)
    radiance = np.where(surface[:, None], radiance * (1 - haze[:, None]) + light.horizon_rgb * haze[:, None], sky)

    # camera: exposure and white balance per image, box filter, vignetting, gamma, noise
    exposure = np.exp(rng.normal(0.0, 0.18)) * 0.9
    wb = rng.uniform(0.94, 1.06, 3)
    img = (radiance * exposure * wb).reshape(H, s, W, s, 3).mean(axis=(1, 3))
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (H / 2)) ** 2
    img = img * (1.0 - 0.18 * r2)[..., None]
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    img = np.clip(img, 0, 1) ** (1 / 2.2)
    sigma = rng.uniform(0.006, 0.016)
    img = img + rng.normal(0.0, 1.0, img.shape) * (sigma * (0.5 + img))
    image = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)

    if s == 1:
        depth = np.where(hit, t, np.inf)
    else:
        centre = (G.pixel_rays(calib.K, W, H, 1) @ R.T).reshape(-1, 3)
        depth, *_ = cast(vol.mat, lower, res, np.broadcast_to(origin, centre.shape), centre)
    return image, depth.reshape(H, W)
