"""gymnasium wrapper and registration of the simulated G1 (``joyra/SimG1-<task>-<setting>``)."""

import string

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._joyra import SimG1, tasks


class SimG1Env(gym.Env):
    """The simulated G1 as a ``gymnasium.Env`` (observations and actions as ``SimG1``'s)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task="cup", setting="easy", image_size=64, wrist_cameras=False,
                 max_ticks=None, render_mode="rgb_array"):
        self.sim = SimG1(task, setting, image_size, wrist_cameras, "g1_gripper", max_ticks)
        self.render_mode = render_mode
        n = self.sim.action_dim
        self.action_space = spaces.Box(-10.0, 10.0, shape=(n,), dtype=np.float32)
        cams = {"head": spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)}
        if wrist_cameras:
            for c in ("left_wrist", "right_wrist"):
                cams[c] = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.observation_space = spaces.Dict({
            "images": spaces.Dict(cams),
            "state": spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32),
            "instruction": spaces.Text(max_length=512, charset=string.printable),
        })

    def reset(self, *, seed=None, options=None):
        """Start the episode of scene ``seed``; returns ``(obs, info)``."""
        super().reset(seed=seed)
        return self.sim.reset(seed=seed, options=options)

    def step(self, action):
        """One tick; returns ``(obs, reward, terminated, truncated, info)``."""
        return self.sim.step(np.asarray(action, dtype=np.float32))

    def render(self):
        """The head camera's image, uint8 (H, W, 3)."""
        return self.sim.render()


def register_all():
    """Register ``joyra/SimG1-<task>-<setting>`` for every task and setting."""
    for task in tasks():
        for setting in ("easy", "hard"):
            env_id = f"joyra/SimG1-{task}-{setting}"
            if env_id in gym.registry:
                continue
            gym.register(
                id=env_id,
                entry_point="joyra._gym:SimG1Env",
                kwargs={"task": task, "setting": setting},
            )
