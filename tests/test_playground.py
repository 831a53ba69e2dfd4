"""PlaygroundVecEnv (envs/playground.py) against the VecEnv contract and raw MuJoCo Playground.

MJX compiles slowly on CPU (a T1 step takes a minute or more), so each env is built and compiled
once by a fixture (T1: the session's, conftest.t1_flat, which tests/test_sim2sim.py shares), and
every test that uses it starts with its own reset().
"""

from __future__ import annotations

import os
import subprocess
import sys
import weakref
from pathlib import Path

import jax
import numpy as np
import pytest
import torch

from envs import EnvError, check_env_options, make_env, resolve_env
from envs.menagerie import missing_message
from envs.playground import TUNED_REWARD_SCALES, PlaygroundVecEnv, task_config

CARTPOLE_EPISODE = 5
NUM_ENVS = 4


@pytest.fixture(scope="module")
def cartpole() -> PlaygroundVecEnv:
    return PlaygroundVecEnv("CartpoleBalance", NUM_ENVS, seed=0, episode_length=CARTPOLE_EPISODE)


@pytest.fixture(scope="module")
def cartpole_raw_step(cartpole):
    """Playground's own batched step of the same task, to step alongside."""
    return jax.jit(jax.vmap(cartpole.playground_env.step))


@pytest.fixture
def t1(t1_flat) -> PlaygroundVecEnv:
    """The session's T1JoystickFlatTerrain: 2 envs of 30-step episodes."""
    return t1_flat


def random_actions(env: PlaygroundVecEnv, generator: torch.Generator) -> torch.Tensor:
    return torch.rand(env.num_envs, env.num_actions, generator=generator) * 2 - 1


# --- CartpoleBalance: contract, auto-reset, agreement with raw Playground ---


def test_cartpole_shapes_dtypes_devices(cartpole):
    obs, critic_obs = cartpole.reset()
    assert (cartpole.num_obs, cartpole.num_critic_obs, cartpole.num_actions) == (5, 5, 1)
    assert not cartpole.asymmetric_obs and critic_obs is obs
    assert cartpole.max_episode_length == CARTPOLE_EPISODE
    assert cartpole.jax_device.platform == "cpu"
    assert obs.shape == (NUM_ENVS, 5) and obs.dtype == torch.float32 and obs.device.type == "cpu"

    obs, rewards, dones, infos = cartpole.step(torch.zeros(NUM_ENVS, 1))
    expected = {
        "obs": (obs, (NUM_ENVS, 5), torch.float32),
        "rewards": (rewards, (NUM_ENVS,), torch.float32),
        "dones": (dones, (NUM_ENVS,), torch.bool),
        "critic_obs": (infos["critic_obs"], (NUM_ENVS, 5), torch.float32),
        "time_outs": (infos["time_outs"], (NUM_ENVS,), torch.bool),
        "final_obs": (infos["final_obs"], (NUM_ENVS, 5), torch.float32),
        "final_critic_obs": (infos["final_critic_obs"], (NUM_ENVS, 5), torch.float32),
        "episode_return": (infos["episode_return"], (NUM_ENVS,), torch.float32),
        "episode_length": (infos["episode_length"], (NUM_ENVS,), torch.int64),
    }
    for key, (tensor, shape, dtype) in expected.items():
        assert tensor.shape == shape and tensor.dtype == dtype and tensor.device == cartpole.device, key
    assert infos["critic_obs"] is obs
    assert set(infos["log"]) == {*cartpole.metric_names, "nonfinite_resets"} and "reward/upright" in infos["log"]
    for key in cartpole.metric_names:
        assert infos["log"][key].shape == (NUM_ENVS,) and infos["log"][key].dtype == torch.float32
    # the run's count of envs reset for a non-finite step (tests/test_nonfinite.py)
    assert infos["log"]["nonfinite_resets"].shape == () and infos["log"]["nonfinite_resets"].dtype == torch.float32
    # Every leaf of the carried state lives on the JAX device that matches the torch device.
    assert {leaf.device for leaf in jax.tree.leaves(cartpole.env_state)} == {cartpole.jax_device}


