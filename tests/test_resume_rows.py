"""What all three scripts share about stopping and resuming: a resume from an earlier checkpoint
drops the metrics rows (and TensorBoard events) past it, and a stop signal cuts an evaluation short
so that a preempted run checkpoints within its grace period."""

import csv

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import fast_sac
import fast_td3
import ppo_baseline
from envs import make_env

NETS = ["--device", "cpu", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16"]
OFF_POLICY = [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--batch-size", "32", "--num-atoms", "11",
              "--buffer-size", "500", "--num-updates", "1"]
# (module, its tiny flags, env steps per iteration): checkpoints every 4 iterations, rows every 2
SCRIPTS = [
    pytest.param(fast_td3, OFF_POLICY, 2, id="fast_td3"),
    pytest.param(fast_sac, OFF_POLICY, 2, id="fast_sac"),
    pytest.param(ppo_baseline, [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--num-steps-per-env", "8",
                                "--num-minibatches", "2", "--num-epochs", "1"], 16, id="ppo"),
]


def env_steps_column(path):
    with open(path) as f:
        return [int(row["env_steps"]) for row in csv.DictReader(f)]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_resuming_an_earlier_checkpoint_drops_the_rows_past_it(tmp_path, capsys, module, tiny, per_iteration):
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(12 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", "--save-interval", "4", *tiny])
    assert env_steps_column(out / "metrics.csv") == [per_iteration * i for i in range(2, 13, 2)]
    earlier = out / "checkpoints" / f"step_{4 * per_iteration}.pt"

    module.main(["--resume", str(earlier), "--total-steps", str(8 * per_iteration)])
    assert (f"metrics.csv: dropped 4 rows logged after env step {4 * per_iteration} (the checkpoint's); "
            "the resumed run logs them again") in capsys.readouterr().out
    assert env_steps_column(out / "metrics.csv") == [per_iteration * i for i in (2, 4, 6, 8)]
    events = EventAccumulator(str(out))
    events.Reload()
    assert [event.step for event in events.Scalars("wall_time_s")] == [per_iteration * i for i in (2, 4, 6, 8)]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_stop_signal_cuts_an_evaluation_short(monkeypatch, module, tiny, per_iteration):
    args = module.parse_args(["--env", "Pendulum-v1", *tiny])[0]
    agent_class = {fast_td3: "FastTD3", fast_sac: "FastSAC", ppo_baseline: "PPO"}[module]
    agent = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    envs = make_env("Pendulum-v1", 1, 0, "cpu")
    steps = []
    step = type(envs).step
    monkeypatch.setattr(type(envs), "step", lambda self, actions: (steps.append(1), step(self, actions))[1])
    policy = [agent.act] if module is ppo_baseline else []
    _, length, _ = module.evaluate(agent, *policy, envs, False)
    assert len(steps) == 200 and length == 200  # Pendulum's episodes last 200 steps
    steps.clear()
    module.evaluate(agent, *policy, envs, False, [15])  # SIGTERM has arrived
    assert len(steps) == 1
    envs.close()
