"""mcop-edge: multi-UAV collaborative 3D occupancy prediction on the edge (MCOP, ICCV 2025)."""

__version__ = "0.1.0"
