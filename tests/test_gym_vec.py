"""envs/gym_vec.py's worker groups: k envs per SubprocVecEnv worker change the speed, never the data."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
from envs import EnvError, auto_num_workers, check_env_options, resolve_num_workers
from envs.gym_vec import EnvGroup, GymVecEnv

NUM_ENVS, SEED, EPISODE_LENGTH, STEPS = 4, 3, 12, 30
# Envs 0 and 3 push hard and topple the pole within a few steps (termination); envs 1 and 2 barely
# push and last until the 12-step limit (truncation): both kinds of end, at different steps, mixed
# within a worker.
ACTION_SCALE = torch.tensor([[1.0], [0.02], [0.02], [1.0]])


def rollout(num_workers: int) -> tuple[dict[str, torch.Tensor], str]:
    venv = envs.make_env("InvertedPendulum-v5", NUM_ENVS, SEED, episode_length=EPISODE_LENGTH,
                         num_workers=num_workers)
    try:
        assert (venv.num_workers, venv.envs_per_worker) == (num_workers, NUM_ENVS // num_workers)
        assert (venv.num_obs, venv.num_actions, venv.max_episode_length) == (4, 1, EPISODE_LENGTH)
        assert venv.action_low.tolist() == [-3.0] and venv.action_high.tolist() == [3.0]
        generator = torch.Generator().manual_seed(0)
        record = {key: [] for key in ("obs", "rewards", "dones", "time_outs", "final_obs", "episode_length",
                                      "reward_survive")}
        obs, _ = venv.reset()
        record["reset_obs"] = obs
        for _ in range(STEPS):
            actions = (torch.rand(NUM_ENVS, 1, generator=generator) * 2 - 1) * ACTION_SCALE
            obs, rewards, dones, infos = venv.step(actions)
            for key, value in [("obs", obs), ("rewards", rewards), ("dones", dones),
                               ("time_outs", infos["time_outs"]), ("final_obs", infos["final_obs"]),
                               ("episode_length", infos["episode_length"]),
                               ("reward_survive", infos["log"]["reward_survive"])]:
                record[key].append(value)
        kind = type(venv.envs).__name__
    finally:
        venv.close()
    return {key: value if key == "reset_obs" else torch.stack(value) for key, value in record.items()}, kind


def test_grouped_workers_give_the_same_data_as_one_env_per_worker():
    reference, kind = rollout(4)  # one env per worker, as before grouping
    assert kind == "SubprocVecEnv"
    for num_workers, expected_kind in [(2, "SubprocVecEnv"), (1, "DummyVecEnv")]:
        data, kind = rollout(num_workers)
        assert kind == expected_kind
        for key, value in reference.items():
            assert torch.equal(data[key], value), (num_workers, key)

    # Env n is seeded seed + n, whatever the grouping (the old one-env-per-worker seeding).
    for n in range(NUM_ENVS):
        single = gym.make("InvertedPendulum-v5")
        first_obs = single.reset(seed=SEED + n)[0]
        single.close()
        assert torch.equal(reference["reset_obs"][n], torch.as_tensor(first_obs, dtype=torch.float32))
    assert len({tuple(row.tolist()) for row in reference["reset_obs"]}) == NUM_ENVS

    dones, time_outs = reference["dones"], reference["time_outs"]
    # final_obs is the observation before the automatic reset: it differs from obs exactly where done.
    assert torch.equal((reference["final_obs"] != reference["obs"]).any(-1), dones)
    # time outs exactly at the truncation step; every other end is a fall (reward 0, survive term 0)
    assert torch.equal(time_outs, dones & (reference["episode_length"] == EPISODE_LENGTH))
    falls = dones & ~time_outs
    assert torch.all(reference["rewards"][falls] == 0) and torch.all(reference["reward_survive"][falls] == 0)
    assert torch.all(reference["rewards"][~falls] == 1)
    assert time_outs[:, [1, 2]].any() and not time_outs[:, [0, 3]].any()
    assert falls[:, 0].sum() >= 2 and falls[:, 3].sum() >= 2
    assert not torch.equal(dones[:, 0], dones[:, 3])  # the falls of the two fallers come at different steps


class Counter(gym.Env):
    """obs = [seed of the last seeded reset, steps since reset]; ends after ``length`` steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    render_mode = "rgb_array"

    def __init__(self, length: int):
        self.length, self.seeded, self.t = length, -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.seeded = seed
        self.t = 0
        return np.array([self.seeded, self.t], dtype=np.float64), {}

    def step(self, action):
        self.t += 1
        obs = np.array([self.seeded, self.t], dtype=np.float64)
        return obs, float(action[0]), False, self.t == self.length, {"length": self.length}

    def render(self):
        return np.full((2, 2, 3), self.length, dtype=np.uint8)


