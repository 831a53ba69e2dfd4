"""An --env name is looked up without importing MuJoCo Playground (JAX and every task: ~10 s), from a list of its
task names (envs.playground.REGISTRY_TASKS) that these tests keep equal to the installed registry's, so that a
misspelt name is refused in a second or two, with the message it always had."""

import subprocess
import sys
from pathlib import Path

import pytest

from envs import EnvError, playground, resolve_env

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ["fast_td3.py", "fast_sac.py", "ppo_baseline.py"]
# what every script printed for this typo when the names came from Playground's registry itself
REFUSAL = ("error: unknown env 'T1JoystickFlatt'. Did you mean: T1JoystickFlat, G1JoystickFlat, T1JoystickFlatTerrain, "
           "G1JoystickFlatTerrain, Go1JoystickFlatTerrain? Pass a MuJoCo Playground task, an HBLike-* or HumanoidBench "
           "(h1hand-walk-v0, ...) task, or any registered gymnasium id.")


def test_the_task_list_is_the_installed_playground_registry():
    from mujoco_playground import registry

    installed = playground._installed_version()
    assert installed == playground.REGISTRY_VERSION, (
        f"Playground {installed} is installed: set envs/playground.py's REGISTRY_VERSION to it and REGISTRY_TASKS to "
        "its registry.ALL_ENVS")
    assert playground.REGISTRY_TASKS == tuple(registry.ALL_ENVS), (
        "envs/playground.py's REGISTRY_TASKS differ from the installed Playground's registry.ALL_ENVS; copy them")


@pytest.mark.parametrize("name", ["T1JoystickFlatt", "CartpoleBalanse", "Pendulm-v1"])
def test_the_list_refuses_as_the_registry_does(monkeypatch, name):
    with pytest.raises(EnvError) as from_list:
        resolve_env(name)
    monkeypatch.setattr(playground, "REGISTRY_VERSION", "another")  # the registry itself is asked
    with pytest.raises(EnvError) as from_registry:
        resolve_env(name)
    assert str(from_list.value) == str(from_registry.value)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_misspelt_env_is_refused_before_jax_is_imported(script):
    # the script as `python SCRIPT --env T1JoystickFlatt` runs it, then what it had imported when it refused the name
    code = ("import runpy, sys\n"
            f"sys.argv = [{script!r}, '--env', 'T1JoystickFlatt']\n"
            "try:\n"
            f"    runpy.run_path({script!r}, run_name='__main__')\n"
            "except SystemExit as stop:\n"
            "    print(stop.code)\n"
            "    print(sorted(name for name in ('jax', 'mujoco_playground') if name in sys.modules))\n")
    finished = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert finished.stdout.splitlines() == [f"{script}: {REFUSAL}", "[]"]
