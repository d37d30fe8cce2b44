"""cage: visuomotor diffusion policies (CAGE, Diffusion Policy, RISE-lite) for robot manipulation."""

__version__ = "0.1.0"
