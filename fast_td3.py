"""FastTD3: TD3 scaled up with massively parallel simulation, huge batches and a distributional critic.

Differences from plain TD3 (Fujimoto et al., 2018; CleanRL's td3_continuous_action.py):
- Thousands of envs step in parallel: an *iteration* is one step of every env, then ``num_updates`` updates on
  batches of 32,768; n-step returns from a per-env ring replay buffer on the training device.
- Distributional twin critics (C51) over ``num_atoms`` returns in [v_min, v_max], trained by cross-entropy to the
  projected n-step target; clipped double Q takes, per sample, the target critic of smaller mean.
- Exploration noise of a per-env scale ~ U[std_min, std_max], redrawn when that env resets; running observation
  normalisation; the critic sees privileged observations; no target actor by default.
- Speed: bf16 autocast, torch.compile with CUDA graphs, and (--overlap) the updates on a CUDA stream of their own
  while the envs step; only metrics rows, evaluations and checkpoints wait for the device.

Run ``python fast_td3.py --env T1JoystickRough`` (defaults: hparams.yaml; ``--help`` shows them for that env).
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

ALGORITHM = "fast_td3"  # its section in hparams.yaml


@dataclasses.dataclass(kw_only=True)
class Args(EnvOptions):  # the env options (--episode-length, ..., --num-workers) are EnvOptions'
    gamma: float  # discount factor
    batch_size: int  # transitions per gradient update
    buffer_size: int  # replay capacity per env: the buffer holds buffer_size x num_envs transitions on the device
    learning_starts: int  # iterations of data collection before the first update (at least num_steps)
    num_updates: int  # critic updates per iteration
    num_steps: int  # n of the n-step return (it stops at episode ends)
    tau: float  # soft target update: target <- target + tau (online - target)
    critic_lr: float  # critic learning rate at the start of the cosine decay
    actor_lr: float  # actor learning rate at the start
    critic_lr_end: float  # critic learning rate at the end (equal to critic_lr: constant)
    actor_lr_end: float  # actor learning rate at the end
    weight_decay: float  # AdamW weight decay of both optimisers
    max_grad_norm: float  # clip gradient norms to this (0: no clipping)
    actor_hidden_dims: tuple[int, ...]  # actor MLP widths
    critic_hidden_dims: tuple[int, ...]  # MLP widths of each twin critic
    actor_init_scale: float  # std of the actor's last-layer weights: small, for near-zero first actions
    num_atoms: int  # atoms of the C51 support
    v_min: float  # lowest return on the support (targets below are clamped)
    v_max: float  # highest return on the support (targets above are clamped)
    use_cdq: bool  # clipped double Q (off: each critic learns its own target, the actor the mean of both)
    reward_normalization: bool  # scale rewards by the running std of the discounted return
    obs_normalization: bool  # normalise observations by running mean and variance
    policy_frequency: int  # one actor update every policy_frequency critic updates
    std_min: float  # lower end of the per-env exploration noise scale
    std_max: float  # upper end of the per-env exploration noise scale
    policy_noise: float  # std of the target policy smoothing noise (under bf16, below ~0.002 it mostly rounds away)
    noise_clip: float  # the smoothing noise is clipped to +-noise_clip
    use_target_actor: bool  # next actions from a soft-updated target actor (plain TD3), not the current actor
    overlap: bool  # run each iteration's updates while its env step runs: they see the buffer before that step
    env: str  # task: a Playground name (aliases like T1JoystickRough work), HBLike-*, HumanoidBench or gymnasium id
    seed: int  # seed of torch, numpy, python and the envs
    num_envs: int  # parallel training envs (may change on resume)
    num_eval_envs: int  # parallel evaluation envs, one episode each per evaluation
    total_steps: int  # env steps to train for, summed over all envs, in whole iterations (rounded down)
    max_wall_time_s: float  # also stop after this many seconds of training, summed over resumes (0: no limit)
    device: Literal["auto", "cpu", "cuda"]  # training device; auto: cuda when available
    out: str | None = None  # run directory (default runs/<env>__fast_td3__<seed>__<time>, or the resumed run's)
    resume: str | None = None  # checkpoint to continue from: its config is the base, flags given here override it
    log_interval: int  # iterations between metrics rows
    eval_interval: int  # iterations between evaluations of the deterministic policy (0: only at the end)
    save_interval: int  # iterations between checkpoints (one is always written at the end)
    # replay buffer files (GiBs; a resume without one collapses for a while) beside: runs stopped short, all, none
    save_buffer: Literal["on_stop", "always", "never"]
    render_interval: int  # iterations between MP4 videos of an evaluation (0: none; a multiple of eval_interval)
    compile: Literal["auto", "on", "off"]  # torch.compile the updates and the policy; auto: on for CUDA
    amp: Literal["auto", "on", "off"]  # bf16 autocast; auto: on for CUDA
    # torch.compile's mode on CUDA ("reduce-overhead" captures CUDA graphs)
    compile_mode: Literal["default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"]
    wandb_project: str | None  # also log to this Weights & Biases project


# ===== Networks and the C51 projection =====

class Actor(nn.Sequential):
    """Deterministic policy: an MLP with ReLU and a tanh output in [-1, 1]."""

    def __init__(self, num_obs: int, num_actions: int, hidden_dims: tuple[int, ...], init_scale: float):
        widths = (num_obs, *hidden_dims)
        layers = [layer for a, b in zip(widths, widths[1:]) for layer in (nn.Linear(a, b), nn.ReLU())]
        super().__init__(*layers, nn.Linear(widths[-1], num_actions), nn.Tanh())
        nn.init.normal_(self[-2].weight, 0.0, init_scale)  # near-zero first actions: a flailing humanoid falls
        nn.init.zeros_(self[-2].bias)


class EnsembleLinear(nn.Module):
    """``num_members`` independent linear layers in one bmm: [(members,) batch, in] -> [members, batch, out]."""

    def __init__(self, num_members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's initialisation, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Rows of an odd width (T1's critic input, 203) are unaligned in bf16 and cuBLAS picks a slow kernel: padding
        # adds exact zeros. Expanded, a shared input spares a copy; added after bmm, the bias fuses into the ReLU.
        weight, pad = self.weight, -self.weight.shape[1] % 8
        if pad:
            x, weight = nn.functional.pad(x, (0, pad)), nn.functional.pad(weight, (0, 0, 0, pad))
        return torch.bmm(x.expand(weight.shape[0], *x.shape) if x.dim() == 2 else x, weight) + self.bias


class DistributionalTwinCritic(nn.Module):
    """Twin C51 critics: logits [num_critics, batch, num_atoms] over a fixed support of returns."""

    def __init__(self, num_obs, num_actions, hidden_dims, num_atoms, v_min, v_max, num_critics=2):
        super().__init__()
        widths = (num_obs + num_actions, *hidden_dims)
        layers = [layer for a, b in zip(widths, widths[1:]) for layer in (EnsembleLinear(num_critics, a, b), nn.ReLU())]
        self.net = nn.Sequential(*layers, EnsembleLinear(num_critics, widths[-1], num_atoms))
        self.register_buffer("support", torch.linspace(v_min, v_max, num_atoms))

    def forward(self, critic_obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([critic_obs, actions], dim=-1))

    def expected_value(self, logits: torch.Tensor) -> torch.Tensor:
        return (torch.softmax(logits.float(), dim=-1) * self.support).sum(-1)


def project_distribution(next_probs, rewards, bootstrap, discount, support) -> torch.Tensor:
    """C51 projection of r + bootstrap * discount * z onto the evenly spaced support: each atom's mass (next_probs
    [batch, atoms], or [critics, batch, atoms]) is split between the two support points around its target by
    closeness; targets outside [v_min, v_max] land on the end points. The total mass is conserved exactly."""
    num_atoms, v_min, v_max = support.shape[0], support[0], support[-1]
    target_z = rewards.unsqueeze(-1) + (bootstrap * discount).unsqueeze(-1) * support
    position = ((target_z.clamp(v_min, v_max) - v_min) / ((v_max - v_min) / (num_atoms - 1))).clamp(0, num_atoms - 1)
    # lower <= num_atoms - 2, so that lower + 1 exists: a target on a support point gives it all its mass
    lower = position.floor().clamp(max=num_atoms - 2)
    upper_weight, lower_index = position - lower, lower.long().expand(next_probs.shape)  # the same for every critic
    projected = torch.zeros_like(next_probs)
    projected.scatter_add_(-1, lower_index, next_probs * (1.0 - upper_weight))
    return projected.scatter_add_(-1, lower_index + 1, next_probs * upper_weight)


# ===== Replay buffer, normalisers and exploration =====

class ReplayBuffer:
    """Per-env rings of ``capacity`` steps on the training device, all written once per iteration, sampled as
    n-step windows: discounted rewards up to the window's first episode end, then (unless that episode
    terminated) a bootstrap from the next observation stored there, a finished episode's final one."""

    FIELDS = ("obs", "critic_obs", "next_obs", "next_critic_obs", "actions", "rewards", "dones", "terminations")

    def __init__(self, num_envs, capacity, num_obs, num_critic_obs, num_actions, device):
        self.num_envs, self.capacity, self.device = num_envs, capacity, torch.device(device)
        self.steps_written = 0  # per env; a host counter: sampling needs no device sync
        widths = (num_obs, num_critic_obs, num_obs, num_critic_obs, num_actions)
        layout = {key: ((width,), torch.float32) for key, width in zip(self.FIELDS, widths)}
        layout.update(rewards=((), torch.float32), dones=((), torch.bool), terminations=((), torch.bool))
        fit_memory(self.device, sum(math.prod(shape) * dtype.itemsize for shape, dtype in layout.values()), num_envs,
                   capacity)
        for key, (shape, dtype) in layout.items():
            setattr(self, key, torch.zeros(num_envs, capacity, *shape, dtype=dtype, device=device))

    def extend(self, obs, critic_obs, actions, rewards, dones, time_outs, next_obs, next_critic_obs) -> None:
        step = dict(obs=obs, critic_obs=critic_obs, next_obs=next_obs, next_critic_obs=next_critic_obs,
                    actions=actions, rewards=rewards, dones=dones, terminations=dones & ~time_outs)
        for key, value in step.items():
            getattr(self, key)[:, self.steps_written % self.capacity] = value
        self.steps_written += 1

    def sample(self, batch_size: int, num_steps: int, gamma: float) -> dict[str, torch.Tensor]:
        oldest = max(0, self.steps_written - self.capacity)
        assert self.steps_written - oldest >= num_steps, "sample() before num_steps iterations were written"
        env = torch.randint(0, self.num_envs, (batch_size,), device=self.device)
        start = torch.randint(oldest, self.steps_written - num_steps + 1, (batch_size,), device=self.device)
        window = (start.unsqueeze(1) + torch.arange(num_steps, device=self.device)) % self.capacity  # [batch, n]
        dones = self.dones[env.unsqueeze(1), window]
        alive = (dones.cumsum(1) - dones.long()) == 0  # step k counts while no episode ended before it
        discounts = gamma ** torch.arange(num_steps, device=self.device, dtype=torch.float32)
        last = torch.where(dones.any(1), dones.long().argmax(1), num_steps - 1)  # the first episode end, else n - 1
        first, last_slot = window[:, 0], window.gather(1, last.unsqueeze(1)).squeeze(1)
        return {"obs": self.obs[env, first], "critic_obs": self.critic_obs[env, first],
                "actions": self.actions[env, first],
                "rewards": (self.rewards[env.unsqueeze(1), window] * alive * discounts).sum(1),
                "next_obs": self.next_obs[env, last_slot], "next_critic_obs": self.next_critic_obs[env, last_slot],
                "bootstrap": (~self.terminations[env, last_slot]).float(), "discount": gamma ** (last + 1).float()}

    def state_dict(self) -> dict:
        """The written slots, copied to the host one env at a time (all at once would need as large a device copy)."""
        filled, state = min(self.steps_written, self.capacity), {"steps_written": self.steps_written}
        for key in self.FIELDS:
            ring = getattr(self, key)
            state[key] = torch.empty((self.num_envs, filled, *ring.shape[2:]), dtype=ring.dtype)
            for env in range(self.num_envs):
                state[key][env].copy_(ring[env, :filled])
        return state

    def load_state_dict(self, state: dict) -> None:
        """Refills from state_dict(); ValueError when its shapes are not this buffer's."""
        filled = min(state["steps_written"], self.capacity)
        for key in self.FIELDS:
            if tuple(state[key].shape) != (expected := (self.num_envs, filled, *getattr(self, key).shape[2:])):
                raise ValueError(f"its {key} has shape {tuple(state[key].shape)}, this run's {expected}")
        for key in self.FIELDS:
            for env in range(self.num_envs):
                getattr(self, key)[env, :filled].copy_(state[key][env])
        self.steps_written = state["steps_written"]
        if filled:  # the envs restart: each env's last stored step ends its episode (a truncation: it bootstraps)
            self.dones[:, (self.steps_written - 1) % self.capacity] = True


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


