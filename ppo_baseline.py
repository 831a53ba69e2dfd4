"""PPO tuned for thousands of parallel envs: the on-policy baseline of the FastTD3 report.

Differences from CleanRL's ppo_continuous_action.py (the "37 details" recipe for a few CPU envs), in the manner
of rsl_rl and Brax PPO:
- Thousands of envs step in lock-step on the training device. An *iteration* is a short rollout of
  ``num_steps_per_env`` steps of every env (20-24, not 2048), then ``num_epochs`` passes of ``num_minibatches``
  minibatches over it; the rollout never leaves the device.
- Asymmetric actor-critic: the critic sees the env's ``critic_obs`` (privileged state), the actor ``obs``.
- Truncation is bootstrapped: where an episode hit its time limit the reward gets ``+ gamma * V(final_critic_obs)``
  (rsl_rl uses V of the state before the step); terminations never, and GAE never crosses an episode end.
- The critic scores the whole rollout in one batched pass afterwards (the policy and the normaliser do not change
  during a rollout); the observation statistics are updated after each update, so that the rollout and the update
  see the same inputs (the first ratio of every iteration is exactly 1).
- The learning rate adapts to the KL between the rollout policy and the current one (``schedule: adaptive``: /1.5
  above 2 x desired_kl, x1.5 below desired_kl / 2, within [min_lr, max_lr], on the device); ``fixed`` (Brax,
  Playground) and ``linear`` (CleanRL) are the alternatives. Value clipping (rsl_rl), advantages normalised per
  minibatch, ``reward_scale`` (Brax) and no reward normalisation.
- One learnable, state-independent log-std; actions are sampled unbounded and the env gets clamp(a, -1, 1).
  Evaluation acts with the mean.
- Speed: bf16 autocast (hidden layers only: values and means come from fp32 output layers) and torch.compile
  (CUDA graphs with mode reduce-overhead); only metrics rows, evaluations and checkpoints wait for the device.

Run ``python ppo_baseline.py --env T1JoystickFlatTerrain`` (defaults: hparams.yaml, section ``ppo``; ``--help``).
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
import re
import signal
import sys
import time
import types
import typing
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import tyro
import yaml
from tqdm import tqdm

from envs import EnvError, EnvWorkerDied, auto_num_workers, check_env_options, make_env, resolve_env, user_cache_dir
from envs.options import EnvOptions, env_options_of

ALGORITHM = "ppo"  # its section in hparams.yaml


@dataclasses.dataclass(kw_only=True)
class Args(EnvOptions):  # the env options (--episode-length, ..., --num-workers) are EnvOptions'
    gamma: float  # discount factor
    gae_lambda: float  # lambda of generalised advantage estimation
    num_steps_per_env: int  # rollout length: steps of every env per iteration (Brax: unroll_length)
    num_epochs: int  # passes over each rollout (Brax: num_updates_per_batch)
    num_minibatches: int  # minibatches per epoch, of num_envs x num_steps_per_env / num_minibatches transitions
    learning_rate: float  # Adam learning rate (the start of adaptive and linear; an adaptive resume keeps its own)
    schedule: Literal["adaptive", "fixed", "linear"]  # adaptive: from the KL (rsl_rl); linear: down to 0 at the end
    desired_kl: float  # KL target of the adaptive schedule
    min_lr: float  # lower bound of the adaptive learning rate
    max_lr: float  # upper bound of the adaptive learning rate
    clip_coef: float  # the ratio is clipped to [1 - clip_coef, 1 + clip_coef] (the value too, with clip_value_loss)
    clip_value_loss: bool  # clip the value to within clip_coef of the rollout's (the pessimistic, larger loss)
    value_loss_coef: float  # weight of the value loss mean((V - return)^2) (Brax's 0.5 x vf_loss_coefficient)
    ent_coef: float  # weight of the entropy bonus
    max_grad_norm: float  # clip the global gradient norm to this (0: no clipping)
    actor_hidden_dims: tuple[int, ...]  # actor MLP widths
    critic_hidden_dims: tuple[int, ...]  # critic MLP widths
    activation: Literal["elu", "relu", "tanh", "silu"]  # hidden activation of both MLPs (rsl_rl: elu; Brax: silu)
    init_noise_std: float  # initial action std of the Gaussian policy (its log is learned, one per action)
    obs_normalization: bool  # normalise observations by running mean and variance
    reward_scale: float  # rewards are multiplied by this before learning (logged returns are unscaled)
    env: str  # task: a Playground name (aliases like T1JoystickRough work), HBLike-*, HumanoidBench or gymnasium id
    seed: int  # seed of torch, numpy, python and the envs
    num_envs: int  # parallel training envs
    num_eval_envs: int  # parallel evaluation envs, one episode each per evaluation
    total_steps: int  # env steps to train for, in whole iterations of num_envs x num_steps_per_env (rounded down)
    max_wall_time_s: float  # also stop after this many seconds of training, summed over resumes (0: no limit)
    device: Literal["auto", "cpu", "cuda"]  # training device; auto: cuda when available
    out: str | None = None  # run directory (default runs/<env>__ppo__<seed>__<time>, or the resumed run's)
    resume: str | None = None  # checkpoint to continue from: its config is the base, flags given here override it
    log_interval: int  # iterations (rollout + update) between metrics rows
    eval_interval: int  # iterations between evaluations of the deterministic policy (0: only at the end)
    save_interval: int  # iterations between checkpoints (one is always written at the end)
    render_interval: int  # iterations between MP4 videos of an evaluation (0: none; a multiple of eval_interval)
    compile: Literal["auto", "on", "off"]  # torch.compile the update and policy functions; auto: on for CUDA
    amp: Literal["auto", "on", "off"]  # bf16 autocast; auto: on for CUDA
    # torch.compile's mode on CUDA ("reduce-overhead" captures CUDA graphs)
    compile_mode: Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"]
    wandb_project: str | None  # also log to this Weights & Biases project


# ===== Networks =====

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def mlp(num_in: int, hidden_dims: tuple[int, ...], num_out: int, activation: str, out_gain: float) -> nn.Sequential:
    widths = (num_in, *hidden_dims)
    layers = [layer for a, b in zip(widths, widths[1:]) for layer in (nn.Linear(a, b), ACTIVATIONS[activation]())]
    net = nn.Sequential(*layers, nn.Linear(widths[-1], num_out))
    nn.init.orthogonal_(net[-1].weight, out_gain)
    nn.init.zeros_(net[-1].bias)
    return net


def fp32_head(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """The MLP with its last layer in fp32 under bf16 autocast (--amp): PPO reads values and means directly, and
    bf16's steps (2**-7 near 1.5) would be noise of the size of the TD residuals, the clip range and desired_kl.
    The hidden layers, nearly all the FLOPs, stay in bf16."""
    hidden = net[:-1](x)
    with torch.autocast(device_type=x.device.type, enabled=False):
        return net[-1](hidden.float())


class Actor(nn.Module):
    """Gaussian policy: an MLP for the mean, one learnable log-std per action (state-independent)."""

    def __init__(self, num_obs, num_actions, hidden_dims, activation: str, init_noise_std: float):
        super().__init__()
        # last layer at gain 0.01 (CleanRL): the first means are near zero, exploration comes from the std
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
    var_ratio, mean_term = torch.exp(2.0 * (old_log_std - log_std)), (old_mean - mean) ** 2 * torch.exp(-2.0 * log_std)
    return (log_std - old_log_std + 0.5 * (var_ratio + mean_term) - 0.5).sum(-1)


# ===== GAE, the clipped losses and the adaptive learning rate =====

def compute_gae(rewards, values, dones, time_outs, final_values, last_values, gamma: float, gae_lambda: float):
    """Generalised advantage estimates and returns (advantage + value) of a rollout, all [T, N] but
    ``last_values`` [N], V after the rollout's last step. A truncated step (``time_outs``) gets
    ``+ gamma * final_values`` (V of the state it reached), a terminated one nothing; neither looks past its
    episode's end, since the next step belongs to a new episode."""
    rewards, not_done = rewards + gamma * final_values * time_outs, (~dones).float()
    advantages, advantage, next_values = torch.zeros_like(values), torch.zeros_like(last_values), last_values
    for t in reversed(range(values.shape[0])):
        delta = rewards[t] + gamma * next_values * not_done[t] - values[t]
        advantages[t] = advantage = delta + gamma * gae_lambda * not_done[t] * advantage
        next_values = values[t]
    return advantages, advantages + values


