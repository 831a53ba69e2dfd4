"""The HumanoidBench-like H1 suite (envs.hblike) against shared/reference/HUMANOIDBENCH.md.

Expected values are written out here from the spec, independently of the suite's own tables, so
a wrong gain, range or reward formula in envs/hblike fails a test instead of being copied into it.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import envs
import envs.hblike  # noqa: F401  (registers the HBLike-* ids)
from envs.hblike.rewards import tolerance
from envs.hblike.tasks import H1Walk

TASK_IDS = ["HBLike-H1Stand-v0", "HBLike-H1Walk-v0", "HBLike-H1Run-v0"]

# joint: (kp, kv, force limit, ctrl low, ctrl high), from the spec's tables.
SPEC_ACTUATORS = {
    "left_hip_yaw": (200, 5, 200, -0.43, 0.43),
    "left_hip_roll": (200, 5, 200, -0.43, 0.43),
    "left_hip_pitch": (200, 5, 200, -3.14, 2.53),
    "left_knee": (300, 6, 300, -0.26, 2.05),
    "left_ankle": (40, 2, 40, -0.87, 0.52),
    "right_hip_yaw": (200, 5, 200, -0.43, 0.43),
    "right_hip_roll": (200, 5, 200, -0.43, 0.43),
    "right_hip_pitch": (200, 5, 200, -3.14, 2.53),
    "right_knee": (300, 6, 300, -0.26, 2.05),
    "right_ankle": (40, 2, 40, -0.87, 0.52),
    "torso": (300, 6, 200, -2.35, 2.35),
    "left_shoulder_pitch": (100, 2, 40, -2.87, 2.87),
    "left_shoulder_roll": (100, 2, 40, -0.34, 3.11),
    "left_shoulder_yaw": (100, 2, 18, -1.3, 4.45),
    "left_elbow": (100, 2, 18, -1.25, 2.61),
    "right_shoulder_pitch": (100, 2, 40, -2.87, 2.87),
    "right_shoulder_roll": (100, 2, 40, -3.11, 0.34),
    "right_shoulder_yaw": (100, 2, 18, -4.45, 1.3),
    "right_elbow": (100, 2, 18, -1.25, 2.61),
}
HOME_QPOS = [0, 0, 0.98, 1, 0, 0, 0] + [0, 0, -0.4, 0.8, -0.4] * 2 + [0] + [0] * 8
# Actions are laid out in this order (left leg, right leg, torso, left arm, right arm: Menagerie's and
# HumanoidBench's actuator order, the same as the joints' order in qpos).
ACTION_JOINTS = list(SPEC_ACTUATORS)


def make(task_id: str, menagerie_path: Path, **kwargs) -> gym.Env:
    return gym.make(task_id, menagerie_path=menagerie_path, **kwargs)


@pytest.fixture(scope="module")
def task_envs(menagerie_path):
    made = {task_id: make(task_id, menagerie_path) for task_id in TASK_IDS}
    yield made
    for env in made.values():
        env.close()


def test_spaces_and_registration(task_envs):
    for task_id, env in task_envs.items():
        assert env.spec.max_episode_steps == 1000, task_id
        assert env.observation_space.shape == (51,)
        assert env.action_space.shape == (19,)
        np.testing.assert_array_equal(env.action_space.low, -1.0)
        np.testing.assert_array_equal(env.action_space.high, 1.0)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (51,)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (51,) and 0.0 <= reward <= 1.0


def test_missing_menagerie_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("MENAGERIE_PATH", raising=False)
    with pytest.raises(envs.EnvError, match="needs MuJoCo Menagerie's unitree_h1 model"):
        gym.make("HBLike-H1Walk-v0")


@pytest.mark.parametrize("given", ["none", "no robot", "no scene"])
def test_a_missing_robot_model_stops_before_the_workers_start(tmp_path, monkeypatch, given):
    """With worker processes the envs are built in SubprocVecEnv's workers, where this error came
    back as a worker's traceback and a ConnectionResetError; it is raised in the main process."""
    import fast_td3

    monkeypatch.delenv("MENAGERIE_PATH", raising=False)
    menagerie = tmp_path / "menagerie"
    if given == "none":
        path_flags, message = [], "this task needs MuJoCo Menagerie's unitree_h1 model and no Menagerie path"
    else:
        (menagerie / ("unitree_h1" if given == "no scene" else "unitree_g1")).mkdir(parents=True)
        path_flags = ["--menagerie-path", str(menagerie)]
        message = (f"{menagerie / 'unitree_h1' / 'scene.xml'} does not exist" if given == "no scene" else
                   f"--menagerie-path points to {menagerie}, which has no unitree_h1/ folder")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        fast_td3.main(["--env", "HBLike-H1Walk-v0", "--num-envs", "2", "--num-workers", "2", "--device", "cpu",
                       "--out", str(out), *path_flags])
    assert stop.value.code.startswith(f"fast_td3.py: error: {message}")
    assert not out.exists()
    with pytest.raises(envs.EnvError, match="unitree_h1"):
        envs.make_env("HBLike-H1Walk-v0", 2, 0, num_workers=2,
                      menagerie_path=str(menagerie) if path_flags else None)