class RewardScale(nn.Module):
    """--reward-normalization: rewards / std of the running discounted return (per env, restarted with the envs)."""

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8):
        super().__init__()
        self.gamma, self.eps, self.return_stats = gamma, eps, RunningNorm(1)
        self.register_buffer("discounted_return", torch.zeros(num_envs), persistent=False)

    @torch.no_grad()
    def update(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self.discounted_return.mul_(self.gamma).add_(rewards)
        self.return_stats.update(self.discounted_return.unsqueeze(1))
        self.discounted_return.masked_fill_(dones, 0.0)

    def forward(self, rewards: torch.Tensor) -> torch.Tensor:
        return rewards / (self.return_stats.var.sqrt() + self.eps)


class ExplorationNoise(nn.Module):
    """Gaussian action noise with a per-env scale ~ U[std_min, std_max], redrawn at that env's resets. Its own
    generator (checkpointed) keeps the actions independent of what the updates drew before them (--overlap)."""

    def __init__(self, num_envs: int, std_min: float, std_max: float, device, seed: int = 0):
        super().__init__()
        self.std_min, self.std_max = std_min, std_max
        self.generator = torch.Generator(device).manual_seed(seed)
        self.register_buffer("scales", self.draw(num_envs, device))

    def draw(self, count: int, device) -> torch.Tensor:
        return torch.empty(count, 1, device=device).uniform_(self.std_min, self.std_max, generator=self.generator)

    def redraw(self, dones: torch.Tensor) -> None:
        self.scales.copy_(torch.where(dones.unsqueeze(1), self.draw(len(self.scales), self.scales.device), self.scales))

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        draws = torch.randn(actions.shape, generator=self.generator, device=actions.device, dtype=actions.dtype)
        return (actions + draws * self.scales).clamp(-1.0, 1.0)


# ===== The agent's updates =====

class FastTD3(nn.Module):
    def __init__(self, args: Args, num_obs: int, num_critic_obs: int, num_actions: int, device):
        super().__init__()
        self.args, on_cuda = args, torch.device(device).type == "cuda"
        self.actor, self.target_actor = (Actor(num_obs, num_actions, args.actor_hidden_dims, args.actor_init_scale)
                                         for _ in range(2))
        critic = (num_critic_obs, num_actions, args.critic_hidden_dims, args.num_atoms, args.v_min, args.v_max)
        self.critic, self.target_critic = DistributionalTwinCritic(*critic), DistributionalTwinCritic(*critic)
        for target, online in ((self.target_actor, self.actor), (self.target_critic, self.critic)):
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)
        self.obs_norm, self.critic_obs_norm = RunningNorm(num_obs), RunningNorm(num_critic_obs)
        self.reward_scale = RewardScale(args.num_envs, args.gamma)
        self.to(device)
        # lr as a device tensor: the schedule changes it without recompiling; capturable fused AdamW steps on the GPU
        opt = lambda module, lr: torch.optim.AdamW(module.parameters(), lr=torch.tensor(lr, device=device),
                                                   weight_decay=args.weight_decay, capturable=on_cuda, fused=on_cuda)
        self.critic_optimizer, self.actor_optimizer = opt(self.critic, args.critic_lr), opt(self.actor, args.actor_lr)
        self.autocast = dict(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=False)

    def normalize(self, obs: torch.Tensor, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        normalized = self.args.obs_normalization
        return (self.obs_norm(obs), self.critic_obs_norm(critic_obs)) if normalized else (obs, critic_obs)

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action for normalised observations (exploration adds ExplorationNoise)."""
        with torch.autocast(**self.autocast):
            return self.actor(obs).float()

    def update_critic(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        args = self.args
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        next_obs, next_critic_obs = self.normalize(batch["next_obs"], batch["next_critic_obs"])
        rewards = self.reward_scale(batch["rewards"]) if args.reward_normalization else batch["rewards"]
        with torch.no_grad(), torch.autocast(**self.autocast):
            next_actions = (self.target_actor if args.use_target_actor else self.actor)(next_obs)
            smoothing = (torch.randn_like(next_actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = (next_actions + smoothing).clamp(-1.0, 1.0)
            next_probs = torch.softmax(self.target_critic(next_critic_obs, next_actions).float(), dim=-1)
            if args.use_cdq:  # per sample, the distribution of the target critic with the lowest mean
                lowest = (next_probs * self.target_critic.support).sum(-1).argmin(0)  # of all critics, [batch]
                next_probs = next_probs[lowest, torch.arange(lowest.shape[0], device=lowest.device)]
            # without CDQ each critic learns its own target critic's distribution, as in the report's code
            target = project_distribution(next_probs, rewards, batch["bootstrap"], batch["discount"],
                                          self.critic.support)
        with torch.autocast(**self.autocast):
            log_probs = torch.log_softmax(self.critic(critic_obs, batch["actions"]).float(), dim=-1)
        # cross-entropy to the projected target: the batch's mean, summed over the critics
        critic_loss = -(target * log_probs).sum(-1).mean(-1).sum()
        grad_norm = self.step(self.critic_optimizer, self.critic, critic_loss)
        q_values = (log_probs.detach().exp() * self.critic.support).sum(-1)
        return {"critic_loss": critic_loss.detach(), "q_mean": q_values.mean(), "critic_grad_norm": grad_norm}

    def update_actor(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs, critic_obs = self.normalize(batch["obs"], batch["critic_obs"])
        # the critic as a constant: its detached parameters spare computing (and discarding) their gradients
        frozen_critic = {name: p.detach() for name, p in self.critic.named_parameters()}
        with torch.autocast(**self.autocast):
            logits = torch.func.functional_call(self.critic, frozen_critic, (critic_obs, self.actor(obs)))
        values = self.critic.expected_value(logits)
        actor_loss = -(values.min(0).values if self.args.use_cdq else values.mean(0)).mean()
        grad_norm = self.step(self.actor_optimizer, self.actor, actor_loss)
        return {"actor_loss": actor_loss.detach(), "actor_grad_norm": grad_norm}

    def step(self, optimizer: torch.optim.Optimizer, module: nn.Module, loss: torch.Tensor) -> torch.Tensor:
        """One optimiser step on ``loss``; returns the gradient norm before clipping (--max-grad-norm)."""
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.args.max_grad_norm if self.args.max_grad_norm > 0 else float("inf")
        grad_norm = nn.utils.clip_grad_norm_(module.parameters(), max_norm).detach()
        optimizer.step()
        return grad_norm

    @torch.no_grad()
    def soft_update(self, actor_too: bool) -> None:
        """target <- target + tau (online - target), one fused kernel per parameter group."""
        pairs = [(self.target_critic, self.critic)] + ([(self.target_actor, self.actor)] if actor_too else [])
        for target, online in pairs:
            torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), self.args.tau)

    def set_learning_rates(self, progress: float) -> None:
        """Cosine decay from *_lr at progress 0 to *_lr_end at progress 1."""
        weight = 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
        for optimizer, start, end in ((self.critic_optimizer, self.args.critic_lr, self.args.critic_lr_end),
                                      (self.actor_optimizer, self.args.actor_lr, self.args.actor_lr_end)):
            optimizer.param_groups[0]["lr"].fill_(end + (start - end) * weight)

    def full_state(self) -> dict:
        return {"modules": self.state_dict(), "critic_optimizer": self.critic_optimizer.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict()}

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["modules"])
        for name in ("critic_optimizer", "actor_optimizer"):  # this run's --weight-decay; the lr is the schedule's
            load_optimizer(getattr(self, name), state[name], weight_decay=self.args.weight_decay)


# ===== Training =====

def train(args: Args, checkpoint: dict | None = None) -> dict:
    """Trains (from ``checkpoint`` where given) and returns the last metrics row."""
    device, envs, eval_envs = setup(args)
    agent = FastTD3(args, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    noise = ExplorationNoise(args.num_envs, args.std_min, args.std_max, device, seed=args.seed)
    buffer = ReplayBuffer(args.num_envs, args.buffer_size, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    update_critic, update_actor, policy = speed_switches(args, device, agent, agent.update_critic, agent.update_actor,
                                                         agent.act)
    run = Run(args, checkpoint, agent, envs, eval_envs, buffer, generators={"exploration": noise.generator})
    if checkpoint is not None and args.use_target_actor and not checkpoint["config"].get("use_target_actor"):
        agent.target_actor.load_state_dict(agent.actor.state_dict())  # unused so far, it never left the first weights
    # NaN until the first update, so that every metric has a column from the first row on
    metrics = dict.fromkeys(("critic_loss", "q_mean", "critic_grad_norm", "actor_loss", "actor_grad_norm"),
                            torch.full((), float("nan"), device=device))
    # --overlap: the card runs the updates while the simulator steps (JAX's kernels, or CPU workers), on a stream of
    # their own so that the env step, which waits for the default stream's actions, does not wait for them too.
    # Safe: that stream first waits for all the default one did (the last insert, this policy call), the env step
    # reads only the actions, and the default stream waits for the updates before the next insert.
    stream = torch.cuda.Stream(device) if args.overlap and device.type == "cuda" else None

    def run_updates() -> None:
        """num_updates critic updates, every policy_frequency-th with an actor update; none waits for the device."""
        if stream is not None:
            stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
            agent.set_learning_rates(run.progress)
            for _ in range(args.num_updates):
                batch = buffer.sample(args.batch_size, args.num_steps, args.gamma)
                if device.type == "cuda":
                    torch.compiler.cudagraph_mark_step_begin()
                metrics.update({k: v.clone() for k, v in update_critic(batch).items()})  # graph outputs get reused
                run.counters["updates"] += 1
                actor_step = run.counters["updates"] % args.policy_frequency == 0
                if actor_step:
                    metrics.update({k: v.clone() for k, v in update_actor(batch).items()})
                agent.soft_update(actor_too=actor_step and args.use_target_actor)

    # a restored replay buffer counts towards learning_starts
    first_update = run.counters["iteration"] + max(0, max(args.learning_starts, args.num_steps) - buffer.steps_written)
    obs, critic_obs = envs.reset()  # before the stop signals are caught: Ctrl-C in a first compile stops at once
    with run:
        while run.going():
            with torch.no_grad():
                if args.obs_normalization:
                    agent.obs_norm.update(obs)
                    agent.critic_obs_norm.update(critic_obs)
                actions = noise(policy(agent.normalize(obs, critic_obs)[0]))
            updating = run.counters["iteration"] >= first_update
            if updating and args.overlap:  # from the buffer as it was before this step
                run_updates()
            next_obs, rewards, dones, infos = envs.step(actions)
            if stream is not None:
                torch.cuda.current_stream(device).wait_stream(stream)
            buffer.extend(obs, critic_obs, actions, rewards, dones, infos["time_outs"], infos["final_obs"],
                          infos["final_critic_obs"])
            if args.reward_normalization:
                agent.reward_scale.update(rewards, dones)
            noise.redraw(dones)
            run.track(dones, infos)
            obs, critic_obs = next_obs, infos["critic_obs"]
            if updating and not args.overlap:  # from the buffer with this step in it
                run_updates()
            run.iteration_done(lambda: {**{k: v.item() for k, v in metrics.items()},
                                        "critic_lr": agent.critic_optimizer.param_groups[0]["lr"].item(),
                                        "actor_lr": agent.actor_optimizer.param_groups[0]["lr"].item()})
    return run.row


# ===== What the appendix reads from this script =====

OTHER_SCRIPTS_PLAIN_KEYS: set[str] = set()  # the plain keys of hparams.yaml that only other scripts read
# What the networks' shapes and inputs depend on (the critics learnt returns on the reward_normalization scale), and
# actor_init_scale, which only a new run's first weights use. (--num-envs may change: the run counts env steps.)
FIXED_ON_RESUME = ("env", "actor_hidden_dims", "critic_hidden_dims", "num_atoms", "v_min", "v_max",
                   "obs_normalization", "reward_normalization", "actor_init_scale")


steps_per_iteration = lambda args: args.num_envs  # env steps per iteration


def checks(args: Args, saved: dict | None) -> list[tuple[bool, str]]:
    """This script's impossible values, each with its fix (``saved``: a resumed run's config)."""
    return [
        (args.total_steps >= args.num_envs, "--total-steps must cover at least one iteration (>= num_envs)"),
        (args.buffer_size > 0, f"--buffer-size must be positive, got {args.buffer_size}"),
        (args.batch_size > 0, f"--batch-size must be positive, got {args.batch_size}"),
        (args.batch_size <= args.buffer_size * args.num_envs,
         f"--batch-size {args.batch_size} is larger than the replay buffer holds (buffer_size x num_envs = "
         f"{args.buffer_size * args.num_envs}); lower it or raise --buffer-size"),
        (args.v_min < args.v_max, f"--v-min ({args.v_min}) must be below --v-max ({args.v_max})"),
        (args.num_atoms >= 2, f"--num-atoms must be at least 2, got {args.num_atoms}"),
        (args.num_steps >= 1, f"--num-steps must be at least 1, got {args.num_steps}"),
        (args.learning_starts >= 0, f"--learning-starts must be >= 0, got {args.learning_starts}"),
        (args.num_steps <= args.buffer_size, "--num-steps must not exceed --buffer-size"),
        (args.num_updates >= 1, f"--num-updates must be at least 1, got {args.num_updates}"),
        (args.policy_frequency >= 1, f"--policy-frequency must be at least 1, got {args.policy_frequency}"),
        (0.0 < args.gamma <= 1.0, f"--gamma must be in (0, 1], got {args.gamma}"),
        (0.0 < args.tau <= 1.0, f"--tau must be in (0, 1], got {args.tau}"),
        (0.0 <= args.std_min <= args.std_max, "need 0 <= --std-min <= --std-max"),
        (args.policy_noise >= 0 and args.noise_clip >= 0,  # clamp(-c, c) with c < 0 gives c everywhere
         f"--policy-noise and --noise-clip must be >= 0, got {args.policy_noise} and {args.noise_clip}"),
        (min(args.critic_lr, args.actor_lr, args.critic_lr_end, args.actor_lr_end) >= 0, "learning rates must be >= 0"),
        (len(args.actor_hidden_dims) > 0 and len(args.critic_hidden_dims) > 0, "hidden dims must not be empty"),
        (min(args.actor_hidden_dims + args.critic_hidden_dims, default=1) > 0, "hidden dims must be positive"),
        (args.weight_decay >= 0, f"--weight-decay must be >= 0, got {args.weight_decay}"),
        (args.max_grad_norm >= 0, f"--max-grad-norm must be >= 0 (0: no clipping), got {args.max_grad_norm}"),
        (args.actor_init_scale >= 0, f"--actor-init-scale must be >= 0, got {args.actor_init_scale}"),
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