def clipped_surrogate_loss(log_probs, old_log_probs, advantages, clip_coef: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped objective as a loss, mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))) with r the probability
    ratio (a sample already past the clip range in its advantage's direction gives no gradient), and the fraction
    of clipped samples."""
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    return torch.maximum(-advantages * ratio, clipped).mean(), ((ratio - 1.0).abs() > clip_coef).float().mean()


def value_loss_fn(values, old_values, returns, clip_coef: float, clip: bool) -> torch.Tensor:
    """mean((V - R)^2); clipped: the larger of that and the loss of V clipped to old V +- clip_coef."""
    loss = (values - returns) ** 2
    if clip:
        loss = torch.maximum(loss, (old_values + (values - old_values).clamp(-clip_coef, clip_coef) - returns) ** 2)
    return loss.mean()


def adapt_learning_rate(lr: torch.Tensor, kl: torch.Tensor, desired_kl: float, min_lr: float, max_lr: float) -> None:
    """rsl_rl's KL-adaptive rule, in place on the device (no host sync)."""
    lower, higher = torch.clamp(lr / 1.5, min=min_lr), torch.clamp(lr * 1.5, max=max_lr)
    lr.copy_(torch.where(kl > 2.0 * desired_kl, lower, torch.where((kl < 0.5 * desired_kl) & (kl > 0), higher, lr)))


# ===== Rollout storage and normaliser =====

class RolloutStorage:
    """One rollout, [num_steps, num_envs, ...], on the training device. The env loop writes what stepping gives;
    values and log-probs come afterwards from one batched pass over the whole rollout (PPO.score_rollout)."""

    def __init__(self, num_steps, num_envs, num_obs, num_critic_obs, num_actions, device):
        self.num_steps, self.num_envs = num_steps, num_envs
        zeros = lambda *shape, dtype=torch.float32: torch.zeros(num_steps, num_envs, *shape, dtype=dtype, device=device)
        self.obs, self.actions, self.means = zeros(num_obs), zeros(num_actions), zeros(num_actions)
        # each step's critic obs, the one it reached before any automatic reset, and the one after the last step
        self.critic_obs, self.final_critic_obs = zeros(num_critic_obs), zeros(num_critic_obs)
        self.last_critic_obs = torch.zeros(num_envs, num_critic_obs, device=device)
        self.log_probs, self.values, self.final_values, self.rewards, self.advantages, self.returns = (
            zeros() for _ in range(6))
        self.dones, self.time_outs = zeros(dtype=torch.bool), zeros(dtype=torch.bool)
        self.old_log_std = torch.zeros(num_actions, device=device)

    def compute_returns(self, score_rollout, gamma: float, gae_lambda: float) -> None:
        """Values, final values and log-probs from ``score_rollout``, then GAE."""
        values, final_values, last_values, log_probs = score_rollout(
            self.critic_obs, self.final_critic_obs, self.last_critic_obs, self.actions, self.means, self.old_log_std)
        advantages, returns = compute_gae(self.rewards, values, self.dones, self.time_outs, final_values, last_values,
                                          gamma, gae_lambda)
        for name, value in dict(values=values, final_values=final_values, log_probs=log_probs, advantages=advantages,
                                returns=returns).items():
            getattr(self, name).copy_(value)  # out of the graph before its next replay

    def minibatches(self, num_epochs: int, num_minibatches: int):
        """num_epochs x num_minibatches dicts of equally sized, shuffled transitions (a remainder that does not fill a
        minibatch sits out that epoch)."""
        total = self.num_steps * self.num_envs
        size = total // num_minibatches
        flat = {key: getattr(self, key).flatten(0, 1)
                for key in ("obs", "critic_obs", "actions", "means", "log_probs", "values", "advantages", "returns")}
        for _ in range(num_epochs):
            order = torch.randperm(total, device=self.obs.device)
            for i in range(num_minibatches):
                index = order[i * size:(i + 1) * size]
                yield {**{key: value[index] for key, value in flat.items()}, "old_log_std": self.old_log_std}


class RunningNorm(nn.Module):
    """Running mean and variance of everything seen (Chan et al.'s parallel update)."""

    def __init__(self, size: int, eps: float = 1e-2):
        super().__init__()
        self.eps = eps
        for name, value in (("mean", torch.zeros(size)), ("var", torch.ones(size)), ("count", torch.zeros(()))):
            self.register_buffer(name, value)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        total, delta = self.count + n, batch_mean - self.mean
        self.var.copy_((self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / (self.var.sqrt() + self.eps)


# ===== The agent's update =====

class PPO(nn.Module):
    def __init__(self, args: Args, num_obs: int, num_critic_obs: int, num_actions: int, device):
        super().__init__()
        self.args, self.device = args, torch.device(device)
        self.actor = Actor(num_obs, num_actions, args.actor_hidden_dims, args.activation, args.init_noise_std)
        self.critic = Critic(num_critic_obs, args.critic_hidden_dims, args.activation)
        self.obs_norm, self.critic_obs_norm = RunningNorm(num_obs), RunningNorm(num_critic_obs)
        self.to(device)
        # lr as a device tensor: the adaptive rule changes it inside the (compiled) update, the linear schedule
        # between updates, with no host sync or recompile; capturable fused Adam steps on the GPU
        on_cuda = self.device.type == "cuda"
        self.optimizer = torch.optim.Adam(self.parameters(), lr=torch.tensor(args.learning_rate, device=device),
                                          capturable=on_cuda, fused=on_cuda)
        self.autocast = dict(device_type=self.device.type, dtype=torch.bfloat16, enabled=False)

    @property
    def lr(self) -> torch.Tensor:
        return self.optimizer.param_groups[0]["lr"]

    def normalize(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        normalized = self.args.obs_normalization
        return (self.obs_norm(obs), self.critic_obs_norm(critic_obs)) if normalized else (obs, critic_obs)

    @torch.no_grad()
    def update_normalizers(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> None:
        if self.args.obs_normalization:
            self.obs_norm.update(obs)
            self.critic_obs_norm.update(critic_obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (the mean, clamped to [-1, 1]) for normalised observations."""
        with torch.autocast(**self.autocast):
            return self.actor(obs).float().clamp(-1.0, 1.0)

    @torch.no_grad()
    def explore(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions for raw observations: the unclamped sample (the env gets it clamped) and the mean."""
        with torch.autocast(**self.autocast):
            mean = self.actor(self.obs_norm(obs) if self.args.obs_normalization else obs).float()
        return mean + torch.randn_like(mean) * self.actor.log_std.exp(), mean

    @torch.no_grad()
    def score_rollout(self, critic_obs, final_critic_obs, last_critic_obs, actions, means, old_log_std):
        """One batched pass over a rollout (raw observations): V of every step's critic obs, of the state each step
        reached (final_critic_obs) and of the obs after the last step, and the sampled actions' log-probs; equal to
        scoring step by step, since the policy and the normaliser did not change during the rollout."""
        steps, envs = critic_obs.shape[:2]
        inputs = torch.cat([critic_obs.flatten(0, 1), final_critic_obs.flatten(0, 1), last_critic_obs])
        with torch.autocast(**self.autocast):
            values = self.critic(self.critic_obs_norm(inputs) if self.args.obs_normalization else inputs).float()
        step_values, final_values = values[: 2 * steps * envs].view(2, steps, envs).unbind(0)
        return step_values, final_values, values[2 * steps * envs:], gaussian_log_prob(actions, means, old_log_std)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient step on a minibatch (normalised here with the rollout's statistics)."""
        args = self.args
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        with torch.autocast(**self.autocast):
            mean, values = self.actor(obs).float(), self.critic(critic_obs).float()
        log_std = self.actor.log_std
        entropy = (log_std + 0.5 + LOG_SQRT_2PI).sum()  # the same for every state
        advantages = (batch["advantages"] - batch["advantages"].mean()) / (batch["advantages"].std() + 1e-8)
        policy_loss, clip_fraction = clipped_surrogate_loss(gaussian_log_prob(batch["actions"], mean, log_std),
                                                            batch["log_probs"], advantages, args.clip_coef)
        value_loss = value_loss_fn(values, batch["values"], batch["returns"], args.clip_coef, args.clip_value_loss)
        loss = policy_loss + args.value_loss_coef * value_loss - args.ent_coef * entropy
        with torch.no_grad():
            kl = gaussian_kl(batch["means"], batch["old_log_std"], mean, log_std).mean()
            if args.schedule == "adaptive":  # before the step, as rsl_rl
                adapt_learning_rate(self.lr, kl, args.desired_kl, args.min_lr, args.max_lr)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.parameters(), args.max_grad_norm if args.max_grad_norm > 0 else
                                             float("inf"))
        self.optimizer.step()
        return {"policy_loss": policy_loss.detach(), "value_loss": value_loss.detach(), "entropy": entropy.detach(),
                "kl": kl, "clip_fraction": clip_fraction, "grad_norm": grad_norm.detach()}

    @torch.no_grad()
    def set_learning_rate(self, progress: float) -> None:
        """The linear schedule: learning_rate at progress 0 down to 0 at progress 1."""
        self.lr.fill_(self.args.learning_rate * (1.0 - min(max(progress, 0.0), 1.0)))

    def full_state(self) -> dict:
        return {"modules": self.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["modules"])
        # An adaptive rate is state to carry on, moved into this run's bounds (--min-lr and --max-lr may change on
        # resume); a fixed one is this run's --learning-rate (the linear schedule sets it every iteration).
        lr = self.args.learning_rate
        if self.args.schedule == "adaptive":
            lr = min(max(float(state["optimizer"]["param_groups"][0]["lr"]), self.args.min_lr), self.args.max_lr)
        load_optimizer(self.optimizer, state["optimizer"], lr=lr)


# ===== Training =====

def train(args: Args, checkpoint: dict | None = None) -> dict:
    """Trains (from ``checkpoint`` where given) and returns the last metrics row."""
    device, envs, eval_envs = setup(args)
    agent = PPO(args, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    storage = RolloutStorage(args.num_steps_per_env, args.num_envs, envs.num_obs, envs.num_critic_obs,
                             envs.num_actions, device)
    update, explore, score_rollout = speed_switches(args, device, agent, agent.update, agent.explore,
                                                    agent.score_rollout)
    mark_step = torch.compiler.cudagraph_mark_step_begin if device.type == "cuda" else lambda: None
    run = Run(args, checkpoint, agent, envs, eval_envs)
    sums: dict[str, torch.Tensor] = {}  # of the update metrics since the last row

    def averages() -> dict:
        updates = run.interval_iterations * args.num_epochs * args.num_minibatches
        row = {key: value.item() / updates for key, value in sums.items()}
        sums.clear()
        return {**row, "learning_rate": agent.lr.item(), "action_std": agent.actor.log_std.exp().mean().item()}

    obs, critic_obs = envs.reset()  # before the stop signals are caught: Ctrl-C in a first compile stops at once
    with run:
        while run.going():
            if args.schedule == "linear":
                agent.set_learning_rate(run.progress)
            with torch.no_grad():  # the rollout: the normaliser and the policy stay fixed until the update
                storage.old_log_std.copy_(agent.actor.log_std)
                for t in range(args.num_steps_per_env):
                    mark_step()
                    actions, means = explore(obs)
                    storage.actions[t], storage.means[t] = actions, means  # out of the graph before its next replay
                    storage.obs[t], storage.critic_obs[t] = obs, critic_obs
                    obs, rewards, dones, infos = envs.step(storage.actions[t].clamp(-1.0, 1.0))
                    critic_obs, storage.final_critic_obs[t] = infos["critic_obs"], infos["final_critic_obs"]
                    storage.rewards[t] = rewards * args.reward_scale
                    storage.dones[t], storage.time_outs[t] = dones, infos["time_outs"]
                    run.track(dones, infos)
                storage.last_critic_obs.copy_(critic_obs)
                mark_step()
                storage.compute_returns(score_rollout, args.gamma, args.gae_lambda)
            for batch in storage.minibatches(args.num_epochs, args.num_minibatches):
                mark_step()
                for key, value in update(batch).items():  # summed out of the graph before its next replay
                    sums[key] = sums[key] + value if key in sums else value.clone()
            run.counters["updates"] += args.num_epochs * args.num_minibatches
            agent.update_normalizers(storage.obs.flatten(0, 1), storage.critic_obs.flatten(0, 1))
            run.iteration_done(averages)
    return run.row


# ===== What the appendix reads from this script =====

OTHER_SCRIPTS_PLAIN_KEYS = {"save_buffer"}  # the plain keys of hparams.yaml that only other scripts read
# What shapes the networks or the meaning of a checkpoint (num_envs x num_steps_per_env turns the iteration counter
# into env steps), and init_noise_std, which only a new run's policy starts from.
FIXED_ON_RESUME = ("env", "num_envs", "num_steps_per_env", "actor_hidden_dims", "critic_hidden_dims", "activation",
                   "obs_normalization", "init_noise_std")


steps_per_iteration = lambda args: args.num_envs * args.num_steps_per_env  # env steps per iteration (a rollout)


def checks(args: Args, saved: dict | None) -> list[tuple[bool, str]]:
    """This script's impossible values, each with its fix (``saved``: a resumed run's config)."""
    rollout, adaptive = args.num_envs * args.num_steps_per_env, args.schedule == "adaptive"
    return [
        (args.num_steps_per_env >= 1, f"--num-steps-per-env must be at least 1, got {args.num_steps_per_env}"),
        (args.total_steps >= rollout, f"--total-steps {args.total_steps} must cover at least one rollout "
                                      f"(num_envs x num_steps_per_env = {rollout})"),
        (args.num_epochs >= 1, f"--num-epochs must be at least 1, got {args.num_epochs}"),
        (rollout >= 2, f"a rollout needs at least 2 transitions (num_envs x num_steps_per_env = {rollout})"),
        (1 <= args.num_minibatches <= rollout // 2,
         f"--num-minibatches must be between 1 and {rollout // 2}: each minibatch needs at least 2 of the rollout's "
         f"{rollout} transitions (num_envs x num_steps_per_env) to normalise its advantages, got "
         f"{args.num_minibatches}"),
        (0.0 < args.gamma <= 1.0, f"--gamma must be in (0, 1], got {args.gamma}"),
        (0.0 <= args.gae_lambda <= 1.0, f"--gae-lambda must be in [0, 1], got {args.gae_lambda}"),
        (args.learning_rate > 0, f"--learning-rate must be positive, got {args.learning_rate}"),
        # only the adaptive schedule reads the bounds; a resumed run carries its checkpoint's rate into them
        (not adaptive or 0.0 < args.min_lr <= args.max_lr,
         f"need 0 < --min-lr ({args.min_lr}) <= --max-lr ({args.max_lr}) for the adaptive schedule"),
        (not adaptive or saved is not None or args.min_lr <= args.learning_rate <= args.max_lr,
         f"--learning-rate {args.learning_rate} must lie in [--min-lr, --max-lr] = [{args.min_lr}, {args.max_lr}] "
         "for the adaptive schedule"),
        (not adaptive or args.desired_kl > 0, f"--desired-kl must be positive, got {args.desired_kl}"),
        (args.clip_coef > 0, f"--clip-coef must be positive, got {args.clip_coef}"),
        (args.value_loss_coef >= 0, f"--value-loss-coef must be >= 0, got {args.value_loss_coef}"),
        (args.max_grad_norm >= 0, f"--max-grad-norm must be >= 0 (0: no clipping), got {args.max_grad_norm}"),
        (args.init_noise_std > 0, f"--init-noise-std must be positive, got {args.init_noise_std}"),
        (args.reward_scale > 0, f"--reward-scale must be positive, got {args.reward_scale}"),
        (len(args.actor_hidden_dims) > 0 and len(args.critic_hidden_dims) > 0, "hidden dims must not be empty"),
        (min(args.actor_hidden_dims + args.critic_hidden_dims, default=1) > 0, "hidden dims must be positive"),
    ]


# ===== Appendix: run plumbing, the same text in every algorithm script (tests/test_appendix.py) =====
# Config layers, checks, checkpoints, metrics, stop signals, evaluation and main(). It reads from the script above:
# ALGORITHM, Args, OTHER_SCRIPTS_PLAIN_KEYS, FIXED_ON_RESUME, steps_per_iteration() and checks().

SCRIPT = os.path.basename(__file__)
TAG = SCRIPT.removesuffix(".py")  # the "algorithm" tag of this script's checkpoints names the script
HPARAMS_PATH = Path(__file__).resolve().parent / "hparams.yaml"
# a script that keeps --num-envs on resume counts its progress in iterations, one that may change it in env steps
PROGRESS = "iteration" if "num_envs" in FIXED_ON_RESUME else "env_steps"
NAN = float("nan")


class ConfigError(ValueError):
    """Bad hyperparameters or checkpoint; the message names the problem and the fix."""


class RunStopped(RuntimeError):
    """The run cannot go on (its training diverged, or its last checkpoint cannot be written); the message says what
    happened and which checkpoint resumes it."""


class NothingToTrain(ConfigError):
    """A finished run resumed without more steps or time; ``flag`` is the one to raise (for scripts/reproduce.py)."""

    def __init__(self, message: str, flag: str):
        super().__init__(message)
        self.flag = flag


def load_layers(env_name: str, suite: str, path: Path | None = None) -> dict:
    """hparams.yaml's defaults -> suites.<suite> -> tasks.<env_name>; in each, the plain keys, then this script's."""
    path = path or HPARAMS_PATH
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path.name} is not valid YAML ({' '.join(str(error).split())}); fix it "
                          f"(`git diff {path.name}` shows what changed)") from None

    def mapping(value, where: str) -> dict:
        if value is not None and not isinstance(value, dict):
            raise ConfigError(f"{path.name}: {where} must map keys to values, not be a {type(value).__name__}; "
                              "check its indentation")
        return value or {}

    spec, fields, config = mapping(spec, "the file"), {field.name for field in dataclasses.fields(Args)}, {}
    suites, tasks = mapping(spec.get("suites"), "suites"), mapping(spec.get("tasks"), "tasks")
    for where, layer in [("defaults", spec.get("defaults")), (f"suites.{suite}", suites.get(suite)),
                         (f"tasks.{env_name}", tasks.get(env_name))]:
        layer = mapping(layer, where)
        # a key that names no script (sections:) is every script's: one this script does not read is a typo
        plain = {key: value for key, value in layer.items() if key not in {*spec.get("sections", ()), ALGORITHM}}
        if unknown := sorted(set(plain) - fields - OTHER_SCRIPTS_PLAIN_KEYS):
            raise ConfigError(f"{path.name}: {where} has keys {unknown} that {SCRIPT} does not read; fix their "
                              "spelling, or move a key of one script into that script's section")
        if unknown := sorted(set(section := mapping(layer.get(ALGORITHM), f"{where}.{ALGORITHM}")) - fields):
            raise ConfigError(f"{path.name}: {where}.{ALGORITHM} has unknown keys {unknown}; remove them")
        config.update({key: value for key, value in plain.items() if key in fields}, **section)
    return config


def check_types(config: dict, source: str) -> dict:
    """``config``, lists as tuples; ConfigError for a key unknown, missing or mistyped (tyro checks the CLI's)."""

    def fits(value, hint) -> bool:  # a list for a tuple; a bool only where a bool goes (isinstance takes it for an int)
        origin, params = typing.get_origin(hint), typing.get_args(hint)
        if origin is Literal or origin is types.UnionType:
            return value in params if origin is Literal else any(fits(value, param) for param in params)
        if origin is tuple:
            return isinstance(value, (list, tuple)) and all(fits(item, params[0]) for item in value)
        return isinstance(value, (int, float) if hint is float else hint) and (hint is bool) == isinstance(value, bool)

    hints = typing.get_type_hints(Args)
    for key, value in config.items():
        if key not in hints:
            raise ConfigError(f"{source}: unknown key {key!r}; remove it")
        if not fits(value, hints[key]):
            # PyYAML reads YAML 1.1, where a float with an exponent needs a dot and a signed exponent
            as_text = isinstance(value, str) and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+", value)
            fix = "; YAML reads 3e-4 or 1.0e3 as text: write 3.0e-4 or 1.0e+3" if as_text else ""
            raise ConfigError(f"{source}: {key} must be {hints[key]}, got {value!r}{fix}")
        config[key] = tuple(value) if isinstance(value, list) else value
    required = [field.name for field in dataclasses.fields(Args) if field.default is dataclasses.MISSING]
    if missing := [key for key in required if key not in config]:
        raise ConfigError(f"{source}: no value for {missing}; add them to hparams.yaml")
    return config


def validate(args: Args, saved: dict | None) -> None:
    """Stops an impossible value, with its fix, before anything is written (``saved``: a resumed run's config)."""
    for name, value in vars(args).items():  # NaN passes every comparison that it is not the first operand of
        if isinstance(value, float) and not math.isfinite(value) and not (
                value == math.inf and name in ("max_wall_time_s", "max_grad_norm")):  # inf: no limit
            raise ConfigError(f"--{name.replace('_', '-')} must be a finite number, got {value}")
    # A resume continues in its checkpoint's run: <run>/checkpoints/<file>.pt, as given (a linked checkpoints/ is the
    # linking run's), beside <run>/config.yaml (every run writes one as it starts); no run writes into another's.
    resumed = Path(os.path.abspath(args.resume or "."))
    in_checkpoints = bool(args.resume) and resumed.parent.name == "checkpoints"
    in_run_dir = in_checkpoints and (resumed.parent.parent / "config.yaml").is_file()
    out = Path(args.out or ".")
    nearest = next(path for path in (out.absolute(), *out.absolute().parents) if path.exists())
    own = bool(args.resume) and out.resolve() == resumed.parent.parent.resolve()
    holds_run = bool(args.out) and not (own and in_run_dir) and (
        (out / "metrics.csv").exists() or any((out / "checkpoints").glob("*.pt")))
    writer = TAG  # of the run there, from its checkpoints' tag
    for path in sorted((out / "checkpoints").glob("*.pt")) if holds_run else ():
        with contextlib.suppress(Exception):  # a checkpoint being written, or no checkpoint at all
            writer = torch.load(path, map_location="cpu", weights_only=False, mmap=True)["algorithm"]
            break
    where = ("is in a checkpoints/ folder without a config.yaml beside it (every run writes one as it starts)"
             if in_checkpoints else "is not in a run directory's checkpoints/ folder (beside its config.yaml)")
    for ok, message in [
        (0 <= args.seed < 2**32, f"--seed must be in [0, 2**32), got {args.seed}"),
        (args.num_envs > 0, f"--num-envs must be positive, got {args.num_envs}"),
        (args.num_eval_envs > 0, f"--num-eval-envs must be positive, got {args.num_eval_envs}"),
        (args.max_wall_time_s >= 0, f"--max-wall-time-s must be >= 0 (0: no limit), got {args.max_wall_time_s}"),
        *checks(args, saved),
        (min(args.log_interval, args.eval_interval, args.save_interval, args.render_interval) >= 0,
         "intervals must be >= 0"),
        (not (args.render_interval and args.eval_interval) or args.render_interval % args.eval_interval == 0,
         f"--render-interval {args.render_interval} must be a multiple of --eval-interval {args.eval_interval}: "
         "videos are recorded at evaluations"),
        (args.device != "cuda" or torch.cuda.is_available(),
         "--device cuda was asked for but torch sees no CUDA device; use --device cpu"),
        (not args.wandb_project or importlib.util.find_spec("wandb") is not None,
         "--wandb-project needs wandb, which is not installed: pip install -e '.[wandb]'"),
        (in_run_dir or args.out or not args.resume,
         f"{args.resume} {where}, so there is no run to continue; pass --out DIR for the resumed run"),
        (not args.out or nearest.is_dir() and os.access(nearest, os.W_OK | os.X_OK),
         f"--out {args.out} cannot be created: {nearest} is not a writable directory; pass another --out"),
        (not (holds_run and own and in_checkpoints),  # continuing it is what was asked
         f"--out {args.out} holds {args.resume}'s run but no config.yaml, so it cannot be told from another run's "
         f"folder; put back {out / 'config.yaml'} (the resumed run rewrites it) to continue there, or pass a new "
         "--out"),
        (not holds_run, f"--out {args.out} already holds a run; continue it with "
         f"{'' if writer == TAG else f'python {writer}.py '}--resume {out / 'checkpoints'}/<checkpoint>.pt, or pass a "
         "new --out"),
    ]:
        if not ok:
            raise ConfigError(message)
    check_env_options(args.env, num_envs=args.num_envs, **env_options_of(args))


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint, with its replay buffer (mapped, not read) under "replay_buffer" where one lies beside it."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # not a torch file, or one cut short: pickle's own words ("invalid load key") would puzzle
        missing = "" if os.path.isfile(path) else " (there is no such file)"
        raise ConfigError(f"{path} is not a readable {SCRIPT} checkpoint{missing}; pass a checkpoints/*.pt written by "
                          f"{SCRIPT}") from None
    tag = checkpoint.get("algorithm") if isinstance(checkpoint, dict) else None
    if tag != TAG:
        raise ConfigError(f"{path} was written by {tag}.py, not {SCRIPT}; resume it with python {tag}.py --resume "
                          f"{path}" if isinstance(tag, str) else
                          f"{path} is not a {SCRIPT} checkpoint; pass a file from <run>/checkpoints/")
    # a file with the tag but not this layout (made or edited by hand) would fail after the envs have started
    broken = [key for key in ("config", "agent", "counters", "rng") if not isinstance(checkpoint.get(key), dict)]
    if broken or not isinstance(checkpoint["counters"].get(PROGRESS), int):
        raise ConfigError(f"{path} is not a complete {SCRIPT} checkpoint (no "
                          f"{', '.join(broken) or f'counters.{PROGRESS}'}); pass a file from <run>/checkpoints/")
    if (buffer_path := Path(path).with_suffix(".buffer")).exists():
        with contextlib.suppress(Exception):  # cut short, it is no replay buffer either
            checkpoint["replay_buffer"] = torch.load(buffer_path, map_location="cpu", weights_only=True, mmap=True)
        if not (isinstance(replay := checkpoint.get("replay_buffer"), dict) and replay.get("algorithm") == TAG):
            raise ConfigError(f"{buffer_path} is not a {SCRIPT} replay buffer; delete it to resume with an empty "
                              "buffer")
    return checkpoint


def parse_args(argv: list[str] | None = None) -> tuple[Args, dict | None]:
    """hparams.yaml's layers for --env (or under a checkpoint's config), then the command line: (args, checkpoint)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    pre.add_argument("--resume")
    known, checkpoint = pre.parse_known_args(argv)[0], None
    if known.resume:
        checkpoint = load_checkpoint(known.resume)
        saved = checkpoint["config"]  # fields newer than the checkpoint take hparams.yaml's values for its env
        # the run continues beside its checkpoint, wherever the run directory was moved since it saved its --out
        base = check_types({**load_layers(*resolve_env(saved.get("env", ""))), **saved, "resume": known.resume,
                            "out": None}, f"checkpoint {known.resume}")
    elif known.env or "-h" in argv or "--help" in argv:
        env, suite = resolve_env(known.env) if known.env else ("<required>", "")
        base = check_types({**load_layers(env, suite), "env": env}, HPARAMS_PATH.name)
    else:
        raise ConfigError("pass --env NAME (for example --env T1JoystickRough) or --resume CHECKPOINT")
    args = tyro.cli(Args, args=argv, default=Args(**base), prog=SCRIPT, description=__doc__)
    args.env = resolve_env(args.env)[0] if known.env else args.env
    for key in FIXED_ON_RESUME if checkpoint is not None else ():
        if getattr(args, key) != (value := base[key]):
            flag = f"--{key.replace('_', '-')}"  # the checkpoint's value as it would be typed
            typed = f"{flag} {' '.join(map(str, value)) if isinstance(value, tuple) else value}"
            typed = (flag if value else f"--no-{flag[2:]}") if isinstance(value, bool) else typed
            raise ConfigError(f"{flag} cannot change on resume (the checkpoint has {typed}); start a new run instead")
    validate(args, base if checkpoint is not None else None)
    # final.pt's run is done and its final evaluation logged (a step_*.pt with the training done owes that evaluation)
    if checkpoint is not None and Path(args.resume).name == "final.pt":
        counters, per = checkpoint["counters"], steps_per_iteration(args)
        steps = counters["iteration"] * per if PROGRESS == "iteration" else counters["env_steps"]
        at = (f"{steps} env steps" if PROGRESS == "env_steps" else
              f"iteration {counters['iteration']} ({steps} env steps)")
        if args.total_steps - steps < per:
            raise NothingToTrain(f"nothing to train: {args.resume} is at {at} and --total-steps is {args.total_steps}; "
                                 f"pass a --total-steps of at least {steps + per} (one more iteration) to continue",
                                 "--total-steps")
        if 0 < args.max_wall_time_s <= counters.get("wall_time_s", 0.0):
            raise NothingToTrain(f"nothing to train: {args.resume} has trained for {counters['wall_time_s']:.4g} s and "
                                 f"--max-wall-time-s is {args.max_wall_time_s:g}; pass a larger --max-wall-time-s "
                                 "(or 0: no limit) to continue", "--max-wall-time-s")
    args.out = args.out or str(Path(os.path.abspath(args.resume)).parent.parent.resolve() if args.resume else
                               Path("runs") / f"{args.env}__{ALGORITHM}__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}")
    return args, checkpoint


def setup(args: Args) -> tuple:
    """Seeds the generators; (device, envs, eval_envs): evaluating on the training envs would cut their episodes."""
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    envs = make_env(args.env, args.num_envs, args.seed, device, **env_options_of(args))
    # --num-workers need not divide --num-eval-envs: the eval envs take the auto rule, capped by it
    workers = None if args.num_workers is None else auto_num_workers(args.num_eval_envs, args.num_workers)
    eval_envs = make_env(args.env, args.num_eval_envs, args.seed + 10_000, device, render=args.render_interval > 0,
                         **{**env_options_of(args), "num_workers": workers})
    return device, envs, eval_envs


def speed_switches(args: Args, device: torch.device, agent, *functions) -> tuple:
    """--amp's bf16 autocast (the agent's functions enter agent.autocast) and --compile's torch.compile of functions."""
    on_cuda = device.type == "cuda"
    agent.autocast["enabled"] = args.amp == "on" or (args.amp == "auto" and on_cuda)
    if not (args.compile == "on" or (args.compile == "auto" and on_cuda)):
        return functions
    # compiled graphs are kept beside JAX's for a machine's later runs (a TORCHINDUCTOR_CACHE_DIR set wins)
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", user_cache_dir("inductor"))
    return tuple(torch.compile(function, mode=args.compile_mode if on_cuda else None) for function in functions)


class Run:
    """train()'s plumbing: restores a checkpoint, then owns the run directory, clock, evaluations, metrics rows and
    checkpoints. Within ``with run:`` SIGTERM (preemption, `timeout`) and Ctrl-C end the iteration in flight."""

    def __init__(self, args: Args, checkpoint: dict | None, agent, envs, eval_envs, buffer=None, generators=None):
        self.args, self.agent, self.envs, self.eval_envs, self.buffer = args, agent, envs, eval_envs, buffer
        self.generators, self.per_iteration = generators or {}, steps_per_iteration(args)
        self.counters = {"iteration": 0, "env_steps": 0, "updates": 0, "wall_time_s": 0.0}
        if checkpoint is not None:
            try:  # shapes and contents meet the agent only here (load_checkpoint checked the layout)
                agent.load_full_state(checkpoint["agent"])
                restore_rng(checkpoint["rng"], envs.device, self.generators)
            except torch.OutOfMemoryError:  # a RuntimeError too, but not a checkpoint that does not fit
                raise
            except (KeyError, RuntimeError, TypeError, ValueError) as error:
                raise ConfigError(f"checkpoint {args.resume} does not load into {args.env}'s agent "
                                  f"({' '.join(str(error).split())}); resume a checkpoint {SCRIPT} wrote for "
                                  "this env, or start a new run") from None
            self.counters.update(checkpoint["counters"])
            if buffer is not None and "replay_buffer" not in checkpoint:
                print("no replay buffer beside the checkpoint: it refills from empty (see --save-buffer)")
            elif buffer is not None:
                try:
                    buffer.load_state_dict(checkpoint.pop("replay_buffer"))
                    print(f"replay buffer restored: {buffer.steps_written} steps of each of {args.num_envs} envs")
                except ValueError as error:
                    print(f"replay buffer not restored ({error}): it refills from empty")
        if PROGRESS == "iteration":
            self.counters["env_steps"] = self.counters["iteration"] * self.per_iteration
        start = self.counters["env_steps"]  # whole iterations from there, never past --total-steps
        self.total_steps = start + max(0, args.total_steps - start) // self.per_iteration * self.per_iteration
        self.dir, self.progress = Path(args.out), start / self.total_steps  # progress: the fraction of it done
        (self.dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        config = {key: list(v) if isinstance(v, tuple) else v for key, v in dataclasses.asdict(args).items()}
        (self.dir / "config.yaml").write_text(yaml.safe_dump(config))
        self.logger = MetricsLogger(self.dir, args, start if checkpoint is not None else None)
        print(f"{ALGORITHM}: {args.env} on {envs.device}, {args.num_envs} envs, {self.total_steps} env steps "
              f"-> {self.dir}")
        self.bar = tqdm(total=self.total_steps, initial=start, unit="step", unit_scale=True, dynamic_ncols=True,
                        mininterval=1.0)
        self.stop: list[int] = []  # the stop signals received
        self.done = start >= self.total_steps or 0 < args.max_wall_time_s <= self.counters["wall_time_s"]
        # a stop during the final evaluation left a step_*.pt with the training done, owing that evaluation
        self.owes_evaluation = self.done and checkpoint is not None and Path(args.resume).name != "final.pt"
        self.row, self.env_log, self.shown_eval, self.interval_s, self.interval_iterations = {}, {}, NAN, 0.0, 0
        self.episodes = torch.zeros(3, device=envs.device)  # return, length and count of the episodes since a row
        self.finite: set[str] = set()  # the losses finite in a row so far (NaN until their first update)
        self.mark = time.perf_counter()  # the clock runs from here: the first reset (and compile) is training time

    def going(self) -> bool:
        return not (self.done or self.stop)

    def tick(self) -> None:
        # evaluations and checkpoint writes move the mark past them: wall_time_s and env_steps_per_s leave them out
        now = time.perf_counter()
        self.counters["wall_time_s"] += now - self.mark
        self.interval_s += now - self.mark
        self.mark = now

    def track(self, dones: torch.Tensor, infos: dict) -> None:
        """Adds the episodes that ended at this env step to the next row's train_return and train_length."""
        self.episodes += torch.stack([(infos["episode_return"] * dones).sum(), (infos["episode_length"] * dones).sum(),
                                      dones.sum()])
        self.env_log = infos["log"]

    def iteration_done(self, metrics) -> None:
        """Counts an iteration, then at their intervals evaluates, logs a row (``metrics()`` adds the script's) and
        checkpoints; at --total-steps or --max-wall-time-s the run is done, with a last evaluation and row."""
        args, counters = self.args, self.counters
        counters["iteration"] += 1
        counters["env_steps"] += self.per_iteration
        self.bar.update(self.per_iteration)
        self.interval_iterations += 1
        self.tick()
        self.progress = counters["env_steps"] / self.total_steps
        self.done = counters["env_steps"] >= self.total_steps or 0 < args.max_wall_time_s <= counters["wall_time_s"]
        due = lambda interval: bool(interval) and counters["iteration"] % interval == 0
        if due(args.eval_interval) or due(args.log_interval) or self.done:
            returns, lengths, count = self.episodes.tolist()  # waits for the device: with evaluations, the only sync
            self.episodes.zero_()
            extra = {**metrics(), **{f"env/{key}": value.float().mean().item() for key, value in self.env_log.items()}}
            losses = {key: value for key, value in extra.items() if key.endswith("_loss")}
            if bad := [f"{key} {value}" for key, value in losses.items()
                       if key in self.finite and not math.isfinite(value)]:
                raise RunStopped(f"{', '.join(bad)} at env step {counters['env_steps']}: the training diverged; no "
                                 f"checkpoint is written (its state is corrupt); {self.newest()}")
            self.finite.update(key for key, value in losses.items() if math.isfinite(value))
            self.tick()
            self.log({"env_steps_per_s": self.interval_iterations * self.per_iteration / max(self.interval_s, 1e-9),
                      "iteration_s": self.interval_s / self.interval_iterations,
                      "train_return": returns / count if count else NAN,
                      "train_length": lengths / count if count else NAN,
                      **(self.evaluation(due(args.render_interval) or self.done) if due(args.eval_interval) or self.done
                         else {"eval_return": NAN, "eval_length": NAN}), **extra})
            self.interval_s, self.interval_iterations = 0.0, 0
        if due(args.save_interval) and not (self.done or self.stop):  # a stop's own checkpoint comes at the end
            self.checkpoint(f"step_{counters['env_steps']}.pt", periodic=True)

    def evaluation(self, record: bool) -> dict:
        """The mean eval return and length, NaN when a stop signal cut it short; a video where ``record``."""
        video = self.dir / f"eval_{self.counters['env_steps']}.mp4" if record and self.args.render_interval else None
        eval_return, eval_length, _ = evaluate(self.agent, self.eval_envs, video, self.stop)
        self.mark = time.perf_counter()
        if self.stop:  # a partial evaluation is none
            eval_return = eval_length = NAN
        self.shown_eval = eval_return  # the progress bar shows it until the next
        return {"eval_return": eval_return, "eval_length": eval_length}

    def log(self, row: dict) -> None:
        self.row = {**{key: self.counters[key] for key in ("env_steps", "iteration", "wall_time_s")}, **row}
        self.logger.log(self.row)
        self.bar.set_postfix(ret=f"{self.row.get('train_return', NAN):.3g}", eval=f"{self.shown_eval:.3g}")

    def newest(self, intact: bool = False) -> str:
        """The newest checkpoint on disk (a *.tmp is a write cut short), with the command that resumes it."""
        newest = max((self.dir / "checkpoints").glob("*.pt"), default=None, key=lambda path: (  # ties: by env step
            path.stat().st_mtime_ns, int(path.stem[5:]) if path.stem[5:].isdigit() else math.inf))
        if intact:
            return f"the newest checkpoint {newest} is intact" if newest else "there is no earlier checkpoint"
        return (f"the newest checkpoint is {newest}: continue with python {SCRIPT} --resume {newest}" if newest else
                "there is no checkpoint to resume: start a new run")

    def checkpoint(self, name: str, on_stop: bool = False, periodic: bool = False) -> None:
        """Writes checkpoints/``name`` (and its buffer): never of a non-finite agent; where the disk is full (or --out
        unwritable) a periodic one is skipped with a warning, the last one stops the run naming the one to resume."""
        path = target = self.dir / "checkpoints" / name
        if not torch.stack([param.isfinite().all() for param in self.agent.parameters()]).all():  # one sync
            raise RunStopped(f"the agent's parameters are non-finite at env step {self.counters['env_steps']}: the "
                             f"training diverged; {name} is not written; {self.newest()}")
        path.with_suffix(".buffer").unlink(missing_ok=True)  # one of an abandoned branch of the run must not pair
        try:
            save_checkpoint(path, self.agent, self.args, dict(self.counters), self.generators)
            target = path.with_suffix(".buffer")
            if self.buffer is not None and self.args.save_buffer in (("always", "on_stop") if on_stop else ("always",)):
                save_replay_buffer(path, self.buffer)
        except OSError as error:  # ENOSPC, EFBIG, EACCES: the file written aside is gone, the older ones are intact
            if not periodic:
                raise RunStopped(f"cannot write {target} ({error}); {self.newest()} once {self.dir} has room (free "
                                 "disk space) and is writable") from None
            tqdm.write(f"warning: cannot write {target} ({error}); training goes on and {self.newest(intact=True)}")
        self.mark = time.perf_counter()

    def __enter__(self) -> Run:
        self.previous = {sig: signal.signal(sig, lambda signum, frame: self.stop.append(signum))
                         for sig in (signal.SIGTERM, signal.SIGINT)}
        if self.owes_evaluation:  # logged here once, training no further (cut short again, it stays owed)
            row = self.evaluation(True)
            if not self.stop:
                self.log(row)
        return self

    def __exit__(self, error_type, error, _) -> None:
        try:  # a dead env worker stops the run as a stop signal does (the training state is intact)
            died = error_type is not None and issubclass(error_type, EnvWorkerDied)
            if error_type is None or died:
                name = f"step_{self.counters['env_steps']}.pt" if self.stop or died else "final.pt"
                # ended by --max-wall-time-s, a run is likely to go on under a larger budget: it keeps its buffer
                self.checkpoint(name, on_stop=bool(self.stop) or died or self.counters["env_steps"] < self.total_steps)
                if died:  # main() exits with its message, which ends with the command that goes on
                    error.args = (f"{error}; the run stopped with a checkpoint: continue with python {SCRIPT} "
                                  f"--resume {self.dir / 'checkpoints' / name}",)
                elif self.stop:  # (tqdm.write: on a line of its own, not after the progress bar)
                    tqdm.write(f"stopped by {signal.Signals(self.stop[0]).name}; continue with --resume "
                               f"{self.dir / 'checkpoints' / name}")
                for closable in (self.bar, self.logger, self.envs, self.eval_envs):
                    closable.close()
        finally:
            for sig, handler in self.previous.items():
                signal.signal(sig, handler)


class MetricsLogger:
    """Rows to metrics.csv (a column per key, in first-logged order), TensorBoard and wandb, opened at the first row (a
    run stopped as it starts leaves them be), which drops the rows past a resumed checkpoint (``resume_env_steps``)."""

    def __init__(self, run_dir: Path, args: Args, resume_env_steps: int | None = None):
        self.path, self.resume_env_steps = run_dir / "metrics.csv", resume_env_steps
        self.rows, self.columns, self.tensorboard, self.wandb = [], [], None, None
        if args.wandb_project:
            import wandb

            self.wandb = wandb.init(project=args.wandb_project, config=dataclasses.asdict(args), dir=str(run_dir))

    def log(self, row: dict) -> None:
        rewrite = self.tensorboard is None or any(key not in self.columns for key in row)
        if self.tensorboard is None:
            if self.resume_env_steps is not None and self.path.exists():
                text = self.path.read_text()  # a row cut short (a kill -9 as it was appended) has no line end
                reader = csv.DictReader(text[:text.rfind("\n") + 1].splitlines())
                old, self.columns = list(reader), list(reader.fieldnames or [])
                whole = [line for line in old if None not in line and None not in line.values()  # its every field
                         and re.fullmatch(r"\d+", line["env_steps"])]
                self.rows = [line for line in whole if int(line["env_steps"]) <= self.resume_env_steps]
                if torn := len(old) - len(whole) + (text[-1:] not in "\n"):  # not "" nor a line end
                    tqdm.write(f"metrics.csv: dropped {torn} rows cut short (a kill as they were written)")
                if len(self.rows) < len(whole):
                    tqdm.write(f"metrics.csv: dropped {len(whole) - len(self.rows)} rows logged after env step "
                               f"{self.resume_env_steps} (the checkpoint's); the resumed run logs them again")
            from torch.utils.tensorboard import SummaryWriter

            # purge_step hides the TensorBoard events past the checkpoint in the same way
            purge = None if self.resume_env_steps is None else self.resume_env_steps + 1
            self.tensorboard = SummaryWriter(str(self.path.parent), purge_step=purge)
        self.rows.append(row)
        self.columns += [key for key in row if key not in self.columns]
        # under a new header, all rows (earlier ones get blanks in a new column), written aside and renamed
        with open(self.path.with_suffix(".tmp") if rewrite else self.path, "w" if rewrite else "a", newline="") as f:
            writer = csv.DictWriter(f, self.columns, restval="")
            if rewrite:
                writer.writeheader()
            writer.writerows(self.rows if rewrite else [row])
        if rewrite:
            os.replace(self.path.with_suffix(".tmp"), self.path)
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


def save_checkpoint(path: Path, agent, args: Args, counters: dict, generators: dict | None = None) -> None:
    """All a resume needs but the replay buffer and per-env state, written aside and renamed (never half a file)."""
    state = {"algorithm": TAG, "config": dataclasses.asdict(args), "agent": agent.full_state(), "counters": counters,
             "rng": rng_state(next(agent.parameters()).device, generators)}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_aside(state, path, path.with_suffix(".tmp"))


def write_aside(state: dict, path: Path, tmp: Path) -> None:
    """torch.save to ``tmp``, then renamed to ``path``. A write that fails leaves no part of itself and raises its
    OSError (ENOSPC, EFBIG, EACCES), which torch's writer reports as a RuntimeError (its cause, from a Python file)."""
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
        os.replace(tmp, path)
    except RuntimeError as error:
        if isinstance(error.__context__, OSError):
            raise error.__context__ from None
        raise
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def save_replay_buffer(checkpoint_path: Path, buffer) -> None:
    """<checkpoint>.buffer, written aside and renamed; older buffers (GiBs each) and writes cut short go."""
    path = checkpoint_path.with_suffix(".buffer")
    write_aside({"algorithm": TAG, **buffer.state_dict()}, path, path.with_suffix(".buffer.tmp"))
    for older in {*path.parent.glob("*.buffer"), *path.parent.glob("*.buffer.tmp")} - {path}:
        older.unlink()


def load_optimizer(optimizer: torch.optim.Optimizer, state: dict, lr: float | None = None, **settings) -> None:
    """``state`` but this run's capturable/fused flags (they place Adam's step counters: a checkpoint may come from
    the other device) and ``settings`` (flags given with --resume); the lr (or ``lr``) as a tensor on this device."""
    first = optimizer.param_groups[0]
    own, device = {key: first[key] for key in ("capturable", "fused")}, first["lr"].device
    optimizer.load_state_dict({**state, "param_groups": [{**old, **own, **settings} for old in state["param_groups"]]})
    for group in optimizer.param_groups:
        group["lr"] = torch.tensor(float(group["lr"]) if lr is None else lr, device=device)


def rng_state(device: torch.device, generators: dict | None = None) -> dict:
    """The generators' states; of the GPUs', only the training device's (an 8-GPU node's run resumes on 1 GPU)."""
    return {"torch": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "numpy": np.random.get_state(), "python": random.getstate(),
            "generators": {name: generator.get_state() for name, generator in (generators or {}).items()}}


def restore_rng(rng: dict, device: torch.device, generators: dict | None = None) -> None:
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and device.type == "cuda":
        torch.cuda.set_rng_state(rng["cuda"], device)
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    for name, generator in (generators or {}).items():
        generator.set_state(rng["generators"][name])


MEMORY: dict = {}  # the replay buffer's size and the memory free before it, for a start that runs out of memory


def fit_memory(device: torch.device, per_step: int, num_envs: int, capacity: int) -> None:
    """Notes a replay buffer of ``num_envs`` x ``capacity`` steps of ``per_step`` bytes; ConfigError if too big."""
    MEMORY.update(device=device, per_step=per_step, num_envs=num_envs, capacity=capacity, free=free_memory(device))
    if MEMORY["free"] is not None and per_step * num_envs * capacity > MEMORY["free"]:
        raise ConfigError(memory_advice())


def memory_advice(share: float = 1.0) -> str:
    """What the replay buffer needs, and the largest --buffer-size or --num-envs that fits ``share`` of free memory."""
    if MEMORY.get("free") is None:
        return "use fewer --num-envs" + (" or a smaller --buffer-size" if MEMORY else "")
    num_envs, capacity, free = MEMORY["num_envs"], MEMORY["capacity"], MEMORY["free"]
    needed = MEMORY["per_step"] * num_envs * capacity
    buffer = f"the replay buffer ({num_envs} envs x {capacity} steps) needs {needed / 2**30:.1f} GiB"
    if needed <= share * free:  # not the buffer's doing
        return f"{buffer} of the {free / 2**30:.1f} GiB free on {MEMORY['device']}; use fewer --num-envs"
    return (f"{buffer} but {MEMORY['device']} has {free / 2**30:.1f} GiB free; lower --buffer-size to at most "
            f"{int(capacity * share * free / needed)} or --num-envs to at most {int(num_envs * share * free / needed)}"
            + " (half the free memory: the rest is for the networks and envs)" * (share < 1))


def free_memory(device: torch.device) -> int | None:
    """Bytes free on ``device``: CUDA's, or the host's MemAvailable (a container's own limit may be lower); None where
    unknown. On the CPU a larger allocation fails with a traceback, or overcommits and is killed later."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    with contextlib.suppress(OSError, ValueError, StopIteration), open("/proc/meminfo") as f:
        return 1024 * int(next(line for line in f if line.startswith("MemAvailable:")).split()[1])
    return None


@torch.no_grad()
def evaluate(agent, eval_envs, video: Path | None = None, interrupt: list | None = None) -> tuple[float, float, list]:
    """One episode of every eval env with the deterministic policy: the mean return and length, and eval env 0's
    frames (written to ``video``). A stop signal in ``interrupt`` ends it early, so that a preempted run checkpoints
    in its grace period; envs without a time limit stop at 1000 steps, counted with their return and length so far."""
    obs, critic_obs = eval_envs.reset()
    finished = torch.zeros(eval_envs.num_envs, dtype=torch.bool, device=obs.device)
    result, frames = torch.zeros(2, eval_envs.num_envs, device=obs.device), []  # returns and lengths
    for _ in range(eval_envs.max_episode_length or 1000):
        if video:
            try:
                frames.append(eval_envs.render())
            except NotImplementedError as reason:
                tqdm.write(f"video skipped: {reason}")
                video, frames = None, []
        obs, _, dones, infos = eval_envs.step(agent.act(agent.normalize(obs, critic_obs)[0]))
        critic_obs, now = infos["critic_obs"], torch.stack([infos["episode_return"], infos["episode_length"].float()])
        result, finished = torch.where(dones & ~finished, now, result), finished | dones
        if finished.all() or interrupt:
            break
    if frames and not interrupt:
        try:
            import imageio.v2 as imageio

            imageio.mimwrite(video, frames, fps=50, macro_block_size=1)
        except Exception as error:  # no imageio or ffmpeg: a notice, not a crash
            tqdm.write(f"video skipped: cannot write {video.name} ({error}); pip install 'imageio[ffmpeg]'")
    return *torch.where(finished, result, now).mean(1).tolist(), frames


def main(argv: list[str] | None = None) -> dict:
    """Trains as the command line says; returns the last metrics row."""
    MEMORY.clear()
    try:
        return train(*parse_args(argv))
    except (ConfigError, EnvError, RunStopped) as error:  # EnvError: building envs; EnvWorkerDied: a dead worker
        sys.exit(f"{SCRIPT}: error: {error}")
    except torch.OutOfMemoryError as error:  # past fit_memory(): the networks, envs, compiles or first updates
        sys.exit(f"{SCRIPT}: error: out of memory ({'. '.join(str(error).split('. ')[:2]).rstrip('.')}); "
                 f"{memory_advice(0.5)}")
    except KeyboardInterrupt:  # Ctrl-C outside the training loop (env start-up, compiles), which catches its own
        print(f"\n{SCRIPT}: interrupted outside the training loop; checkpoints written so far are kept",
              file=sys.stderr)
        sys.exit(128 + signal.SIGINT)


if __name__ == "__main__":
    main()
