"""Stage I: reconstructors from sparse measurements and partial geometry to a belief."""

from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import Reconstructor, available_reconstructors, make_reconstructor, register_reconstructor

__all__ = [
    "Belief",
    "Observation",
    "Reconstructor",
    "available_reconstructors",
    "make_reconstructor",
    "register_reconstructor",
]