def test_env_group_stacks_members_and_never_ends_itself():
    group = EnvGroup([lambda: Counter(2), lambda: Counter(3), lambda: Counter(5)], first_seed=40)
    assert group.observation_space.shape == (3, 2) and group.action_space.shape == (3, 1)
    assert group.single_observation_space.shape == (2,) and group.single_action_space.shape == (1,)
    assert np.all(group.action_space.low == -1.0) and group.action_space.dtype == np.float32
    obs, _ = group.reset()
    assert obs.tolist() == [[40, 0], [41, 0], [42, 0]]  # member j starts from first_seed + j
    for step in range(1, 4):
        obs, rewards, terminated, truncated, info = group.step(np.array([[0.5], [0.25], [-1.0]], np.float32))
        assert terminated is False and truncated is False
        assert rewards.tolist() == [0.5, 0.25, -1.0]
        assert info["member_dones"].tolist() == [step == 2, step == 3, False]
        assert [member["length"] for member in info["member_infos"]] == [2, 3, 5]
    # member 1 just hit its time limit: SB3's terminal observation and truncation flag, then a reset
    member = info["member_infos"][1]
    assert member["terminal_observation"].tolist() == [41, 3] and member["TimeLimit.truncated"]
    assert obs.tolist() == [[40, 1], [41, 0], [42, 3]]
    assert "terminal_observation" not in info["member_infos"][2]
    obs, _ = group.reset(seed=7)  # a worker seeded 7: member j gets 7 * 3 + j
    assert obs.tolist() == [[21, 0], [22, 0], [23, 0]]
    assert group.render().tolist() == np.full((2, 2, 3), 2).tolist()  # member 0's frame
    group.close()


def test_auto_num_workers_is_the_largest_divisor_up_to_the_cpu_count(monkeypatch):
    for cpus, num_envs, expected in [(16, 128, 16), (12, 128, 8), (16, 8, 8), (2, 4, 2), (2, 7, 1), (16, 1, 1),
                                     (6, 18, 6), (4, 18, 3)]:
        monkeypatch.setattr(os, "cpu_count", lambda cpus=cpus: cpus)
        assert auto_num_workers(num_envs) == expected, (cpus, num_envs)
        assert resolve_num_workers(num_envs) == expected
    monkeypatch.setattr(os, "cpu_count", lambda: None)  # unknown: one worker
    assert auto_num_workers(16) == 1
    # the eval envs' rule: also capped by an explicit --num-workers
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert auto_num_workers(16, 6) == 4 and auto_num_workers(16, 32) == 16 and auto_num_workers(3, 2) == 1
    # make_env applies it
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    venv = envs.make_env("Pendulum-v1", 4, 0)
    try:
        assert (venv.num_workers, venv.envs_per_worker, type(venv.envs).__name__) == (2, 2, "SubprocVecEnv")
    finally:
        venv.close()


@pytest.mark.parametrize("num_workers", [1, 2])
def test_a_renderer_that_fails_gives_its_reason_and_the_envs_go_on(num_workers):
    # Pendulum draws with pygame, which the project does not install: what this process's own
    # Pendulum gives (a frame, or the error) is what the vector env's env 0 must give, in a worker too
    reference = gym.make("Pendulum-v1", render_mode="rgb_array")
    reference.reset(seed=0)
    try:
        expected = reference.render()
    except Exception as error:
        expected = f"{type(error).__name__}: {str(error).splitlines()[0]}"
    reference.close()
    venv = GymVecEnv("Pendulum-v1", 2, 0, render=True, num_workers=num_workers)
    try:
        venv.reset()
        if isinstance(expected, str):
            with pytest.raises(NotImplementedError) as raised:
                venv.render()
            assert str(raised.value) == expected
        else:
            assert venv.render().shape == expected.shape
        obs, *_ = venv.step(torch.zeros(2, 1))  # every worker still answers
        assert obs.shape == (2, 3)
    finally:
        venv.close()


