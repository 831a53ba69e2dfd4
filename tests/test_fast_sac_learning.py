"""fast_sac.py learns: Pendulum-v1 on CPU reaches a mean evaluation return above -400."""

import pytest
import torch

import fast_sac


@pytest.fixture
def one_torch_thread():
    # 64-wide networks and batches of 256 gain nothing from intra-op threads, and on a shared 2-core
    # machine OpenMP threads waiting for each other made the updates 5-30x slower (measured). The
    # SubprocVecEnv workers are separate processes either way.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_pendulum_reaches_minus_400(tmp_path, one_torch_thread):
    # hparams.yaml's defaults (init_alpha 0.001, log-std in [-5, 0], target entropy -1) with small
    # networks and batch: 4 envs in SubprocVecEnv, 1500 iterations x 4 updates. About 45 s of
    # training plus ~20 s of env start-up on a busy 2-core machine. Seeds 1-3 all ended at -90 to
    # -140 (evaluation returns at 4000-5000 steps were -150 to -300: the margin is in the last steps).
    row = fast_sac.main([
        "--env", "Pendulum-v1", "--device", "cpu", "--seed", "1", "--num-envs", "4", "--num-eval-envs", "8",
        "--total-steps", "6000", "--num-updates", "4", "--batch-size", "256", "--actor-hidden-dims", "64", "64",
        "--critic-hidden-dims", "64", "64", "--v-min", "-1600", "--v-max", "0", "--eval-interval", "0",
        "--log-interval", "250", "--out", str(tmp_path / "run"),
    ])
    assert row["env_steps"] == 6000
    assert row["eval_return"] > -400, row
    assert row["alpha"] > 0.001  # the temperature rose: the policy's entropy sat below the target
