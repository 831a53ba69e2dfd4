"""FastSAC: the FastTD3 recipe (parallel envs, big batches, distributional critic) applied to SAC.

Differences from plain SAC (Haarnoja et al., 2018; CleanRL's sac_continuous_action.py):
- Thousands of envs step in parallel (one *iteration* = one step of every env, then
  ``num_updates`` gradient updates), and updates use very large batches (32,768).
- The twin critics are distributional (C51): each predicts a categorical distribution over
  ``num_atoms`` fixed returns in [v_min, v_max], trained by cross-entropy against the n-step soft
  Bellman target projected onto that support. Clipped double Q picks, per sample, the target
  critic whose expected value is smaller.
- The soft target's entropy term moves the support: the target distribution is that of
  r + gamma^k * bootstrap * (z - alpha * log_pi(a'|s')), i.e. every atom of the bootstrapped
  distribution is shifted by -alpha * log_pi before the projection (see ``FastSAC.update_critic``).
  Only the bootstrap state's entropy enters an n-step target, not that of the k-1 states between.
- n-step returns, a per-env ring replay buffer kept on the training device, running observation
  normalisation, AdamW with weight decay, optional cosine learning-rate decay, target critics
  with tau=0.1, actor (and temperature) updates every ``policy_frequency`` critic updates.
- Asymmetric actor-critic: the critic sees the env's privileged observations when it has any.
- A small initial temperature (``init_alpha`` 0.001, as in the FastTD3 release's FastSAC) and
  log-std bounded to [-5, 0] (plain SAC implementations use [-5, 2]); see ``Actor``.
- Speed: bf16 autocast, torch.compile and CUDA graphs (all switchable). Acting, the buffer and the
  updates never wait for the host; only metrics rows, evaluations and checkpoints do, and the envs
  simulated on the CPU (gymnasium, HumanoidBench) at every step.

Differences from fast_td3.py (otherwise the same file, section for section):
- The actor is a tanh-squashed Gaussian with a state-dependent log-std; exploration is sampling
  from it, so there is no mixed exploration noise (std_min/std_max), no target policy smoothing
  (policy_noise/noise_clip) and no target actor. Evaluation acts with tanh(mean).
- The critic target subtracts the entropy term (above); the actor minimises alpha * log_pi - Q.
- A learned temperature alpha = exp(log_alpha) (``autotune``, ``alpha_lr``, ``init_alpha``,
  ``target_entropy_scale``), updated with the actor.

Run ``python fast_sac.py --env T1JoystickRough`` (defaults from hparams.yaml; ``--help`` shows
the values that will run for that env).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import importlib.util
import math
import os
import random
import signal
import sys
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
import yaml
from tqdm import tqdm

from envs import EnvError, auto_num_workers, check_env_options, make_env, resolve_env, user_cache_dir

ALGORITHM = "fast_sac"
# The "algorithm" tag each of the three scripts writes into its checkpoints, and the script.
CHECKPOINT_WRITERS = {"fast_td3": "fast_td3.py", "fast_sac": "fast_sac.py", "ppo": "ppo_baseline.py"}
HPARAMS_PATH = Path(__file__).resolve().parent / "hparams.yaml"
OTHER_SCRIPTS_PLAIN_KEYS: set[str] = set()  # plain keys of hparams.yaml that only other scripts read


@dataclass(kw_only=True)
class Args:
    """Every field's default comes from hparams.yaml (defaults -> suite -> task)."""

    # --- run ---
    env: str
    """task: a MuJoCo Playground name (aliases like T1JoystickRough work), an HBLike-* or
    HumanoidBench id (h1hand-walk-v0, g1-walk-v0, ...), or any gymnasium id"""
    seed: int
    """seed of torch, numpy, python and the envs"""
    num_envs: int
    """parallel training envs"""
    num_eval_envs: int
    """parallel evaluation envs (a separate env instance; each runs one episode per evaluation)"""
    total_steps: int
    """environment steps to train for, summed over all envs, in whole iterations (iterations =
    total_steps // num_envs, rounded down)"""
    max_wall_time_s: float
    """also stop once training has taken this many seconds, summed over resumes (0: no limit);
    the clock (wall_time_s in metrics.csv) leaves out evaluations and checkpoint writes"""
    device: Literal["auto", "cpu", "cuda"]
    """training device; auto picks cuda when available"""
    out: str | None = None
    """run directory (config.yaml, metrics.csv, TensorBoard events, checkpoints/); default
    runs/<env>__fast_sac__<seed>__<time>, or the resumed run's own directory (needed for a checkpoint
    kept outside one)"""
    resume: str | None = None
    """checkpoint to continue from; its config is the base and flags given here override it"""
    log_interval: int
    """iterations between metrics rows (with evaluations and checkpoints, the loop's only host syncs)"""
    eval_interval: int
    """iterations between evaluations of the deterministic policy tanh(mean) (0: only at the end)"""
    save_interval: int
    """iterations between checkpoints (one is always written at the end)"""
    save_buffer: Literal["on_stop", "always", "never"]
    """also write the replay buffer (<checkpoint>.buffer, only the newest kept) so that --resume
    continues from the same data: on_stop for a run that stops short of --total-steps, beside the
    checkpoint a stop signal leaves (preemption, `timeout`, Ctrl-C) and beside final.pt when
    --max-wall-time-s ended it; always for every checkpoint (each write is buffer_size x num_envs
    transitions: GiBs). Resumed with an empty buffer, a trained policy can collapse for a while
    (README, Run directory)"""
    render_interval: int
    """iterations between MP4 videos of an evaluation episode (0: none); videos are recorded at
    evaluations, so a multiple of eval_interval (with eval_interval 0: the final evaluation's)"""
    compile: Literal["auto", "on", "off"]
    """torch.compile the update and policy functions; auto: on for CUDA, off for CPU"""
    amp: Literal["auto", "on", "off"]
    """bf16 autocast; auto: on for CUDA, off for CPU"""
    compile_mode: Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"]
    """torch.compile mode on CUDA ("reduce-overhead" captures CUDA graphs; "default" does not)"""
    overlap: bool
    """run each iteration's updates while its env step runs (on CUDA, on a stream of their own): they
    learn from the buffer as it was before that step, whose transition goes in after them"""
    wandb_project: str | None
    """also log to this Weights & Biases project (needs wandb installed)"""

    # --- env options (a suite that cannot honour one refuses it) ---
    episode_length: int | None
    """override the task's episode length in env steps (None: the task's own)"""
    domain_randomization: bool
    """Playground: randomise physics per env with the task's domain randomiser"""
    push_perturbations: bool
    """Playground: random pushes (T1/G1/Go1 joystick tasks); off as in the report"""
    tuned_reward: bool
    """Playground T1/G1: the FastTD3-tuned reward scales (gait figure, sim-to-real)"""
    physics_impl: str
    """Playground physics backend: jax (MJX) or warp (needs warp-lang)"""
    menagerie_path: str | None
    """MuJoCo Menagerie checkout for robot models (default: $MENAGERIE_PATH)"""
    num_workers: int | None = None  # = None too: checkpoints from before this field still resume
    """worker processes for CPU-simulated envs (gymnasium, HBLike, HumanoidBench), each stepping num_envs /
    num_workers envs; must divide num_envs. None: the largest divisor of num_envs up to the CPU count. The
    eval envs take the largest divisor of num_eval_envs up to both"""

    # --- algorithm (names shared with fast_td3.py mean the same thing there) ---
    gamma: float
    """discount factor"""
    batch_size: int
    """transitions per gradient update"""
    buffer_size: int
    """replay capacity per env; the buffer holds buffer_size x num_envs transitions on the device"""
    learning_starts: int
    """iterations of data collection (with the initial, near-zero-mean policy) before the first update
    (at least num_steps: a whole n-step window)"""
    num_updates: int
    """critic updates per iteration"""
    num_steps: int
    """n of the n-step return (stops at episode ends)"""
    tau: float
    """soft target update rate of the critics: target <- target + tau (online - target)"""
    critic_lr: float
    """critic learning rate at the start"""
    actor_lr: float
    """actor learning rate at the start"""
    critic_lr_end: float
    """critic learning rate at the end of the cosine decay (equal to critic_lr: constant)"""
    actor_lr_end: float
    """actor learning rate at the end of the cosine decay"""
    weight_decay: float
    """AdamW weight decay of the actor and critic optimisers (never of the temperature)"""
    max_grad_norm: float
    """clip gradient norms to this (0: no clipping)"""
    actor_hidden_dims: tuple[int, ...]
    """actor MLP widths (shared trunk of the mean and log-std heads)"""
    critic_hidden_dims: tuple[int, ...]
    """critic MLP widths (each of the twin critics)"""
    actor_init_scale: float
    """std of the last-layer weights of both actor heads: a small value starts every state at
    mean 0 and log-std in the middle of [log_std_min, log_std_max]"""
    num_atoms: int
    """atoms of the C51 support"""
    v_min: float
    """lowest return on the support (targets below are clamped)"""
    v_max: float
    """highest return on the support (targets above are clamped)"""
    use_cdq: bool
    """clipped double Q: target from the critic with the smaller expected value, actor loss on the
    smaller of the two expected values (off: each critic's target from its own target critic, and
    the actor loss on the mean of the two)"""
    reward_normalization: bool
    """scale rewards by the running std of the discounted return"""
    obs_normalization: bool
    """normalise observations by running mean and variance"""
    policy_frequency: int
    """one actor and temperature update every policy_frequency critic updates"""
    log_std_min: float
    """lower bound of the actor's pre-tanh log-std"""
    log_std_max: float
    """upper bound of the actor's pre-tanh log-std; the entropy of tanh(N(0, std)) peaks near
    std 0.9 and falls beyond, so std above ~1 only pushes actions onto +-1"""
    autotune: bool
    """learn the temperature towards the target entropy (off: alpha stays init_alpha)"""
    init_alpha: float
    """initial (or, without autotune, fixed) entropy temperature alpha"""
    alpha_lr: float
    """Adam learning rate of log_alpha (constant)"""
    target_entropy_scale: float
    """target entropy = target_entropy_scale x (-action_dim) nats (1.0: SAC's usual heuristic)"""


