"""The real-HumanoidBench path (envs.humanoidbench): lazy import, the missing-package error, and
stepping an ``h1-*`` id through make_env, with a fake ``humanoid_bench`` package standing in for
the real one (which cannot be installed next to this environment's mujoco/gymnasium)."""

from __future__ import annotations

import sys
import textwrap

import gymnasium as gym
import pytest
import torch

import envs
from envs import humanoidbench

FAKE_ID = "h1-fakewalk-v0"

# A package named humanoid_bench whose import registers FAKE_ID, as the real one registers its ids.
FAKE_PACKAGE = {
    "__init__.py": f"""
        import gymnasium
        gymnasium.register(
            id="{FAKE_ID}", entry_point="humanoid_bench.fake_env:FakeWalk", max_episode_steps=7
        )
    """,
    "fake_env.py": """
        import gymnasium
        import numpy as np

        class FakeWalk(gymnasium.Env):
            # Observation 5 zeros then the last action, so the test can see the action mapping.
            observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (8,), np.float64)
            action_space = gymnasium.spaces.Box(-2.0, 2.0, (3,), np.float32)

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                return np.zeros(8), {}

            def step(self, action):
                obs = np.concatenate([np.ones(5), np.asarray(action, dtype=np.float64)])
                return obs, 0.5, False, False, {}
    """,
}


def forget_humanoid_bench() -> None:
    for name in [m for m in sys.modules if m == "humanoid_bench" or m.startswith("humanoid_bench.")]:
        del sys.modules[name]
    gym.registry.pop(FAKE_ID, None)


@pytest.fixture
def fake_humanoid_bench(tmp_path, monkeypatch):
    package = tmp_path / "humanoid_bench"
    package.mkdir()
    for filename, source in FAKE_PACKAGE.items():
        (package / filename).write_text(textwrap.dedent(source))
    forget_humanoid_bench()
    monkeypatch.syspath_prepend(str(tmp_path))  # also reaches the SubprocVecEnv workers
    yield
    forget_humanoid_bench()


def test_humanoidbench_ids():
    for name in ["h1-walk-v0", "h1hand-push-v0", "h1hand-bookshelf_simple-v0", "h1strong-highbar_hard-v0",
                 "h1touch-cube-v0", "g1-walk-v0", FAKE_ID]:
        assert humanoidbench.is_humanoidbench_id(name), name
    for name in ["HBLike-H1Walk-v0", "Pendulum-v1", "h1-walk", "g2-walk-v0", "H1-walk-v0", "h1hands-walk-v0"]:
        assert not humanoidbench.is_humanoidbench_id(name), name
    assert envs.resolve_env("h1hand-walk-v0") == ("h1hand-walk-v0", "humanoidbench")


def test_humanoid_bench_imported_only_for_its_ids(fake_humanoid_bench, menagerie_path):
    for name, options in [("HBLike-H1Walk-v0", {"menagerie_path": str(menagerie_path)}), ("Pendulum-v1", {})]:
        envs.make_env(name, 1, 0, **options).close()
        assert "humanoid_bench" not in sys.modules, name
    assert FAKE_ID not in gym.registry

    venv = envs.make_env(FAKE_ID, 1, 0)
    try:
        assert "humanoid_bench" in sys.modules and FAKE_ID in gym.registry
        assert (venv.num_obs, venv.num_actions, venv.max_episode_length) == (8, 3, 7)
        venv.reset()
        obs, _, dones, infos = venv.step(torch.tensor([[-1.0, 0.0, 1.0]]))
        # Actions in [-1, 1] were mapped onto the env's [-2, 2] Box.
        torch.testing.assert_close(obs[:, 5:], torch.tensor([[-2.0, 0.0, 2.0]]))
    finally:
        venv.close()


def test_humanoidbench_id_in_subproc_workers(fake_humanoid_bench):
    # Worker processes start fresh: they must be able to make an id that only the parent's
    # lazy `import humanoid_bench` registered.
    venv = envs.make_env(FAKE_ID, 2, 0, num_workers=2)
    try:
        assert type(venv.envs).__name__ == "SubprocVecEnv"
        obs, _ = venv.reset()
        assert obs.shape == (2, 8)
        actions = torch.tensor([[-1.0, 0.0, 1.0], [0.5, -0.5, 0.25]])
        for step in range(1, 8):
            obs, rewards, dones, infos = venv.step(actions)
            assert dones.tolist() == [step == 7] * 2
        torch.testing.assert_close(infos["final_obs"][:, 5:], 2 * actions)
        assert infos["time_outs"].all() and torch.equal(obs, torch.zeros(2, 8))
        torch.testing.assert_close(infos["episode_return"], torch.full((2,), 3.5))
    finally:
        venv.close()


def test_unknown_task_of_the_installed_package(fake_humanoid_bench):
    expected = f"h1-fakewalkk-v0 is not a task of the installed humanoid_bench. Did you mean: {FAKE_ID}"
    with pytest.raises(envs.EnvError, match=expected):
        envs.make_env("h1-fakewalkk-v0", 1, 0)


def test_missing_package_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "humanoid_bench", None)  # import humanoid_bench now fails
    with pytest.raises(envs.EnvError) as error:
        envs.make_env("h1hand-walk-v0", 2, 0)
    assert str(error.value) == (
        "h1hand-walk-v0 is a HumanoidBench task and needs the humanoid_bench package, which is not "
        "installed. It pins mujoco 3.1.6 and gymnasium 0.29.1, so install it in its OWN environment (a "
        "separate venv, not this one): pip install git+https://github.com/carlosferrazza/humanoid-bench. "
        "In this environment, the HumanoidBench-like tasks HBLike-H1Stand-v0, HBLike-H1Walk-v0, "
        "HBLike-H1Run-v0 run without it."
    )


def test_missing_dependency_of_the_package(tmp_path, monkeypatch):
    package = tmp_path / "humanoid_bench"
    package.mkdir()
    (package / "__init__.py").write_text("import dm_control_not_installed_anywhere\n")
    forget_humanoid_bench()
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        with pytest.raises(envs.EnvError, match="dependency 'dm_control_not_installed_anywhere' is missing"):
            envs.make_env("h1-walk-v0", 1, 0)
    finally:
        forget_humanoid_bench()
