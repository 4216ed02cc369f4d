"""Drone-side services and the `mcop-edge` command line."""
