"""envs/sim2sim_t1.py and scripts/sim2sim.py: T1JoystickFlatTerrain in plain MuJoCo against Playground.

The numpy observation equals Playground's own for the same states (copied into MjData) at reset
and along a rollout; one control step from a copied state matches Playground's step (the
bookkeeping exactly, the physics within the MJX/MuJoCo gap); the side-by-side comparison and its
command line run at tiny size. MJX compiles a T1 reset and step in minutes on CPU, so the tests use
the session's env of 2 copies (conftest.t1_flat, which tests/test_playground.py shares) and every
test starts with its own reset.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

import fast_td3
from envs.sim2sim_t1 import OBS_LAYOUT, T1MujocoSim, compare, playground_noise_free, table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import export_policy  # noqa: E402
import sim2sim  # noqa: E402

TASK = "T1JoystickFlatTerrain"
NUM_ENVS = 2
EPISODE = 30
ROLLOUT_STEPS = 12
# the actor observation's parts, as slices
PARTS = {}
_start = 0
for _name, _size in OBS_LAYOUT:
    PARTS[_name] = slice(_start, _start + _size)
    _start += _size
PHYSICS = ("local_linvel", "gyro", "gravity", "joint_pos_minus_default", "joint_vel")
BOOKKEEPING = ("command", "last_action", "gait_phase_cos", "gait_phase_sin")


@pytest.fixture(scope="module")
def t1(t1_flat):
    assert (t1_flat.name, t1_flat.num_envs, t1_flat.max_episode_length) == (TASK, NUM_ENVS, EPISODE)
    return t1_flat


def one_env(tree, i: int):
    return jax.tree.map(lambda leaf: leaf[i], tree)


@pytest.fixture(scope="module")
def rollout(t1):
    """Playground states along one rollout with small random actions: per step the state before,
    the actions, the step's (final) actor and critic observations, dones and the state after."""
    obs, critic_obs = t1.reset()
    reset = {"state": jax.device_get(t1.env_state), "obs": obs.numpy().copy(), "critic_obs": critic_obs.numpy().copy()}
    generator = torch.Generator().manual_seed(0)
    steps = []
    for _ in range(ROLLOUT_STEPS):
        before = jax.device_get(t1.env_state)
        actions = (torch.rand(NUM_ENVS, t1.num_actions, generator=generator) * 2 - 1) * 0.3
        _, _, dones, infos = t1.step(actions)
        steps.append({"before": before, "actions": actions.numpy(), "obs": infos["final_obs"].numpy().copy(),
                      "critic_obs": infos["final_critic_obs"].numpy().copy(), "dones": dones.numpy().copy(),
                      "after": jax.device_get(t1.env_state)})
    return reset, steps


@pytest.fixture(scope="module")
def sim(t1) -> T1MujocoSim:
    return T1MujocoSim.from_playground(t1.playground_env, noise=False)


@pytest.fixture(scope="module")
def playground_observe(t1):
    """Playground's own _get_obs of a state whose kinematics are recomputed from its qpos and qvel
    (mjx.forward), as a reset computes them: the observation of exactly that state."""
    from mujoco import mjx

    task = t1.playground_env

    def observe(data, info):
        obs = task._get_obs(mjx.forward(task.mjx_model, data), dict(info), jnp.zeros(2, dtype=bool))
        return obs["state"], obs["privileged_state"]

    return jax.jit(observe)


def copy_into(sim: T1MujocoSim, state, i: int, warmstart: bool = False) -> np.ndarray:
    data, info = state.data, state.info
    return sim.set_state(data.qpos[i], data.qvel[i], ctrl=data.ctrl[i], command=info["command"][i],
                         phase=info["phase"][i], last_action=info["last_act"][i],
                         phase_dt=float(np.ravel(info["phase_dt"][i])[0]), steps=int(info["step"][i]),
                         qacc_warmstart=data.qacc_warmstart[i] if warmstart else None)


def test_the_observation_equals_playgrounds_at_reset_states(rollout, sim):
    reset, _ = rollout
    expected = playground_noise_free(reset["obs"], reset["critic_obs"])
    for i in range(NUM_ENVS):
        assert np.abs(copy_into(sim, reset["state"], i) - expected[i]).max() <= 1e-5


