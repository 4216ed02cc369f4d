"""Serve configuration (file, environment, flags) and image preprocessing with intrinsics kept exact."""

import cv2
import numpy as np
import pytest

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.images import ImageError, decode_image, fit_to_model, scale_intrinsics
from mcop_edge.service.config import ConfigError, load_config


def test_file_then_environment_then_flags(tmp_path):
    f = tmp_path / "uav.toml"
    f.write_text('uav_id = 3\nport = 9000\npeers = ["http://a:1"]\n[[cameras]]\nname = "front"\nhfov_deg = 70.0\n')
    cfg = load_config(str(f), env={"MCOP_EDGE_PORT": "9100", "MCOP_EDGE_PEERS": "http://b:2,http://c:3"},
                      uav_id=None, deadline_ms=80.0)
    assert (cfg.uav_id, cfg.port, cfg.peers, cfg.deadline_ms) == (3, 9100, ("http://b:2", "http://c:3"), 80.0)
    assert cfg.cameras[0].hfov_deg == 70.0
    assert load_config(str(f), env={}, port=9200).port == 9200
    for text, message in (("uav_id = 'x'\n", "bad setting|must be"), ("colour = 1\n", "unknown setting"),
                          ("peers = ['ftp://x']\n", "not an http"), ("port = 0\n", "port must be"), ("[[x\n", "TOML")):
        f.write_text(text)
        with pytest.raises(ConfigError, match=message):
            load_config(str(f), env={})
    with pytest.raises(ConfigError, match="must be an integer"):
        load_config(None, env={"MCOP_EDGE_PORT": "eighty"})
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(str(tmp_path / "missing.toml"), env={})


def test_resize_and_crop_keep_projections_exact():
    K = G.intrinsics(640, 400, np.radians(80))
    img = np.random.default_rng(0).integers(0, 255, (400, 640, 3), dtype=np.uint8)
    out, K2 = fit_to_model(img, K, (256, 128))  # scale 0.4 to cover (256 × 160), crop 16 rows top and bottom
    assert out.shape == (128, 256, 3)
    point = np.array([3.0, -1.0, 20.0])  # camera frame
    uv = (K @ point)[:2] / point[2]
    uv2 = (K2 @ point)[:2] / point[2]
    assert np.allclose(uv2, (uv + 0.5) * 0.4 - 0.5 - [0, 16])
    assert np.allclose(scale_intrinsics(K, (640, 400), (640, 400)), K)


def test_decode_refuses_what_is_not_an_image_or_too_large():
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    assert decode_image(png.tobytes()).shape == (8, 8, 3)
    for data, message in ((b"", "empty"), (b"GIF89a....", "not a JPEG or PNG"), (png.tobytes()[:40], "corrupt"),
                          (b"\xff\xd8\xff" + b"\0" * 100, "corrupt")):
        with pytest.raises(ImageError, match=message):
            decode_image(data)
    bomb = bytearray(png.tobytes())
    bomb[16:24] = (100000).to_bytes(4, "big") * 2  # IHDR claims 100000 × 100000
    with pytest.raises(ImageError, match="pixels exceeds"):
        decode_image(bytes(bomb))
    with pytest.raises(ImageError, match="bytes exceeds"):
        decode_image(png.tobytes(), max_bytes=10)
