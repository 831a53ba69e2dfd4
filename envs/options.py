"""The env options every algorithm script takes: each script's Args inherits EnvOptions, so the flags
(--episode-length, --menagerie-path, --num-workers, ...) are declared here once. The defaults are the
neutral values: a suite that cannot honour an option accepts it only there (envs.NEUTRAL_OPTIONS)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(kw_only=True)
class EnvOptions:
    episode_length: int | None = None  # override the task's episode length in env steps (None: the task's own)
    domain_randomization: bool = False  # Playground: randomise physics per env with the task's domain randomiser
    push_perturbations: bool = False  # Playground: random pushes (T1/G1/Go1 joystick tasks); off as in the report
    tuned_reward: bool = False  # Playground T1/G1: the FastTD3-tuned reward scales (gait figure, sim-to-real)
    physics_impl: str = "jax"  # Playground physics backend: jax (MJX) or warp (needs warp-lang)
    menagerie_path: str | None = None  # MuJoCo Menagerie checkout for robot models; $MENAGERIE_PATH when unset
    # CPU suites' worker processes, each stepping num_envs / num_workers envs (None: the largest divisor of
    # num_envs up to the CPU count); the eval envs take the largest divisor of num_eval_envs up to both
    num_workers: int | None = None
    # fault injection (tests, fault battery): each env's observation turns NaN at a step with this
    # probability, before the non-finite check of envs.base's contract ends and resets that env
    nan_injection_rate: float = 0.0


def env_options_of(args: EnvOptions) -> dict:
    """The env options of ``args`` (an Args, or anything with these fields), as make_env takes them."""
    return {field.name: getattr(args, field.name) for field in dataclasses.fields(EnvOptions)}
