"""Sim-to-sim for MuJoCo Playground's T1JoystickFlatTerrain: the task stepped in plain MuJoCo.

:class:`T1MujocoSim` steps one T1 on the CPU with ``mujoco.MjData`` and ``mujoco.mj_step`` (no
JAX), with the task's control and its actor observation built in numpy, so that a policy trained
in Playground (MJX) can be run in a second simulator before it goes near a robot.
:func:`compare` runs episodes with random velocity commands in both and reports survival time
and velocity-tracking error side by side: the sim-to-sim gap.

What is copied from Playground (``mujoco_playground/_src/locomotion/t1/joystick.py``) and how:

- The model: Playground's own ``MjModel`` of the task (``env.mj_model``: the scene XML with its
  ``opt.timestep = sim_dt`` and ``ccd_iterations = 10``), so the PD gains (position actuators,
  kp 10-50 per joint class, ctrlrange = joint range), joint damping, armature, friction loss,
  actuator force limits, solver iterations and the Euler integrator are the same by construction.
- Control: ``ctrl = default_pose + action * action_scale`` (``_default_pose``: the "home"
  keyframe's joint angles; ``action_scale`` 1.0), held for ``n_substeps`` = ctrl_dt / sim_dt =
  0.02 / 0.002 = 10 physics steps. Actions are clipped to [-1, 1] first, as envs/playground.py does.
- The actor observation (85 values, :data:`OBS_LAYOUT`): the imu's velocimeter and gyro, gravity
  in the imu frame (``site_xmat[imu].T @ [0, 0, -1]``), the command, joint angles minus the default
  pose, joint velocities, the *previous* action and the gait phase's cos and sin. It is built as
  Playground builds it after a step: sensors and site frames from the last substep's
  ``mj_forward`` (as ``mj_step``/``mjx.step`` leave them: computed before the last integration),
  joint angles and velocities after it; the last action and the phase are the values from before
  this step's update (the observation after action a_t holds a_{t-1}). Uniform noise of
  ``noise_config.level * scale`` is added to five of its parts, as in Playground (0: none).
- Bookkeeping: the phase advances by ``2 pi ctrl_dt f`` (f ~ U(1.25, 1.75) per episode), wrapped to
  [-pi, pi), and is held at pi while the command is (near) zero; the command is resampled after
  500 steps; a T1 whose imu z axis points down (``upvector`` z < 0) or whose state is NaN has fallen.
- Reset: the "home" pose moved by U(-0.5, 0.5) in x and y, turned by U(-3.14, 3.14) in yaw, joint
  angles scaled by U(0.5, 1.5), base velocities U(-0.5, 0.5), ctrl = the joint angles; the command
  from the task's ranges, zero with probability 0.1.

Not modelled: push perturbations (off in this project's runs unless --push-perturbations), domain
randomisation, and the task's reward (the comparison reports tracking errors, not returns).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

SUPPORTED_TASKS = ("T1JoystickFlatTerrain",)

# The actor observation of T1JoystickFlatTerrain ("state" in Playground's _get_obs), in order.
OBS_LAYOUT: tuple[tuple[str, int], ...] = (
    ("local_linvel", 3),  # imu velocimeter, m/s (noise: linvel)
    ("gyro", 3),  # imu gyro, rad/s (noise: gyro)
    ("gravity", 3),  # unit gravity in the imu frame (noise: gravity)
    ("command", 3),  # commanded vx, vy (m/s), yaw rate (rad/s)
    ("joint_pos_minus_default", 23),  # qpos[7:] - default pose, rad (noise: joint_pos)
    ("joint_vel", 23),  # qvel[6:], rad/s (noise: joint_vel)
    ("last_action", 23),  # the action before the latest one, in [-1, 1]
    ("gait_phase_cos", 2),  # cos of the left/right gait phase
    ("gait_phase_sin", 2),
)
NUM_OBS = sum(size for _, size in OBS_LAYOUT)
# Where, in the critic's observation ("privileged_state"), the noise-free values of the noisy actor
# parts sit: after the 85 actor values come gyro (3), accelerometer (3), gravity (3), linvel (3),
# global angular velocity (3), joint angles minus the default pose (23), joint velocities (23), ...
PRIVILEGED_GYRO = slice(85, 88)
PRIVILEGED_GRAVITY = slice(91, 94)
PRIVILEGED_LINVEL = slice(94, 97)
PRIVILEGED_JOINT_POS = slice(100, 123)
PRIVILEGED_JOINT_VEL = slice(123, 146)


def playground_noise_free(obs: np.ndarray, critic_obs: np.ndarray) -> np.ndarray:
    """Playground's actor observation without its noise, from its actor and critic observations
    ([..., 85] and [..., 180]): the noisy parts from their noise-free copies in the critic's."""
    return np.concatenate([critic_obs[..., PRIVILEGED_LINVEL], critic_obs[..., PRIVILEGED_GYRO],
                           critic_obs[..., PRIVILEGED_GRAVITY], obs[..., 9:12], critic_obs[..., PRIVILEGED_JOINT_POS],
                           critic_obs[..., PRIVILEGED_JOINT_VEL], obs[..., 58:85]], axis=-1)

