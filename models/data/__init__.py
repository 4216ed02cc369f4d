"""Datasets: the synthetic multi-UAV benchmark (`synth`) and readers returning `SwarmFrame`s."""

from .frame import SwarmFrame
from .reader import SynthDataset

__all__ = ["SwarmFrame", "SynthDataset"]
