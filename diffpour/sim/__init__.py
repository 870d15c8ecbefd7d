"""MuJoCo simulation of the dual-arm pouring task: assets, env, subtasks, expert, collection."""

import os

# Headless rendering: must be chosen before mujoco is first imported anywhere in the process.
os.environ.setdefault("MUJOCO_GL", "egl")
