"""MuJoCo simulation of the dual-arm pouring task: assets, env, subtasks, expert, collection.

Headless rendering (``MUJOCO_GL=egl`` unless set) is chosen in ``diffpour/__init__.py``, which
runs before any module of this package.
"""
