"""ppo_baseline.py learns: Pendulum on CPU, 4 envs in SubprocVecEnv, 40 iterations of 4 x 256 steps."""

import csv

import pytest
import torch

import ppo_baseline


@pytest.fixture
def one_torch_thread():
    # The SubprocVecEnv workers want the 2 cores too: torch's intra-op threads spinning against
    # them made these tiny networks ~10x slower. Results are the same either way.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_pendulum_reaches_minus_500(tmp_path, one_torch_thread):
    # ~1 minute on 2 idle cores. Seeds 1-4 end at -243, -193, -127 and -167 (random policy: ~-1200).
    out = tmp_path / "run"
    row = ppo_baseline.main([
        "--env", "Pendulum-v1", "--device", "cpu", "--seed", "1", "--num-envs", "4", "--num-eval-envs", "4",
        "--total-steps", "40960", "--num-steps-per-env", "256", "--num-minibatches", "8", "--num-epochs", "10",
        "--gamma", "0.95", "--learning-rate", "1e-3", "--schedule", "adaptive", "--ent-coef", "0",
        "--reward-scale", "0.1", "--no-clip-value-loss", "--actor-hidden-dims", "64", "64",
        "--critic-hidden-dims", "64", "64", "--eval-interval", "0", "--log-interval", "10", "--out", str(out),
    ])
    assert row["env_steps"] == 40960
    assert row["eval_return"] > -500, row
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    # training episodes (all cut by the 200-step time limit) got better too
    assert float(rows[-1]["train_return"]) > float(rows[0]["train_return"]) + 300, rows
    assert float(rows[-1]["train_length"]) == 200