# ----------------------------------------------------------------------------------------------
# Configuration: hparams.yaml layers, then the command line; bad input stops before any output.
# ----------------------------------------------------------------------------------------------


class ConfigError(ValueError):
    """Bad hyperparameters or checkpoint; the message names the problem and the fix."""


class NothingToTrain(ConfigError):
    """A finished run resumed without more steps or time; the message names the flag to raise, and
    ``flag`` is that flag (``--total-steps`` or ``--max-wall-time-s``), for callers that set it
    themselves (scripts/reproduce.py)."""

    def __init__(self, message: str, flag: str):
        super().__init__(message)
        self.flag = flag


def load_layers(env_name: str, suite: str, path: Path | None = None) -> dict:
    """Merges defaults -> suites.<suite> -> tasks.<env> for this script (see hparams.yaml)."""
    path = path or HPARAMS_PATH
    with open(path) as f:
        try:
            spec = yaml.safe_load(f)
        except yaml.YAMLError as error:
            raise ConfigError(f"{path.name} is not valid YAML ({' '.join(str(error).split())}); fix it "
                              f"(`git diff {path.name}` shows what changed)") from None

    def mapping(value, where: str) -> dict:
        if value is not None and not isinstance(value, dict):
            raise ConfigError(f"{path.name}: {where} must map keys to values, not be a {type(value).__name__}; "
                              "check its indentation")
        return value or {}

    spec = mapping(spec, "the file")
    script_names = {"fast_td3", "fast_sac", "ppo"}
    fields = {f.name for f in dataclasses.fields(Args)}
    config: dict = {}
    suites, tasks = mapping(spec.get("suites"), "suites"), mapping(spec.get("tasks"), "tasks")
    layers = [("defaults", spec.get("defaults")), (f"suites.{suite}", suites.get(suite)),
              (f"tasks.{env_name}", tasks.get(env_name))]
    for where, layer in layers:
        layer = mapping(layer, where)
        # plain keys are every script's (but OTHER_SCRIPTS_PLAIN_KEYS), so one this script does not
        # know is a typo; within a layer this script's own section wins over them, wherever it stands
        plain = {key: value for key, value in layer.items() if key not in script_names}
        unknown = sorted(set(plain) - fields - OTHER_SCRIPTS_PLAIN_KEYS)
        if unknown:
            raise ConfigError(f"{path.name}: {where} has keys {unknown} that {ALGORITHM}.py does not read; fix "
                              "their spelling, or move a key of one script into that script's section")
        config.update({key: value for key, value in plain.items() if key in fields})
        section = mapping(layer.get(ALGORITHM), f"{where}.{ALGORITHM}")
        unknown = sorted(set(section) - fields)
        if unknown:
            raise ConfigError(f"{path.name}: {where}.{ALGORITHM} has unknown keys {unknown}; remove them")
        config.update(section)
    return config


