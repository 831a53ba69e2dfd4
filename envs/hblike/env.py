"""The base gymnasium env of the HumanoidBench-like suite: robot, scene, reset, step, observation.

A task is a subclass that defines ``compute_reward`` (and, if it can fail, ``is_terminated``).
Tasks with terrain or objects (hurdles, stairs, ...) also override ``edit_spec``, which sees the
converted robot + floor spec before it is compiled; bodies it adds after the robot get their
joints' default positions in the "home" key (MuJoCo pads a shorter key qpos with qpos0), so reset
needs no change.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from envs.hblike import robot


class H1Env(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / (robot.TIMESTEP * robot.FRAME_SKIP))}

    reset_noise_scale = 0.01  # half-width of the uniform noise added to every qpos entry at reset

    def __init__(
        self,
        menagerie_path: str | os.PathLike | None = None,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        spec = robot.to_humanoidbench(robot.load_scene(menagerie_path))
        self.edit_spec(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.frame_skip = robot.FRAME_SKIP

        self._home_key = self.model.key(robot.HOME_KEY).id
        self._head = self.model.site("head").id
        self._torso = self.model.body("torso_link").id
        com_sensor = self.model.sensor(robot.COM_VELOCITY_SENSOR).id
        self._com_velocity = slice(self.model.sensor_adr[com_sensor], self.model.sensor_adr[com_sensor] + 3)
        self._ctrl_low, self._ctrl_high = self.model.actuator_ctrlrange.T.copy()

        # The policy acts in [-1, 1] per actuator; step() maps that onto each control range, so
        # one action scale fits every joint.
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(self.model.nu,), dtype=np.float32)
        obs_size = self.model.nq + self.model.nv
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_size,), dtype=np.float64)

        self.render_mode = render_mode
        self._render_size = (height, width)
        self._renderer: mujoco.Renderer | None = None  # made on the first render(): needs OpenGL

    # ----------------------------------------------------------------- task hooks (override)

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Adds the task's terrain or objects to the robot + floor spec. The plain scene by default."""

    def compute_reward(self) -> tuple[float, dict[str, float]]:
        """Reward of the current state and its named terms (returned in ``info``)."""
        raise NotImplementedError

    def is_terminated(self) -> bool:
        return False

    # ---------------------------------------------------------------- quantities for rewards

    def head_height(self) -> float:
        return float(self.data.site_xpos[self._head, 2])

    def torso_upright(self) -> float:
        """z-z entry of the torso link's rotation matrix: 1 upright, 0 lying, -1 upside down."""
        return float(self.data.xmat[self._torso, 8])

    def pelvis_height(self) -> float:
        return float(self.data.qpos[2])

    def com_velocity(self) -> np.ndarray:
        """World-frame linear velocity of the robot's centre of mass (x, y, z)."""
        return self.data.sensordata[self._com_velocity].copy()

    def actuator_forces(self) -> np.ndarray:
        return self.data.actuator_force.copy()

    # ------------------------------------------------------------------------ gymnasium API

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        unit = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return self._ctrl_low + (unit + 1.0) * 0.5 * (self._ctrl_high - self._ctrl_low)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetDataKeyframe(self.model, self.data, self._home_key)
        # Noise on every entry, the free joint's quaternion included (MuJoCo normalises quaternions
        # when it computes poses and integrates), so episodes start from slightly different poses;
        # velocities start at zero.
        noise = self.reset_noise_scale
        self.data.qpos[:] += self.np_random.uniform(-noise, noise, size=self.model.nq)
        mujoco.mj_forward(self.model, self.data)
        return self._observation(), {}

    def step(self, action: np.ndarray):
        self.data.ctrl[:] = self.action_to_ctrl(action)
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        # Like HumanoidBench (gymnasium's MujocoEnv) no extra mj_forward here: positions-derived
        # quantities (sites, xmat, sensors) are those MuJoCo computed at the start of the last
        # 2 ms substep. One more forward pass per step would cost about a tenth more time.
        reward, terms = self.compute_reward()
        terminated = self.is_terminated()
        # Truncation is gymnasium's TimeLimit's job (max_episode_steps at registration).
        return self._observation(), reward, terminated, False, terms

    def _observation(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel])

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._make_renderer()
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def _make_renderer(self) -> None:
        height, width = self._render_size
        self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        # A camera that follows the pelvis from the front-left, so a walking robot stays in view.
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self._camera.trackbodyid = self.model.body("pelvis").id
        self._camera.distance = 4.0
        self._camera.azimuth = 135.0
        self._camera.elevation = -15.0

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
