"""The pouring simulator as a ``gymnasium.Env``, registered as ``diffpour/DualArmPouring-v0``.

``PouringGymEnv`` holds a :class:`~diffpour.sim.pouring_env.PouringEnv` and changes none of
its physics, resets or step outputs; it adds what gymnasium's agents and wrappers expect:

- ``observation_space``: a ``spaces.Dict`` of PouringEnv's observation keys (the configured
  cameras as uint8 (H, W, 3) in [0, 255], ``robot_state``, ``joint_torque``, ``ee_wrench``,
  ``object_state`` float32, ``timestamp`` float64). The one change of form: ``timestamp``,
  a Python float in PouringEnv, is returned as a float64 array of shape (1,).
- ``action_space``: Box(16,) float32, the 14 joint targets within the model's joint ranges
  (left A1..A7, right A1..A7 [rad]), then the two gripper commands in [0, 1]. An action
  outside it is clipped into it by PouringEnv, as the robot's controller would; an action of
  the wrong shape, or with NaN or Inf, raises ``ValueError``. The joint speed limits
  (``JOINT_SPEED_LIMITS``) are not part of the space and are not enforced.
- ``reset(seed=..., options=None)`` returns ``(obs, info)``, ``info`` being PouringEnv's
  ground truth at the reset. An integer seed resets PouringEnv with that seed, so the
  episode is the one ``PouringEnv.reset(seed=seed)`` gives; ``seed=None`` draws the episode's
  seed from the env's ``np_random``, so that ``reset(seed=s)`` followed by unseeded resets
  repeats (gymnasium's convention; PouringEnv alone draws fresh entropy).
- ``render()`` (``render_mode="rgb_array"``) returns the top camera (``camera_0``) at the
  configured image size, whether or not ``camera_0`` is among the observed cameras.

Keyword arguments of the constructor (and of ``gymnasium.make``) are PouringEnvConfig fields
(``cameras``, ``image_size``, ``max_steps``, ...). PouringEnv truncates at its own
``max_steps``; the registration's ``max_episode_steps`` is the config's default (1500).
Registration happens on ``import diffpour.sim.gym_env`` (gymnasium 1.x loads no plugin entry
points), or inside ``gymnasium.make("diffpour.sim.gym_env:diffpour/DualArmPouring-v0")``.
The rollouts of ``diffpour.env_runner.sim_pouring_runner`` keep driving PouringEnv in their
own worker processes; they do not go through this class.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from diffpour.common.schema import EE_WRENCH_DIM
from diffpour.sim.pouring_env import PouringEnv, PouringEnvConfig

ENV_ID = "diffpour/DualArmPouring-v0"
TOP_CAMERA = "camera_0"


class PouringGymEnv(gymnasium.Env):
    """Gymnasium API over :class:`PouringEnv`; see the module docstring for the spaces."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": PouringEnvConfig().control_hz}

    def __init__(self, render_mode: str | None = None, config: PouringEnvConfig | None = None,
                 **overrides: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"PouringGymEnv: render_mode expected one of "
                             f"{self.metadata['render_modes']} or None, found {render_mode!r}")
        self.render_mode = render_mode
        self.pouring_env = PouringEnv(config, **overrides)
        cfg = self.pouring_env.config
        self.metadata = {**type(self).metadata, "render_fps": float(cfg.control_hz)}
        self.observation_space = self._observation_space()
        self.action_space = self._action_space()

    # -- spaces ----------------------------------------------------------------------------
    def _observation_space(self) -> spaces.Dict:
        env = self.pouring_env
        h, w = env.config.image_size
        obs: dict[str, spaces.Space] = {
            cam: spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8) for cam in env.config.cameras
        }
        # Joint angles are not bounded by the joint ranges: MuJoCo's limits are soft.
        n_joints = len(env.arm_qpos)
        low = np.concatenate([np.full(n_joints, -np.inf), np.zeros(len(env.grip_act))])
        high = np.concatenate([np.full(n_joints, np.inf), np.ones(len(env.grip_act))])
        obs["robot_state"] = spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                        dtype=np.float32)
        for key, dim in (("joint_torque", len(env.arm_dof)), ("ee_wrench", EE_WRENCH_DIM),
                         ("object_state", env.object_state().shape[0])):
            obs[key] = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        obs["timestamp"] = spaces.Box(0.0, np.inf, shape=(1,), dtype=np.float64)
        return spaces.Dict(obs)

    def _action_space(self) -> spaces.Box:
        env = self.pouring_env
        # The ranges PouringEnv clips joint targets to, and the gripper commands' [0, 1].
        jr = env.model.jnt_range[env.model.actuator_trnid[env.arm_act, 0]]
        n_grip = len(env.grip_act)
        low = np.concatenate([jr[:, 0], np.zeros(n_grip)]).astype(np.float32)
        high = np.concatenate([jr[:, 1], np.ones(n_grip)]).astype(np.float32)
        return spaces.Box(low, high, dtype=np.float32)

    def _convert(self, obs: dict) -> dict:
        out = dict(obs)
        out["timestamp"] = np.array([obs["timestamp"]], dtype=np.float64)
        return out

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"PouringGymEnv.reset: no options are defined, found "
                             f"{sorted(options)}")
        if seed is None:
            seed = int(self.np_random.integers(0, 2**63 - 1))
        obs = self.pouring_env.reset(seed=int(seed))
        return self._convert(obs), self.pouring_env.info()

    def step(self, action):
        obs, reward, terminated, truncated, info = self.pouring_env.step(action)
        return self._convert(obs), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "PouringGymEnv.render: no render_mode was given; "
                "construct it with render_mode='rgb_array'"
            )
            return None
        return self.pouring_env.render(TOP_CAMERA)

    def close(self) -> None:
        self.pouring_env.close()
        super().close()


def register_env() -> None:
    """Registers ``diffpour/DualArmPouring-v0`` with gymnasium (once; repeated calls are no-ops)."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=ENV_ID,
        entry_point=f"{__name__}:PouringGymEnv",
        max_episode_steps=PouringEnvConfig().max_steps,
    )


register_env()
