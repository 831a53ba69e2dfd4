"""The project's main job, fast_td3.py on T1JoystickRough, for a handful of iterations on CPU."""

import csv
from pathlib import Path

import pytest

import fast_td3

MENAGERIE_STANDIN = Path(__file__).resolve().parents[2] / "shared" / "menagerie-standin"


def test_fast_td3_trains_on_t1_joystick_rough(tmp_path):
    if not (MENAGERIE_STANDIN / "booster_t1").is_dir():
        pytest.fail(f"the Menagerie stand-in is missing at {MENAGERIE_STANDIN}")
    out = tmp_path / "run"
    # tiny settings; the eval env has the training env's shapes so it reuses its compilation
    row = fast_td3.main([
        "--env", "T1JoystickRough", "--device", "cpu", "--menagerie-path", str(MENAGERIE_STANDIN),
        "--num-envs", "2", "--num-eval-envs", "2", "--total-steps", "24", "--episode-length", "6",
        "--learning-starts", "2", "--batch-size", "16", "--buffer-size", "20",
        "--actor-hidden-dims", "16", "--critic-hidden-dims", "16", "--num-atoms", "11", "--out", str(out),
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