def test_simulation_settings(task_envs):
    env = task_envs["HBLike-H1Walk-v0"]
    model, data = env.unwrapped.model, env.unwrapped.data
    assert model.opt.timestep == 0.002
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert model.opt.iterations == 100 and model.opt.ls_iterations == 50
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert model.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE
    env.reset(seed=0)
    env.step(np.zeros(19))
    assert data.time == pytest.approx(10 * 0.002)  # frame_skip 10: control at 50 Hz


def test_position_actuators_match_spec(task_envs):
    model = task_envs["HBLike-H1Walk-v0"].unwrapped.model
    assert model.nu == 19
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    hinges = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == hinge]
    actuated = [model.joint(model.actuator_trnid[a, 0]).name for a in range(model.nu)]
    assert actuated == hinges == ACTION_JOINTS
    for a, joint in enumerate(actuated):
        kp, kv, force, low, high = SPEC_ACTUATORS[joint]
        # A position servo: force = kp * (ctrl - q) - kv * qdot, clamped to the force range.
        assert model.actuator_gainprm[a, 0] == kp, joint
        np.testing.assert_array_equal(model.actuator_biasprm[a, :3], [0, -kp, -kv], err_msg=joint)
        assert model.actuator_forcelimited[a] and model.actuator_ctrllimited[a]
        np.testing.assert_array_equal(model.actuator_forcerange[a], [-force, force], err_msg=joint)
        np.testing.assert_array_equal(model.actuator_ctrlrange[a], [low, high], err_msg=joint)


def test_actions_reach_both_ends_of_every_control_range(task_envs):
    env = task_envs["HBLike-H1Walk-v0"]
    model, data = env.unwrapped.model, env.unwrapped.data
    env.reset(seed=0)
    for action, column in ((-1.0, 0), (1.0, 1)):
        env.step(np.full(19, action, dtype=np.float32))
        np.testing.assert_allclose(data.ctrl, model.actuator_ctrlrange[:, column], rtol=0, atol=1e-12)
    env.step(np.zeros(19))
    np.testing.assert_allclose(data.ctrl, model.actuator_ctrlrange.mean(axis=1), atol=1e-12)
    env.step(np.full(19, 3.0))  # outside [-1, 1]: clipped to the range's end, not beyond
    np.testing.assert_allclose(data.ctrl, model.actuator_ctrlrange[:, 1], atol=1e-12)


def test_reset_is_home_keyframe_plus_small_uniform_noise(task_envs):
    env = task_envs["HBLike-H1Walk-v0"]
    obs, _ = env.reset(seed=3)
    qpos, qvel = obs[:26], obs[26:]
    offset = qpos - np.array(HOME_QPOS)
    assert np.all(np.abs(offset) <= 0.01 + 1e-12) and np.abs(offset).max() > 0.005
    np.testing.assert_array_equal(qvel, 0.0)
    np.testing.assert_array_equal(env.reset(seed=3)[0], obs)
    assert not np.array_equal(env.reset(seed=4)[0], obs)


