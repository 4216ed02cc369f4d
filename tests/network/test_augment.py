"""Augmentation keeps images and calibration consistent."""

import numpy as np

from mcop_edge.models.data.augment import AugmentConfig, augment_camera, grid_mask, scale_crop
from mcop_edge.runtime import geometry as G


def test_scale_crop_moves_a_projected_point_with_the_image():
    K = G.intrinsics(64, 32, 1.2)
    img = np.zeros((32, 64, 3), np.uint8)
    img[10:13, 40:43] = 255  # a bright 3x3 blob centred at pixel (41, 11)
    out, K2 = scale_crop(img, K, 1.25, (5, 2))
    p = np.linalg.inv(K) @ np.array([41.0, 11.0, 1.0])  # the ray of the blob's centre
    u, v, w = K2 @ p
    ys, xs = np.nonzero(out[..., 0] > 128)
    assert abs(u / w - xs.mean()) < 0.6 and abs(v / w - ys.mean()) < 0.6


def test_identity_scale_crop_changes_nothing():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)
    K = G.intrinsics(64, 32, 1.2)
    out, K2 = scale_crop(img, K, 1.0, (0, 0))
    assert np.array_equal(out, img) and np.allclose(K2, K)


def test_grid_mask_zeroes_part_of_the_image():
    img = np.full((64, 128, 3), 200, np.uint8)
    out = grid_mask(img, np.random.default_rng(1), 0.4)
    share = (out == 0).all(-1).mean()
    assert 0.05 < share < 0.4


def test_augment_camera_returns_same_size_and_dtype():
    img = np.full((32, 64, 3), 100, np.uint8)
    out, K = augment_camera(img, G.intrinsics(64, 32, 1.2), np.random.default_rng(2), AugmentConfig())
    assert out.shape == img.shape and out.dtype == np.uint8 and K.shape == (3, 3)
