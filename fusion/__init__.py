"""pivot-fusion: tactile state estimation and grip control for in-hand gravitational pivoting."""

__version__ = "0.1.0"
