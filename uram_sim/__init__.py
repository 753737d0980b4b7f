"""uram-sim: a physics-simulated drone gym for active 3D radio-map reconstruction."""

__version__ = "0.1.0"