# Constants of Playground's T1 joystick reset and step (literals in joystick.py, not in its config).
GAIT_FREQ_RANGE = (1.25, 1.75)  # Hz
RESET_XY = 0.5  # m, +-
RESET_YAW = 3.14  # rad, +-
RESET_JOINT_SCALE = (0.5, 1.5)
RESET_BASE_VEL = 0.5  # +-, each of the 6 base velocities
ZERO_COMMAND_PROBABILITY = 0.1
COMMAND_RESAMPLE_STEPS = 500
PHASE_HOLD_NORM = 0.01  # command norm at or below which the phase is held at pi


class Sim2SimError(ValueError):
    """A task or policy the sim-to-sim cannot run; the message says what to do instead."""


def check_supported(task: str, source: str = "the policy") -> None:
    if task not in SUPPORTED_TASKS:
        raise Sim2SimError(
            f"sim-to-sim supports {', '.join(SUPPORTED_TASKS)} only; {source} is for {task}. "
            "Run it in its own env with scripts/play.py instead, or pass a policy trained on "
            f"{SUPPORTED_TASKS[0]}"
        )


@dataclasses.dataclass
class T1Control:
    """What the task's control and observation need, read from Playground's env object."""

    default_pose: np.ndarray  # [23], the "home" keyframe's joint angles
    init_qpos: np.ndarray  # [30], the "home" keyframe
    action_scale: float
    ctrl_dt: float
    sim_dt: float
    n_substeps: int
    episode_length: int  # control steps
    noise_level: float
    noise_scales: dict[str, float]  # joint_pos, joint_vel, gravity, linvel, gyro
    command_ranges: dict[str, tuple[float, float]]  # lin_vel_x, lin_vel_y, ang_vel_yaw
    joint_names: list[str]  # of the actuated joints, in action order

    @classmethod
    def of(cls, playground_env) -> T1Control:
        """From a Playground T1 joystick env (``PlaygroundVecEnv.playground_env``)."""
        import mujoco

        config = playground_env._config
        model = playground_env.mj_model
        joints = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[i, 0]))
                  for i in range(model.nu)]
        return cls(
            default_pose=np.asarray(playground_env._default_pose, dtype=np.float64),
            init_qpos=np.asarray(playground_env._init_q, dtype=np.float64),
            action_scale=float(config.action_scale),
            ctrl_dt=float(playground_env.dt),
            sim_dt=float(playground_env.sim_dt),
            n_substeps=int(playground_env.n_substeps),
            episode_length=int(config.episode_length),
            noise_level=float(config.noise_config.level),
            noise_scales={key: float(value) for key, value in config.noise_config.scales.items()},
            command_ranges={key: (float(config[key][0]), float(config[key][1]))
                            for key in ("lin_vel_x", "lin_vel_y", "ang_vel_yaw")},
            joint_names=joints,
        )

    def gains(self, model) -> dict[str, list[float]]:
        """The PD loop as the model has it: kp of each position actuator, the joint damping (the
        D term: the actuators have kv 0) and the actuator force limits, per joint in action order."""
        dofs = [int(model.jnt_dofadr[model.actuator_trnid[i, 0]]) for i in range(model.nu)]
        return {"kp": model.actuator_gainprm[:, 0].tolist(), "damping": model.dof_damping[dofs].tolist(),
                "force_limit": model.jnt_actfrcrange[model.actuator_trnid[:, 0], 1].tolist()}