def test_reward_sites_and_com_velocity_sensor(task_envs):
    model = task_envs["HBLike-H1Walk-v0"].unwrapped.model
    expected = {
        "head": ("torso_link", [0, 0, 0.7]),
        "left_foot": ("left_ankle_link", [0, 0, -0.05]),
        "right_foot": ("right_ankle_link", [0, 0, -0.05]),
        "left_hand": ("left_elbow_link", [0.31, 0, -0.01]),
        "right_hand": ("right_elbow_link", [0.31, 0, -0.01]),
    }
    for site, (body, pos) in expected.items():
        assert model.body(model.site(site).bodyid[0]).name == body
        np.testing.assert_allclose(model.site(site).pos, pos)
    sensor = model.sensor("center_of_mass_velocity")
    assert sensor.type[0] == mujoco.mjtSensor.mjSENS_SUBTREELINVEL
    assert model.body(sensor.objid[0]).name == "pelvis"


class HurdleWalk(H1Walk):
    """What a terrain/object task looks like: the spec hook adds a fixed hurdle and a loose box."""

    def edit_spec(self, spec):
        hurdle = spec.worldbody.add_body(name="hurdle", pos=[2.0, 0.0, 0.0])
        hurdle.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 1.0, 0.15], pos=[0, 0, 0.15])
        box = spec.worldbody.add_body(name="box", pos=[1.0, 0.5, 0.1])
        box.add_freejoint()
        box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.1], mass=1.0)


def test_task_subclass_edits_the_scene_in_a_hook(menagerie_path):
    env = HurdleWalk(menagerie_path=menagerie_path)
    assert env.model.body("hurdle").id > 0 and env.model.nu == 19
    obs, _ = env.reset(seed=0)
    # The box's free joint extends qpos/qvel; reset puts the robot at "home" and the box where the
    # hook placed it (each with the same small noise).
    assert obs.shape == (26 + 7 + 25 + 6,) == env.observation_space.shape
    assert np.all(np.abs(obs[:26] - np.array(HOME_QPOS)) <= 0.01 + 1e-12)
    assert np.all(np.abs(obs[26:33] - [1.0, 0.5, 0.1, 1, 0, 0, 0]) <= 0.01 + 1e-12)
    _, reward, terminated, _, info = env.step(np.zeros(19))
    assert 0 <= reward <= 1 and not terminated and "move" in info
    env.close()


def test_tolerance_sigmoids():
    # Inside the bounds: 1; margin 0: a hard indicator.
    assert tolerance(2.0, bounds=(1.0, 3.0), margin=1.0) == 1.0
    assert tolerance(3.5, bounds=(1.0, 3.0)) == 0.0
    # Gaussian (default): value_at_margin one margin away, value_at_margin ** (d ** 2) in general.
    assert tolerance(4.0, bounds=(1.0, 3.0), margin=1.0) == pytest.approx(0.1)
    assert tolerance(-1.0, bounds=(1.0, 3.0), margin=4.0, value_at_margin=0.3) == pytest.approx(0.3**0.25)
    # Linear and quadratic with value_at_margin 0 reach 0 after one margin.
    assert tolerance(0.5, margin=2.0, sigmoid="linear", value_at_margin=0) == pytest.approx(0.75)
    assert tolerance(-5.0, margin=2.0, sigmoid="linear", value_at_margin=0) == 0.0
    assert tolerance(0.5, margin=2.0, sigmoid="quadratic", value_at_margin=0) == pytest.approx(1 - 0.25**2)
    assert tolerance(2.5, margin=2.0, sigmoid="quadratic", value_at_margin=0) == 0.0
    np.testing.assert_allclose(
        tolerance(np.array([0.0, 1.0, 30.0]), bounds=(0.0, np.inf), margin=1.0), [1.0, 1.0, 1.0]
    )
    np.testing.assert_allclose(tolerance(np.array([-1.0, 0.0]), bounds=(0.0, np.inf), margin=1.0), [0.1, 1.0])
    with pytest.raises(ValueError):
        tolerance(0.0, margin=1.0, value_at_margin=0.0)  # a gaussian never reaches 0


# (pelvis height, pitch of the whole robot about y in rad, centre-of-mass velocity x, y)
HAND_STATES = [(0.9, 0.9, 0.7, -0.4), (1.0, 0.0, 6.0, 0.1), (1.2, 2.0, -1.5, 3.0)]


