"""Procedural multi-UAV occupancy benchmark: towns, swarms, ray-cast images and Occ3D-style labels."""

GENERATOR_NAME = "mcop-edge-synth"
GENERATOR_VERSION = "1.0"
