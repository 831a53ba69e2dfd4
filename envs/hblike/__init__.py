"""HumanoidBench-like H1 tasks on CPU MuJoCo, as gymnasium envs that run in this environment.

The real HumanoidBench pins mujoco 3.1.6 / gymnasium 0.29.1 and so cannot be installed next to
MuJoCo Playground; this suite rebuilds its H1 locomotion tasks (stand, walk, run) from
Menagerie's unitree_h1 following shared/reference/HUMANOIDBENCH.md: same position control,
solver, reset, observation (qpos + qvel), rewards and termination. Importing this package
registers the ids below with ``max_episode_steps=1000``; make them with
``gymnasium.make(id, menagerie_path=DIR)`` (or $MENAGERIE_PATH) and, for videos,
``render_mode="rgb_array"`` (headless machines: MUJOCO_GL=egl).

Layout: :mod:`.robot` converts the Menagerie model, :mod:`.env` is the base env (build, reset,
step, observation, render), :mod:`.tasks` holds one small subclass per task, :mod:`.rewards`
the ``tolerance`` building block.
"""

from __future__ import annotations

import gymnasium

EPISODE_STEPS = 1000

TASKS = {
    "HBLike-H1Stand-v0": "envs.hblike.tasks:H1Stand",
    "HBLike-H1Walk-v0": "envs.hblike.tasks:H1Walk",
    "HBLike-H1Run-v0": "envs.hblike.tasks:H1Run",
}

for _env_id, _entry_point in TASKS.items():
    # Re-imports (importlib.reload, worker processes) must not warn about re-registration.
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point=_entry_point, max_episode_steps=EPISODE_STEPS)
