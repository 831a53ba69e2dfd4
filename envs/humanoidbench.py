"""The real HumanoidBench: ``<robot>-<task>-v0`` ids (h1, h1hand, h1strong, g1, ...) of ``humanoid_bench``.

``import humanoid_bench`` registers those ids with gymnasium, after which :func:`envs.make_env`
steps them through :class:`envs.gym_vec.GymVecEnv` like any gymnasium id. The package is imported
only when such an id is asked for (:func:`ensure_installed`), for two reasons: it is slow to
import, and it is usually absent, because it pins mujoco 3.1.6 and gymnasium 0.29.1 and so lives
in its own environment, apart from MuJoCo Playground (mujoco >= 3.6). This module therefore uses
only APIs that gymnasium 0.29 and 1.x share.

In an environment without the package, :mod:`envs.hblike` offers the HumanoidBench-like
HBLike-H1Stand/Walk/Run-v0 tasks.
"""

from __future__ import annotations

import difflib
import re

PACKAGE = "humanoid_bench"
INSTALL_COMMAND = "pip install git+https://github.com/carlosferrazza/humanoid-bench"

# HumanoidBench registers <robot>-<task>-v0 for each of its robot variants
_ID = re.compile(r"^(h1|h1hand|h1simplehand|h1strong|h1touch|g1)-[a-z_]+-v\d+$")


def is_humanoidbench_id(name: str) -> bool:
    """Whether ``name`` has the shape of a HumanoidBench id (``h1-walk-v0``, ``h1hand-push-v0``,
    ``h1strong-highbar_hard-v0``, ``g1-walk-v0``).
    Cheap: never imports the package."""
    return bool(_ID.match(name))


def missing_message(name: str) -> str:
    from envs.hblike import TASKS

    alternatives = ", ".join(TASKS)
    return (
        f"{name} is a HumanoidBench task and needs the {PACKAGE} package, which is not installed. "
        "It pins mujoco 3.1.6 and gymnasium 0.29.1, so install it in its OWN environment (a separate "
        f"venv, not this one): {INSTALL_COMMAND}. In this environment, the HumanoidBench-like tasks "
        f"{alternatives} run without it."
    )


def ensure_installed(name: str) -> None:
    """Imports ``humanoid_bench`` (registering its ids) and checks that it knows ``name``.

    Raises EnvError saying how to install the package when it is missing, or naming close
    matches when ``name`` is not one of its tasks.
    """
    import gymnasium

    from envs import EnvError

    try:
        import humanoid_bench  # noqa: F401  (registers its ids)
    except ModuleNotFoundError as error:
        if error.name != PACKAGE:
            raise EnvError(
                f"{PACKAGE} is installed but its dependency {error.name!r} is missing; reinstall it in "
                f"its own environment: {INSTALL_COMMAND}"
            ) from error
        raise EnvError(missing_message(name)) from None
    if name not in gymnasium.registry:
        known = [env_id for env_id in gymnasium.registry if is_humanoidbench_id(env_id)]
        matches = difflib.get_close_matches(name, known, n=5, cutoff=0.6)
        hint = f" Did you mean: {', '.join(matches)}?" if matches else ""
        raise EnvError(f"{name} is not a task of the installed {PACKAGE}.{hint}")