def test_cartpole_time_limit_matches_raw_playground(cartpole, cartpole_raw_step):
    """Two episodes cut by the time limit: our obs, rewards and final observations equal those of
    Playground's own step from the same state with the same actions."""
    generator = torch.Generator().manual_seed(1)
    first_obs, _ = cartpole.reset()
    raw_state = cartpole.env_state
    episode_return = torch.zeros(NUM_ENVS)
    for step in range(1, 2 * CARTPOLE_EPISODE + 1):
        actions = random_actions(cartpole, generator)
        obs, rewards, dones, infos = cartpole.step(actions)
        raw_state = cartpole_raw_step(raw_state, jax.numpy.asarray(actions.numpy()))
        raw_obs = torch.from_dlpack(raw_state.obs)

        torch.testing.assert_close(rewards, torch.from_dlpack(raw_state.reward))
        torch.testing.assert_close(infos["final_obs"], raw_obs)
        torch.testing.assert_close(infos["final_critic_obs"], raw_obs)
        episode_return += rewards
        at_limit = step % CARTPOLE_EPISODE == 0
        assert dones.tolist() == [at_limit] * NUM_ENVS, step
        assert infos["time_outs"].tolist() == [at_limit] * NUM_ENVS, step
        if not at_limit:
            torch.testing.assert_close(obs, raw_obs)
            assert infos["episode_length"].tolist() == [step % CARTPOLE_EPISODE] * NUM_ENVS
            continue
        # The episode ended: obs is a new episode's first observation, final_obs the last one.
        assert infos["episode_length"].tolist() == [CARTPOLE_EPISODE] * NUM_ENVS
        torch.testing.assert_close(infos["episode_return"], episode_return)
        assert not torch.isclose(obs, infos["final_obs"]).all(dim=1).any()
        # A fresh randomised reset per env, not a replay of the first state.
        assert not torch.isclose(obs, first_obs).all(dim=1).any()
        assert len({tuple(row) for row in obs.tolist()}) == NUM_ENVS
        episode_return.zero_()
        raw_state = cartpole.env_state  # the raw env has no auto-reset: continue from ours


def test_cartpole_termination_is_not_a_time_out(cartpole):
    """Playground's Cartpole terminates when its state turns NaN; a NaN action does that."""
    cartpole.reset()
    resets_before = cartpole._carry.nonfinite_resets.item()
    for step in range(1, CARTPOLE_EPISODE + 1):
        actions = torch.zeros(NUM_ENVS, 1)
        if step == 2:
            actions[0] = float("nan")  # env 0 terminates mid-episode
        if step == CARTPOLE_EPISODE:
            actions[1] = float("nan")  # env 1 terminates on the step that also reaches the limit
        obs, rewards, dones, infos = cartpole.step(actions)
        if step == 2:
            assert dones.tolist() == [True, False, False, False]
            assert not infos["time_outs"].any()
            # the NaN final observation is replaced by the reset one (tests/test_nonfinite.py)
            assert torch.equal(infos["final_obs"][0], obs[0]) and obs[0].isfinite().all()
            assert rewards[0] == 0 and infos["log"]["nonfinite_resets"] == resets_before + 1
            assert infos["episode_length"][0] == 2
    # At the limit: env 0 (restarted at step 2) runs on; env 1 terminated; envs 2, 3 time out.
    assert dones.tolist() == [False, True, True, True]
    assert infos["time_outs"].tolist() == [False, False, True, True]
    assert obs.isfinite().all() and infos["final_obs"].isfinite().all()
    assert infos["log"]["nonfinite_resets"] == resets_before + 2


def test_actions_of_another_shape_are_refused_before_a_trace(cartpole):
    """They came back from JAX's tracer (scan carry types, vmap sizes), each after a new compile."""
    cartpole.reset()
    cartpole.step(torch.zeros(NUM_ENVS, 1))
    traces = cartpole.step_traces
    for shape in [(NUM_ENVS,), (NUM_ENVS, 2), (NUM_ENVS - 1, 1)]:
        with pytest.raises(ValueError) as error:
            cartpole.step(torch.zeros(shape))
        assert str(error.value) == f"actions must have shape [num_envs, num_actions] = [4, 1], got {list(shape)}"
    assert cartpole.step_traces == traces


def test_envs_of_one_configuration_share_their_compiled_step(monkeypatch):
    import envs.playground as playground

    def rollout(env) -> list[torch.Tensor]:
        """Reset observations, then each step's observations, rewards, dones and final observations."""
        generator = torch.Generator().manual_seed(5)
        tensors = [env.reset()[0]]
        for _ in range(4):
            obs, rewards, dones, infos = env.step(random_actions(env, generator))
            tensors += [obs, rewards, dones, infos["final_obs"]]
        return tensors

    monkeypatch.setattr(playground, "_COMPILED", weakref.WeakValueDictionary())
    first = PlaygroundVecEnv("CartpoleBalance", 3, seed=1, episode_length=3)
    second = PlaygroundVecEnv("CartpoleBalance", 3, seed=2, episode_length=3)
    other = PlaygroundVecEnv("CartpoleBalance", 3, seed=2, episode_length=4)  # another configuration
    first_rollout, second_rollout, other_rollout = rollout(first), rollout(second), rollout(other)
    assert second._jitted_step is first._jitted_step and other._jitted_step is not first._jitted_step
    assert first.step_traces == second.step_traces == 1 and other.step_traces == 1
    assert not torch.equal(first_rollout[0], second_rollout[0])  # its own seed
    # the reference: the same env compiled on its own
    monkeypatch.setattr(playground, "_COMPILED", weakref.WeakValueDictionary())
    alone = PlaygroundVecEnv("CartpoleBalance", 3, seed=2, episode_length=3)
    assert alone._jitted_step is not first._jitted_step
    for shared, own in zip(second_rollout, rollout(alone), strict=True):
        torch.testing.assert_close(shared, own)
    assert bool(second_rollout[11].all())  # step 3: the 3-step episodes ended (and reset) within it
    # the other configuration ran its own step: its 4-step episodes end at step 4, not 3
    assert not bool(other_rollout[11].any()) and bool(other_rollout[15].all())