def load_playground_env(menagerie_path: str | os.PathLike | None = None, *, noise: bool = True,
                        episode_length: int | None = None):
    """Playground's T1JoystickFlatTerrain env object as this project configures it (pushes off),
    for its model and constants; builds no JAX computation. ``noise=False`` turns the observation
    noise off (noise_config.level 0)."""
    from mujoco_playground import registry

    from envs.playground import _point_playground_at_menagerie, task_config

    name = SUPPORTED_TASKS[0]
    config = task_config(name, episode_length=episode_length)
    if not noise:
        config.noise_config.level = 0.0
    _point_playground_at_menagerie(name, menagerie_path)
    return registry.load(name, config=config)


def _sensor(model, name: str) -> slice:
    sensor = model.sensor(name)
    start = int(model.sensor_adr[sensor.id])
    return slice(start, start + int(model.sensor_dim[sensor.id]))


class T1MujocoSim:
    """One T1 in plain MuJoCo with T1JoystickFlatTerrain's control, observation and termination."""

    def __init__(self, model, control: T1Control, seed: int = 0, noise: bool = True):
        """``noise=False``: observations without the task's noise, whatever its noise level."""
        import mujoco

        self.mujoco = mujoco
        self.model = copy.deepcopy(model)
        self.data = mujoco.MjData(self.model)
        self.control = control
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.num_actions = int(self.model.nu)
        if self.num_actions != len(control.default_pose):
            raise Sim2SimError(f"model has {self.num_actions} actuators, the task's default pose "
                               f"{len(control.default_pose)} joints")
        self._linvel = _sensor(self.model, "local_linvel")
        self._gyro = _sensor(self.model, "gyro")
        self._upvector = _sensor(self.model, "upvector")
        self._imu = self.model.site("imu").id
        self.command = np.zeros(3)
        self.last_action = np.zeros(self.num_actions)
        self.phase = np.array([0.0, math.pi])
        self.phase_dt = 0.0
        self.steps = 0  # since the last command sample (Playground's info["step"])

    @classmethod
    def from_playground(cls, playground_env, seed: int = 0, noise: bool = True) -> T1MujocoSim:
        return cls(playground_env.mj_model, T1Control.of(playground_env), seed, noise)

    # --- commands, reset ---

    def sample_command(self) -> np.ndarray:
        ranges = self.control.command_ranges
        command = np.array([self.rng.uniform(*ranges["lin_vel_x"]), self.rng.uniform(*ranges["lin_vel_y"]),
                            self.rng.uniform(*ranges["ang_vel_yaw"])])
        return np.zeros(3) if self.rng.random() < ZERO_COMMAND_PROBABILITY else command

    def reset(self, command: Sequence[float] | None = None) -> np.ndarray:
        """A new episode from the task's randomised start (and the given command, or a random one)."""
        mujoco, rng = self.mujoco, self.rng
        qpos = self.control.init_qpos.copy()
        qpos[0:2] += rng.uniform(-RESET_XY, RESET_XY, 2)
        yaw_quat, turned = np.zeros(4), np.zeros(4)
        mujoco.mju_axisAngle2Quat(yaw_quat, np.array([0.0, 0.0, 1.0]), rng.uniform(-RESET_YAW, RESET_YAW))
        mujoco.mju_mulQuat(turned, qpos[3:7], yaw_quat)
        qpos[3:7] = turned
        qpos[7:] *= rng.uniform(*RESET_JOINT_SCALE, self.num_actions)
        qvel = np.zeros(self.model.nv)
        qvel[0:6] = rng.uniform(-RESET_BASE_VEL, RESET_BASE_VEL, 6)
        gait_freq = rng.uniform(*GAIT_FREQ_RANGE)
        return self.set_state(qpos, qvel, ctrl=qpos[7:],
                              command=self.sample_command() if command is None else command,
                              phase_dt=2 * math.pi * self.control.ctrl_dt * gait_freq)

    def set_state(self, qpos, qvel, *, ctrl=None, command, phase_dt: float, phase=(0.0, math.pi),
                  last_action=None, steps: int = 0, qacc_warmstart=None) -> np.ndarray:
        """Puts the robot in the given state (mj_forward) and returns the observation of it, as a
        reset does; the rest of Playground's per-episode state comes as keywords."""
        mujoco, data = self.mujoco, self.data
        mujoco.mj_resetData(self.model, data)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        data.ctrl[:] = qpos[7:] if ctrl is None else ctrl
        if qacc_warmstart is not None:
            data.qacc_warmstart[:] = qacc_warmstart
        mujoco.mj_forward(self.model, data)
        self.command = np.asarray(command, dtype=np.float64).copy()
        self.phase = np.asarray(phase, dtype=np.float64).copy()
        self.phase_dt = float(phase_dt)
        self.last_action = np.zeros(self.num_actions) if last_action is None else np.asarray(last_action, float).copy()
        self.steps = int(steps)
        return self.observation()

    # --- the observation ---

    def observation(self, noise: bool | None = None) -> np.ndarray:
        """The actor observation of the current MjData (float32 [85]), with the task's noise unless
        ``noise`` (default: the sim's) is False or the task's noise level is 0."""
        noise = self.noise if noise is None else noise
        data, control = self.data, self.control
        parts = {
            "linvel": data.sensordata[self._linvel].copy(),
            "gyro": data.sensordata[self._gyro].copy(),
            "gravity": data.site_xmat[self._imu].reshape(3, 3).T @ np.array([0.0, 0.0, -1.0]),
            "joint_pos": data.qpos[7:].copy(),
            "joint_vel": data.qvel[6:].copy(),
        }
        if noise and control.noise_level > 0:
            for key, value in parts.items():
                value += (2 * self.rng.random(value.shape) - 1) * control.noise_level * control.noise_scales[key]
        obs = np.concatenate([
            parts["linvel"], parts["gyro"], parts["gravity"], self.command,
            parts["joint_pos"] - control.default_pose, parts["joint_vel"], self.last_action,
            np.cos(self.phase), np.sin(self.phase),
        ])
        return obs.astype(np.float32)

    def tracking(self) -> tuple[float, float]:
        """(|command vx,vy - local vx,vy| in m/s, |command yaw rate - gyro z| in rad/s), noise-free."""
        linvel, gyro = self.data.sensordata[self._linvel], self.data.sensordata[self._gyro]
        return float(np.linalg.norm(self.command[:2] - linvel[:2])), float(abs(self.command[2] - gyro[2]))

    def fallen(self) -> bool:
        data = self.data
        return bool(data.sensordata[self._upvector][2] < 0.0 or np.isnan(data.qpos).any()
                    or np.isnan(data.qvel).any())

    # --- the step ---

    def step(self, action: Sequence[float]) -> tuple[np.ndarray, bool, tuple[float, float]]:
        """One control step: PD targets from ``action`` (clipped to [-1, 1]) for n_substeps physics
        steps. Returns (observation, fallen, tracking errors), in Playground's order: the
        observation holds the command, last action and phase from before this step's update."""
        mujoco, data, control = self.mujoco, self.data, self.control
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.num_actions), -1.0, 1.0)
        data.ctrl[:] = control.default_pose + action * control.action_scale
        for _ in range(control.n_substeps):
            mujoco.mj_step(self.model, data)
        obs = self.observation()
        fallen = self.fallen()
        tracking = self.tracking()
        self.steps += 1
        phase = np.fmod(self.phase + self.phase_dt + math.pi, 2 * math.pi) - math.pi
        self.phase = phase if np.linalg.norm(self.command) > PHASE_HOLD_NORM else np.full(2, math.pi)
        self.last_action = action
        if self.steps > COMMAND_RESAMPLE_STEPS:
            self.command = self.sample_command()
        if fallen or self.steps > COMMAND_RESAMPLE_STEPS:
            self.steps = 0
        return obs, fallen, tracking


