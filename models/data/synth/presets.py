"""Benchmark presets (docs/ARCHITECTURE.md §3): image size, ego grid, world voxel size and swarm defaults."""

from __future__ import annotations

from dataclasses import dataclass

from mcop_edge.runtime.grid import EgoGrid

RIGS = ("oblique", "five")


@dataclass(frozen=True)
class SynthPreset:
    """Everything that fixes the size and look of a generated benchmark."""

    name: str
    image_size: dict  # rig -> (width, height) of every camera
    grid: EgoGrid  # ego label grid
    world_res: float  # metres per voxel of the scene volume that images and labels are cast from
    world_extent: float  # side of the square scene in metres (centred on the world origin)
    scenes: int  # default number of scenes
    frames: int  # default frames per scene
    frame_dt: float = 0.5  # seconds between frames
    hfov_deg: float = 80.0  # horizontal field of view of the oblique camera
    hfov_five_deg: float = 90.0  # horizontal field of view of each camera of the five rig
    supersample: int = 1  # rays per pixel along each axis for the image (depth uses pixel centres)
    blur_sigma: float = 0.6  # optical blur of the lens, pixels
    image_format: str = "jpg"  # jpg or png
    jpeg_quality: int = 92
    altitude_range: tuple[float, float] = (45.0, 65.0)  # UAV height above ground in metres

    def default_uavs(self, rig: str) -> int:
        """4 UAVs for the Air-Co-Pred-like oblique rig, 5 for the UAV3D-like five-camera rig."""
        return 5 if rig == "five" else 4


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset(
        name="tiny",
        image_size={"oblique": (256, 128), "five": (256, 144)},
        grid=EgoGrid(shape=(64, 64, 16), voxel_size=(1.5625, 1.5625, 1.6)),
        world_res=0.5,
        world_extent=340.0,
        scenes=50,
        frames=10,
    ),
    "paper": SynthPreset(
        name="paper",
        image_size={"oblique": (1600, 900), "five": (800, 450)},
        grid=EgoGrid(shape=(250, 250, 64), voxel_size=(0.4, 0.4, 0.4)),
        world_res=0.4,
        world_extent=280.0,
        scenes=100,
        frames=20,
    ),
}


def get_preset(name: str) -> SynthPreset:
    """The preset called `name`, or a ValueError listing the known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
