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
                                        them only at logging intervals. Every suite has
                                        "nonfinite_resets" (float32 []), see below.

Non-finite steps. MuJoCo, MJX above all, can turn a state NaN (or blow it up to values it then
treats as broken), and one NaN stored as a final observation makes a critic's target
``(1 - done) * Q(final_obs)`` = 0 * NaN = NaN for good. So nothing non-finite leaves ``step()``
(obs, critic_obs, final_obs, final_critic_obs, rewards, episode_return): an env whose observation,
critic observation or reward comes out of a step NaN or infinite, or whose physics state is broken
by MuJoCo's own test (a qpos, qvel or qacc entry NaN or beyond mjMAXVAL = 1e10: CPU MuJoCo warns
"Nan, Inf or huge value in QACC" and silently restarts that simulation from its default pose, MJX
carries on with the values), is ended at that step as a termination and reset:
    - dones true, time_outs false: it is never bootstrapped through;
    - its reward is 0 (the step's own is meaningless; 0 neither rewards nor punishes it, and the
      termination already costs a task with alive bonuses their future), and its reward terms in
      "log" are 0 too;
    - its final_obs and final_critic_obs are its reset observation, the same as obs and critic_obs
      of that step, rather than zeros: multiplied by done = 1 in the target, they only need to be
      finite, and a reset observation is also one the task really produces, so it leaves the
      observation normalisers' statistics (fed final observations) where the task puts them and
      keeps Q's input in range, where a zero vector can lie many standard deviations out (a
      humanoid's gravity vector, joint heights and default pose are far from 0);
    - it restarts from a fresh reset drawn from its own key or seed, like any finished env;
    - episode_return and episode_length include that step (reward 0) and then restart;
    - infos["log"]["nonfinite_resets"], float32 [], counts such resets since the env was built
      (over reset() calls), so the scripts' metrics.csv gets the column ``env/nonfinite_resets``.
A reset whose own observation is not finite is a broken task, not a fault this handles.
The option ``nan_injection_rate`` (envs.make_env) makes each env's observation NaN at a step with
that probability, before this check: fault injection for tests.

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
