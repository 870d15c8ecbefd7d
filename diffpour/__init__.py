"""diffpour: force- and vision-guided diffusion policies for dual-arm pouring."""

import os

# MuJoCo picks its OpenGL backend when it is first imported, and any diffpour module may be
# the first to import it: headless EGL unless the user chose a backend. This is the one place
# that sets it; every diffpour import runs it first.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