def _type_ok(value, hint) -> bool:
    origin, params = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] or X | None
        return any(_type_ok(value, p) for p in params)
    if origin is Literal:
        return value in params
    if origin is tuple:
        return isinstance(value, (list, tuple)) and all(_type_ok(v, params[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def check_types(config: dict, source: str) -> dict:
    hints = typing.get_type_hints(Args)
    for key, value in config.items():
        if key not in hints:
            raise ConfigError(f"{source}: unknown key {key!r}; remove it")
        if not _type_ok(value, hints[key]):
            # PyYAML follows YAML 1.1, where a float with an exponent needs a dot and a signed exponent
            as_text = isinstance(value, str) and "e" in value.lower() and _is_number(value)
            fix = "; YAML reads 3e-4 or 1.0e3 as text: write 3.0e-4 or 1.0e+3" if as_text else ""
            raise ConfigError(f"{source}: {key} must be {hints[key]}, got {value!r}{fix}")
        if typing.get_origin(hints[key]) is tuple:
            config[key] = tuple(value)
    missing = [f.name for f in dataclasses.fields(Args) if f.name not in config and f.default is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{source}: no value for {missing}; add them to hparams.yaml")
    return config


def env_options_of(args: Args) -> dict:
    return dict(
        episode_length=args.episode_length,
        domain_randomization=args.domain_randomization,
        push_perturbations=args.push_perturbations,
        tuned_reward=args.tuned_reward,
        physics_impl=args.physics_impl,
        menagerie_path=args.menagerie_path,
        num_workers=args.num_workers,
    )


def validate(args: Args) -> None:
    """Impossible values, each with the fix."""
    # NaN passes every comparison below that it is not the first operand of, and inf learning
    # rates, supports or noise scales turn the first update into NaNs far from the flag. (inf is
    # a limit's "none" for the wall-clock budget and gradient clipping; NaN is refused below.)
    for field in dataclasses.fields(args):
        value = getattr(args, field.name)
        if isinstance(value, float) and not math.isfinite(value) and not (
                value == math.inf and field.name in ("max_wall_time_s", "max_grad_norm")):
            raise ConfigError(f"--{field.name.replace('_', '-')} must be a finite number, got {value}")
    checks = [
        (0 <= args.seed < 2**32, f"--seed must be in [0, 2**32), got {args.seed}"),
        (args.num_envs > 0, f"--num-envs must be positive, got {args.num_envs}"),
        (args.num_eval_envs > 0, f"--num-eval-envs must be positive, got {args.num_eval_envs}"),
        (args.total_steps >= args.num_envs, "--total-steps must cover at least one iteration (>= num_envs)"),
        (args.max_wall_time_s >= 0, f"--max-wall-time-s must be >= 0 (0: no limit), got {args.max_wall_time_s}"),
        (args.buffer_size > 0, f"--buffer-size must be positive, got {args.buffer_size}"),
        (args.batch_size > 0, f"--batch-size must be positive, got {args.batch_size}"),
        (
            args.batch_size <= args.buffer_size * args.num_envs,
            f"--batch-size {args.batch_size} is larger than the replay buffer holds "
            f"(buffer_size x num_envs = {args.buffer_size * args.num_envs}); lower it or raise --buffer-size",
        ),
        (args.v_min < args.v_max, f"--v-min ({args.v_min}) must be below --v-max ({args.v_max})"),
        (args.num_atoms >= 2, f"--num-atoms must be at least 2, got {args.num_atoms}"),
        (args.num_steps >= 1, f"--num-steps must be at least 1, got {args.num_steps}"),
        (args.learning_starts >= 0, f"--learning-starts must be >= 0, got {args.learning_starts}"),
        (args.num_steps <= args.buffer_size, "--num-steps must not exceed --buffer-size"),
        (args.num_updates >= 1, f"--num-updates must be at least 1, got {args.num_updates}"),
        (args.policy_frequency >= 1, f"--policy-frequency must be at least 1, got {args.policy_frequency}"),
        (0.0 < args.gamma <= 1.0, f"--gamma must be in (0, 1], got {args.gamma}"),
        (0.0 < args.tau <= 1.0, f"--tau must be in (0, 1], got {args.tau}"),
        (
            args.log_std_min < args.log_std_max,
            f"--log-std-min ({args.log_std_min}) must be below --log-std-max ({args.log_std_max})",
        ),
        (args.init_alpha > 0.0, f"--init-alpha must be positive (alpha = exp(log_alpha)), got {args.init_alpha}"),
        (min(args.critic_lr, args.actor_lr, args.critic_lr_end, args.actor_lr_end, args.alpha_lr) >= 0,
         "learning rates must be >= 0"),
        (len(args.actor_hidden_dims) > 0 and len(args.critic_hidden_dims) > 0, "hidden dims must not be empty"),
        (min(args.actor_hidden_dims + args.critic_hidden_dims, default=1) > 0, "hidden dims must be positive"),
        (args.weight_decay >= 0, f"--weight-decay must be >= 0, got {args.weight_decay}"),
        (args.max_grad_norm >= 0, f"--max-grad-norm must be >= 0 (0: no clipping), got {args.max_grad_norm}"),
        (args.actor_init_scale >= 0, f"--actor-init-scale must be >= 0, got {args.actor_init_scale}"),
        (min(args.log_interval, args.eval_interval, args.save_interval, args.render_interval) >= 0,
         "intervals must be >= 0"),
        (not (args.render_interval and args.eval_interval) or args.render_interval % args.eval_interval == 0,
         f"--render-interval {args.render_interval} must be a multiple of --eval-interval {args.eval_interval}: "
         "videos are recorded at evaluations"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    if args.wandb_project and importlib.util.find_spec("wandb") is None:
        raise ConfigError("--wandb-project needs wandb, which is not installed: pip install -e '.[wandb]'")
    check_env_options(args.env, num_envs=args.num_envs, **env_options_of(args))
    # A resumed run continues in its checkpoint's run directory (<run>/checkpoints/<file>.pt beside
    # <run>/config.yaml, which every run writes as it starts), unless --out names another; a
    # checkpoint kept anywhere else has no run directory of its own, and its grandparent folder may
    # be another run's or none.
    in_checkpoints = bool(args.resume) and Path(os.path.abspath(args.resume)).parent.name == "checkpoints"
    in_run_dir = in_checkpoints and (run_dir_of(args.resume) / "config.yaml").is_file()
    # a checkpoints/ folder without config.yaml beside it: a copy of a run without it, or a folder
    # merely named so
    no_config = in_checkpoints and not in_run_dir
    if args.resume and not in_run_dir and not args.out:
        if no_config:
            raise ConfigError(f"{args.resume} is in a checkpoints/ folder without a config.yaml beside it (every run "
                              "writes one as it starts), so there is no run to continue; pass --out DIR for the "
                              "resumed run")
        raise ConfigError(f"{args.resume} is not in a run directory's checkpoints/ folder (beside its config.yaml), "
                          "so there is no run to continue; pass --out DIR for the resumed run")
    if args.out:  # a resume may continue its own run directory, never write into another run's
        existing = Path(args.out)
        nearest = next(p for p in (existing.absolute(), *existing.absolute().parents) if p.exists())
        if not (nearest.is_dir() and os.access(nearest, os.W_OK | os.X_OK)):
            raise ConfigError(f"--out {args.out} cannot be created: {nearest} is not a writable directory; "
                              "pass another --out")
        own_run = in_run_dir and existing.resolve() == run_dir_of(args.resume)
        if not own_run and ((existing / "metrics.csv").exists() or any((existing / "checkpoints").glob("*.pt"))):
            if no_config and existing.resolve() == run_dir_of(args.resume):  # continuing it is what was asked
                raise ConfigError(f"--out {args.out} holds {args.resume}'s run but no config.yaml, so it cannot be "
                                  f"told from another run's folder; put back {existing / 'config.yaml'} (the resumed "
                                  "run rewrites it) to continue there, or pass a new --out")
            resume = f"--resume {existing / 'checkpoints'}/<checkpoint>.pt"
            writer = checkpoint_writer(existing)
            if writer not in (None, "fast_sac.py"):  # another script's run: its own --resume continues it
                resume = f"python {writer} {resume}"
            raise ConfigError(f"--out {args.out} already holds a run; continue it with {resume}, or pass a new --out")


# What the networks' shapes and inputs depend on (obs_normalization: they learnt on normalised
# observations; reward_normalization: the critics learnt returns on that scale; log_std_min/max:
# the actor's log-std head maps onto them, so new bounds change its policy), actor_init_scale,
# which only a new run's first weights use, and num_envs, which turns the iteration counter into
# env steps (step_<env steps>.pt, metrics.csv): a resumed run must keep them.
FIXED_ON_RESUME = ("env", "num_envs", "actor_hidden_dims", "critic_hidden_dims", "num_atoms", "v_min", "v_max",
                   "obs_normalization", "reward_normalization", "actor_init_scale", "log_std_min", "log_std_max")


def checkpoint_writer(run_dir: Path) -> str | None:
    """The script that wrote the checkpoints in run_dir/checkpoints (None: none is readable)."""
    for path in sorted((run_dir / "checkpoints").glob("*.pt")):
        with contextlib.suppress(Exception):  # a checkpoint being written, or not one at all
            return CHECKPOINT_WRITERS[torch.load(path, map_location="cpu", weights_only=False, mmap=True)["algorithm"]]
    return None


def run_dir_of(checkpoint_path: str | Path) -> Path:
    """The run directory a checkpoint belongs to: checkpoints are written to <run>/checkpoints/. Read
    from the path as given, so that a checkpoints/ folder (or file) linked from elsewhere still
    belongs to the run that links it."""
    return Path(os.path.abspath(checkpoint_path)).parent.parent.resolve()


def load_checkpoint(path: str | Path) -> dict:
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # unreadable, truncated or not a torch file
        raise ConfigError(f"cannot read checkpoint {path}: {error}; pass a file written by fast_sac.py") from None
    tag = checkpoint.get("algorithm") if isinstance(checkpoint, dict) else None
    if tag != ALGORITHM:
        if isinstance(tag, str) and tag in CHECKPOINT_WRITERS:
            writer = CHECKPOINT_WRITERS[tag]
            raise ConfigError(f"{path} was written by {writer}, not fast_sac.py; resume it with "
                              f"python {writer} --resume {path}")
        raise ConfigError(f"{path} is not a fast_sac.py checkpoint; pass a file from <run>/checkpoints/")
    # save_checkpoint's layout: a file with the tag but without it (made or edited by hand) would
    # otherwise fail deep in train(), after the envs have started
    layout = {"config": dict, "agent": dict, "counters": dict, "rng": dict}
    broken = [key for key, kind in layout.items() if not isinstance(checkpoint.get(key), kind)]
    if not broken and not isinstance(checkpoint["counters"].get("iteration"), int):
        broken = ["counters.iteration"]
    if broken:
        raise ConfigError(f"{path} is not a complete fast_sac.py checkpoint (no {', '.join(broken)}); "
                          "pass a file from <run>/checkpoints/")
    buffer_path = Path(path).with_suffix(".buffer")
    if buffer_path.exists():  # mapped, not read: train() copies it into the buffer it allocates
        try:
            replay = torch.load(buffer_path, map_location="cpu", weights_only=True, mmap=True)
        except Exception as error:
            raise ConfigError(f"cannot read replay buffer {buffer_path}: {error}; "
                              "delete it to resume with an empty buffer") from None
        if not (isinstance(replay, dict) and replay.get("algorithm") == ALGORITHM
                and isinstance(replay.get("steps_written"), int) and replay["steps_written"] >= 0
                and all(torch.is_tensor(replay.get(key)) for key in ReplayBuffer.FIELDS)):
            raise ConfigError(f"{buffer_path} is not a fast_sac.py replay buffer; "
                              "delete it to resume with an empty buffer")
        checkpoint["replay_buffer"] = replay
    return checkpoint


def parse_args(argv: list[str] | None = None) -> tuple[Args, dict | None]:
    """Resolves hparams.yaml for --env (or the checkpoint's config for --resume), then the CLI.

    Returns the arguments and the loaded checkpoint (None for a fresh run).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    pre.add_argument("--resume")
    known, _ = pre.parse_known_args(argv)
    checkpoint = None
    if known.resume:
        checkpoint = load_checkpoint(known.resume)
        # A checkpoint from an older version of this file may lack fields added since: they take
        # hparams.yaml's values for its env. Renamed or removed ones are refused by check_types.
        saved = dict(checkpoint["config"])
        canonical, suite = resolve_env(saved.get("env", ""))
        base = check_types({**load_layers(canonical, suite), **saved}, f"checkpoint {known.resume}")
        base["resume"] = known.resume
        # The run continues beside its checkpoint, wherever the run directory has been copied or
        # moved since: the saved --out names where it was written, and would send the resumed run
        # back there, over that directory's files.
        base["out"] = None
    elif known.env:
        canonical, suite = resolve_env(known.env)
        base = check_types({**load_layers(canonical, suite), "env": canonical}, HPARAMS_PATH.name)
    elif any(flag in argv for flag in ("-h", "--help")):
        base = check_types({**load_layers("", ""), "env": "<required>"}, HPARAMS_PATH.name)
    else:
        raise ConfigError("pass --env NAME (for example --env T1JoystickRough) or --resume CHECKPOINT")
    args = tyro.cli(Args, args=argv, default=Args(**base), prog="fast_sac.py", description=__doc__)
    if known.env:
        args.env = resolve_env(args.env)[0]
    if checkpoint is not None:
        for key in FIXED_ON_RESUME:
            saved = base[key]  # the checkpoint's (hparams.yaml's where an older checkpoint lacks it)
            if getattr(args, key) != saved:
                flag = f"--{key.replace('_', '-')}"
                # the checkpoint's value as it would be typed: --critic-hidden-dims 512 256, --no-obs-normalization
                if isinstance(saved, bool):
                    typed = flag if saved else f"--no-{flag[2:]}"
                else:
                    typed = f"{flag} {' '.join(map(str, saved)) if isinstance(saved, tuple) else saved}"
                raise ConfigError(f"{flag} cannot change on resume (the checkpoint has {typed}); "
                                  "start a new run instead")
        # The checkpoint's log_alpha is what a resumed run goes on from: a new --init-alpha would
        # be silently ignored.
        if args.init_alpha != base["init_alpha"]:
            raise ConfigError(f"--init-alpha only sets a new run's starting temperature; a resumed run goes on "
                              f"from the checkpoint's alpha (it started at {base['init_alpha']}): drop the flag, "
                              "or start a new run")
    validate(args)
    # final.pt's run is done, its final evaluation logged: resumed without more steps or time, it
    # would only write its files again. (A step_*.pt with the training done owes that evaluation.)
    if checkpoint is not None and Path(args.resume).name == "final.pt":
        counters = {"wall_time_s": 0.0, **checkpoint["counters"]}
        per_iteration, iteration = args.num_envs, counters["iteration"]
        if max(1, args.total_steps // per_iteration) <= iteration:
            raise NothingToTrain(f"nothing to train: {args.resume} is at iteration {iteration} "
                                 f"({iteration * per_iteration} env steps) and --total-steps is {args.total_steps}; "
                                 "pass a --total-steps of at least "
                                 f"{(iteration + 1) * per_iteration} (one more iteration) to continue", "--total-steps")
        if args.max_wall_time_s and counters["wall_time_s"] >= args.max_wall_time_s:
            raise NothingToTrain(f"nothing to train: {args.resume} has trained for {counters['wall_time_s']:.4g} s and "
                                 f"--max-wall-time-s is {args.max_wall_time_s:g}; pass a larger --max-wall-time-s "
                                 "(or 0: no limit) to continue", "--max-wall-time-s")
    return args, checkpoint


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------


def squashed_gaussian_log_prob(pre_tanh: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log density of the action a = tanh(u), u ~ N(mean, exp(log_std)), summed over action dims.

    Change of variables: log p(a) = log N(u) - log|da/du| = log N(u) - log(1 - tanh(u)^2), with
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite where tanh(u) rounds to
    +-1 (the usual log(1 - a^2 + 1e-6) caps the correction instead and biases log_pi there).
    """
    z = (pre_tanh - mean) * torch.exp(-log_std)
    log_normal = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (log_normal - log_det).sum(-1)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: MLP trunk with ReLU, then a mean head and a log-std head.

    The log-std is bounded smoothly by tanh rescaling onto [log_std_min, log_std_max] (no dead
    gradient at a hard clamp). The defaults [-5, 0] do two things. The upper bound std 1 sits just
    above where the entropy of tanh(N(0, std)) peaks (std ~0.9): a larger std only saturates actions
    at +-1 (bang-bang control, rough on a humanoid) while *lowering* the squashed entropy, so plain
    SAC's bound of 2 (std 7.4) adds nothing the temperature asks for. With a small
    ``actor_init_scale`` every state starts at the middle of the range, log-std -2.5 (std 0.08):
    about where a tanh-Gaussian meets the default target entropy of -1 nat per action dim (std
    0.09), so the temperature starts with no large correction to make in either direction.
    """

    def __init__(
        self,
        num_obs: int,
        num_actions: int,
        hidden_dims: tuple[int, ...],
        init_scale: float,
        log_std_min: float,
        log_std_max: float,
    ):
        super().__init__()
        layers, width = [], num_obs
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.mean_head = nn.Linear(width, num_actions)
        self.log_std_head = nn.Linear(width, num_actions)
        # Near-zero initial means: a humanoid that starts by flailing falls at once.
        for head in (self.mean_head, self.log_std_head):
            nn.init.normal_(head.weight, 0.0, init_scale)
            nn.init.zeros_(head.bias)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns the pre-tanh mean and log-std, [batch, num_actions] each, in float32."""
        features = self.trunk(obs)
        mean = self.mean_head(features).float()
        squashed = torch.tanh(self.log_std_head(features).float())
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (squashed + 1.0)
        return mean, log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample a = tanh(mean + std * eps) and its log-prob [batch]."""
        mean, log_std = self(obs)
        pre_tanh = mean + torch.exp(log_std) * torch.randn_like(mean)
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(pre_tanh, mean, log_std)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class EnsembleLinear(nn.Module):
    """``num_members`` independent linear layers evaluated in one batched matmul."""

    def __init__(self, num_members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [batch, in] (shared by all members) or [members, batch, in] -> [members, batch, out].
        weight = self.weight
        # Rows of an odd width (T1's critic input is 180 + 23 = 203) are not 16-byte aligned in bf16,
        # and cuBLAS then picks a pre-Hopper kernel (an H200 profile: cutlass_75_*, 2 calls, 23% of
        # the critic update for a tenth of its arithmetic). Zero-padding the input and the weight to
        # a multiple of 8 adds exact zeros to every sum; the parameter keeps its shape.
        pad = -weight.shape[1] % 8
        if pad:
            x = nn.functional.pad(x, (0, pad))
            weight = nn.functional.pad(weight, (0, 0, 0, pad))
        # A shared input is broadcast explicitly: given a 2-D input that needs gradients (the actor
        # update's actions), matmul folds the members into one transposed mm and copies its output.
        # The bias is added after bmm rather than through baddbmm: compiled, the add fuses into the
        # ReLU that follows, while baddbmm first copies the broadcast bias into its output.
        if x.dim() == 2:
            x = x.expand(weight.shape[0], *x.shape)
        return torch.bmm(x, weight) + self.bias


class DistributionalTwinCritic(nn.Module):
    """Twin C51 critics: logits over ``num_atoms`` returns on a fixed support, for each critic."""

    def __init__(self, num_obs, num_actions, hidden_dims, num_atoms, v_min, v_max, num_critics=2):
        super().__init__()
        layers, width = [], num_obs + num_actions
        for hidden in hidden_dims:
            layers += [EnsembleLinear(num_critics, width, hidden), nn.ReLU()]
            width = hidden
        self.net = nn.Sequential(*layers, EnsembleLinear(num_critics, width, num_atoms))
        self.register_buffer("support", torch.linspace(v_min, v_max, num_atoms))

    def forward(self, critic_obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Returns logits [num_critics, batch, num_atoms]."""
        return self.net(torch.cat([critic_obs, actions], dim=-1))

    def expected_value(self, logits: torch.Tensor) -> torch.Tensor:
        return (torch.softmax(logits.float(), dim=-1) * self.support).sum(-1)


def project_distribution(
    next_probs: torch.Tensor,
    rewards: torch.Tensor,
    bootstrap: torch.Tensor,
    discount: torch.Tensor,
    support: torch.Tensor,
) -> torch.Tensor:
    """C51 projection of r + bootstrap * discount * z onto the critic's support (evenly spaced
    atoms from v_min = support[0] to v_max = support[-1]).

    next_probs [batch, num_atoms], or [critics, batch, num_atoms] for one target per critic;
    rewards, bootstrap (0/1), discount [batch]. Each atom's mass is split between the two support
    points around its target in proportion to closeness; targets outside [v_min, v_max] are clamped
    onto the end points. Total mass is conserved exactly.
    """
    num_atoms = support.shape[0]
    v_min, v_max = support[0], support[-1]
    delta_z = (v_max - v_min) / (num_atoms - 1)
    target_z = rewards.unsqueeze(-1) + (bootstrap * discount).unsqueeze(-1) * support
    position = ((target_z.clamp(v_min, v_max) - v_min) / delta_z).clamp(0, num_atoms - 1)
    # lower is at most num_atoms - 2 so that lower + 1 always exists; an atom that lands exactly on
    # a support point then gives all its mass to one of the two (weight 1 and 0), none is lost.
    lower = position.floor().clamp(max=num_atoms - 2)
    upper_weight = position - lower
    lower_index = lower.long().expand(next_probs.shape)  # the same atoms' targets for every critic
    projected = torch.zeros_like(next_probs)
    projected.scatter_add_(-1, lower_index, next_probs * (1.0 - upper_weight))
    projected.scatter_add_(-1, lower_index + 1, next_probs * upper_weight)
    return projected


# ----------------------------------------------------------------------------------------------
# Replay and normalisation
# ----------------------------------------------------------------------------------------------


def free_memory(device: torch.device) -> int | None:
    """Bytes free on ``device``: the CUDA allocator's, or the host's available memory (Linux's
    MemAvailable; a container's or cluster job's own memory limit may be lower); None where unknown.
    A CPU allocation larger than this fails with the allocator's traceback, or is overcommitted and
    killed later."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    if device.type == "cpu":
        with contextlib.suppress(OSError, ValueError, StopIteration), open("/proc/meminfo") as f:
            return 1024 * int(next(line for line in f if line.startswith("MemAvailable:")).split()[1])
    return None


class ReplayBuffer:
    """Per-env ring buffers on the training device, sampled as n-step transitions.

    Each env has its own ring of ``capacity`` steps, all written together once per iteration, so
    consecutive slots of one env's ring are consecutive steps of that env. A sample picks an env
    and a start step whose n-step window is already written, sums discounted rewards up to the
    first episode end in the window, and bootstraps from the next observation stored at the
    window's last step (the final observation of a finished episode, never the next episode's
    first one), except where that episode terminated.
    """

    @staticmethod
    def layout(num_obs: int, num_critic_obs: int, num_actions: int) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Each stored field's shape per transition and its dtype. The next observations are stored,
        not read from the following slot, because a finished episode's is its final observation."""
        return {
            "obs": ((num_obs,), torch.float32), "critic_obs": ((num_critic_obs,), torch.float32),
            "next_obs": ((num_obs,), torch.float32), "next_critic_obs": ((num_critic_obs,), torch.float32),
            "actions": ((num_actions,), torch.float32), "rewards": ((), torch.float32),
            "dones": ((), torch.bool), "terminations": ((), torch.bool),
        }

    FIELDS = tuple(layout(0, 0, 0))

    def __init__(self, num_envs, capacity, num_obs, num_critic_obs, num_actions, device):
        self.num_envs, self.capacity, self.device = num_envs, capacity, torch.device(device)
        layout = self.layout(num_obs, num_critic_obs, num_actions)
        needed = num_envs * capacity * sum(math.prod(size) * dtype.itemsize for size, dtype in layout.values())
        free = free_memory(self.device)
        if free is not None and needed > free:
            raise ConfigError(
                f"the replay buffer ({num_envs} envs x {capacity} steps) needs {needed / 2**30:.1f} GiB but "
                f"{self.device} has {free / 2**30:.1f} GiB free; lower --buffer-size to at most "
                f"{int(capacity * free / needed)} or use fewer --num-envs")
        for key, (size, dtype) in layout.items():  # self.obs, self.critic_obs, ..., self.terminations
            setattr(self, key, torch.zeros(num_envs, capacity, *size, dtype=dtype, device=device))
        self.steps_written = 0  # per env; a host counter, so sampling needs no device sync

    def extend(self, obs, critic_obs, actions, rewards, dones, time_outs, next_obs, next_critic_obs):
        slot = self.steps_written % self.capacity
        self.obs[:, slot] = obs
        self.critic_obs[:, slot] = critic_obs
        self.actions[:, slot] = actions
        self.rewards[:, slot] = rewards
        self.dones[:, slot] = dones
        self.terminations[:, slot] = dones & ~time_outs
        self.next_obs[:, slot] = next_obs
        self.next_critic_obs[:, slot] = next_critic_obs
        self.steps_written += 1

    def state_dict(self) -> dict:
        """The written steps of every env, copied to the host one env at a time: each env's written
        slots are contiguous, while all envs' together are not and would need a device copy as
        large as the buffer's filled part."""
        filled = min(self.steps_written, self.capacity)
        state: dict = {"steps_written": self.steps_written}
        for key in self.FIELDS:
            ring = getattr(self, key)
            state[key] = torch.empty((self.num_envs, filled, *ring.shape[2:]), dtype=ring.dtype)
            for env in range(self.num_envs):
                state[key][env].copy_(ring[env, :filled])
        return state

    def load_state_dict(self, state: dict) -> None:
        """Refills from state_dict(), one env at a time (as it was saved); ValueError when its shapes
        are not this buffer's."""
        filled = min(state["steps_written"], self.capacity)
        for key in self.FIELDS:
            expected = (self.num_envs, filled, *getattr(self, key).shape[2:])
            if tuple(state[key].shape) != expected:
                raise ValueError(f"its {key} has shape {tuple(state[key].shape)}, this run's {expected}")
        for key in self.FIELDS:
            ring = getattr(self, key)
            for env in range(self.num_envs):
                ring[env, :filled].copy_(state[key][env])
        self.steps_written = state["steps_written"]
        if filled:
            # The envs restart on resume: each env's last stored step ends its episode there, as a
            # truncation (it bootstraps from its stored next observation), so no n-step window runs
            # on into the next episode.
            self.dones[:, (self.steps_written - 1) % self.capacity] = True

    def sample(self, batch_size: int, num_steps: int, gamma: float) -> dict[str, torch.Tensor]:
        oldest = max(0, self.steps_written - self.capacity)
        num_starts = self.steps_written - oldest - num_steps + 1
        assert num_starts > 0, "sample() before num_steps iterations were written"
        env = torch.randint(0, self.num_envs, (batch_size,), device=self.device)
        start = torch.randint(oldest, oldest + num_starts, (batch_size,), device=self.device)
        window = (start.unsqueeze(1) + torch.arange(num_steps, device=self.device)) % self.capacity
        env_rows = env.unsqueeze(1)
        dones = self.dones[env_rows, window]  # [batch, n]
        # step k counts while no episode ended at steps 0..k-1 of the window
        alive = (dones.cumsum(1) - dones.long()) == 0
        discounts = gamma ** torch.arange(num_steps, device=self.device, dtype=torch.float32)
        rewards = (self.rewards[env_rows, window] * alive * discounts).sum(1)
        last = torch.where(dones.any(1), dones.long().argmax(1), num_steps - 1)  # first done, else n-1
        last_slot = window.gather(1, last.unsqueeze(1)).squeeze(1)
        first_slot = window[:, 0]
        return {
            "obs": self.obs[env, first_slot],
            "critic_obs": self.critic_obs[env, first_slot],
            "actions": self.actions[env, first_slot],
            "rewards": rewards,
            "next_obs": self.next_obs[env, last_slot],
            "next_critic_obs": self.next_critic_obs[env, last_slot],
            "bootstrap": (~self.terminations[env, last_slot]).float(),
            "discount": gamma ** (last + 1).float(),
        }


class RunningNorm(nn.Module):
    """Running mean and variance over all observations seen (Chan et al.'s parallel update)."""

    def __init__(self, size: int, eps: float = 1e-2):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("var", torch.ones(size))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total = self.count + n
        delta = batch_mean - self.mean
        self.var.copy_((self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / (self.var.sqrt() + self.eps)


class RewardScale(nn.Module):
    """Reward scale 1 / std of the running discounted return (optional reward normalisation)."""

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8):
        super().__init__()
        self.gamma, self.eps = gamma, eps
        self.return_stats = RunningNorm(1)
        # per-env running sums restart with the envs, so they are not checkpointed (and a resumed
        # run may use another num_envs)
        self.register_buffer("discounted_return", torch.zeros(num_envs), persistent=False)

    @torch.no_grad()
    def update(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self.discounted_return.mul_(self.gamma).add_(rewards)
        self.return_stats.update(self.discounted_return.unsqueeze(1))
        self.discounted_return.masked_fill_(dones, 0.0)

    def forward(self, rewards: torch.Tensor) -> torch.Tensor:
        return rewards / (self.return_stats.var.sqrt() + self.eps)


# ----------------------------------------------------------------------------------------------
# The agent: networks, temperature, optimisers and the update functions
# ----------------------------------------------------------------------------------------------


def temperature_loss(log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """SAC's temperature loss -log_alpha * (log_pi + target_entropy), averaged over the batch.

    Its gradient on log_alpha is entropy - target_entropy (entropy = -mean log_pi): negative when
    the policy's entropy is below the target, so gradient descent raises alpha and with it the
    entropy bonus; positive above the target, lowering alpha. (Differentiating log_alpha rather
    than alpha keeps the step size independent of alpha's scale.)
    """
    return -(log_alpha * (log_pi + target_entropy).detach()).mean()


class FastSAC(nn.Module):
    """Actor, twin distributional critic with targets, temperature, normalisers and optimisers.

    No target actor: as in SAC, the next action of the soft target is sampled from the current
    actor. log_alpha is a parameter of this module, so it is checkpointed with the networks.
    """

    def __init__(self, args: Args, num_obs: int, num_critic_obs: int, num_actions: int, device):
        super().__init__()
        self.args = args
        self.actor = Actor(num_obs, num_actions, args.actor_hidden_dims, args.actor_init_scale,
                           args.log_std_min, args.log_std_max)
        critic_shape = (num_critic_obs, num_actions, args.critic_hidden_dims, args.num_atoms, args.v_min, args.v_max)
        self.critic = DistributionalTwinCritic(*critic_shape)
        self.target_critic = DistributionalTwinCritic(*critic_shape)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(args.init_alpha)), requires_grad=args.autotune)
        self.target_entropy = -args.target_entropy_scale * num_actions
        self.obs_norm = RunningNorm(num_obs)
        self.critic_obs_norm = RunningNorm(num_critic_obs)
        self.reward_scale = RewardScale(args.num_envs, args.gamma)
        self.to(device)
        on_cuda = torch.device(device).type == "cuda"
        # lr as a tensor so a schedule can change it without recompiling or re-capturing graphs;
        # capturable/fused AdamW keeps the step on the GPU (CUDA-graph safe).
        optim = dict(weight_decay=args.weight_decay, capturable=on_cuda, fused=on_cuda)
        self.critic_optimizer = torch.optim.AdamW(
            self.critic.parameters(), lr=torch.tensor(args.critic_lr, device=device), **optim
        )
        self.actor_optimizer = torch.optim.AdamW(
            self.actor.parameters(), lr=torch.tensor(args.actor_lr, device=device), **optim
        )
        # Plain Adam for the temperature: weight decay would pull log_alpha towards 0 (alpha 1).
        # Fused like them: the foreach Adam's step counter is a mutated input, and inductor then
        # runs the compiled actor update without CUDA graphs (NOTES.md, twentieth session).
        self.alpha_optimizer = torch.optim.Adam(
            [self.log_alpha], lr=torch.tensor(args.alpha_lr, device=device), capturable=on_cuda, fused=on_cuda
        )
        self.autocast = dict(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=False)

    def normalize(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.args.obs_normalization:
            return obs, critic_obs
        return self.obs_norm(obs), self.critic_obs_norm(critic_obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(mean) for normalised observations (evaluation)."""
        with torch.autocast(**self.autocast):
            return self.actor.deterministic(obs).float()

    @torch.no_grad()
    def explore(self, obs: torch.Tensor) -> torch.Tensor:
        """Sampled action for normalised observations (data collection)."""
        with torch.autocast(**self.autocast):
            return self.actor.sample(obs)[0].float()

    def update_critic(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        args = self.args
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        next_obs, next_critic_obs = self.normalize(batch["next_obs"], batch["next_critic_obs"])
        rewards = self.reward_scale(batch["rewards"]) if args.reward_normalization else batch["rewards"]
        with torch.no_grad(), torch.autocast(**self.autocast):
            next_actions, next_log_pi = self.actor.sample(next_obs)
            next_probs = torch.softmax(self.target_critic(next_critic_obs, next_actions).float(), dim=-1)
            if args.use_cdq:
                # per sample, the distribution of the target critic with the lowest expected value
                # (of any number of critics: update_actor's min is over all of them too); the entropy
                # term is the same for every critic, so it does not change which is lowest
                next_values = (next_probs * self.target_critic.support).sum(-1)  # [critics, batch]
                lowest = next_values.argmin(0)  # [batch]
                next_probs = next_probs[lowest, torch.arange(lowest.shape[0], device=lowest.device)]
            # Without CDQ each critic learns from its own target critic's distribution, as the FastTD3
            # report's code does for TD3 (its no-CDQ tasks, LeapCube*, were tuned that way):
            # next_probs stays [2, batch, atoms], and the loss below pairs target i with critic i.
            # Soft target: the distribution of r + discount * bootstrap * (Z' - alpha * log_pi(a'|s')).
            # -alpha * log_pi is one number per sample, so it shifts every atom z of Z' alike:
            # r + d*b*(z - alpha*log_pi) = (r - d*b*alpha*log_pi) + d*b*z. Folding the shift into the
            # reward argument lets the unchanged C51 projection place (and clamp) the shifted atoms.
            # A terminated transition (bootstrap 0) gets no entropy term, as in SAC.
            discounted = batch["discount"] * batch["bootstrap"]
            soft_rewards = rewards - discounted * self.log_alpha.exp() * next_log_pi
            target = project_distribution(
                next_probs, soft_rewards, batch["bootstrap"], batch["discount"], self.critic.support
            )
        with torch.autocast(**self.autocast):
            logits = self.critic(critic_obs, batch["actions"])
        log_probs = torch.log_softmax(logits.float(), dim=-1)
        # cross-entropy to the projected target, averaged over the batch, summed over both critics
        critic_loss = -(target * log_probs).sum(-1).mean(-1).sum()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        grad_norm = self._clip(self.critic)
        self.critic_optimizer.step()
        q_values = (log_probs.detach().exp() * self.critic.support).sum(-1)
        return {"critic_loss": critic_loss.detach(), "q_mean": q_values.mean(), "critic_grad_norm": grad_norm}

    def update_actor(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One actor step on alpha * log_pi - Q, then (with autotune) one temperature step."""
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        # The critic is a constant here: calling it with detached parameters keeps the actor loss
        # from computing (and then discarding) gradients of the critic's weights.
        frozen_critic = {name: p.detach() for name, p in self.critic.named_parameters()}
        alpha = self.log_alpha.detach().exp()
        with torch.autocast(**self.autocast):
            actions, log_pi = self.actor.sample(obs)
            logits = torch.func.functional_call(self.critic, frozen_critic, (critic_obs, actions))
        values = self.critic.expected_value(logits)
        q_value = values.min(0).values if self.args.use_cdq else values.mean(0)
        actor_loss = (alpha * log_pi - q_value).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        grad_norm = self._clip(self.actor)
        self.actor_optimizer.step()
        metrics = {"actor_loss": actor_loss.detach(), "actor_grad_norm": grad_norm, "entropy": -log_pi.detach().mean()}
        if self.args.autotune:
            # the log-probs of the actions just sampled (before the actor step): no second forward pass
            alpha_loss = temperature_loss(self.log_alpha, log_pi, self.target_entropy)
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()
            metrics["alpha_loss"] = alpha_loss.detach()
        metrics["alpha"] = self.log_alpha.detach().exp()
        return metrics

    def _clip(self, module: nn.Module) -> torch.Tensor:
        max_norm = self.args.max_grad_norm if self.args.max_grad_norm > 0 else float("inf")
        return nn.utils.clip_grad_norm_(module.parameters(), max_norm).detach()

    @torch.no_grad()
    def soft_update(self) -> None:
        # target <- target + tau * (online - target), one fused kernel per parameter group
        targets, online = list(self.target_critic.parameters()), list(self.critic.parameters())
        torch._foreach_lerp_(targets, online, self.args.tau)

    def set_learning_rates(self, progress: float) -> None:
        """Cosine decay from *_lr at progress 0 to *_lr_end at progress 1 (the temperature's stays)."""
        weight = 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
        for optimizer, start, end in (
            (self.critic_optimizer, self.args.critic_lr, self.args.critic_lr_end),
            (self.actor_optimizer, self.args.actor_lr, self.args.actor_lr_end),
        ):
            for group in optimizer.param_groups:
                group["lr"].fill_(end + (start - end) * weight)

    def full_state(self) -> dict:
        return {
            "modules": self.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
        }

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["modules"])
        for name in ("critic_optimizer", "actor_optimizer", "alpha_optimizer"):
            optimizer = getattr(self, name)
            device = optimizer.param_groups[0]["lr"].device
            # capturable/fused are this run's device's (a checkpoint moved between CPU and GPU carries the
            # other's), and load_state_dict puts Adam's step counters where the loaded flags say
            own_flags = {key: optimizer.param_groups[0][key] for key in ("capturable", "fused")}
            saved = state[name]
            optimizer.load_state_dict({**saved, "param_groups": [{**group, **own_flags}
                                                                 for group in saved["param_groups"]]})
            # load_state_dict keeps the saved lr tensor (on the CPU); the update reads it on the device.
            # The actor's and critic's lr is the schedule's (rewritten every iteration); the temperature's
            # lr and the weight decay are this run's, so that flags given with --resume take effect (the
            # state brings Adam's moments).
            for group in optimizer.param_groups:
                if name == "alpha_optimizer":
                    group["lr"] = torch.tensor(self.args.alpha_lr, device=device)
                else:
                    group["lr"] = torch.as_tensor(group["lr"], device=device).clone()
                    group["weight_decay"] = self.args.weight_decay


# Update metrics, each a column of metrics.csv from the first row on (NaN until it exists), so
# that the columns keep one order (a key an update returns beside these gets a column when first
# logged).
UPDATE_METRICS = ("critic_loss", "q_mean", "critic_grad_norm", "actor_loss", "actor_grad_norm", "entropy",
                  "alpha", "alpha_loss")


# ----------------------------------------------------------------------------------------------
# Run directory: metrics (CSV + TensorBoard + optional wandb), checkpoints, videos
# ----------------------------------------------------------------------------------------------


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class MetricsLogger:
    """One row per log call to metrics.csv (a column per key logged, in the order first seen),
    TensorBoard, wandb. Files are touched from the first row on: a run stopped while it starts
    leaves its run directory's metrics as they were."""

    def __init__(self, run_dir: Path, args: Args, resume_env_steps: int | None = None):
        """A resumed run (``resume_env_steps``: its checkpoint's step) appends under the existing
        header; its first row drops the rows logged past the checkpoint: that training is done again."""
        self.run_dir, self.csv_path, self.resume_env_steps = run_dir, run_dir / "metrics.csv", resume_env_steps
        self.columns: list[str] | None = None
        self.tensorboard = None
        self.wandb = None
        if args.wandb_project:
            import wandb

            self.wandb = wandb.init(project=args.wandb_project, config=dataclasses.asdict(args), dir=str(run_dir))

    def _open(self) -> None:
        if self.csv_path.exists():
            with open(self.csv_path, newline="") as f:
                reader = csv.reader(f)
                self.columns = next(reader, None)
                rows = list(reader)
            if self.columns and "env_steps" in self.columns and self.resume_env_steps is not None:
                column = self.columns.index("env_steps")
                readable = [row for row in rows if len(row) == len(self.columns) and _is_number(row[column])]
                kept = [row for row in readable if float(row[column]) <= self.resume_env_steps]
                # rewritten even when nothing is dropped: a row torn by a crash would swallow the next
                self._rewrite(kept)
                if len(rows) > len(readable):
                    tqdm.write(f"metrics.csv: dropped {len(rows) - len(readable)} unreadable rows (torn by a crash?)")
                if len(readable) > len(kept):
                    tqdm.write(f"metrics.csv: dropped {len(readable) - len(kept)} rows logged after env step "
                               f"{self.resume_env_steps} (the checkpoint's); the resumed run logs them again")
        from torch.utils.tensorboard import SummaryWriter

        # purge_step hides TensorBoard events past the checkpoint in the same way
        self.tensorboard = SummaryWriter(
            str(self.run_dir), purge_step=None if self.resume_env_steps is None else self.resume_env_steps + 1
        )

    def _rewrite(self, rows: list[list[str]]) -> None:
        """metrics.csv becomes the header and ``rows``, whole or not at all (a stop mid-write keeps
        the old file)."""
        partial = self.csv_path.with_suffix(".csv.tmp")
        with open(partial, "w", newline="") as f:
            csv.writer(f).writerows([self.columns, *rows])
        os.replace(partial, self.csv_path)

    def log(self, row: dict[str, float]) -> None:
        if self.tensorboard is None:
            self._open()
        new_keys = [key for key in row if key not in (self.columns or ())]
        if new_keys:
            # the first row, or a key first logged now (a metric an edited update returns, a resumed
            # run of an older version): the header widens, and earlier rows get blanks under it
            rows = []
            if self.columns is not None:
                with open(self.csv_path, newline="") as f:
                    rows = list(csv.reader(f))[1:]
            self.columns = [*(self.columns or ()), *new_keys]
            self._rewrite([row + [""] * (len(self.columns) - len(row)) for row in rows])
        with open(self.csv_path, "a", newline="") as f:
            csv.DictWriter(f, self.columns).writerow(row)
        for key, value in row.items():
            if key != "env_steps" and isinstance(value, (int, float)) and math.isfinite(value):
                self.tensorboard.add_scalar(key, value, row["env_steps"])
        if self.wandb is not None:
            self.wandb.log(row, step=int(row["env_steps"]))

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.wandb is not None:
            self.wandb.finish()


def save_checkpoint(path: Path, agent: FastSAC, args: Args, counters: dict) -> None:
    """Everything needed to resume except the replay buffer (gigabytes: save_replay_buffer writes it
    on its own) and per-env state (envs restart on resume). Written to a temporary file, then
    renamed, so a crash mid-write never leaves a truncated checkpoint behind."""
    state = {
        "algorithm": ALGORITHM,
        "config": dataclasses.asdict(args),
        "agent": agent.full_state(),
        "counters": counters,
        "rng": rng_state(next(agent.parameters()).device),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def save_replay_buffer(checkpoint_path: Path, buffer: ReplayBuffer) -> None:
    """Writes <checkpoint>.buffer (temporary file, then rename) and deletes older ones, and any write
    a kill cut short: each is GiBs."""
    path = checkpoint_path.with_suffix(".buffer")
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"algorithm": ALGORITHM, **buffer.state_dict()}, tmp)
    os.replace(tmp, path)
    for older in [*path.parent.glob("*.buffer"), *path.parent.glob("*.buffer.tmp")]:
        if older != path:
            older.unlink()


@contextlib.contextmanager
def signals_caught(*signums: int):
    """Within the block, the given signals are only recorded (in the yielded list), not acted on."""
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in signums}
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def rng_state(device: torch.device) -> dict:
    """The random generators' states; of the GPUs', only the training device's, so that a run saved
    on an 8-GPU node resumes on a 1-GPU one."""
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "numpy": np.random.get_state(), "python": random.getstate()}


def restore_rng(rng: dict, device: torch.device) -> None:
    torch.set_rng_state(rng["torch"])
    cuda = rng["cuda"]
    if isinstance(cuda, list):  # checkpoints from before rng_state held every visible GPU's state
        index = device.index or 0
        cuda = cuda[index] if index < len(cuda) else None
    if cuda is not None and device.type == "cuda":
        torch.cuda.set_rng_state(cuda, device)
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
    except Exception as error:  # no imageio / ffmpeg: a notice, not a crash
        tqdm.write(f"video skipped: cannot write {path.name} ({error}); pip install 'imageio[ffmpeg]'")


@torch.no_grad()
def evaluate(agent: FastSAC, eval_envs, record: bool,
             interrupt: list | None = None) -> tuple[float, float, list[np.ndarray]]:
    """Runs every eval env for one episode with the deterministic policy tanh(mean); returns the mean
    return, the mean length and (if ``record``) the frames of eval env 0. A non-empty ``interrupt``
    (a stop signal arrived) ends it early, so that a preempted run checkpoints within its grace period."""
    obs, critic_obs = eval_envs.reset()
    finished = torch.zeros(eval_envs.num_envs, dtype=torch.bool, device=obs.device)
    returns = torch.zeros(eval_envs.num_envs, device=obs.device)
    lengths = torch.zeros(eval_envs.num_envs, device=obs.device)
    frames: list[np.ndarray] = []
    # envs with no time limit would never finish: cap them at 1000 steps
    for _ in range(eval_envs.max_episode_length or 1000):
        if record:
            try:
                frames.append(eval_envs.render())
            except NotImplementedError as reason:
                tqdm.write(f"video skipped: {reason}")
                record, frames = False, []
        actions = agent.act(agent.normalize(obs, critic_obs)[0])
        obs, _, dones, infos = eval_envs.step(actions)
        newly_done = dones & ~finished
        returns = torch.where(newly_done, infos["episode_return"], returns)
        lengths = torch.where(newly_done, infos["episode_length"].float(), lengths)
        finished |= dones
        critic_obs = infos["critic_obs"]
        if finished.all() or interrupt:
            break
    # envs still running at the cap count with their return and length so far
    returns = torch.where(finished, returns, infos["episode_return"])
    lengths = torch.where(finished, lengths, infos["episode_length"].float())
    return returns.mean().item(), lengths.mean().item(), frames


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def train(args: Args, checkpoint: dict | None = None) -> dict:
    """Trains and returns the last logged metrics row."""
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    on_cuda = device.type == "cuda"
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    env_options = env_options_of(args)
    envs = make_env(args.env, args.num_envs, args.seed, device, **env_options)
    # Evaluation never runs on the training envs: their episodes would be cut.
    # --num-workers need not divide --num-eval-envs: the eval envs take the auto rule, capped by it
    eval_workers = None if args.num_workers is None else auto_num_workers(args.num_eval_envs, args.num_workers)
    eval_envs = make_env(args.env, args.num_eval_envs, args.seed + 10_000, device, render=args.render_interval > 0,
                         **{**env_options, "num_workers": eval_workers})

    agent = FastSAC(args, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    buffer = ReplayBuffer(args.num_envs, args.buffer_size, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    counters = {"iteration": 0, "updates": 0, "wall_time_s": 0.0}
    total_iterations = max(1, args.total_steps // args.num_envs)
    if checkpoint is not None:
        try:  # shapes and contents only meet the agent here (load_checkpoint checked the layout)
            agent.load_full_state(checkpoint["agent"])
            restore_rng(checkpoint["rng"], device)
        except torch.OutOfMemoryError:  # a RuntimeError too, but not a checkpoint that does not fit
            raise
        except (KeyError, RuntimeError, TypeError, ValueError) as error:
            raise ConfigError(f"checkpoint {args.resume} does not load into {args.env}'s agent "
                              f"({' '.join(str(error).split())}); resume a checkpoint fast_sac.py wrote for "
                              "this env, or start a new run") from None
        counters.update(checkpoint["counters"])
        # the schedule from this run's flags (--critic-lr, --total-steps, ...) from the first update on
        agent.set_learning_rates(counters["iteration"] / total_iterations)
        if "replay_buffer" in checkpoint:
            try:
                buffer.load_state_dict(checkpoint.pop("replay_buffer"))
                print(f"replay buffer restored: {buffer.steps_written} steps of each of {args.num_envs} envs")
            except ValueError as error:
                print(f"replay buffer not restored ({error}): it refills from empty")
        else:
            print("no replay buffer beside the checkpoint: it refills from empty (see --save-buffer)")

    # --- speed switches, applied once the functions exist ---
    use_amp = args.amp == "on" or (args.amp == "auto" and on_cuda)
    agent.autocast["enabled"] = use_amp
    update_critic, update_actor = agent.update_critic, agent.update_actor
    policy = agent.explore
    if args.compile == "on" or (args.compile == "auto" and on_cuda):
        # TorchInductor's compiled graphs are kept beside JAX's compilations, so that a machine's
        # later runs load them; a TORCHINDUCTOR_CACHE_DIR the user set wins, and
        # TORCHINDUCTOR_FX_GRAPH_CACHE=0 TORCHINDUCTOR_AUTOGRAD_CACHE=0 turn caching off.
        os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", user_cache_dir("inductor"))
        mode = args.compile_mode if on_cuda else None
        update_critic = torch.compile(update_critic, mode=mode)
        update_actor = torch.compile(update_actor, mode=mode)
        policy = torch.compile(policy, mode=mode)
    # --overlap: the card runs an iteration's updates while the simulator steps (JAX's kernels, or
    # CPU workers while the host waits), on a stream of their own so that the env step, which waits
    # for the default stream's actions, does not also wait for them. Safe because the update stream
    # first waits for all the default stream did (the last insert, the normaliser update, this
    # policy call), the env step reads only the actions, and the default stream waits for the
    # updates before the insert and the next policy call, which read or write what they touch.
    update_stream = torch.cuda.Stream(device) if args.overlap and on_cuda else None

    def run_updates() -> None:
        """num_updates critic updates (and every policy_frequency-th, an actor update), queued on
        update_stream where there is one; nothing here waits for the device."""
        if update_stream is not None:
            update_stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(update_stream) if update_stream is not None else contextlib.nullcontext():
            for _ in range(args.num_updates):
                batch = buffer.sample(args.batch_size, args.num_steps, args.gamma)
                if on_cuda:
                    torch.compiler.cudagraph_mark_step_begin()
                # clone: CUDA-graph outputs are overwritten by the next replay
                update_metrics.update({k: v.clone() for k, v in update_critic(batch).items()})
                counters["updates"] += 1
                if counters["updates"] % args.policy_frequency == 0:
                    update_metrics.update({k: v.clone() for k, v in update_actor(batch).items()})
                agent.soft_update()
            agent.set_learning_rates(counters["iteration"] / total_iterations)

    run_dir = Path(args.out) if args.out else (
        run_dir_of(args.resume) if args.resume
        else Path("runs") / f"{args.env}__{ALGORITHM}__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    )
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.yaml", "w") as f:
        yaml.safe_dump({k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(args).items()}, f)
    logger = MetricsLogger(run_dir, args, counters["iteration"] * args.num_envs if checkpoint is not None else None)
    print(f"{ALGORITHM}: {args.env} on {device}, {args.num_envs} envs, {total_iterations} iterations -> {run_dir}")

    progress = tqdm(total=total_iterations * args.num_envs, initial=counters["iteration"] * args.num_envs,
                    unit="step", unit_scale=True, dynamic_ncols=True, mininterval=1.0)
    clock_start = time.perf_counter()
    obs, critic_obs = envs.reset()  # the first reset (and its compile) counts as training time
    counters["wall_time_s"] += time.perf_counter() - clock_start
    # Episode statistics accumulate on the device and are read only at logging time.
    episode_return_sum = torch.zeros((), device=device)
    episode_length_sum = torch.zeros((), device=device)
    episode_count = torch.zeros((), device=device)
    update_metrics: dict[str, torch.Tensor] = {}
    row: dict[str, float] = {}
    last_eval = (float("nan"), float("nan"))
    shown_eval_return = float("nan")  # the progress bar keeps the newest evaluation until the next
    interval_start, interval_iterations = time.perf_counter(), 0
    # a restored replay buffer counts towards learning_starts
    collect_first = max(args.learning_starts, args.num_steps) - buffer.steps_written
    first_update_iteration = counters["iteration"] + max(0, collect_first)

    def checkpoint_now(name: str, on_stop: bool = False) -> None:
        path = run_dir / "checkpoints" / name
        # a buffer under this name from an abandoned branch of the run must not pair with it
        path.with_suffix(".buffer").unlink(missing_ok=True)
        save_checkpoint(path, agent, args, dict(counters))
        if args.save_buffer == "always" or (on_stop and args.save_buffer == "on_stop"):
            save_replay_buffer(path, buffer)

    def budget_spent(seconds: float) -> bool:
        return bool(args.max_wall_time_s) and seconds >= args.max_wall_time_s

    # SIGTERM (a cluster's preemption, `timeout`) or Ctrl-C ends the iteration in flight, then the
    # run writes a checkpoint to resume from and stops cleanly.
    with signals_caught(signal.SIGTERM, signal.SIGINT) as stop_signal:

        def evaluate_now(record: bool) -> tuple[float, float]:
            """Mean eval return and length (NaN when a stop signal cut the evaluation short: a partial
            evaluation is no evaluation), writing the episode's video when recorded."""
            eval_return, eval_length, frames = evaluate(agent, eval_envs, record, stop_signal)
            if stop_signal:
                return float("nan"), float("nan")
            if frames:
                write_video(run_dir / f"eval_{counters['iteration'] * args.num_envs}.mp4", frames, fps=50)
            return eval_return, eval_length

        # The loop ends only where done_training is decided, so its last iteration evaluates.
        done_training = counters["iteration"] >= total_iterations or budget_spent(counters["wall_time_s"])
        # A stop signal during the final evaluation leaves a step_*.pt with the training done, so the
        # loop below never runs on resume: run (and log) that evaluation here, training no further.
        # final.pt's was logged already. Cut short again, it stays owed (the step_*.pt below).
        if done_training and checkpoint is not None and Path(args.resume).name != "final.pt":
            eval_return, eval_length = evaluate_now(bool(args.render_interval))
            if not stop_signal:
                row = {"env_steps": counters["iteration"] * args.num_envs, "iteration": counters["iteration"],
                       "wall_time_s": counters["wall_time_s"], "eval_return": eval_return, "eval_length": eval_length}
                logger.log(row)
        while not done_training and not stop_signal:
            iteration_start = time.perf_counter()
            eval_time = 0.0  # wall_time_s leaves evaluations out: their cost depends on eval_interval
            iteration = counters["iteration"]
            with torch.no_grad():
                if args.obs_normalization:
                    agent.obs_norm.update(obs)
                    agent.critic_obs_norm.update(critic_obs)
                actions = policy(agent.normalize(obs, critic_obs)[0])
            updating = iteration >= first_update_iteration
            if updating and args.overlap:  # from the buffer as it is before this step
                run_updates()
            next_obs, rewards, dones, infos = envs.step(actions)
            if update_stream is not None:
                torch.cuda.current_stream(device).wait_stream(update_stream)
            buffer.extend(obs, critic_obs, actions, rewards, dones, infos["time_outs"],
                          infos["final_obs"], infos["final_critic_obs"])
            if args.reward_normalization:
                agent.reward_scale.update(rewards, dones)
            episode_return_sum += (infos["episode_return"] * dones).sum()
            episode_length_sum += (infos["episode_length"] * dones).sum()
            episode_count += dones.sum()
            obs, critic_obs = next_obs, infos["critic_obs"]

            if updating and not args.overlap:  # from the buffer with this step's transition in it
                run_updates()
            counters["iteration"] = iteration = iteration + 1
            progress.update(args.num_envs)
            interval_iterations += 1

            done_training = iteration >= total_iterations or budget_spent(
                counters["wall_time_s"] + time.perf_counter() - iteration_start
            )
            if args.eval_interval and iteration % args.eval_interval == 0 or done_training:
                record = bool(args.render_interval) and (iteration % args.render_interval == 0 or done_training)
                eval_start = time.perf_counter()
                last_eval = evaluate_now(record)
                shown_eval_return = last_eval[0]
                eval_time = time.perf_counter() - eval_start
            if args.log_interval and iteration % args.log_interval == 0 or done_training or (
                args.eval_interval and iteration % args.eval_interval == 0
            ):
                elapsed = time.perf_counter() - interval_start
                count = episode_count.item()
                row = {
                    "env_steps": iteration * args.num_envs,
                    "iteration": iteration,
                    "wall_time_s": counters["wall_time_s"] + time.perf_counter() - iteration_start - eval_time,
                    "env_steps_per_s": interval_iterations * args.num_envs / max(elapsed - eval_time, 1e-9),
                    "train_return": episode_return_sum.item() / count if count else float("nan"),
                    "train_length": episode_length_sum.item() / count if count else float("nan"),
                    "eval_return": last_eval[0],
                    "eval_length": last_eval[1],
                    **dict.fromkeys(UPDATE_METRICS, float("nan")), **{k: v.item() for k, v in update_metrics.items()},
                    "critic_lr": agent.critic_optimizer.param_groups[0]["lr"].item(),
                    "actor_lr": agent.actor_optimizer.param_groups[0]["lr"].item(),
                    **{f"env/{k}": v.float().mean().item() for k, v in infos["log"].items()},
                }
                logger.log(row)
                progress.set_postfix(ret=f"{row['train_return']:.3g}", eval=f"{shown_eval_return:.3g}")
                last_eval = (float("nan"), float("nan"))
                episode_return_sum.zero_(), episode_length_sum.zero_(), episode_count.zero_()
                interval_start, interval_iterations = time.perf_counter(), 0
            counters["wall_time_s"] += time.perf_counter() - iteration_start - eval_time
            # a stop signal's own checkpoint (below) is this one: written once, with its buffer
            if args.save_interval and iteration % args.save_interval == 0 and not (done_training or stop_signal):
                save_start = time.perf_counter()
                checkpoint_now(f"step_{iteration * args.num_envs}.pt")
                # env_steps_per_s leaves the write out, as wall_time_s does
                interval_start += time.perf_counter() - save_start
        if stop_signal:
            name = f"step_{counters['iteration'] * args.num_envs}.pt"
            checkpoint_now(name, on_stop=True)
            # (tqdm.write: on a line of its own, not after the progress bar)
            tqdm.write(f"stopped by {signal.Signals(stop_signal[0]).name}; continue with --resume "
                       f"{run_dir / 'checkpoints' / name}")
        else:
            # ended by --max-wall-time-s, a run is likely to go on under a larger budget (reproduce.py)
            checkpoint_now("final.pt", on_stop=counters["iteration"] < total_iterations)
    progress.close()
    logger.close()
    envs.close()
    eval_envs.close()
    return row


def main(argv: list[str] | None = None) -> dict:
    try:
        args, checkpoint = parse_args(argv)
        return train(args, checkpoint)
    except (ConfigError, EnvError) as error:  # train() raises EnvError only while building envs
        sys.exit(f"fast_sac.py: error: {error}")
    except KeyboardInterrupt:  # Ctrl-C outside the training loop, which catches it itself (env start-up, compiles)
        print("\nfast_sac.py: interrupted outside the training loop; checkpoints written so far are kept",
              file=sys.stderr)
        sys.exit(128 + signal.SIGINT)


if __name__ == "__main__":
    main()