# ----------------------------------------------------------------------------------------------
# The side-by-side comparison
# ----------------------------------------------------------------------------------------------

Policy = Callable[[np.ndarray], np.ndarray]  # observations [N, 85] float32 -> actions [N, 23]


@dataclasses.dataclass
class Episode:
    length: int  # control steps
    fell: bool
    lin_vel_error: float  # mean over the episode's steps, m/s
    yaw_rate_error: float  # rad/s


def summarise(episodes: list[Episode], ctrl_dt: float, episode_length: int) -> dict[str, float]:
    lengths = np.array([e.length for e in episodes], dtype=float)
    return {
        "episodes": len(episodes),
        "survival_s_mean": float(lengths.mean() * ctrl_dt),
        "survival_s_min": float(lengths.min() * ctrl_dt),
        "falls": int(sum(e.fell for e in episodes)),
        "lin_vel_error_mean": float(np.mean([e.lin_vel_error for e in episodes])),
        "yaw_rate_error_mean": float(np.mean([e.yaw_rate_error for e in episodes])),
        "episode_s": episode_length * ctrl_dt,
    }


def run_mjx(env, policy: Policy) -> tuple[list[Episode], list[dict[str, np.ndarray]]]:
    """One episode in each env of a T1JoystickFlatTerrain PlaygroundVecEnv, with Playground's random
    commands. Returns the episodes and each one's start (qpos, qvel, ctrl, command, phase_dt), so
    that the plain-MuJoCo episodes can start where these did."""
    import jax
    import torch

    obs, _ = env.reset()
    obs = obs.cpu()
    state = jax.device_get(env.env_state)
    starts = [{"qpos": state.data.qpos[i], "qvel": state.data.qvel[i], "ctrl": state.data.ctrl[i],
               "command": state.info["command"][i], "phase_dt": float(np.ravel(state.info["phase_dt"][i])[0])}
              for i in range(env.num_envs)]
    n = env.num_envs
    finished = np.zeros(n, dtype=bool)
    lengths, fell = np.zeros(n, dtype=int), np.zeros(n, dtype=bool)
    lin_sum, yaw_sum = np.zeros(n), np.zeros(n)
    for _ in range(env.max_episode_length):
        actions = np.asarray(policy(obs.numpy()), dtype=np.float32).reshape(n, env.num_actions)
        obs, _, dones, infos = env.step(torch.from_numpy(actions).to(env.device))
        obs = obs.cpu()
        final_obs, final_critic = infos["final_obs"].cpu().numpy(), infos["final_critic_obs"].cpu().numpy()
        running = ~finished
        command = final_obs[:, 9:12]
        lin = np.linalg.norm(command[:, :2] - final_critic[:, PRIVILEGED_LINVEL][:, :2], axis=1)
        yaw = np.abs(command[:, 2] - final_critic[:, PRIVILEGED_GYRO][:, 2])
        lin_sum += np.where(running, lin, 0.0)
        yaw_sum += np.where(running, yaw, 0.0)
        lengths += running
        done = dones.cpu().numpy() & running
        fell |= done & ~infos["time_outs"].cpu().numpy()
        finished |= done
        if finished.all():
            break
    episodes = [Episode(int(lengths[i]), bool(fell[i]), float(lin_sum[i] / lengths[i]), float(yaw_sum[i] / lengths[i]))
                for i in range(n)]
    return episodes, starts


