"""Vector envs behind one contract (:mod:`envs.base`), for every suite the algorithms train on.

``make_env(name, ...)`` is the only entry point the algorithm scripts use. ``resolve_env(name)``
maps a user-facing name (or alias) to ``(canonical_name, suite)``; ``suite`` selects the
``suites:`` block of hparams.yaml:

- ``playground``: MuJoCo Playground (MJX on JAX), :mod:`envs.playground`
- ``humanoidbench``: the in-environment HumanoidBench-like suite (``HBLike-*`` gymnasium ids,
  :mod:`envs.hblike`) and the real ``humanoid_bench`` package (``h1-*-v0``, ``h1hand-*-v0``, the
  other robot variants, :mod:`envs.humanoidbench`), both stepped on CPU MuJoCo in SubprocVecEnv
- ``gymnasium``: any other gymnasium id, :mod:`envs.gym_vec`

Suite-specific options (domain randomisation, push perturbations, worker processes, ...) are
keyword arguments of ``make_env``; a suite that cannot honour an option set away from its neutral
value refuses it instead of ignoring it.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import signal
from typing import Any

import torch

from envs.base import VecEnv
from envs.options import EnvOptions

__all__ = ["EnvError", "EnvWorkerDied", "VecEnv", "auto_num_workers", "check_env_options", "make_env", "resolve_env",
           "resolve_num_workers", "user_cache_dir"]


class EnvError(ValueError):
    """A task name or env option that cannot be honoured; the message says how to fix it."""


def _how_it_died(exitcode: int) -> str:
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        reason = {signal.SIGKILL: ": the kernel's out-of-memory killer sends it (see `dmesg`), as does kill -9",
                  signal.SIGSEGV: ": a segmentation fault, in the simulator or another extension"}.get(-exitcode, "")
        return f"was killed by {name} (signal {-exitcode}){reason}"
    if exitcode == 0:
        return "exited (status 0) without being asked to"
    return f"exited with status {exitcode} (a Python error in it prints its traceback above)"


class EnvWorkerDied(EnvError):
    """A worker process of a CPU vector env died mid-run (a crash in MuJoCo, the out-of-memory killer, ...). The envs
    it stepped are gone with their state; the training state is not, so the algorithm scripts stop as they do for a
    stop signal: a checkpoint and replay buffer, then this message with the ``--resume`` command.

    ``worker`` is the index of the worker (of ``num_workers``), ``pid`` its process id, ``envs`` the indices of the
    vector env's envs it stepped, ``exitcode`` what multiprocessing reports (-N: killed by signal N; None: not
    exited)."""

    def __init__(self, env_id: str, worker: int | None, num_workers: int, pid: int | None, envs: range,
                 num_envs: int, exitcode: int | None, also_died: tuple[int, ...] = ()):
        """``worker`` None: a pipe broke and no worker had exited (then ``envs`` is all of them); ``also_died``: the
        indices of other workers found dead with it."""
        self.env_id, self.worker, self.num_workers, self.pid = env_id, worker, num_workers, pid
        self.envs, self.num_envs, self.exitcode, self.also_died = envs, num_envs, exitcode, also_died
        if worker is None:
            who = f"a pipe to one of the {num_workers} env workers broke, yet none has exited"
        else:
            held = f"env {envs[0]}" if len(envs) == 1 else f"envs {envs[0]}-{envs[-1]}"
            who = (f"env worker {worker} of {num_workers} (pid {pid}), which stepped {held} of {num_envs}, "
                   f"{_how_it_died(exitcode)}")
        also = f" (workers {', '.join(map(str, also_died))} died too)" if also_died else ""
        super().__init__(f"{env_id}: {who}{also}; the envs cannot go on without their state")


def user_cache_dir(kind: str) -> str:
    """Where compilations of ``kind`` ("jax", "inductor") are kept between runs: ~/.cache/fast_td3/KIND,
    under $XDG_CACHE_HOME when set."""
    return os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "fast_td3", kind)


def _gymnasium_ids() -> list[str]:
    import gymnasium

    import envs.hblike  # noqa: F401  (registers the HBLike-* ids)

    return list(gymnasium.registry.keys())


def resolve_env(name: str) -> tuple[str, str]:
    """Returns (canonical name, suite) or raises EnvError naming close matches."""
    from envs import humanoidbench, playground

    # Cheapest look-ups first. Playground names come from a list of them (playground.REGISTRY_TASKS) where it matches
    # the installed version: importing MuJoCo Playground takes ~10 s (JAX and every task).
    gym_ids = _gymnasium_ids()
    if humanoidbench.is_humanoidbench_id(name):
        return name, "humanoidbench"
    if name in gym_ids:
        return name, "humanoidbench" if name.startswith("HBLike-") else "gymnasium"
    canonical = playground.canonical_name(name)
    if canonical is not None:
        return canonical, "playground"
    known = gym_ids + playground.known_names()
    matches = difflib.get_close_matches(name, known, n=5, cutoff=0.6)
    hint = f" Did you mean: {', '.join(matches)}?" if matches else ""
    raise EnvError(
        f"unknown env {name!r}.{hint} Pass a MuJoCo Playground task, an HBLike-* or HumanoidBench "
        "(h1hand-walk-v0, ...) task, or any registered gymnasium id."
    )


# The neutral value of every suite option (EnvOptions' defaults): a suite that does not support an
# option accepts it only at this value.
NEUTRAL_OPTIONS: dict[str, Any] = dataclasses.asdict(EnvOptions())


def _refuse_unsupported(suite: str, options: dict[str, Any], supported: set[str]) -> None:
    for key, value in options.items():
        if key not in NEUTRAL_OPTIONS:
            raise EnvError(f"unknown env option {key!r}")
        if key not in supported and value != NEUTRAL_OPTIONS[key]:
            raise EnvError(
                f"--{key.replace('_', '-')} {value} is not supported by {suite} envs; "
                f"leave it at {NEUTRAL_OPTIONS[key]}"
            )


def _supported_options(canonical: str, suite: str) -> set[str]:
    if suite == "playground":  # one process steps every env on the accelerator: no workers
        return set(NEUTRAL_OPTIONS) - {"num_workers"}
    if canonical.startswith("HBLike-"):  # builds its robot from Menagerie's unitree_h1
        return {"episode_length", "menagerie_path", "num_workers", "nan_injection_rate"}
    return {"episode_length", "num_workers", "nan_injection_rate"}


def auto_num_workers(num_envs: int, at_most: int | None = None) -> int:
    """The CPU suites' default number of worker processes: the largest divisor of ``num_envs`` that
    is at most the CPU count (and at most ``at_most`` when given), so that every worker steps the
    same number of envs."""
    limit = os.cpu_count() or 1
    if at_most is not None:
        limit = min(limit, at_most)
    return max(d for d in range(1, max(1, min(num_envs, limit)) + 1) if num_envs % d == 0)


def resolve_num_workers(num_envs: int, num_workers: int | None = None) -> int:
    """``num_workers`` for ``num_envs`` CPU-simulated envs, or :func:`auto_num_workers` for None.

    Raises EnvError when it does not divide ``num_envs`` (every worker steps the same number of envs).
    """
    if num_workers is None:
        return auto_num_workers(num_envs)
    auto = "or leave --num-workers unset for the largest divisor of --num-envs up to the CPU count"
    if num_workers < 1:
        raise EnvError(f"--num-workers must be positive, got {num_workers}; pass a divisor of --num-envs, {auto}")
    if num_envs % num_workers:
        divisors = [d for d in range(1, num_envs + 1) if num_envs % d == 0]
        choices = f"one of {', '.join(map(str, divisors))}" if len(divisors) <= 12 else f"a divisor of {num_envs}"
        raise EnvError(
            f"--num-workers {num_workers} does not divide --num-envs {num_envs} (every worker steps the same "
            f"number of envs); pass {choices}, {auto}"
        )
    return num_workers


def _check_robot_model(canonical: str, suite: str, options: dict[str, Any]) -> None:
    # here in the main process: raised in a SubprocVecEnv worker, the same EnvError would reach the
    # user as that worker's traceback and a broken pipe
    if canonical.startswith("HBLike-"):
        from envs.hblike import robot

        robot.scene_file(options.get("menagerie_path"))
    if suite == "playground" and options.get("menagerie_path") is not None:
        from envs.playground import needs_menagerie

        if not needs_menagerie(canonical):  # the path would be ignored, however wrong
            raise EnvError(f"{canonical} loads no Menagerie robot (the DM Control suite ships its models); "
                           "leave --menagerie-path unset (--menagerie-path None clears a resumed run's)")


def _checked(name: str, options: dict[str, Any]) -> tuple[str, str, set[str]]:
    """(canonical name, suite, supported options) of task ``name``, after refusing an unknown task,
    an option its suite cannot honour and a missing robot model."""
    canonical, suite = resolve_env(name)
    supported = _supported_options(canonical, suite)
    _refuse_unsupported(suite, options, supported)
    episode_length = options.get("episode_length")
    if episode_length is not None and episode_length < 1:
        raise EnvError(f"--episode-length must be positive (or unset for the task's own), got {episode_length}")
    rate = options.get("nan_injection_rate", 0.0)
    if not 0.0 <= rate <= 1.0:  # also refuses NaN
        raise EnvError(f"nan_injection_rate is a probability per env and step, in [0, 1]; got {rate}")
    _check_robot_model(canonical, suite, options)
    return canonical, suite, supported


def check_env_options(name: str, *, num_envs: int | None = None, **options: Any) -> None:
    """Raises EnvError for an unknown task, an option its suite cannot honour, a missing robot model
    or a gymnasium id that cannot be trained (cheap: one gymnasium env at most is built); given
    ``num_envs``, also for a ``num_workers`` that does not divide it."""
    canonical, suite, _ = _checked(name, options)
    if suite == "gymnasium":  # any registered id: one env made here (cheap) shows it can be trained
        from envs.gym_vec import check_makes

        check_makes(canonical)
    if num_envs is not None and options.get("num_workers") is not None:
        resolve_num_workers(num_envs, options["num_workers"])


def make_env(
    name: str,
    num_envs: int,
    seed: int,
    device: torch.device | str = "cpu",
    *,
    render: bool = False,
    **options: Any,
) -> VecEnv:
    """Builds ``num_envs`` copies of task ``name`` as a VecEnv with tensors on ``device``.

    ``render=True`` asks for an env whose ``render()`` works (CPU suites must create their
    simulators with a renderer); options are those of NEUTRAL_OPTIONS.
    """
    canonical, suite, supported = _checked(name, options)
    if suite == "playground":
        from envs.playground import PlaygroundVecEnv

        # the others are at their neutral values (num_workers: None), which Playground has no use for
        playground_options = {key: value for key, value in options.items() if key in supported}
        return PlaygroundVecEnv(canonical, num_envs, seed, device, **playground_options)
    from envs import humanoidbench
    from envs.gym_vec import GymVecEnv

    make_kwargs: dict[str, Any] = {}
    if "menagerie_path" in supported:
        make_kwargs["menagerie_path"] = options.get("menagerie_path")
    if humanoidbench.is_humanoidbench_id(canonical):
        humanoidbench.ensure_installed(canonical)
    return GymVecEnv(
        canonical,
        num_envs,
        seed,
        device,
        episode_length=options.get("episode_length"),
        render=render,
        make_kwargs=make_kwargs,
        num_workers=options.get("num_workers"),
        nan_injection_rate=options.get("nan_injection_rate", 0.0),
    )