@pytest.mark.parametrize("state", HAND_STATES)
@pytest.mark.parametrize("task_id", TASK_IDS)
def test_reward_terms_of_hand_built_states(task_envs, task_id, state):
    z, pitch, vx, vy = state
    env = task_envs[task_id].unwrapped
    model, data = env.model, env.data
    env.reset(seed=0)
    # Joints at 0 and at rest; the free joint pitched about y and translating at (vx, vy, 0), so the
    # centre of mass moves at exactly (vx, vy, 0) and the torso's z axis is tilted by `pitch`.
    data.qpos[:] = 0.0
    data.qpos[:7] = [0.0, 0.0, z, math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
    data.qvel[:] = 0.0
    data.qvel[:2] = [vx, vy]
    # Position targets slightly off the joints' zero: actuator force = kp * target (clamped).
    targets = np.linspace(-0.06, 0.06, model.nu)
    data.ctrl[:] = targets
    mujoco.mj_forward(model, data)

    joints = [model.joint(model.actuator_trnid[a, 0]).name for a in range(model.nu)]
    kp = np.array([SPEC_ACTUATORS[joint][0] for joint in joints])
    limit = np.array([SPEC_ACTUATORS[joint][2] for joint in joints])
    forces = np.clip(kp * targets, -limit, limit)
    np.testing.assert_allclose(data.actuator_force, forces, atol=1e-9)

    # The head is 0.7 m up the torso's z axis; the torso link sits at the pelvis origin.
    head_z = z + 0.7 * math.cos(pitch)
    depth = max(0.0, 1.65 - head_z) / (1.65 / 4)
    standing = 0.1 ** (depth**2)
    upright = max(0.0, 1.0 - max(0.0, 0.9 - math.cos(pitch)) / 1.9)
    per_actuator = [max(0.0, 1.0 - (f / 10.0) ** 2) for f in forces]
    small_control = (4.0 + sum(per_actuator) / len(per_actuator)) / 5.0
    expected = {"standing": standing, "upright": upright, "small_control": small_control}
    if task_id == "HBLike-H1Stand-v0":
        expected["dont_move"] = (0.1 ** ((vx / 2) ** 2) + 0.1 ** ((vy / 2) ** 2)) / 2
        last = expected["dont_move"]
    else:
        speed = 1.0 if task_id == "HBLike-H1Walk-v0" else 5.0
        forward = 1.0 if vx >= speed else max(0.0, 1.0 - (speed - vx) / speed)
        expected["move"] = (5.0 * forward + 1.0) / 6.0
        last = expected["move"]
    expected_reward = small_control * standing * upright * last

    reward, terms = env.compute_reward()
    for name, value in expected.items():
        assert terms[name] == pytest.approx(value, rel=1e-9), name
    assert terms["stand_reward"] == pytest.approx(standing * upright, rel=1e-9)
    assert reward == pytest.approx(expected_reward, rel=1e-9)


def test_step_reports_reward_terms_in_info(task_envs):
    env = task_envs["HBLike-H1Run-v0"]
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(19))
    assert set(info) >= {"standing", "upright", "stand_reward", "small_control", "move"}
    assert reward == pytest.approx(info["small_control"] * info["stand_reward"] * info["move"])


def test_termination_below_pelvis_height(task_envs):
    env = task_envs["HBLike-H1Walk-v0"]
    inner = env.unwrapped
    env.reset(seed=0)
    inner.data.qpos[2] = 0.199
    assert inner.is_terminated()
    inner.data.qpos[2] = 0.201
    assert not inner.is_terminated()
    # Random actions topple the robot; every step terminates exactly when the pelvis is below 0.2.
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(500):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 19))
        assert terminated == (obs[2] < 0.2) and not truncated
        if terminated:
            break
    assert terminated, "random actions did not make the robot fall in 500 steps"


def test_truncation_at_1000_steps(menagerie_path):
    env = make("HBLike-H1Stand-v0", menagerie_path)
    inner = env.unwrapped
    env.reset(seed=0)
    home = np.array(HOME_QPOS, dtype=np.float64)
    for step in range(1, 1001):
        # Hold the robot up by resetting its state, so only the time limit can end the episode.
        inner.data.qpos[:] = home
        inner.data.qvel[:] = 0.0
        _, _, terminated, truncated, _ = env.step(np.zeros(19))
        assert not terminated
        assert truncated == (step == 1000), step
    env.close()