def run_mujoco(sim: T1MujocoSim, policy: Policy, episode_length: int,
               starts: Sequence[dict[str, np.ndarray]] | None = None, episodes: int | None = None) -> list[Episode]:
    """Episodes in plain MuJoCo: from the given starts (``run_mjx``'s), else ``episodes`` random ones."""
    results = []
    for start in (starts if starts is not None else [None] * int(episodes or 1)):
        if start is None:
            obs = sim.reset()
        else:
            obs = sim.set_state(start["qpos"], start["qvel"], ctrl=start["ctrl"], command=start["command"],
                                phase_dt=start["phase_dt"])
        lin_sum = yaw_sum = 0.0
        fell, length = False, 0
        for _ in range(episode_length):
            action = np.asarray(policy(obs[None]), dtype=np.float32).reshape(sim.num_actions)
            obs, fell, (lin, yaw) = sim.step(action)
            lin_sum, yaw_sum, length = lin_sum + lin, yaw_sum + yaw, length + 1
            if fell:
                break
        results.append(Episode(length, fell, lin_sum / length, yaw_sum / length))
    return results


def compare(policy: Policy, env, seed: int = 0) -> dict[str, Any]:
    """Runs one episode per env of ``env`` (a T1JoystickFlatTerrain PlaygroundVecEnv) in MJX, then
    the same episodes (same start states and commands) in plain MuJoCo; returns both summaries,
    the per-episode figures and the PD gains used."""
    check_supported(env.name, "the env")
    sim = T1MujocoSim.from_playground(env.playground_env, seed=seed)
    mjx_episodes, starts = run_mjx(env, policy)
    mujoco_episodes = run_mujoco(sim, policy, env.max_episode_length, starts=starts)
    ctrl_dt = sim.control.ctrl_dt
    return {
        "task": env.name,
        "mjx": summarise(mjx_episodes, ctrl_dt, env.max_episode_length),
        "mujoco": summarise(mujoco_episodes, ctrl_dt, env.max_episode_length),
        "episodes": {"mjx": [dataclasses.asdict(e) for e in mjx_episodes],
                     "mujoco": [dataclasses.asdict(e) for e in mujoco_episodes]},
        "commands": [np.asarray(start["command"]).tolist() for start in starts],
        "control": {"ctrl_dt": ctrl_dt, "sim_dt": sim.control.sim_dt, "n_substeps": sim.control.n_substeps,
                    "action_scale": sim.control.action_scale, "noise_level": sim.control.noise_level,
                    **sim.control.gains(sim.model)},
    }


ROWS = (("episodes", "episodes", "{:d}"), ("survival_s_mean", "survival, mean (s)", "{:.2f}"),
        ("survival_s_min", "survival, min (s)", "{:.2f}"), ("falls", "falls", "{:d}"),
        ("lin_vel_error_mean", "vx,vy tracking error (m/s)", "{:.3f}"),
        ("yaw_rate_error_mean", "yaw-rate tracking error (rad/s)", "{:.3f}"))


def table(report: dict[str, Any]) -> str:
    """The side-by-side table of :func:`compare`'s report, as Markdown."""
    lines = [f"| {report['task']} (episodes of {report['mjx']['episode_s']:g} s) | Playground (MJX) | plain MuJoCo |",
             "| --- | --- | --- |"]
    for key, label, fmt in ROWS:
        lines.append(f"| {label} | {fmt.format(report['mjx'][key])} | {fmt.format(report['mujoco'][key])} |")
    return "\n".join(lines)
