"""The project's main job, fast_td3.py on T1JoystickRough, for a handful of iterations on CPU, and
the report's baseline, ppo_baseline.py, on the same task (2 envs, 6-step episodes, tiny networks).
Envs of one task, config and size share their compiled reset and step while one of them lives, so
an env of the runs' configuration, kept for the module, makes both runs' training and evaluation
envs use one compilation: T1 compiles once here (a minute or more on 2 cores), not once per run."""

import csv
from pathlib import Path

import pytest
import torch

import fast_td3
import ppo_baseline
from envs.playground import PlaygroundVecEnv


@pytest.fixture(scope="module")
def t1_rough(menagerie_path) -> PlaygroundVecEnv:
    """An env of the runs' configuration (tiny_t1_run's), whose compiled reset and step the runs share."""
    return PlaygroundVecEnv("T1JoystickRoughTerrain", 2, seed=0, episode_length=6, menagerie_path=menagerie_path)


def tiny_t1_run(out: Path, menagerie_path: Path) -> list[str]:
    """The flags both tests share: T1JoystickRough on CPU with 2 training and 2 evaluation envs of
    6-step episodes (one env size, so the evaluation env reuses the compiled step) and tiny networks."""
    return [
        "--env", "T1JoystickRough", "--device", "cpu", "--menagerie-path", str(menagerie_path),
        "--num-envs", "2", "--num-eval-envs", "2", "--total-steps", "24", "--episode-length", "6",
        "--actor-hidden-dims", "16", "--critic-hidden-dims", "16", "--out", str(out),
    ]


def test_fast_td3_trains_on_t1_joystick_rough(tmp_path, menagerie_path, t1_rough):
    out = tmp_path / "run"
    row = fast_td3.main([
        *tiny_t1_run(out, menagerie_path), "--learning-starts", "2", "--batch-size", "16", "--buffer-size", "20",
        "--num-atoms", "11",
    ])
    config = (out / "config.yaml").read_text()
    assert "env: T1JoystickRoughTerrain" in config and "gamma: 0.97" in config  # the Playground suite's values
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["env_steps"]) == 24 and row["iteration"] == 12
    assert row["train_length"] <= 6 and row["eval_length"] <= 6  # episodes ended and were counted
    assert row["critic_loss"] == row["critic_loss"] and row["actor_loss"] == row["actor_loss"]  # not NaN
    assert any(key.startswith("env/reward/") for key in rows[-1])  # Playground's reward terms logged
    assert (out / "checkpoints" / "final.pt").exists()
    assert t1_rough.step_traces == 1  # the run's training and evaluation envs stepped the shared compilation


def test_ppo_trains_on_t1_joystick_rough_with_the_privileged_critic(tmp_path, menagerie_path, t1_rough):
    out = tmp_path / "run"
    row = ppo_baseline.main([
        *tiny_t1_run(out, menagerie_path), "--num-steps-per-env", "4", "--num-minibatches", "2", "--num-epochs", "1",
        "--eval-interval", "1", "--log-interval", "1",
    ])
    config = (out / "config.yaml").read_text()
    # the suite's gamma and Brax PPO settings, with the T1/G1 joystick overrides of hparams.yaml
    assert "gamma: 0.97" in config and "clip_coef: 0.2" in config and "ent_coef: 0.005" in config
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [8, 16, 24] and row["iteration"] == 3
    assert row["eval_length"] == 6  # the evaluation ran whole 6-step episodes on its own envs
    assert all(float(r["policy_loss"]) == float(r["policy_loss"]) for r in rows)  # not NaN
    assert all(float(r["value_loss"]) == float(r["value_loss"]) for r in rows)
    assert any(key.startswith("env/reward/") for key in rows[-1])
    # The actor reads Playground's "state", the critic its "privileged_state": sizes from the raw env.
    sizes = t1_rough.playground_env.observation_size
    modules = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["agent"]["modules"]
    assert modules["actor.net.0.weight"].shape[1] == sizes["state"][0]
    assert modules["critic.net.0.weight"].shape[1] == sizes["privileged_state"][0]
    assert sizes["state"][0] != sizes["privileged_state"][0]
    assert t1_rough.step_traces == 1  # the run's training and evaluation envs stepped the shared compilation