def test_a_num_workers_that_does_not_divide_num_envs_is_refused(menagerie_path):
    # check_env_options also looks for the HBLike robot's model (tests/test_hblike.py checks that part)
    h1_model = {"menagerie_path": str(menagerie_path)}
    expected = ("--num-workers 3 does not divide --num-envs 8 (every worker steps the same number of envs); "
                "pass one of 1, 2, 4, 8, or leave --num-workers unset for the largest divisor of --num-envs up "
                "to the CPU count")
    with pytest.raises(EnvError) as error:
        resolve_num_workers(8, 3)
    assert str(error.value) == expected
    with pytest.raises(EnvError) as error:
        envs.make_env("Pendulum-v1", 8, 0, num_workers=3)
    assert str(error.value) == expected
    with pytest.raises(EnvError) as error:
        check_env_options("HBLike-H1Walk-v0", num_envs=8, num_workers=3, **h1_model)
    assert str(error.value) == expected
    check_env_options("HBLike-H1Walk-v0", num_envs=8, num_workers=4, **h1_model)
    with pytest.raises(EnvError, match=r"^--num-workers 7 does not divide --num-envs 720 .*; pass a divisor of 720, "):
        resolve_num_workers(720, 7)  # 720 has 30 divisors: too many to list
    with pytest.raises(EnvError) as error:
        resolve_num_workers(8, 0)
    assert str(error.value) == ("--num-workers must be positive, got 0; pass a divisor of --num-envs, or leave "
                                "--num-workers unset for the largest divisor of --num-envs up to the CPU count")


def test_playground_refuses_num_workers(menagerie_path):
    # _refuse_unsupported is what check_env_options and make_env apply; resolving a Playground name
    # would import MuJoCo Playground (~10 s), so the suite is named directly.
    from envs import _refuse_unsupported, _supported_options

    with pytest.raises(EnvError) as error:
        _refuse_unsupported("playground", {"num_workers": 4}, _supported_options("T1JoystickFlatTerrain", "playground"))
    assert str(error.value) == "--num-workers 4 is not supported by playground envs; leave it at None"
    _refuse_unsupported("playground", {"num_workers": None}, _supported_options("T1JoystickFlatTerrain", "playground"))
    check_env_options("Pendulum-v1", num_workers=2)
    check_env_options("HBLike-H1Walk-v0", num_workers=2, menagerie_path=str(menagerie_path))


class EnvsBuilt(Exception):
    pass


@pytest.mark.parametrize("script", ["fast_td3", "fast_sac", "ppo_baseline"])
def test_scripts_give_eval_envs_the_auto_rule_capped_by_num_workers(script, monkeypatch):
    module = __import__(script)
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    for flags, expected in [(["--num-workers", "4"], [(8, 4), (6, 3)]), ([], [(8, None), (6, None)])]:
        calls = []

        def make_env(name, num_envs, seed, device, render=False, calls=calls, **options):
            calls.append((num_envs, options["num_workers"]))
            if len(calls) == 2:  # training and eval envs asked for: no need to build or train
                raise EnvsBuilt
            return None

        monkeypatch.setattr(module, "make_env", make_env)
        args, _ = module.parse_args(["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "8",
                                     "--num-eval-envs", "6", *flags])
        with pytest.raises(EnvsBuilt):
            module.train(args)
        assert calls == expected, flags