def test_the_observation_equals_playgrounds_along_a_rollout(rollout, sim, playground_observe):
    _, steps = rollout
    compared = 0
    for k in (0, 3, 7, ROLLOUT_STEPS - 1):
        state = steps[k]["after"]
        for i in range(NUM_ENVS):
            one = one_env(state, i)
            actor, privileged = jax.device_get(playground_observe(one.data, one.info))
            expected = playground_noise_free(actor, privileged)
            assert np.abs(copy_into(sim, state, i) - expected).max() <= 1e-5, (k, i)
            compared += 1
    assert compared == 8


def test_the_noise_is_the_tasks(rollout, t1):
    """Playground's noisy parts stay within level x scale of their noise-free values, as this sim's do."""
    _, steps = rollout
    noisy = np.concatenate([s["obs"] for s in steps])
    clean = playground_noise_free(noisy, np.concatenate([s["critic_obs"] for s in steps]))
    noisy_sim = T1MujocoSim.from_playground(t1.playground_env, noise=True)
    copy_into(noisy_sim, steps[0]["after"], 0)
    ours = np.stack([noisy_sim.observation() for _ in range(200)]) - noisy_sim.observation(noise=False)
    scales = noisy_sim.control.noise_scales
    level = noisy_sim.control.noise_level
    assert level == 1.0
    for part, scale in (("local_linvel", "linvel"), ("gyro", "gyro"), ("gravity", "gravity"),
                        ("joint_pos_minus_default", "joint_pos"), ("joint_vel", "joint_vel")):
        bound = level * scales[scale] * (1 + 1e-4) + 1e-6
        for difference in (noisy[:, PARTS[part]] - clean[:, PARTS[part]], ours[:, PARTS[part]]):
            assert np.abs(difference).max() <= bound and np.abs(difference).max() > 0.5 * bound, part
    for part in BOOKKEEPING:
        assert np.array_equal(noisy[:, PARTS[part]], clean[:, PARTS[part]])


def test_one_step_from_a_copied_state_matches_playgrounds_step(rollout, sim):
    """Same state, same action: the command, last action and gait phase of the observation and the
    bookkeeping after the step agree exactly; the physics within the MJX / MuJoCo gap (measured:
    joint angles 3e-3 rad, joint velocities 0.14 rad/s at most, on the first step after a reset)."""
    _, steps = rollout
    gaps = []
    for step in steps:
        expected = playground_noise_free(step["obs"], step["critic_obs"])
        for i in range(NUM_ENVS):
            copy_into(sim, step["before"], i, warmstart=True)
            obs, fell, _ = sim.step(step["actions"][i])
            assert fell == bool(step["dones"][i])
            for part in BOOKKEEPING:
                assert np.abs(obs[PARTS[part]] - expected[i][PARTS[part]]).max() <= 1e-6, part
            joints = PARTS["joint_pos_minus_default"]
            assert np.abs(obs[joints] - expected[i][joints]).max() <= 2e-2
            gaps.append(max(np.abs(obs[PARTS[part]] - expected[i][PARTS[part]]).max() for part in PHYSICS))
            if not step["dones"][i]:
                after = step["after"].info
                assert np.abs(sim.phase - after["phase"][i]).max() <= 1e-5
                assert np.array_equal(sim.last_action.astype(np.float32), step["actions"][i])
                assert np.array_equal(sim.command.astype(np.float32), after["command"][i])
                assert sim.steps == int(after["step"][i])
    assert max(gaps) <= 0.5
    assert np.median(gaps) <= 1e-3  # most steps agree to float32 precision


def test_the_side_by_side_comparison_runs(t1):
    report = compare(lambda obs: np.zeros((len(obs), 23), dtype=np.float32), t1, seed=1)
    for simulator in ("mjx", "mujoco"):
        summary = report[simulator]
        assert summary["episodes"] == NUM_ENVS and summary["episode_s"] == pytest.approx(EPISODE * 0.02)
        assert 0 < summary["survival_s_min"] <= summary["survival_s_mean"] <= EPISODE * 0.02 + 1e-9
        assert np.isfinite(summary["lin_vel_error_mean"]) and np.isfinite(summary["yaw_rate_error_mean"])
        assert all(1 <= e["length"] <= EPISODE for e in report["episodes"][simulator])
    assert len(report["commands"]) == NUM_ENVS
    assert (report["control"]["ctrl_dt"], report["control"]["n_substeps"], report["control"]["action_scale"]) == \
        (0.02, 10, 1.0)
    lines = table(report).splitlines()
    assert lines[0] == f"| {TASK} (episodes of 0.6 s) | Playground (MJX) | plain MuJoCo |"
    assert [line.split(" | ")[0] for line in lines[2:]] == [
        "| episodes", "| survival, mean (s)", "| survival, min (s)", "| falls", "| vx,vy tracking error (m/s)",
        "| yaw-rate tracking error (rad/s)"]


