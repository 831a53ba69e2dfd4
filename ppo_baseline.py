"""PPO tuned for thousands of parallel envs: the on-policy baseline of the FastTD3 report.

Differences from CleanRL's ppo_continuous_action.py (which follows the "37 implementation details"
recipe for a few CPU envs), in the manner of rsl_rl and Brax PPO:
- Thousands of envs step in lock-step on the training device. One *iteration* is a rollout of
  ``num_steps_per_env`` steps of every env (short: 20-24 steps, not 2048), then ``num_epochs``
  passes of ``num_minibatches`` minibatches over it. The rollout never leaves the device.
- Asymmetric actor-critic: the critic MLP sees the env's ``critic_obs`` (privileged state on
  Playground), the actor MLP only ``obs``. Separate networks, one Adam over both (as CleanRL).
- Truncation is bootstrapped (rsl_rl's trick): where an episode hit its time limit the reward
  gets ``+ gamma * V(final_critic_obs)``, the value of the state the env actually reached, where
  rsl_rl uses V of the state before the step as a stand-in. Terminations are never bootstrapped,
  and GAE never crosses an episode end. CleanRL treats truncation as termination.
- The env loop runs only the actor; the critic scores the whole rollout afterwards in one batched
  pass (values, final values, bootstrap value), which equals step-by-step scoring because the
  networks and the normaliser do not change during a rollout.
- The learning rate adapts to the KL between the rollout policy and the current one
  (``schedule: adaptive``: divided by 1.5 above 2 x desired_kl, multiplied by 1.5 below
  desired_kl / 2, kept within [min_lr, max_lr]; changed in place on the device, no host sync);
  ``fixed`` (Brax, Playground) and ``linear`` (CleanRL's anneal to 0) are the alternatives.
- The value loss is clipped around the rollout's values (``clip_value_loss``, as rsl_rl) and
  advantages are normalised per minibatch; no reward normalisation, only ``reward_scale``
  (Brax's reward_scaling).
- Observation normalisation by running mean and variance for actor and critic. Its statistics
  are frozen during an iteration and updated with the rollout's observations after the update
  (the first rollout sees raw observations),
  so the rollout's log-probs and values and the update's ratios, KL and value clipping all see
  the same inputs (the first ratio of every iteration is exactly 1).
- The Gaussian's log-std is one learnable vector (state-independent, as rsl_rl); actions are
  sampled unbounded, the env gets clamp(a, -1, 1) and the log-prob is the unclamped sample's
  (Brax uses a tanh-squashed Gaussian instead). The deterministic evaluation policy is the mean.
- Speed: bf16 autocast (hidden layers only: values and means come from fp32 output layers)
  and torch.compile (CUDA graphs with mode reduce-overhead), both switchable. Rollouts and
  updates never wait for the host; only metrics rows, evaluations and checkpoints do, and the envs
  simulated on the CPU (gymnasium, HumanoidBench) at every step.

Run ``python ppo_baseline.py --env T1JoystickFlatTerrain`` (defaults from hparams.yaml, section
``ppo``; ``--help`` shows the values that will run for that env).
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
import tyro
import yaml
from tqdm import tqdm

from envs import EnvError, auto_num_workers, check_env_options, make_env, resolve_env

ALGORITHM = "ppo"
SCRIPT = "ppo_baseline.py"
# The "algorithm" tag each of the three scripts writes into its checkpoints, and the script.
CHECKPOINT_WRITERS = {"fast_td3": "fast_td3.py", "fast_sac": "fast_sac.py", "ppo": "ppo_baseline.py"}
HPARAMS_PATH = Path(__file__).resolve().parent / "hparams.yaml"
OTHER_SCRIPTS_PLAIN_KEYS = {"save_buffer"}  # plain keys of hparams.yaml that only the off-policy scripts read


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
    total_steps // (num_envs x num_steps_per_env), rounded down)"""
    max_wall_time_s: float
    """also stop once training has taken this many seconds, summed over resumes (0: no limit);
    the clock (wall_time_s in metrics.csv) leaves out evaluations and checkpoint writes"""
    device: Literal["auto", "cpu", "cuda"]
    """training device; auto picks cuda when available"""
    out: str | None = None
    """run directory (config.yaml, metrics.csv, TensorBoard events, checkpoints/); default
    runs/<env>__ppo__<seed>__<time>, or the resumed run's own directory (needed for a checkpoint
    kept outside one)"""
    resume: str | None = None
    """checkpoint to continue from; its config is the base and flags given here override it"""
    log_interval: int
    """iterations (rollout + update) between metrics rows (with evaluations and checkpoints, the
    loop's only host syncs)"""
    eval_interval: int
    """iterations between evaluations of the deterministic policy (0: only at the end)"""
    save_interval: int
    """iterations between checkpoints (one is always written at the end)"""
    render_interval: int
    """iterations between MP4 videos of an evaluation episode (0: none); videos are recorded at
    evaluations, so a multiple of eval_interval (with eval_interval 0: the final evaluation's)"""
    compile: Literal["auto", "on", "off"]
    """torch.compile the update and policy functions; auto: on for CUDA, off for CPU"""
    amp: Literal["auto", "on", "off"]
    """bf16 autocast; auto: on for CUDA, off for CPU"""
    compile_mode: Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"]
    """torch.compile mode on CUDA ("reduce-overhead" captures CUDA graphs; "default" does not)"""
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

    # --- algorithm ---
    gamma: float
    """discount factor"""
    gae_lambda: float
    """lambda of generalised advantage estimation"""
    num_steps_per_env: int
    """rollout length: steps of every env per iteration (Brax: unroll_length)"""
    num_epochs: int
    """passes over each rollout (Brax: num_updates_per_batch)"""
    num_minibatches: int
    """minibatches per epoch; each holds num_envs x num_steps_per_env / num_minibatches transitions"""
    learning_rate: float
    """Adam learning rate (the start value of the adaptive and linear schedules; a resumed adaptive run
    continues from its checkpoint's rate instead, moved into the bounds below)"""
    schedule: Literal["adaptive", "fixed", "linear"]
    """adaptive: from the KL to the rollout policy (rsl_rl); fixed; linear: decays to 0 at the end"""
    desired_kl: float
    """KL target of the adaptive schedule"""
    min_lr: float
    """lower bound of the adaptive learning rate"""
    max_lr: float
    """upper bound of the adaptive learning rate"""
    clip_coef: float
    """surrogate clipping: the ratio is clipped to [1 - clip_coef, 1 + clip_coef] (value clipping too)"""
    clip_value_loss: bool
    """clip the value prediction to within clip_coef of the rollout's value (pessimistic max loss)"""
    value_loss_coef: float
    """weight of the value loss mean((V - return)^2) (Brax's 0.5 x vf_loss_coefficient)"""
    ent_coef: float
    """weight of the entropy bonus"""
    max_grad_norm: float
    """clip the global gradient norm to this (0: no clipping)"""
    actor_hidden_dims: tuple[int, ...]
    """actor MLP widths"""
    critic_hidden_dims: tuple[int, ...]
    """critic MLP widths"""
    activation: Literal["elu", "relu", "tanh", "silu"]
    """hidden activation of both MLPs (rsl_rl: elu; Brax: silu, i.e. swish)"""
    init_noise_std: float
    """initial action std of the Gaussian policy (its log is learned, one value per action)"""
    obs_normalization: bool
    """normalise observations by running mean and variance"""
    reward_scale: float
    """rewards are multiplied by this before learning (logged returns are unscaled)"""


