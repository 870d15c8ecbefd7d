"""diffpour: force- and vision-guided diffusion policies for dual-arm pouring."""

__version__ = "0.1.0"