@pytest.fixture(scope="module")
def t1_policy(tmp_path_factory, t1, menagerie_path) -> Path:
    """A random FastTD3 T1 policy, saved by fast_td3.save_checkpoint and exported to ONNX."""
    folder = tmp_path_factory.mktemp("t1")
    args, _ = fast_td3.parse_args([
        "--env", TASK, "--menagerie-path", str(menagerie_path), "--device", "cpu", "--num-envs", "2",
        "--num-eval-envs", "1", "--buffer-size", "100", "--batch-size", "32", "--actor-hidden-dims", "16",
        "--critic-hidden-dims", "16", "--num-atoms", "11"])
    agent = fast_td3.FastTD3(args, t1.num_obs, t1.num_critic_obs, t1.num_actions, "cpu")
    checkpoint = folder / "checkpoints" / "step_4096.pt"
    fast_td3.save_checkpoint(checkpoint, agent, args, {"iteration": 1, "env_steps": 4096, "updates": 2,
                                                       "wall_time_s": 1.0})
    export_policy.export(checkpoint, "onnx", folder / "t1.onnx")
    return folder / "t1.onnx"


def test_the_t1_sidecar_reads_the_task(t1_policy, t1):
    sidecar = json.loads(Path(f"{t1_policy}.json").read_text())
    task = t1.playground_env
    assert (sidecar["task"], sidecar["suite"], sidecar["step"]) == (TASK, "playground", 4096)
    assert sidecar["observation"]["size"] == 85 and sidecar["action"]["size"] == 23
    assert [(e["name"], e["size"]) for e in sidecar["observation"]["layout"]] == list(OBS_LAYOUT)
    assert sidecar["action"]["scale"] == 1.0
    assert sidecar["action"]["mapping"].startswith("position targets: ctrl = default_joint_positions + action * ")
    assert np.allclose(sidecar["default_joint_positions"], np.asarray(task._default_pose))
    assert (sidecar["control_period_s"], sidecar["sim_dt"], sidecar["n_substeps"]) == (0.02, 0.002, 10)
    assert sidecar["joint_names"][:2] == ["AAHead_yaw", "Head_pitch"] and len(sidecar["joint_names"]) == 23


def test_sim2sim_runs_an_exported_policy(t1_policy, t1, tmp_path, capsys, menagerie_path):
    out = tmp_path / "gap.json"
    # the same task options and env count as the fixture's: its compiled reset and step are reused
    assert sim2sim.main([str(t1_policy), "--episodes", str(NUM_ENVS), "--episode-length", str(EPISODE),
                         "--menagerie-path", str(menagerie_path), "--json", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == f"| {TASK} (episodes of 0.6 s) | Playground (MJX) | plain MuJoCo |"
    assert printed[-1] == f"wrote {out}"
    report = json.loads(out.read_text())
    assert report["mjx"]["episodes"] == report["mujoco"]["episodes"] == NUM_ENVS


def test_sim2sim_refuses_a_task_it_does_not_support(tmp_path, capsys):
    args, _ = fast_td3.parse_args(["--env", "Pendulum-v1", "--device", "cpu", "--actor-hidden-dims", "8",
                                   "--critic-hidden-dims", "8", "--num-atoms", "11"])
    checkpoint = tmp_path / "pendulum.pt"
    fast_td3.save_checkpoint(checkpoint, fast_td3.FastTD3(args, 3, 3, 1, "cpu"), args,
                             {"iteration": 0, "env_steps": 0, "updates": 0, "wall_time_s": 0.0})
    assert sim2sim.main([str(checkpoint), "--json", str(tmp_path / "gap.json")]) == 2
    assert capsys.readouterr().err == (
        f"sim2sim.py: error: sim-to-sim supports {TASK} only; {checkpoint} is for Pendulum-v1. Run it in its own "
        f"env with scripts/play.py instead, or pass a policy trained on {TASK}\n")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["pendulum.pt"]