@pytest.mark.parametrize("case", ["workers_alive", "a_worker_killed", "a_worker_failed_to_build"])
def test_a_process_that_dies_without_closing_its_worker_envs_still_exits(case, tmp_path):
    # The workers ignore SIGTERM (so that a stop signal reaches the training script first), which
    # once made multiprocessing's exit handler wait for them forever after any uncaught exception;
    # with one worker dead, SubprocVecEnv.close() raises on its pipe before it reaches the others,
    # and where a worker dies building its envs, SubprocVecEnv's constructor raises.
    import subprocess
    import sys
    import time

    make_kwargs = "{'no_such_option': 1}" if case == "a_worker_failed_to_build" else "None"
    kill = "    venv.envs.processes[0].kill(); venv.envs.processes[0].join()\n" if case == "a_worker_killed" else ""
    dying = tmp_path / "dying"  # written as the exception leaves: from then on only the exit is left
    code = ("from envs.gym_vec import GymVecEnv\n"
            "try:\n"
            f"    venv = GymVecEnv('Pendulum-v1', 2, 0, num_workers=2, make_kwargs={make_kwargs})\n"
            "    venv.reset()\n"
            + kill
            + "    raise SystemExit('died with the envs open')\n"
            f"finally:\n    open({str(dying)!r}, 'w').close()\n")
    with open(tmp_path / "stderr", "w+") as stderr_file:
        process = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                                   stdout=subprocess.DEVNULL, stderr=stderr_file)
        try:
            # Starting the workers takes what it takes (tens of seconds on a loaded machine); the exit
            # after the exception takes a moment, and a hang there lasts forever.
            started = time.monotonic()
            while not dying.exists() and process.poll() is None and time.monotonic() - started < 600:
                time.sleep(0.1)
            assert dying.exists(), "the process ended, or its envs never started, before the exception"
            process.wait(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("the process hung at exit, waiting for its worker processes")
        finally:
            process.kill()
        stderr_file.seek(0)
        stderr = stderr_file.read()
    if case == "a_worker_failed_to_build":  # the worker's own traceback names the cause
        assert process.returncode == 1 and "unexpected keyword argument 'no_such_option'" in stderr
    else:
        assert (process.returncode, stderr.strip().splitlines()[-1]) == (1, "died with the envs open")


def test_worker_envs_dropped_unclosed_end_their_workers():
    import gc
    import time

    venv = GymVecEnv("Pendulum-v1", 2, 0, num_workers=2)
    processes = venv.envs.processes
    del venv
    gc.collect()  # their pipes close, and each worker leaves its loop
    deadline = time.monotonic() + 30
    while any(process.is_alive() for process in processes) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(process.is_alive() for process in processes)


@contextlib.contextmanager
def registered(env_id: str, env_class: type[gym.Env]):
    """env_id in gymnasium's registry for the block only, so no other test sees it."""
    gym.register(env_id, entry_point=env_class)
    try:
        yield
    finally:
        gym.registry.pop(env_id)


class _NeedsAMissingPackage(gym.Env):
    def __init__(self):
        raise gym.error.DependencyNotInstalled('Box2D is not installed, run `pip install "gymnasium[box2d]"`')


@pytest.mark.parametrize("script", ["fast_td3", "fast_sac", "ppo_baseline"])
def test_a_gymnasium_id_that_cannot_be_trained_stops_with_one_line(script, tmp_path, capsys):
    """Raised in a SubprocVecEnv worker, a discrete action space or a missing package came back as
    the worker's traceback and a broken pipe, after the run directory was made."""
    module = __import__(script)
    with pytest.raises(SystemExit) as stop:
        module.main(["--env", "CartPole-v1", "--device", "cpu", "--out", str(tmp_path / "run")])
    assert stop.value.code == (f"{script}.py: error: CartPole-v1 has a Discrete action space; these algorithms "
                               "need a continuous (Box) one")
    assert not (tmp_path / "run").exists()

    with registered("NeedsAMissingPackage-v0", _NeedsAMissingPackage), pytest.raises(EnvError) as error:
        check_env_options("NeedsAMissingPackage-v0")
    assert str(error.value) == ('NeedsAMissingPackage-v0 cannot be made here: Box2D is not installed, run '
                                '`pip install "gymnasium[box2d]"`')


class _UnboundedActions(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-np.inf, np.inf, (1,))


def test_an_action_space_without_finite_bounds_is_refused():
    """Actions in [-1, 1] map onto the bounds: infinite ones made every action NaN, without a word."""
    with registered("UnboundedActions-v0", _UnboundedActions), pytest.raises(EnvError) as error:
        check_env_options("UnboundedActions-v0")
    assert str(error.value) == ("UnboundedActions-v0's action space Box(-inf, inf, (1,), float32) is unbounded; "
                                "these algorithms need finite bounds (wrap the env in a gymnasium ActionWrapper "
                                "whose action_space has them)")


@pytest.mark.parametrize("num_workers", [1, 2])
def test_actions_of_another_shape_are_refused_with_any_worker_count(num_workers):
    """One worker cropped a [5, 1] or [4, 2] batch to what it needed and two reshaped a [4]; now
    every worker count refuses them all."""
    env = GymVecEnv("Pendulum-v1", 4, seed=0, num_workers=num_workers)
    try:
        env.reset()
        for shape in [(4,), (5, 1), (4, 2)]:
            with pytest.raises(ValueError) as error:
                env.step(torch.zeros(shape))
            assert str(error.value) == f"actions must have shape [num_envs, num_actions] = [4, 1], got {list(shape)}"
        obs, rewards, dones, infos = env.step(torch.zeros(4, 1))  # the envs go on
        assert obs.shape == (4, 3) and rewards.shape == (4,)
    finally:
        env.close()
