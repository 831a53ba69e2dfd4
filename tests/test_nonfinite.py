"""Non-finite steps at the env boundary (envs.base, "Non-finite steps"), in every suite.

An env broken at a step (NaN state, a model driven to blow up, injected NaN observations) must
come out of step() terminated (not timed out), reset from its own key or seed, with reward 0, its
reset observation as final observation, finite bookkeeping and one more in
infos["log"]["nonfinite_resets"]; every other env must step exactly as in an identical vector
env without the fault (its twin).
"""

from __future__ import annotations

import copy
import math

import gymnasium as gym
import jax
import mujoco
import numpy as np
import pytest
import torch

import envs
from envs import EnvError, check_env_options
from envs.playground import PlaygroundVecEnv

NUM_ENVS, BROKEN = 4, 1  # env BROKEN is the one each fault hits
EPISODE = 20  # steps; no test reaches the time limit, and CartpoleBalance never ends by itself
STEPPED = ("obs", "rewards", "dones", "time_outs", "final_obs", "final_critic_obs", "critic_obs",
           "episode_return", "episode_length")


def step(env, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    obs, rewards, dones, infos = env.step(actions)
    out = {"obs": obs, "rewards": rewards, "dones": dones, **{key: infos[key] for key in STEPPED[3:]}}
    out["log"] = infos["log"]
    return {key: value.clone() if isinstance(value, torch.Tensor) else value for key, value in out.items()}


def assert_nothing_non_finite(out: dict[str, torch.Tensor]) -> None:
    for key in ("obs", "critic_obs", "final_obs", "final_critic_obs", "rewards", "episode_return"):
        assert out[key].isfinite().all(), key
    assert out["log"]["nonfinite_resets"].shape == () and out["log"]["nonfinite_resets"].dtype == torch.float32


def assert_same_except(out: dict, twin_out: dict, envs_apart: list[int]) -> None:
    """Every env but ``envs_apart`` stepped exactly as in the twin."""
    others = [i for i in range(NUM_ENVS) if i not in envs_apart]
    for key in STEPPED:
        assert torch.equal(out[key][others], twin_out[key][others]), key
    for key, value in out["log"].items():
        if key != "nonfinite_resets":
            assert torch.equal(value[others], twin_out["log"][key][others]), key


def assert_ended_and_reset(out: dict, i: int, reset_obs: torch.Tensor, length: int) -> None:
    assert out["dones"][i] and not out["time_outs"][i]
    assert out["rewards"][i] == 0
    assert out["episode_length"][i] == length
    # the replaced final observation is the reset one, the new episode's first
    assert torch.equal(out["final_obs"][i], reset_obs) and torch.equal(out["obs"][i], reset_obs)
    assert torch.equal(out["final_critic_obs"][i], out["critic_obs"][i])


# --- MuJoCo Playground (CartpoleBalance on the CPU) ---


@pytest.fixture(scope="module")
def cartpoles() -> tuple[PlaygroundVecEnv, PlaygroundVecEnv]:
    """Two identical envs (they share one compiled step); each test resets both."""
    return tuple(PlaygroundVecEnv("CartpoleBalance", NUM_ENVS, seed=0, episode_length=EPISODE) for _ in range(2))


def next_reset_obs(env: PlaygroundVecEnv) -> torch.Tensor:
    """The observations the automatic reset of the next step gives each env (from its own key)."""
    keys = jax.vmap(jax.random.split)(env._carry.reset_key)[:, 0]
    return torch.from_dlpack(jax.jit(env._reset_batch)(keys).obs).clone()


def with_qvel(env: PlaygroundVecEnv, i: int, value: float) -> None:
    """Sets env i's qvel to ``value`` in the carried state (the same array types: no new compile)."""
    state = env._carry.env_state
    qvel = state.data.qvel.at[i].set(value)
    env._carry = env._carry._replace(env_state=state.replace(data=state.data.replace(qvel=qvel)))


@pytest.mark.parametrize("value", [math.nan, 1e11], ids=["nan", "beyond-mjMAXVAL"])
def test_playground_broken_state_ends_and_resets_that_env_only(cartpoles, value):
    """NaN: Cartpole ends the episode itself, but that step's observation is NaN. 1e11: Cartpole
    steps on with finite observations for several steps, but that is beyond MuJoCo's bound of a
    sane state (1e10), so it is ended too."""
    env, twin = cartpoles
    env._env_key = twin._env_key  # the same reset keys, however often each was reset before
    env.reset()
    twin.reset()
    generator = torch.Generator().manual_seed(0)
    start = env._carry.nonfinite_resets.item()
    for _ in range(2):
        actions = torch.rand(NUM_ENVS, 1, generator=generator) * 2 - 1
        out, twin_out = step(env, actions), step(twin, actions)
        assert_same_except(out, twin_out, [])
    return_so_far = out["episode_return"][BROKEN]

    with_qvel(env, BROKEN, value)
    reset_obs = next_reset_obs(env)[BROKEN]
    actions = torch.rand(NUM_ENVS, 1, generator=generator) * 2 - 1
    out, twin_out = step(env, actions), step(twin, actions)
    assert_nothing_non_finite(out)
    assert_ended_and_reset(out, BROKEN, reset_obs, length=3)
    assert out["episode_return"][BROKEN] == return_so_far  # with reward 0
    assert all(out["log"][key][BROKEN] == 0 for key in env.metric_names)  # its reward terms too
    assert out["log"]["nonfinite_resets"] == start + 1 and twin_out["log"]["nonfinite_resets"] == 0
    assert_same_except(out, twin_out, [BROKEN])

    actions = torch.rand(NUM_ENVS, 1, generator=generator) * 2 - 1
    out, twin_out = step(env, actions), step(twin, actions)
    assert out["episode_length"][BROKEN] == 1 and not out["dones"].any()  # a new episode, running
    assert_nothing_non_finite(out)
    assert_same_except(out, twin_out, [BROKEN])
    # the count runs over reset(), whose carry has the same types: the step is still compiled once
    env.reset()
    out = step(env, actions)
    assert out["log"]["nonfinite_resets"] == start + 1
    assert env.step_traces == 1 and env._jitted_step._cache_size() == 1


def test_playground_nan_injection(cartpoles):
    """A fifth of the envs' observations turn NaN at each step: those envs end and restart, the others
    step as the twin does; the counter counts them."""
    _, twin = cartpoles
    env = PlaygroundVecEnv("CartpoleBalance", NUM_ENVS, seed=0, episode_length=EPISODE, nan_injection_rate=0.2)
    assert env._jitted_step is not twin._jitted_step  # the rate is a constant of the compiled step
    env._env_key = twin._env_key  # (the twin was reset by other tests) both start from the same keys
    env.reset()
    twin.reset()
    generator = torch.Generator().manual_seed(1)
    hit_so_far = torch.zeros(NUM_ENVS, dtype=torch.bool)
    lengths = torch.zeros(NUM_ENVS, dtype=torch.long)
    total = 0
    for _ in range(8):
        reset_obs = next_reset_obs(env)
        actions = torch.rand(NUM_ENVS, 1, generator=generator) * 2 - 1
        out, twin_out = step(env, actions), step(twin, actions)
        assert_nothing_non_finite(out)
        assert not out["time_outs"].any() and not twin_out["dones"].any()
        lengths += 1
        hit = out["dones"]  # Cartpole never ends by itself: every end is an injection
        for i in torch.nonzero(hit).flatten().tolist():
            assert_ended_and_reset(out, i, reset_obs[i], length=int(lengths[i]))
        assert torch.equal(out["episode_length"], lengths)
        lengths[hit] = 0
        total += int(hit.sum())
        assert out["log"]["nonfinite_resets"] == total
        hit_so_far |= hit
        assert_same_except(out, twin_out, torch.nonzero(hit_so_far).flatten().tolist())
    assert 0 < total and not hit_so_far.all()  # (0.2 of 32 steps; this seed hits some, not all)


# --- SubprocVecEnv suites (gymnasium, HBLike, HumanoidBench: envs.gym_vec) ---


def break_qvel(env: gym.Env) -> None:
    env.unwrapped.data.qvel[:] = np.nan  # CPU MuJoCo restarts it from qpos0 mid-step, finite


def blow_up(env: gym.Env) -> None:
    # a real model driven to blow up: forces 1e12 times too strong; MuJoCo warns "Nan, Inf or huge
    # value in QACC" and restarts the simulation from its default pose, every observation finite
    env.unwrapped.model.actuator_gear[:, 0] *= 1e12


def blow_up_without_autoreset(env: gym.Env) -> None:
    blow_up(env)  # and MuJoCo carries the exploding state on (1e31 after one step)
    env.unwrapped.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET


def break_pendulum(env: gym.Env) -> None:  # no MuJoCo: a NaN observation and reward
    env.unwrapped.state = np.array([np.nan, np.nan])


def heal(env: gym.Env, nominal: gym.Env) -> None:
    model, nominal_model = env.unwrapped.model, nominal.unwrapped.model
    model.actuator_gear[:] = nominal_model.actuator_gear
    model.opt.disableflags = nominal_model.opt.disableflags


CPU_FAULTS = {
    "mujoco-nan-qvel": ("InvertedPendulum-v5", break_qvel),
    "mujoco-blow-up": ("InvertedPendulum-v5", blow_up),
    "mujoco-blow-up-without-autoreset": ("InvertedPendulum-v5", blow_up_without_autoreset),
    "classic-control-nan-state": ("Pendulum-v1", break_pendulum),
    "hblike-nan-qvel": ("HBLike-H1Stand-v0", break_qvel),
}


def make_cpu(env_id: str, menagerie=None, **options):
    if menagerie is not None:  # the robot models of HBLike-* tasks (conftest's menagerie_path)
        options["menagerie_path"] = str(menagerie)
    return envs.make_env(env_id, NUM_ENVS, seed=3, episode_length=EPISODE, **options)


def cpu_reset_obs(env_id: str, member: gym.Env, menagerie=None) -> torch.Tensor:
    """The observation ``member`` resets to next, from its own random generator (left as it is)."""
    kwargs = {"menagerie_path": str(menagerie)} if menagerie is not None else {}
    probe = gym.wrappers.FlattenObservation(gym.make(env_id, **kwargs))
    try:
        probe.reset(seed=0)
        probe.unwrapped._np_random = copy.deepcopy(member.unwrapped.np_random)
        return torch.as_tensor(probe.reset()[0], dtype=torch.float32)
    finally:
        probe.close()


@pytest.mark.parametrize("fault", list(CPU_FAULTS))
def test_cpu_broken_state_ends_and_resets_that_env_only(fault, request):
    env_id, breaks = CPU_FAULTS[fault]
    menagerie = request.getfixturevalue("menagerie_path") if env_id.startswith("HBLike-") else None
    env, twin = make_cpu(env_id, menagerie, num_workers=1), make_cpu(env_id, menagerie, num_workers=1)
    try:
        env.reset()
        twin.reset()
        generator = torch.Generator().manual_seed(0)
        small = 0.05  # small actions: nothing falls or ends by itself in these few steps
        for _ in range(2):
            actions = (torch.rand(NUM_ENVS, env.num_actions, generator=generator) * 2 - 1) * small
            out, twin_out = step(env, actions), step(twin, actions)
            assert_same_except(out, twin_out, [])
        return_so_far = out["episode_return"][BROKEN]

        member = env.envs.envs[BROKEN]
        breaks(member)
        reset_obs = cpu_reset_obs(env_id, member, menagerie)
        actions = (torch.rand(NUM_ENVS, env.num_actions, generator=generator) * 2 - 1) * small
        out, twin_out = step(env, actions), step(twin, actions)
        assert not twin_out["dones"].any()
        assert_nothing_non_finite(out)
        assert_ended_and_reset(out, BROKEN, reset_obs, length=3)
        assert out["episode_return"][BROKEN] == return_so_far  # with reward 0
        assert all(out["log"][key][BROKEN] == 0 for key in out["log"] if key != "nonfinite_resets")
        assert out["log"]["nonfinite_resets"] == 1 and twin_out["log"]["nonfinite_resets"] == 0
        assert_same_except(out, twin_out, [BROKEN])

        if hasattr(member.unwrapped, "model"):
            heal(member, twin.envs.envs[BROKEN])
        actions = (torch.rand(NUM_ENVS, env.num_actions, generator=generator) * 2 - 1) * small
        out, twin_out = step(env, actions), step(twin, actions)
        assert out["episode_length"][BROKEN] == 1 and not out["dones"].any()  # a new episode, running
        assert out["log"]["nonfinite_resets"] == 1
        assert_nothing_non_finite(out)
        assert_same_except(out, twin_out, [BROKEN])
    finally:
        env.close()
        twin.close()


def test_cpu_nan_injection_in_worker_processes():
    """Injected NaN observations, in two SubprocVecEnv workers of two envs each."""
    env = make_cpu("InvertedPendulum-v5", num_workers=2, nan_injection_rate=0.2)
    twin = make_cpu("InvertedPendulum-v5", num_workers=2)
    try:
        env.reset()
        twin.reset()
        hit_so_far = torch.zeros(NUM_ENVS, dtype=torch.bool)
        lengths = torch.zeros(NUM_ENVS, dtype=torch.long)
        total = 0
        for _ in range(8):
            actions = torch.zeros(NUM_ENVS, 1)  # the pendulums stay up for these steps
            out, twin_out = step(env, actions), step(twin, actions)
            assert_nothing_non_finite(out)
            assert not out["time_outs"].any() and not twin_out["dones"].any()
            lengths += 1
            hit = out["dones"]  # so every end is an injection
            for i in torch.nonzero(hit).flatten().tolist():
                assert out["rewards"][i] == 0 and out["episode_length"][i] == lengths[i]
                assert torch.equal(out["final_obs"][i], out["obs"][i])
                assert out["obs"][i].abs().max() <= 0.01  # a reset: InvertedPendulum's noise is 0.01 wide
            assert torch.equal(out["episode_length"], lengths)
            lengths[hit] = 0
            total += int(hit.sum())
            assert out["log"]["nonfinite_resets"] == total
            hit_so_far |= hit
            assert_same_except(out, twin_out, torch.nonzero(hit_so_far).flatten().tolist())
        assert 0 < total and not hit_so_far.all()
    finally:
        env.close()
        twin.close()


@pytest.mark.parametrize("rate", [-0.1, 1.5, math.nan])
@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "CartpoleBalance"])
def test_a_nan_injection_rate_outside_0_1_is_refused(env_id, rate):
    with pytest.raises(EnvError, match=r"nan_injection_rate is a probability per env and step, in \[0, 1\]"):
        check_env_options(env_id, nan_injection_rate=rate)

