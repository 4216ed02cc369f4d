"""Drone-side code without torch: geometry, grids, metrics (and later the engine and codec)."""
