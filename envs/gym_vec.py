"""Any gymnasium id as a :class:`envs.base.VecEnv`, stepped in stable-baselines3 vector envs.

``num_envs > 1`` runs one worker process per env (``SubprocVecEnv``); a single env steps in this
process (``DummyVecEnv``). Actions in [-1, 1] are mapped linearly onto the env's Box. SB3 resets
finished envs itself and hands the last observation back as ``terminal_observation``, and the
truncation flag as ``TimeLimit.truncated``; both become the contract's ``final_obs`` and
``time_outs``.
"""

from __future__ import annotations

import signal
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from envs.base import EpisodeTracker, VecEnv


def _make_single(
    env_id: str, episode_length: int | None, render: bool, make_kwargs: dict, in_worker: bool
) -> Callable[[], gym.Env]:
    # Resolved here, in the parent: SubprocVecEnv workers start as fresh processes (forkserver or
    # spawn) that have not run the imports registering lazily-registered ids (envs.hblike,
    # humanoid_bench); the EnvSpec carries its entry point, so they need no registry entry.
    env_spec = gym.spec(env_id)

    def thunk() -> gym.Env:
        if in_worker:
            # Ctrl-C and SIGTERM reach the whole process group; the training script catches them,
            # writes a checkpoint and then closes the workers, so they must not die first.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        kwargs = dict(make_kwargs)
        if render:
            kwargs["render_mode"] = "rgb_array"
        if episode_length is not None:
            kwargs["max_episode_steps"] = episode_length
        env = gym.make(env_spec, **kwargs)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(
                f"{env_id} has a {type(env.action_space).__name__} action space; "
                "these algorithms need a continuous (Box) one"
            )
        return gym.wrappers.FlattenObservation(env)

    return thunk


class GymVecEnv(VecEnv):
    def __init__(
        self,
        env_id: str,
        num_envs: int,
        seed: int,
        device: torch.device | str = "cpu",
        episode_length: int | None = None,
        render: bool = False,
        make_kwargs: dict | None = None,
    ):
        """``make_kwargs`` go to ``gymnasium.make`` in every worker."""
        in_worker = num_envs > 1
        thunks = [_make_single(env_id, episode_length, render, make_kwargs or {}, in_worker) for _ in range(num_envs)]
        self.envs = SubprocVecEnv(thunks) if in_worker else DummyVecEnv(thunks)
        self.envs.seed(seed)  # worker i gets seed + i
        self.device = torch.device(device)
        self.num_envs = num_envs
        self.num_obs = int(np.prod(self.envs.observation_space.shape))
        self.num_critic_obs = self.num_obs
        self.asymmetric_obs = False
        space = self.envs.action_space
        self.num_actions = int(np.prod(space.shape))
        self.action_low = torch.as_tensor(space.low, dtype=torch.float32).flatten()
        self.action_high = torch.as_tensor(space.high, dtype=torch.float32).flatten()
        spec = self.envs.get_attr("spec")[0]
        self.max_episode_length = int(spec.max_episode_steps) if spec and spec.max_episode_steps else 0
        self.episodes = EpisodeTracker(num_envs, self.device)

    def _to_torch(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)

    def reset(self) -> tuple[torch.Tensor, torch.Tensor]:
        obs = self._to_torch(self.envs.reset())
        self.episodes = EpisodeTracker(self.num_envs, self.device)
        return obs, obs

    def step(self, actions: torch.Tensor):
        unit = actions.detach().float().cpu().clamp(-1.0, 1.0)
        scaled = self.action_low + (unit + 1.0) * 0.5 * (self.action_high - self.action_low)
        obs_np, rewards_np, dones_np, infos_list = self.envs.step(scaled.numpy())
        final_np = np.array(obs_np, dtype=np.float32, copy=True)
        time_outs_np = np.zeros(self.num_envs, dtype=bool)
        for i in np.flatnonzero(dones_np):
            final_np[i] = infos_list[i]["terminal_observation"]
            time_outs_np[i] = infos_list[i].get("TimeLimit.truncated", False)
        obs = self._to_torch(obs_np)
        final_obs = self._to_torch(final_np)
        # numeric per-step infos (reward terms and the like) become the contract's "log" entries
        log_keys = [k for k, v in infos_list[0].items() if isinstance(v, (int, float, np.floating))
                    and not isinstance(v, bool) and k != "TimeLimit.truncated"]
        log = {k: self._to_torch([info.get(k, np.nan) for info in infos_list]) for k in log_keys}
        rewards = self._to_torch(rewards_np)
        dones = torch.as_tensor(dones_np, device=self.device)
        episode_return, episode_length = self.episodes.update(rewards, dones)
        infos = {
            "critic_obs": obs,
            "time_outs": torch.as_tensor(time_outs_np, device=self.device),
            "final_obs": final_obs,
            "final_critic_obs": final_obs,
            "episode_return": episode_return,
            "episode_length": episode_length,
            "log": log,
        }
        return obs, rewards, dones, infos

    def render(self) -> np.ndarray:
        frame = self.envs.env_method("render", indices=[0])[0]
        if frame is None:
            raise NotImplementedError("this env was made without render_mode='rgb_array'")
        return np.asarray(frame, dtype=np.uint8)

    def close(self) -> None:
        self.envs.close()