# Fields that shape the networks or the meaning of a checkpoint (num_envs x num_steps_per_env turns
# the iteration counter into env steps), and init_noise_std, which only a new run's policy starts
# from: a resumed run keeps them.
FROZEN_ON_RESUME = ("env", "num_envs", "num_steps_per_env", "actor_hidden_dims", "critic_hidden_dims", "activation",
                    "obs_normalization", "init_noise_std")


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
            raise ConfigError(f"{path.name}: {where} has keys {unknown} that {SCRIPT} does not read; fix "
                              "their spelling, or move a key of one script into that script's section")
        config.update({key: value for key, value in plain.items() if key in fields})
        own = mapping(layer.get(ALGORITHM), f"{where}.{ALGORITHM}")
        unknown = sorted(set(own) - fields)
        if unknown:
            raise ConfigError(f"{path.name}: {where}.{ALGORITHM} has unknown keys {unknown}; remove them")
        config.update(own)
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
    rollout = args.num_envs * args.num_steps_per_env
    checks = [
        (0 <= args.seed < 2**32, f"--seed must be in [0, 2**32), got {args.seed}"),
        (args.num_envs > 0, f"--num-envs must be positive, got {args.num_envs}"),
        (args.num_eval_envs > 0, f"--num-eval-envs must be positive, got {args.num_eval_envs}"),
        (args.num_steps_per_env >= 1, f"--num-steps-per-env must be at least 1, got {args.num_steps_per_env}"),
        (args.total_steps >= rollout,
         f"--total-steps {args.total_steps} must cover at least one rollout "
         f"(num_envs x num_steps_per_env = {rollout})"),
        (args.max_wall_time_s >= 0, f"--max-wall-time-s must be >= 0 (0: no limit), got {args.max_wall_time_s}"),
        (args.num_epochs >= 1, f"--num-epochs must be at least 1, got {args.num_epochs}"),
        (rollout >= 2, f"a rollout needs at least 2 transitions (num_envs x num_steps_per_env = {rollout})"),
        (1 <= args.num_minibatches <= rollout // 2,
         f"--num-minibatches must be between 1 and {rollout // 2}: each minibatch needs at least 2 of the "
         f"rollout's {rollout} transitions (num_envs x num_steps_per_env) to normalise its advantages, "
         f"got {args.num_minibatches}"),
        (0.0 < args.gamma <= 1.0, f"--gamma must be in (0, 1], got {args.gamma}"),
        (0.0 <= args.gae_lambda <= 1.0, f"--gae-lambda must be in [0, 1], got {args.gae_lambda}"),
        (args.learning_rate > 0, f"--learning-rate must be positive, got {args.learning_rate}"),
        # the bounds of the adaptive schedule only (the fixed and linear ones never read them)
        (args.schedule != "adaptive" or 0.0 < args.min_lr <= args.max_lr,
         f"need 0 < --min-lr ({args.min_lr}) <= --max-lr ({args.max_lr}) for the adaptive schedule"),
        # a fresh run's start value; a resumed one carries its checkpoint's rate (PPO.load_full_state)
        (args.schedule != "adaptive" or bool(args.resume) or args.min_lr <= args.learning_rate <= args.max_lr,
         f"--learning-rate {args.learning_rate} must lie in [--min-lr, --max-lr] = [{args.min_lr}, {args.max_lr}] "
         "for the adaptive schedule"),
        (args.schedule != "adaptive" or args.desired_kl > 0, f"--desired-kl must be positive, got {args.desired_kl}"),
        (args.clip_coef > 0, f"--clip-coef must be positive, got {args.clip_coef}"),
        (args.value_loss_coef >= 0, f"--value-loss-coef must be >= 0, got {args.value_loss_coef}"),
        (args.max_grad_norm >= 0, f"--max-grad-norm must be >= 0 (0: no clipping), got {args.max_grad_norm}"),
        (args.init_noise_std > 0, f"--init-noise-std must be positive, got {args.init_noise_std}"),
        (args.reward_scale > 0, f"--reward-scale must be positive, got {args.reward_scale}"),
        (len(args.actor_hidden_dims) > 0 and len(args.critic_hidden_dims) > 0, "hidden dims must not be empty"),
        (min(args.actor_hidden_dims + args.critic_hidden_dims, default=1) > 0, "hidden dims must be positive"),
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
            if writer not in (None, SCRIPT):  # another script's run: its own --resume continues it
                resume = f"python {writer} {resume}"
            raise ConfigError(f"--out {args.out} already holds a run; continue it with {resume}, or pass a new --out")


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
        raise ConfigError(f"cannot read checkpoint {path}: {error}; pass a file written by {SCRIPT}") from None
    tag = checkpoint.get("algorithm") if isinstance(checkpoint, dict) else None
    if tag != ALGORITHM:
        if isinstance(tag, str) and tag in CHECKPOINT_WRITERS:
            writer = CHECKPOINT_WRITERS[tag]
            raise ConfigError(f"{path} was written by {writer}, not {SCRIPT}; resume it with "
                              f"python {writer} --resume {path}")
        raise ConfigError(f"{path} is not a {SCRIPT} checkpoint; pass a file from <run>/checkpoints/")
    # save_checkpoint's layout: a file with the tag but without it (made or edited by hand) would
    # otherwise fail deep in train(), after the envs have started
    layout = {"config": dict, "agent": dict, "counters": dict, "rng": dict}
    broken = [key for key, kind in layout.items() if not isinstance(checkpoint.get(key), kind)]
    if not broken and not isinstance(checkpoint["counters"].get("iteration"), int):
        broken = ["counters.iteration"]
    if broken:
        raise ConfigError(f"{path} is not a complete {SCRIPT} checkpoint (no {', '.join(broken)}); "
                          "pass a file from <run>/checkpoints/")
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
    args = tyro.cli(Args, args=argv, default=Args(**base), prog=SCRIPT, description=__doc__)
    if known.env:
        args.env = resolve_env(args.env)[0]
    if checkpoint is not None:
        for key in FROZEN_ON_RESUME:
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
    validate(args)
    # final.pt's run is done, its final evaluation logged: resumed without more steps or time, it
    # would only write its files again. (A step_*.pt with the training done owes that evaluation.)
    if checkpoint is not None and Path(args.resume).name == "final.pt":
        counters = {"wall_time_s": 0.0, **checkpoint["counters"]}
        per_iteration, iteration = args.num_envs * args.num_steps_per_env, counters["iteration"]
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

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def mlp(num_in: int, hidden_dims: tuple[int, ...], num_out: int, activation: str, out_gain: float) -> nn.Sequential:
    layers, width = [], num_in
    for hidden in hidden_dims:
        layers += [nn.Linear(width, hidden), ACTIVATIONS[activation]()]
        width = hidden
    last = nn.Linear(width, num_out)
    nn.init.orthogonal_(last.weight, out_gain)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


def fp32_head(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """The MLP with its last layer in fp32 even under bf16 autocast (--amp). PPO reads its outputs
    directly: bf16 would round values of ~1.5 to steps of 2**-7 and means to steps of up to 2**-8,
    noise comparable to the TD residuals, the clip range of the ratios and desired_kl (rsl_rl and
    the report's Brax PPO run in fp32). The hidden layers, nearly all the FLOPs, stay in bf16."""
    *body, head = net
    for layer in body:
        x = layer(x)
    with torch.autocast(device_type=x.device.type, enabled=False):
        return head(x.float())


class Actor(nn.Module):
    """Gaussian policy: an MLP for the mean, one learnable log-std per action (state-independent)."""

    def __init__(self, num_obs: int, num_actions: int, hidden_dims: tuple[int, ...], activation: str,
                 init_noise_std: float):
        super().__init__()
        # last layer at gain 0.01 (CleanRL): the initial mean is near zero, exploration comes from the std
        self.net = mlp(num_obs, hidden_dims, num_actions, activation, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((num_actions,), math.log(init_noise_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return fp32_head(self.net, obs)


class Critic(nn.Module):
    """State-value MLP on the critic's observations."""

    def __init__(self, num_critic_obs: int, hidden_dims: tuple[int, ...], activation: str):
        super().__init__()
        self.net = mlp(num_critic_obs, hidden_dims, 1, activation, out_gain=1.0)

    def forward(self, critic_obs: torch.Tensor) -> torch.Tensor:
        return fp32_head(self.net, critic_obs).squeeze(-1)


LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over the action dimensions."""
    return (-0.5 * ((actions - mean) * torch.exp(-log_std)) ** 2 - log_std - LOG_SQRT_2PI).sum(-1)


def gaussian_kl(old_mean, old_log_std, mean, log_std) -> torch.Tensor:
    """KL(old || new) of diagonal Gaussians, summed over the action dimensions."""
    var_ratio = torch.exp(2.0 * (old_log_std - log_std))
    mean_term = (old_mean - mean) ** 2 * torch.exp(-2.0 * log_std)
    return (log_std - old_log_std + 0.5 * (var_ratio + mean_term) - 0.5).sum(-1)


# ----------------------------------------------------------------------------------------------
# The PPO pieces: GAE, the clipped losses, the adaptive learning rate
# ----------------------------------------------------------------------------------------------


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    time_outs: torch.Tensor,
    final_values: torch.Tensor,
    last_values: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and returns (advantage + value) of a rollout.

    All [T, N] except ``last_values`` [N]: V of the observation after the rollout's last step.
    ``dones``: an episode ended at step t (terminated or truncated); ``time_outs``: it was
    truncated, and ``final_values[t]`` is V of the state it reached. A truncated step's reward gets
    ``+ gamma * final_values`` (so the cut-off future still counts), a terminated one gets nothing,
    and neither looks past the episode end: the next step belongs to a new episode.
    """
    rewards = rewards + gamma * final_values * time_outs
    not_done = (~dones).float()
    advantages = torch.zeros_like(values)
    advantage = torch.zeros_like(last_values)
    next_values = last_values
    for t in reversed(range(values.shape[0])):
        delta = rewards[t] + gamma * next_values * not_done[t] - values[t]
        advantage = delta + gamma * gae_lambda * not_done[t] * advantage
        advantages[t] = advantage
        next_values = values[t]
    return advantages, advantages + values


def clipped_surrogate_loss(
    log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip_coef: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped objective as a loss (to minimise), and the fraction of clipped samples.

    mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))), r = exp(log_prob - old_log_prob): a sample
    whose ratio is already past the clip range in the direction its advantage pushes contributes
    no gradient.
    """
    ratio = torch.exp(log_probs - old_log_probs)
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    clip_fraction = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return torch.maximum(unclipped, clipped).mean(), clip_fraction


def value_loss_fn(values, old_values, returns, clip_coef: float, clip: bool) -> torch.Tensor:
    """mean((V - R)^2); clipped: the larger of that and the loss of V clipped to old V +- clip_coef."""
    loss = (values - returns) ** 2
    if clip:
        clipped = old_values + (values - old_values).clamp(-clip_coef, clip_coef)
        loss = torch.maximum(loss, (clipped - returns) ** 2)
    return loss.mean()


def adapt_learning_rate(lr: torch.Tensor, kl: torch.Tensor, desired_kl: float, min_lr: float, max_lr: float) -> None:
    """rsl_rl's KL-adaptive rule, in place on the device (no host sync)."""
    lower = torch.clamp(lr / 1.5, min=min_lr)
    higher = torch.clamp(lr * 1.5, max=max_lr)
    new = torch.where(kl > 2.0 * desired_kl, lower, torch.where((kl < 0.5 * desired_kl) & (kl > 0), higher, lr))
    lr.copy_(new)


# ----------------------------------------------------------------------------------------------
# Rollout storage and normalisation
# ----------------------------------------------------------------------------------------------


class RolloutStorage:
    """One rollout, [num_steps, num_envs, ...], on the training device.

    The env loop writes only what stepping produces (observations, the sampled actions and their
    means, rewards, episode ends); values and log-probs are filled in afterwards by one batched
    pass over the whole rollout (:meth:`PPO.score_rollout`).
    """

    def __init__(self, num_steps, num_envs, num_obs, num_critic_obs, num_actions, device):
        shape = (num_steps, num_envs)
        self.num_steps, self.num_envs = num_steps, num_envs
        self.obs = torch.zeros(*shape, num_obs, device=device)
        self.critic_obs = torch.zeros(*shape, num_critic_obs, device=device)
        # the critic obs each step reached before any automatic reset, and the one after the last step
        self.final_critic_obs = torch.zeros(*shape, num_critic_obs, device=device)
        self.last_critic_obs = torch.zeros(num_envs, num_critic_obs, device=device)
        self.actions = torch.zeros(*shape, num_actions, device=device)
        self.means = torch.zeros(*shape, num_actions, device=device)
        self.log_probs = torch.zeros(*shape, device=device)
        self.values = torch.zeros(*shape, device=device)
        self.rewards = torch.zeros(*shape, device=device)
        self.dones = torch.zeros(*shape, dtype=torch.bool, device=device)
        self.time_outs = torch.zeros(*shape, dtype=torch.bool, device=device)
        self.final_values = torch.zeros(*shape, device=device)
        self.advantages = torch.zeros(*shape, device=device)
        self.returns = torch.zeros(*shape, device=device)
        self.old_log_std = torch.zeros(num_actions, device=device)

    def compute_returns(self, score_rollout, gamma: float, gae_lambda: float) -> None:
        """Values, final values and log-probs from ``score_rollout``, then GAE."""
        values, final_values, last_values, log_probs = score_rollout(
            self.critic_obs, self.final_critic_obs, self.last_critic_obs, self.actions, self.means, self.old_log_std
        )
        self.values.copy_(values)
        self.final_values.copy_(final_values)
        self.log_probs.copy_(log_probs)
        advantages, returns = compute_gae(self.rewards, self.values, self.dones, self.time_outs,
                                          self.final_values, last_values, gamma, gae_lambda)
        self.advantages.copy_(advantages)
        self.returns.copy_(returns)

    def minibatches(self, num_epochs: int, num_minibatches: int):
        """Yields num_epochs x num_minibatches dicts of equally sized, shuffled transitions
        (a remainder that does not fill a minibatch sits out that epoch)."""
        total = self.num_steps * self.num_envs
        size = total // num_minibatches
        flat = {k: getattr(self, k).flatten(0, 1) for k in ("obs", "critic_obs", "actions", "means", "log_probs",
                                                            "values", "advantages", "returns")}
        for _ in range(num_epochs):
            order = torch.randperm(total, device=self.obs.device)
            for i in range(num_minibatches):
                index = order[i * size:(i + 1) * size]
                batch = {k: v[index] for k, v in flat.items()}
                batch["old_log_std"] = self.old_log_std
                yield batch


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


# ----------------------------------------------------------------------------------------------
# The agent: networks, optimiser and the update functions
# ----------------------------------------------------------------------------------------------


class PPO(nn.Module):
    def __init__(self, args: Args, num_obs: int, num_critic_obs: int, num_actions: int, device):
        super().__init__()
        self.args = args
        self.device = torch.device(device)
        self.actor = Actor(num_obs, num_actions, args.actor_hidden_dims, args.activation, args.init_noise_std)
        self.critic = Critic(num_critic_obs, args.critic_hidden_dims, args.activation)
        self.obs_norm = RunningNorm(num_obs)
        self.critic_obs_norm = RunningNorm(num_critic_obs)
        self.to(device)
        on_cuda = self.device.type == "cuda"
        # lr as a device tensor: the adaptive rule changes it inside the (compiled) update, the
        # linear schedule between updates, neither with a host sync or a recompile; capturable
        # fused Adam keeps the step on the GPU (CUDA-graph safe).
        self.optimizer = torch.optim.Adam(
            self.parameters(), lr=torch.tensor(args.learning_rate, device=device), capturable=on_cuda, fused=on_cuda
        )
        self.autocast = dict(device_type=self.device.type, dtype=torch.bfloat16, enabled=False)

    @property
    def lr(self) -> torch.Tensor:
        return self.optimizer.param_groups[0]["lr"]

    def normalize(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.args.obs_normalization:
            return obs, critic_obs
        return self.obs_norm(obs), self.critic_obs_norm(critic_obs)

    @torch.no_grad()
    def update_normalizers(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> None:
        if self.args.obs_normalization:
            self.obs_norm.update(obs)
            self.critic_obs_norm.update(critic_obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action (the mean, clamped to the contract's [-1, 1]) for normalised obs."""
        with torch.autocast(**self.autocast):
            return self.actor(obs).float().clamp(-1.0, 1.0)

    @torch.no_grad()
    def explore(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples actions for raw obs; returns the unclamped sample (the env gets it clamped) and the mean."""
        obs = self.obs_norm(obs) if self.args.obs_normalization else obs
        with torch.autocast(**self.autocast):
            mean = self.actor(obs).float()
        return mean + torch.randn_like(mean) * self.actor.log_std.exp(), mean

    @torch.no_grad()
    def score_rollout(self, critic_obs, final_critic_obs, last_critic_obs, actions, means, old_log_std):
        """One batched pass over a rollout (raw observations): V of every step's critic obs, of the
        state each step reached (final_critic_obs), of the obs after the last step, and the log-probs
        of the sampled actions. The policy and the normaliser did not change during the rollout, so
        this equals computing them step by step, in 1 critic call instead of 2 per step."""
        steps, envs = critic_obs.shape[:2]
        inputs = torch.cat([critic_obs.flatten(0, 1), final_critic_obs.flatten(0, 1), last_critic_obs])
        inputs = self.critic_obs_norm(inputs) if self.args.obs_normalization else inputs
        with torch.autocast(**self.autocast):
            all_values = self.critic(inputs).float()
        values, final_values = all_values[: 2 * steps * envs].view(2, steps, envs).unbind(0)
        return values, final_values, all_values[2 * steps * envs:], gaussian_log_prob(actions, means, old_log_std)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step on a minibatch (normalised here with the rollout's statistics)."""
        args = self.args
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        with torch.autocast(**self.autocast):
            mean = self.actor(obs).float()
            values = self.critic(critic_obs).float()
        log_std = self.actor.log_std
        log_probs = gaussian_log_prob(batch["actions"], mean, log_std)
        entropy = (log_std + 0.5 + LOG_SQRT_2PI).sum()  # the same for every state
        advantages = batch["advantages"]
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        policy_loss, clip_fraction = clipped_surrogate_loss(log_probs, batch["log_probs"], advantages, args.clip_coef)
        value_loss = value_loss_fn(values, batch["values"], batch["returns"], args.clip_coef, args.clip_value_loss)
        loss = policy_loss + args.value_loss_coef * value_loss - args.ent_coef * entropy
        with torch.no_grad():
            kl = gaussian_kl(batch["means"], batch["old_log_std"], mean, log_std).mean()
            if args.schedule == "adaptive":  # before the step, as rsl_rl
                adapt_learning_rate(self.lr, kl, args.desired_kl, args.min_lr, args.max_lr)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = args.max_grad_norm if args.max_grad_norm > 0 else float("inf")
        grad_norm = nn.utils.clip_grad_norm_(self.parameters(), max_norm)
        self.optimizer.step()
        return {
            "policy_loss": policy_loss.detach(),
            "value_loss": value_loss.detach(),
            "entropy": entropy.detach(),
            "kl": kl,
            "clip_fraction": clip_fraction,
            "grad_norm": grad_norm.detach(),
        }

    @torch.no_grad()
    def set_learning_rate(self, progress: float) -> None:
        """The linear schedule: learning_rate at progress 0 down to 0 at progress 1."""
        self.lr.fill_(self.args.learning_rate * (1.0 - min(max(progress, 0.0), 1.0)))

    def full_state(self) -> dict:
        return {"modules": self.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["modules"])
        # capturable/fused are this run's device's (a checkpoint moved between CPU and GPU carries the
        # other's), and load_state_dict puts Adam's step counters where the loaded flags say
        own_flags = {key: self.optimizer.param_groups[0][key] for key in ("capturable", "fused")}
        saved = state["optimizer"]
        self.optimizer.load_state_dict({**saved, "param_groups": [{**group, **own_flags}
                                                                  for group in saved["param_groups"]]})
        # The saved lr (a tensor, loaded onto the CPU) becomes a device tensor again. Only the adaptive
        # schedule's is state to carry on, clamped into this run's bounds (--min-lr/--max-lr may change on
        # resume, and the rule keeps a rate outside them while the KL is on target); a fixed one is this
        # run's, so that --learning-rate given with --resume takes effect (the linear schedule sets it
        # every iteration).
        for group in self.optimizer.param_groups:
            lr = self.args.learning_rate
            if self.args.schedule == "adaptive":
                lr = min(max(float(group["lr"]), self.args.min_lr), self.args.max_lr)
            group["lr"] = torch.tensor(lr, device=self.device)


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


def save_checkpoint(path: Path, agent: PPO, args: Args, counters: dict) -> None:
    """Everything needed to resume (PPO keeps no data across iterations). Written to a temporary
    file, then renamed, so a crash mid-write never leaves a truncated checkpoint behind."""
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
def evaluate(agent: PPO, policy, eval_envs, record: bool,
             interrupt: list | None = None) -> tuple[float, float, list[np.ndarray]]:
    """Runs every eval env for one episode with the deterministic policy; returns the mean return,
    the mean length and (if ``record``) the frames of eval env 0. A non-empty ``interrupt``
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
        actions = policy(agent.normalize(obs, critic_obs)[0]).clone()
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

    agent = PPO(args, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    storage = RolloutStorage(args.num_steps_per_env, args.num_envs, envs.num_obs, envs.num_critic_obs,
                             envs.num_actions, device)
    counters = {"iteration": 0, "updates": 0, "wall_time_s": 0.0}
    if checkpoint is not None:
        try:  # shapes and contents only meet the agent here (load_checkpoint checked the layout)
            agent.load_full_state(checkpoint["agent"])
            restore_rng(checkpoint["rng"], device)
        except torch.OutOfMemoryError:  # a RuntimeError too, but not a checkpoint that does not fit
            raise
        except (KeyError, RuntimeError, TypeError, ValueError) as error:
            raise ConfigError(f"checkpoint {args.resume} does not load into {args.env}'s agent "
                              f"({' '.join(str(error).split())}); resume a checkpoint {SCRIPT} wrote for "
                              "this env, or start a new run") from None
        counters.update(checkpoint["counters"])
    steps_per_iteration = args.num_envs * args.num_steps_per_env
    total_iterations = max(1, args.total_steps // steps_per_iteration)

    # --- speed switches, applied once the functions exist ---
    use_amp = args.amp == "on" or (args.amp == "auto" and on_cuda)
    agent.autocast["enabled"] = use_amp
    update, explore, score_rollout, policy = agent.update, agent.explore, agent.score_rollout, agent.act
    use_compile = args.compile == "on" or (args.compile == "auto" and on_cuda)
    if use_compile:
        mode = args.compile_mode if on_cuda else None
        update = torch.compile(update, mode=mode)
        explore = torch.compile(explore, mode=mode)
        score_rollout = torch.compile(score_rollout, mode=mode)
        policy = torch.compile(policy, mode=mode)
    graphs = use_compile and on_cuda  # CUDA-graph outputs are overwritten by the next replay: copy them out first

    def step_begin() -> None:
        if graphs:
            torch.compiler.cudagraph_mark_step_begin()

    run_dir = Path(args.out) if args.out else (
        run_dir_of(args.resume) if args.resume
        else Path("runs") / f"{args.env}__{ALGORITHM}__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    )
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.yaml", "w") as f:
        yaml.safe_dump({k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(args).items()}, f)
    resume_env_steps = counters["iteration"] * steps_per_iteration if checkpoint is not None else None
    logger = MetricsLogger(run_dir, args, resume_env_steps)
    print(f"{ALGORITHM}: {args.env} on {device}, {args.num_envs} envs x {args.num_steps_per_env} steps, "
          f"{total_iterations} iterations -> {run_dir}")

    progress = tqdm(total=total_iterations * steps_per_iteration, initial=counters["iteration"] * steps_per_iteration,
                    unit="step", unit_scale=True, dynamic_ncols=True, mininterval=1.0)
    clock_start = time.perf_counter()
    obs, critic_obs = envs.reset()  # the first reset (and its compile) counts as training time
    counters["wall_time_s"] += time.perf_counter() - clock_start
    # Episode statistics accumulate on the device and are read only at logging time.
    episode_return_sum = torch.zeros((), device=device)
    episode_length_sum = torch.zeros((), device=device)
    episode_count = torch.zeros((), device=device)
    metric_sums: dict[str, torch.Tensor] = {}
    metric_count = 0
    row: dict[str, float] = {}
    last_eval = (float("nan"), float("nan"))
    shown_eval_return = float("nan")  # the progress bar keeps the newest evaluation until the next
    interval_start, interval_iterations = time.perf_counter(), 0
    updates_per_iteration = args.num_epochs * args.num_minibatches

    def checkpoint_now(name: str) -> None:
        save_checkpoint(run_dir / "checkpoints" / name, agent, args, dict(counters))

    def budget_spent(seconds: float) -> bool:
        return bool(args.max_wall_time_s) and seconds >= args.max_wall_time_s

    # SIGTERM (a cluster's preemption, `timeout`) or Ctrl-C ends the iteration in flight, then the
    # run writes a checkpoint to resume from and stops cleanly.
    with signals_caught(signal.SIGTERM, signal.SIGINT) as stop_signal:

        def evaluate_now(record: bool) -> tuple[float, float]:
            """Mean eval return and length (NaN when a stop signal cut the evaluation short: a partial
            evaluation is no evaluation), writing the episode's video when recorded."""
            eval_return, eval_length, frames = evaluate(agent, policy, eval_envs, record, stop_signal)
            if stop_signal:
                return float("nan"), float("nan")
            if frames:
                write_video(run_dir / f"eval_{counters['iteration'] * steps_per_iteration}.mp4", frames, fps=50)
            return eval_return, eval_length

        # The loop ends only where done_training is decided, so its last iteration evaluates.
        done_training = counters["iteration"] >= total_iterations or budget_spent(counters["wall_time_s"])
        # A stop signal during the final evaluation leaves a step_*.pt with the training done, so the
        # loop below never runs on resume: run (and log) that evaluation here, training no further.
        # final.pt's was logged already. Cut short again, it stays owed (the step_*.pt below).
        if done_training and checkpoint is not None and Path(args.resume).name != "final.pt":
            eval_return, eval_length = evaluate_now(bool(args.render_interval))
            if not stop_signal:
                row = {"env_steps": counters["iteration"] * steps_per_iteration, "iteration": counters["iteration"],
                       "wall_time_s": counters["wall_time_s"], "eval_return": eval_return, "eval_length": eval_length}
                logger.log(row)
        while not done_training and not stop_signal:
            iteration_start = time.perf_counter()
            eval_time = 0.0  # wall_time_s leaves evaluations out: their cost depends on eval_interval
            iteration = counters["iteration"]
            if args.schedule == "linear":
                agent.set_learning_rate(iteration / total_iterations)

            # --- rollout: the normaliser and the policy stay fixed until the update ---
            with torch.no_grad():
                storage.old_log_std.copy_(agent.actor.log_std)
                for t in range(args.num_steps_per_env):
                    step_begin()
                    actions, means = explore(obs)
                    storage.actions[t], storage.means[t] = actions, means  # copied out before the next replay
                    storage.obs[t], storage.critic_obs[t] = obs, critic_obs
                    obs, rewards, dones, infos = envs.step(storage.actions[t].clamp(-1.0, 1.0))
                    critic_obs = infos["critic_obs"]
                    storage.final_critic_obs[t] = infos["final_critic_obs"]
                    storage.rewards[t] = rewards * args.reward_scale
                    storage.dones[t], storage.time_outs[t] = dones, infos["time_outs"]
                    episode_return_sum += (infos["episode_return"] * dones).sum()
                    episode_length_sum += (infos["episode_length"] * dones).sum()
                    episode_count += dones.sum()
                storage.last_critic_obs.copy_(critic_obs)
                step_begin()
                storage.compute_returns(score_rollout, args.gamma, args.gae_lambda)

            # --- update ---
            for batch in storage.minibatches(args.num_epochs, args.num_minibatches):
                step_begin()
                for key, value in update(batch).items():
                    metric_sums[key] = metric_sums[key] + value if key in metric_sums else value.clone()
            metric_count += updates_per_iteration
            counters["updates"] += updates_per_iteration
            agent.update_normalizers(storage.obs.flatten(0, 1), storage.critic_obs.flatten(0, 1))

            counters["iteration"] = iteration = iteration + 1
            progress.update(steps_per_iteration)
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
                elapsed = time.perf_counter() - interval_start - eval_time
                count = episode_count.item()
                row = {
                    "env_steps": iteration * steps_per_iteration,
                    "iteration": iteration,
                    "wall_time_s": counters["wall_time_s"] + time.perf_counter() - iteration_start - eval_time,
                    "env_steps_per_s": interval_iterations * steps_per_iteration / max(elapsed, 1e-9),
                    "iteration_s": elapsed / max(interval_iterations, 1),
                    "train_return": episode_return_sum.item() / count if count else float("nan"),
                    "train_length": episode_length_sum.item() / count if count else float("nan"),
                    "eval_return": last_eval[0],
                    "eval_length": last_eval[1],
                    **{k: v.item() / max(metric_count, 1) for k, v in metric_sums.items()},
                    "learning_rate": agent.lr.item(),
                    "action_std": agent.actor.log_std.exp().mean().item(),
                    **{f"env/{k}": v.float().mean().item() for k, v in infos["log"].items()},
                }
                logger.log(row)
                progress.set_postfix(ret=f"{row['train_return']:.3g}", eval=f"{shown_eval_return:.3g}")
                last_eval = (float("nan"), float("nan"))
                episode_return_sum.zero_(), episode_length_sum.zero_(), episode_count.zero_()
                metric_sums, metric_count = {}, 0
                interval_start, interval_iterations = time.perf_counter(), 0
            counters["wall_time_s"] += time.perf_counter() - iteration_start - eval_time
            # a stop signal's own checkpoint (below) is this one: written once
            if args.save_interval and iteration % args.save_interval == 0 and not (done_training or stop_signal):
                save_start = time.perf_counter()
                checkpoint_now(f"step_{iteration * steps_per_iteration}.pt")
                # env_steps_per_s leaves the write out, as wall_time_s does
                interval_start += time.perf_counter() - save_start
        if stop_signal:
            name = f"step_{counters['iteration'] * steps_per_iteration}.pt"
            checkpoint_now(name)
            # (tqdm.write: on a line of its own, not after the progress bar)
            tqdm.write(f"stopped by {signal.Signals(stop_signal[0]).name}; continue with --resume "
                       f"{run_dir / 'checkpoints' / name}")
        else:
            checkpoint_now("final.pt")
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
        sys.exit(f"{SCRIPT}: error: {error}")
    except KeyboardInterrupt:  # Ctrl-C outside the training loop, which catches it itself (env start-up, compiles)
        print("\nppo_baseline.py: interrupted outside the training loop; checkpoints written so far are kept",
              file=sys.stderr)
        sys.exit(128 + signal.SIGINT)


if __name__ == "__main__":
    main()
