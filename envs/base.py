"""The vector-env contract every algorithm script in this project is written against.

One object steps ``num_envs`` copies of a task in lock-step. Everything crossing the boundary is a
torch tensor on ``device`` (the training device), so the algorithm files never branch on which
suite an env comes from. Shapes, with N = num_envs:

``reset() -> (obs, critic_obs)``
    obs        float32 [N, num_obs]         what the actor sees
    critic_obs float32 [N, num_critic_obs]  what the critic sees. Suites without privileged
                                            observations return ``obs`` itself here (and
                                            ``num_critic_obs == num_obs``), so asymmetric
                                            actor-critic needs no special case.

``step(actions) -> (obs, rewards, dones, infos)``
    actions float32 [N, num_actions] in [-1, 1]; the env maps them onto its own action space
            (another shape: ValueError, from check_actions).
    obs     float32 [N, num_obs]    after the automatic reset of finished envs
    rewards float32 [N]
    dones   bool    [N]             the episode ended at this step (terminated or truncated);
                                    that env has already been reset
    infos   dict with, always:
        "critic_obs"       float32 [N, num_critic_obs]  after the automatic reset
        "time_outs"        bool    [N]  the episode was cut by its time limit (truncation);
                                        false where it terminated. Bootstrap only through these.
        "final_obs"        float32 [N, num_obs]  the observation each env reached with this step,
                                        *before* any automatic reset: for envs that are not done
                                        it equals ``obs``. Use it as the next observation of the
                                        transition, never ``obs``, which for done envs is the
                                        first observation of the next episode.
        "final_critic_obs" float32 [N, num_critic_obs]  the same for the critic.
        "episode_return"   float32 [N]  undiscounted return of the episode that just ended
                                        where ``dones``; elsewhere, of the running one so far
        "episode_length"   int64/float [N]  its length in env steps (the same way)
        "log"              dict[str, float32 tensor [] or [N]]  suite-specific diagnostics
                                        (reward terms, ...). They stay on the device; average
                                        them only at logging intervals.

``render() -> np.ndarray``  uint8 [H, W, 3] frame of env 0, for videos; raises
``NotImplementedError`` (with a one-line reason) where no renderer is available.

Attributes: ``num_envs``, ``num_obs``, ``num_critic_obs``, ``num_actions``,
``max_episode_length`` (env steps before truncation), ``asymmetric_obs`` (critic sees more
than the actor), ``device``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch


class VecEnv(ABC):
    num_envs: int
    num_obs: int
    num_critic_obs: int
    num_actions: int
    max_episode_length: int
    asymmetric_obs: bool
    device: torch.device

    @abstractmethod
    def reset(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Reset every env; returns (obs, critic_obs)."""

    @abstractmethod
    def step(
        self, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Step every env; returns (obs, rewards, dones, infos) as documented above."""

    def check_actions(self, actions: torch.Tensor) -> None:
        """For the top of step(): a wrong shape was cropped or broadcast silently by some suites
        (and worker counts) and came back from JAX's tracer, naming no actions, in others."""
        if tuple(actions.shape) != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape [num_envs, num_actions] = [{self.num_envs}, "
                             f"{self.num_actions}], got {list(actions.shape)}")

    def render(self) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__name__} has no renderer")

    def close(self) -> None:
        pass


class EpisodeTracker:
    """Per-env running return and length, for the ``episode_return``/``episode_length`` infos."""

    def __init__(self, num_envs: int, device: torch.device):
        self.returns = torch.zeros(num_envs, device=device)
        self.lengths = torch.zeros(num_envs, dtype=torch.long, device=device)

    def update(self, rewards: torch.Tensor, dones: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Adds one step; returns the (return, length) of each env's current episode including this
        step, then zeroes the counters of envs that are done."""
        self.returns += rewards
        self.lengths += 1
        finished = self.returns.clone(), self.lengths.clone()
        self.returns.masked_fill_(dones, 0.0)
        self.lengths.masked_fill_(dones, 0)
        return finished
