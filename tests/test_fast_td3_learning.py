"""fast_td3.py learns: Pendulum on CPU, and a MuJoCo task runs through SubprocVecEnv."""

import fast_td3


def test_pendulum_reaches_minus_400(tmp_path):
    # small networks and batch; 4 envs in SubprocVecEnv; ~1-2 minutes on 2 cores
    row = fast_td3.main([
        "--env", "Pendulum-v1", "--device", "cpu", "--seed", "1", "--num-envs", "4", "--num-eval-envs", "8",
        "--total-steps", "8000", "--num-updates", "4", "--batch-size", "256", "--actor-hidden-dims", "64", "64",
        "--critic-hidden-dims", "64", "64", "--v-min", "-1600", "--v-max", "0", "--eval-interval", "0",
        "--log-interval", "500", "--out", str(tmp_path / "run"),
    ])
    assert row["env_steps"] == 8000
    assert row["eval_return"] > -400, row


def test_halfcheetah_runs_through_subprocvecenv(tmp_path):
    row = fast_td3.main([
        "--env", "HalfCheetah-v5", "--device", "cpu", "--num-envs", "4", "--num-eval-envs", "2",
        "--total-steps", "3000", "--batch-size", "128", "--actor-hidden-dims", "32", "--critic-hidden-dims", "32",
        "--episode-length", "250", "--out", str(tmp_path / "run"),
    ])
    assert row["env_steps"] == 3000
    assert row["train_length"] == 250  # episodes ended by the time limit and were counted
    assert row["eval_length"] == 250