def test_cartpole_render_frame_or_one_line_reason(cartpole):
    cartpole.reset()
    try:
        frame = cartpole.render()
    except NotImplementedError as error:
        assert str(error) and "\n" not in str(error)
    else:
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def _build_and_step_cartpole(tmp_path, step: bool = True, render: bool = False,
                             **environment) -> subprocess.CompletedProcess:
    """A fresh process (this one's JAX cache is the test session's) builds CartpoleBalance, resets
    it, steps it (``step``) and renders a frame (``render``), and prints where JAX keeps
    compilations; entries are written however fast they compiled."""
    script = (
        "import jax, numpy as np, torch\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "from envs.playground import PlaygroundVecEnv\n"
        "env = PlaygroundVecEnv('CartpoleBalance', 2, seed=0)\n"
        "env.reset()\n"
        + ("env.step(torch.zeros(2, env.num_actions))\n" if step else "")
        + "print('CACHE', jax.config.jax_compilation_cache_dir)\n"
        + ("try:\n"
           "    frame = env.render()\n"
           "except NotImplementedError as error:\n"
           "    print('NO-RENDERER', error)\n"
           "else:\n"
           "    assert frame.dtype == np.uint8 and frame.shape == (240, 320, 3), frame.shape\n"
           "    assert frame.std() > 0, 'blank frame'\n"
           "    print('FRAME')\n" if render else "")
    )
    inherited = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1],
        env={**inherited, "XDG_CACHE_HOME": str(tmp_path / "xdg"), **environment},
        capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_compilations_are_kept_between_runs_by_default_and_a_fresh_process_renders_with_egl(tmp_path):
    """One fresh process for both: MuJoCo picks its OpenGL backend at import, so EGL (headless GPUs)
    needs its own process, and the default compilation cache is set where none was configured."""
    result = _build_and_step_cartpole(tmp_path, render=True, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    default_dir = tmp_path / "xdg" / "fast_td3" / "jax"
    assert f"CACHE {default_dir}\n" in result.stdout
    assert list(default_dir.glob("jit__step_all-*")) and list(default_dir.glob("jit__reset_all-*"))
    assert "FRAME" in result.stdout or "NO-RENDERER" in result.stdout, result.stdout


def test_a_compilation_cache_the_user_chose_wins(tmp_path):
    chosen = tmp_path / "mine"
    result = _build_and_step_cartpole(tmp_path, JAX_COMPILATION_CACHE_DIR=str(chosen))
    assert f"CACHE {chosen}\n" in result.stdout and list(chosen.glob("jit__step_all-*"))
    assert not (tmp_path / "xdg" / "fast_td3").exists()
    # switched off: no cache set, and the reset's compilation (a cache entry, were it on) written nowhere
    result = _build_and_step_cartpole(tmp_path, step=False, JAX_ENABLE_COMPILATION_CACHE="false")
    assert "CACHE None\n" in result.stdout and not (tmp_path / "xdg" / "fast_td3").exists()


# --- T1 on the Menagerie of the menagerie_path fixture ---


def test_t1_sizes_match_raw_playground(t1):
    raw = t1.playground_env
    sizes = raw.observation_size
    assert t1.asymmetric_obs
    assert t1.num_obs == sizes["state"][0]
    assert t1.num_critic_obs == sizes["privileged_state"][0]
    assert t1.num_actions == raw.action_size
    assert t1.max_episode_length == 30  # the episode_length asked for
    # Push perturbations are off unless asked for.
    assert not raw._config.push_config.enable

    obs, critic_obs = t1.reset()
    assert obs.shape == (2, t1.num_obs) and critic_obs.shape == (2, t1.num_critic_obs)
    generator = torch.Generator().manual_seed(2)
    for _ in range(3):
        obs, rewards, dones, infos = t1.step(random_actions(t1, generator))
        assert obs.shape == (2, t1.num_obs)
        assert infos["critic_obs"].shape == (2, t1.num_critic_obs)
        assert infos["final_critic_obs"].shape == (2, t1.num_critic_obs)
        assert rewards.isfinite().all() and obs.isfinite().all()
        assert "reward/tracking_lin_vel" in infos["log"]
    assert infos["episode_length"].tolist() == [3] * 2


def test_raw_t1_reset_and_step_state_types_differ(t1):
    """The trap the next test guards against: raw Playground reset and step states (as traced by
    the constructor) differ in weak types, so a naive jitted step would compile twice."""
    reset_state, step_state = t1.raw_state_shapes
    reset_types = [(leaf.dtype, leaf.weak_type) for leaf in jax.tree.leaves(reset_state)]
    step_types = [(leaf.dtype, leaf.weak_type) for leaf in jax.tree.leaves(step_state)]
    assert reset_types != step_types
    assert not reset_state.metrics["reward/alive"].weak_type and step_state.metrics["reward/alive"].weak_type


def test_t1_step_compiles_once(t1):
    generator = torch.Generator().manual_seed(3)
    t1.reset()
    t1.step(random_actions(t1, generator))
    t1.step(random_actions(t1, generator))
    t1.reset()
    t1.step(random_actions(t1, generator))
    assert t1.step_traces == 1
    assert t1._jitted_step._cache_size() == 1
    assert t1._jitted_reset._cache_size() == 1


def test_t1_domain_randomization_builds(t1, menagerie_path):
    """Building traces the vmapped-over-models reset and step (compiling them would take minutes)."""
    env = PlaygroundVecEnv(
        "T1JoystickFlatTerrain", 3, seed=0, domain_randomization=True, menagerie_path=menagerie_path
    )
    sizes = (env.num_obs, env.num_critic_obs, env.num_actions)
    assert sizes == (t1.num_obs, t1.num_critic_obs, t1.num_actions)
    assert env.max_episode_length == 1000  # the task's own, without episode_length


# --- names, options, Menagerie ---


def test_unknown_name_lists_close_matches():
    with pytest.raises(EnvError, match="T1JoystickFlatTerrain"):
        resolve_env("T1JoystickFlatTerain")
    assert resolve_env("T1JoystickFlat") == ("T1JoystickFlatTerrain", "playground")
    assert resolve_env("CartpoleBalance") == ("CartpoleBalance", "playground")


def test_missing_menagerie_gives_the_message(monkeypatch, tmp_path):
    from etils import epath
    from mujoco_playground._src import mjx_env

    def no_clone(*args, **kwargs):
        raise AssertionError("Playground tried to clone Menagerie")

    monkeypatch.delenv("MENAGERIE_PATH", raising=False)
    monkeypatch.setattr(mjx_env, "MENAGERIE_PATH", epath.Path(tmp_path / "no-menagerie"))
    monkeypatch.setattr(mjx_env, "ensure_menagerie_exists", no_clone)
    monkeypatch.setattr(mjx_env, "_clone_with_progress", no_clone)
    with pytest.raises(EnvError) as raised:
        make_env("T1JoystickFlat", 2, seed=0)
    assert str(raised.value) == missing_message("booster_t1")
    with pytest.raises(EnvError, match="no unitree_g1/ folder"):
        make_env("G1JoystickFlat", 2, seed=0, menagerie_path=str(tmp_path))
    # a task whose models ship with Playground would ignore the path, however wrong: refused
    for build in (lambda **options: make_env("CartpoleBalance", 2, seed=0, **options),
                  lambda **options: check_env_options("CartpoleBalance", num_envs=2, **options)):
        with pytest.raises(EnvError) as raised:
            build(menagerie_path=str(tmp_path / "no-menagerie"))
        assert str(raised.value) == ("CartpoleBalance loads no Menagerie robot (the DM Control suite ships its "
                                     "models); leave --menagerie-path unset (--menagerie-path None clears a "
                                     "resumed run's)")


def test_tuned_reward_and_push_options():
    config = task_config(
        "T1JoystickFlatTerrain", tuned_reward=True, push_perturbations=True, episode_length=7
    )
    for key, scale in TUNED_REWARD_SCALES.items():
        assert config.reward_config.scales[key] == scale
    assert config.reward_config.scales.alive == 0.25  # untouched
    assert config.push_config.enable and config.episode_length == 7 and config.impl == "jax"
    assert not task_config("G1JoystickRoughTerrain").push_config.enable


@pytest.mark.parametrize(
    "options, message",
    [
        ({"tuned_reward": True}, "only exists for the T1/G1"),
        ({"push_perturbations": True}, "no push perturbations"),
        ({"domain_randomization": True}, "no domain randomizer"),
        ({"physics_impl": "mjwarp"}, "choose one of jax, warp"),
        ({"physics_impl": "warp"}, "NVIDIA GPUs only"),
    ],
)
def test_options_a_task_cannot_honour_are_refused(options, message):
    with pytest.raises(EnvError, match=message):
        PlaygroundVecEnv("CartpoleBalance", 2, seed=0, **options)
