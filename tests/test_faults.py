"""A CPU env worker process that dies mid-run (a segfault in MuJoCo, the out-of-memory killer's SIGKILL): the vector
env raises one EnvWorkerDied naming the env, the worker (index and pid), the envs it stepped and how it died, and the
scripts stop as for a stop signal, with a checkpoint and replay buffer and the --resume command that goes on."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import fast_td3
from envs import EnvError, EnvWorkerDied
from envs.gym_vec import GymVecEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from fault_battery import children  # noqa: E402  (the /proc walk the battery's worker_sigkill case uses)

REPO = Path(__file__).resolve().parents[1]


def assert_all_ended(venv: GymVecEnv) -> None:
    assert [process.exitcode is not None for process in venv.envs.processes] == [True] * venv.num_workers


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSEGV])
def test_a_killed_worker_raises_one_error_naming_it(sig):
    venv = GymVecEnv("Pendulum-v1", 4, 0, num_workers=2)
    venv.reset()
    venv.step(torch.zeros(4, 1))
    worker = venv.envs.processes[1]
    os.kill(worker.pid, sig)
    worker.join()  # dead before the next step: no race with it
    with pytest.raises(EnvWorkerDied) as died:
        venv.step(torch.zeros(4, 1))
    error = died.value
    assert isinstance(error, EnvError)  # what the scripts' main() reports as one line
    assert (error.env_id, error.worker, error.num_workers, error.pid, error.envs, error.exitcode) == (
        "Pendulum-v1", 1, 2, worker.pid, range(2, 4), -sig)
    how = {signal.SIGKILL: "was killed by SIGKILL (signal 9): the kernel's out-of-memory killer sends it (see "
                           "`dmesg`), as does kill -9",
           signal.SIGSEGV: "was killed by SIGSEGV (signal 11): a segmentation fault, in the simulator or another "
                           "extension"}[sig]
    assert str(error) == (f"Pendulum-v1: env worker 1 of 2 (pid {worker.pid}), which stepped envs 2-3 of 4, {how}; "
                          "the envs cannot go on without their state")
    assert_all_ended(venv)  # the other worker too
    with pytest.raises(EnvWorkerDied) as again:  # every later call says the same
        venv.reset()
    assert str(again.value) == str(error)
    venv.close()  # and closing raises nothing


class _DiesInItsThirdStep(gym.Env):
    """Pendulum whose env seeded 3 kills its own worker process in the middle of its third step."""

    def __init__(self):
        self.env = gym.make("Pendulum-v1")
        self.observation_space, self.action_space = self.env.observation_space, self.env.action_space
        self.seed, self.steps = None, 0

    def reset(self, *, seed=None, options=None):
        self.seed = seed if seed is not None else self.seed
        return self.env.reset(seed=seed)

    def step(self, action):
        self.steps += 1
        if self.seed == 3 and self.steps == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        return self.env.step(action)


def test_a_worker_that_dies_during_a_step_is_named():
    """The training process waits for the step's results when the worker dies (SubprocVecEnv's recv, not its send)."""
    gym.register("DiesInItsThirdStep-v0", entry_point=_DiesInItsThirdStep)
    try:
        venv = GymVecEnv("DiesInItsThirdStep-v0", 4, 0, num_workers=2)
    finally:
        gym.registry.pop("DiesInItsThirdStep-v0")
    pid = venv.envs.processes[1].pid
    venv.reset()
    venv.step(torch.zeros(4, 1))
    venv.step(torch.zeros(4, 1))
    with pytest.raises(EnvWorkerDied) as died:
        venv.step(torch.zeros(4, 1))
    assert (died.value.worker, died.value.pid, died.value.envs, died.value.exitcode) == (1, pid, range(2, 4), -9)
    assert_all_ended(venv)
    venv.close()


def test_a_run_whose_worker_is_killed_checkpoints_and_resumes(tmp_path, capsys):
    """A real run with 2 SubprocVecEnv workers, one SIGKILLed once two metrics rows are logged (the run goes on for
    10M steps, so it is mid-run however loaded the machine is)."""
    out = tmp_path / "run"
    flags = ["--env", "Pendulum-v1", "--device", "cpu", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16",
             "--num-envs", "2", "--num-workers", "2", "--num-eval-envs", "1", "--batch-size", "32", "--num-atoms", "11",
             "--buffer-size", "500", "--num-updates", "1", "--learning-starts", "2", "--total-steps", "10000000",
             "--log-interval", "2", "--eval-interval", "0", "--out", str(out)]
    process = subprocess.Popen([sys.executable, str(REPO / "fast_td3.py"), *flags], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not (out / "metrics.csv").exists() or len((out / "metrics.csv").read_text().splitlines()) < 3:
            if process.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the run ended or stalled before two metrics rows:\n{process.communicate()[1][-2000:]}")
            time.sleep(0.5)
        # SubprocVecEnv starts its workers from a forkserver, the run's child; the eval env steps in the run itself
        server = [pid for pid, command in children(process.pid).items() if "multiprocessing.forkserver" in command]
        assert len(server) == 1, children(process.pid)
        workers = sorted(children(server[0]))
        assert len(workers) == 2, children(server[0])
        killed = workers[1]
        os.kill(killed, signal.SIGKILL)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 1, stderr[-2000:]
    checkpoints = list((out / "checkpoints").glob("*.pt"))
    assert len(checkpoints) == 1 and checkpoints[0].name.startswith("step_"), checkpoints
    checkpoint = checkpoints[0]
    assert checkpoint.with_suffix(".buffer").exists()
    message = stderr.strip().splitlines()[-1]
    worker = re.search(rf"env worker (\d) of 2 \(pid {killed}\)", message)
    assert worker, message
    assert message == (f"fast_td3.py: error: Pendulum-v1: env worker {worker[1]} of 2 (pid {killed}), which stepped "
                       f"env {worker[1]} of 2, was killed by SIGKILL (signal 9): the kernel's out-of-memory killer "
                       "sends it (see `dmesg`), as does kill -9; the envs cannot go on without their state; the run "
                       f"stopped with a checkpoint: continue with python fast_td3.py --resume {checkpoint}")
    stopped = torch.load(checkpoint, weights_only=False)["counters"]
    assert 2 * stopped["iteration"] == int(checkpoint.stem.removeprefix("step_")) == stopped["env_steps"]
    assert stopped["iteration"] >= 4  # two rows of 2 iterations each were logged before the kill

    capsys.readouterr()
    fast_td3.main(["--resume", str(checkpoint), "--total-steps", str(2 * (stopped["iteration"] + 3))])
    assert f"replay buffer restored: {stopped['iteration']} steps of each of 2 envs" in capsys.readouterr().out
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["counters"]
    assert resumed["iteration"] == stopped["iteration"] + 3
    assert resumed["updates"] == stopped["updates"] + 3  # learning_starts (2) is past: every iteration updates
    assert np.isfinite(resumed["wall_time_s"])