def test_make_env_subproc_shapes_and_final_obs(menagerie_path):
    venv = envs.make_env("HBLike-H1Walk-v0", 2, 7, menagerie_path=str(menagerie_path), num_workers=2)
    try:
        assert type(venv.envs).__name__ == "SubprocVecEnv"
        assert (venv.num_obs, venv.num_critic_obs, venv.num_actions) == (51, 51, 19)
        assert venv.max_episode_length == 1000
        obs, critic_obs = venv.reset()
        assert obs.shape == (2, 51) and obs.dtype == torch.float32
        assert torch.equal(obs, critic_obs)
        generator = torch.Generator().manual_seed(0)
        ended = torch.zeros(2, dtype=torch.bool)
        for step in range(1, 501):
            actions = torch.rand(2, 19, generator=generator) * 2 - 1
            obs, rewards, dones, infos = venv.step(actions)
            assert obs.shape == infos["final_obs"].shape == (2, 51) and rewards.shape == dones.shape == (2,)
            assert torch.all((rewards >= 0) & (rewards <= 1))
            assert torch.equal(infos["final_obs"][~dones], obs[~dones])
            for i in torch.nonzero(dones).flatten().tolist():
                # A fall: terminated, not timed out; final_obs is the fallen state, obs a fresh reset.
                assert not infos["time_outs"][i]
                assert infos["final_obs"][i, 2] < 0.2
                assert abs(obs[i, 2] - 0.98) <= 0.01 + 1e-6  # float32
                assert 0 < infos["episode_length"][i] <= step
            ended |= dones
            if ended.all():
                break
        assert ended.all(), "random actions did not make both robots fall in 500 steps"
    finally:
        venv.close()


def test_make_env_subproc_time_outs(menagerie_path):
    # A 10-step limit: the held home pose survives it, so both episodes end by truncation.
    venv = envs.make_env("HBLike-H1Stand-v0", 2, 0, menagerie_path=str(menagerie_path), episode_length=10)
    try:
        assert venv.max_episode_length == 10
        venv.reset()
        low, high = torch.tensor([SPEC_ACTUATORS[joint][3:] for joint in ACTION_JOINTS]).T
        hold = 2 * (torch.tensor(HOME_QPOS[7:], dtype=torch.float32) - low) / (high - low) - 1
        for step in range(1, 11):
            obs, _, dones, infos = venv.step(hold.repeat(2, 1))
            assert dones.tolist() == [step == 10] * 2, step
        assert infos["time_outs"].all()
        assert torch.all(infos["final_obs"][:, 2] > 0.5)  # still standing when cut
        assert not torch.equal(infos["final_obs"], obs)
        assert infos["episode_length"].tolist() == [10, 10]
    finally:
        venv.close()


def test_a_mujoco_env_without_a_display_names_the_headless_backend(menagerie_path):
    # MuJoCo picks its OpenGL backend at import: glfw with no display cannot draw, in a fresh process
    script = (
        "import torch, envs\n"
        "venv = envs.make_env('HBLike-H1Walk-v0', 2, 0, 'cpu', render=True, num_workers=2)\n"
        "venv.reset()\n"
        "try:\n"
        "    venv.render()\n"
        "except NotImplementedError as error:\n"
        "    print('REASON', error)\n"
        "print('OBS', tuple(venv.step(torch.zeros(2, venv.num_actions))[0].shape))\n"
        "venv.close()\n"
    )
    environment = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    environment.update(MUJOCO_GL="glfw", MENAGERIE_PATH=str(menagerie_path))
    result = subprocess.run([sys.executable, "-c", script], env=environment, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    reasons = [line for line in result.stdout.splitlines() if line.startswith("REASON")]
    assert len(reasons) == 1 and "OpenGL" in reasons[0] and reasons[0].endswith("(try MUJOCO_GL=egl)"), result.stdout
    assert "OBS (2, 51)" in result.stdout  # the worker that failed to draw still steps
