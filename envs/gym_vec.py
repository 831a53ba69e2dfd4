"""Any gymnasium id as a :class:`envs.base.VecEnv`, stepped in stable-baselines3 vector envs.

The ``num_envs`` envs run in ``num_workers`` worker processes of k = num_envs / num_workers envs
each (``num_workers`` must divide ``num_envs``; None: the largest divisor up to the CPU count, see
:func:`envs.auto_num_workers`). With two or more workers, ``SubprocVecEnv`` runs one
:class:`EnvGroup` per worker: an SB3 ``DummyVecEnv`` that steps that worker's k consecutive envs in
turn, which SubprocVecEnv sees as one env. With one worker, a ``DummyVecEnv`` of all the envs
steps in this process. Either way SB3 resets finished envs itself and hands the last observation
back as ``terminal_observation``, and the truncation flag as ``TimeLimit.truncated``; both become
the contract's ``final_obs`` and ``time_outs``. Env n is seeded ``seed + n`` however the envs are
grouped, so ``num_workers`` changes the speed, never the data. Actions in [-1, 1] are mapped
linearly onto the env's Box.

Non-finite steps (:mod:`envs.base`) are caught where every CPU suite's env is built, in
:func:`_make_single`: :class:`_EndNonFinite` wraps each env in its worker, ends a broken step as a
termination with reward 0, so that SB3 resets it like any other, and flags it for
:meth:`GymVecEnv.step`, which gives it its reset observation as the final one and counts it.

A worker process that dies (a crash in MuJoCo, the out-of-memory killer) ends the vector env: its next call raises
:class:`envs.EnvWorkerDied`, naming the worker, its pid, its envs and how it died, with the other workers ended
(:meth:`GymVecEnv._workers` says why it is not restarted).
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing.connection
import signal
import weakref
from collections.abc import Callable, Sequence

import gymnasium as gym
import mujoco
import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from envs import EnvError, EnvWorkerDied, resolve_num_workers
from envs.base import EpisodeTracker, VecEnv


def _make_single(env_id: str, episode_length: int | None, render: bool, make_kwargs: dict,
                 nan_injection_rate: float = 0.0) -> Callable[[], gym.Env]:
    # Resolved here, in the parent: SubprocVecEnv workers start as fresh processes (forkserver or
    # spawn) that have not run the imports registering lazily-registered ids (envs.hblike,
    # humanoid_bench); the EnvSpec carries its entry point, so they need no registry entry.
    env_spec = gym.spec(env_id)

    def thunk() -> gym.Env:
        kwargs = dict(make_kwargs)
        if render:
            kwargs["render_mode"] = "rgb_array"
        if episode_length is not None:
            kwargs["max_episode_steps"] = episode_length
        env = gym.make(env_spec, **kwargs)
        _require_continuous_actions(env_id, env)
        return _FrameOrReason(_EndNonFinite(gym.wrappers.FlattenObservation(env), nan_injection_rate))

    return thunk


# the info key of a step that _EndNonFinite ended
NONFINITE = "nonfinite_reset"
# MuJoCo's own test of a broken state (mj_checkPos, mj_checkVel, mj_checkAcc: NaN, inf or beyond
# mjMAXVAL = 1e10); each warns "Nan, Inf or huge value in ..." and counts here
_BAD_STATE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC)
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _is_log_value(value) -> bool:
    """A numeric per-step info entry (a reward term and the like): one of the contract's "log" entries."""
    return isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)


class _EndNonFinite(gym.Wrapper):
    """Ends a step that broke the env as a termination, as envs.base ("Non-finite steps") says.

    A step is broken when its observation or reward is not finite as float32 (the dtype
    GymVecEnv hands on: a float64 1e40 is inf there) or, for a MuJoCo env (one whose ``unwrapped``
    has an MjData ``data``: gymnasium's MuJoCo envs, HBLike, HumanoidBench), when MuJoCo found its
    state broken during the step. CPU MuJoCo then warns "Nan, Inf or huge value in QACC" (or QPOS,
    QVEL) and restarts the simulation from the model's default pose mid-step, so such a step's
    observation is finite but a teleport, and the physics of the steps after it starts from a pose
    the task never resets to; its warning counters are the cheap way to tell, and they also catch
    states that blow up to huge finite values (beyond mjMAXVAL = 1e10) before they reach inf.

    Such a step returns terminated (not truncated), reward 0, a zero observation (never used:
    GymVecEnv replaces it with the reset observation) and ``info[NONFINITE] = True``, with the
    numeric entries of its info (reward terms, which become "log" entries) set to 0; SB3's
    auto-reset then resets the env from its own random state.

    ``nan_injection_rate``: the probability that a step's observation is made NaN before the check
    (fault injection), drawn from a generator of its own, seeded by the env's seeded reset, so that
    the env's own randomness stays as without injection.
    """

    def __init__(self, env: gym.Env, nan_injection_rate: float = 0.0):
        super().__init__(env)
        self.nan_injection_rate = nan_injection_rate
        self._injection_rng = np.random.default_rng(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._injection_rng = np.random.default_rng([seed, 0x4E614E])
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        data = getattr(self.env.unwrapped, "data", None)  # looked up each step: an env may replace it
        data = data if isinstance(data, mujoco.MjData) else None
        if data is not None:  # counted from 0 in each step (a reset also zeroes them)
            for warning in _BAD_STATE_WARNINGS:
                data.warning[warning].number = 0
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.nan_injection_rate > 0 and self._injection_rng.random() < self.nan_injection_rate:
            obs = np.full_like(obs, np.nan)
        broken = data is not None and any(data.warning[warning].number for warning in _BAD_STATE_WARNINGS)
        # |NaN| <= x is false: one test for NaN, inf and what float32 cannot hold
        if not broken and np.all(np.abs(obs) <= _FLOAT32_MAX) and abs(reward) <= _FLOAT32_MAX:
            return obs, reward, terminated, truncated, info
        info = {key: 0.0 if _is_log_value(value) else value for key, value in info.items()}
        info[NONFINITE] = True
        return np.zeros_like(obs), 0.0, True, False, info


def _require_continuous_actions(env_id: str, env: gym.Env) -> None:
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise EnvError(f"{env_id} has a {type(space).__name__} action space; "
                       "these algorithms need a continuous (Box) one")
    if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):  # [-1, 1] maps onto them
        raise EnvError(f"{env_id}'s action space {space} is unbounded; these algorithms need finite "
                       "bounds (wrap the env in a gymnasium ActionWrapper whose action_space has them)")


def check_makes(env_id: str) -> None:
    """Makes one ``env_id`` env in this process and raises EnvError where that fails for a missing
    package or the env has no bounded continuous actions: raised in a SubprocVecEnv worker, either
    reached the user as the worker's traceback and a broken pipe."""
    try:
        env = gym.make(env_id)
    except (gym.error.DependencyNotInstalled, ImportError) as error:
        raise EnvError(f"{env_id} cannot be made here: {next(iter(str(error).splitlines()), '')}") from None
    try:
        _require_continuous_actions(env_id, env)
    finally:
        env.close()


class _FrameOrReason(gym.Wrapper):
    """Adds ``frame_or_reason()``: ``render()``'s frame, or the one-line reason it failed. A render
    that raised inside a SubprocVecEnv worker would end that worker, and renderers fail for reasons
    known only when they first draw (gymnasium's classic-control envs need pygame, MuJoCo's need an
    OpenGL context), so the failure comes back as a value and becomes the contract's
    NotImplementedError in the training process."""

    def frame_or_reason(self) -> np.ndarray | str | None:
        try:
            return self.env.render()
        except Exception as error:  # any renderer failure: the run goes on without video
            first_line = next(iter(str(error).splitlines()), "")
            reason = f"{type(error).__name__}: {first_line}"
            # MuJoCo without a display: a headless backend may still work (chosen at import)
            return f"{reason} (try MUJOCO_GL=egl)" if "OpenGL" in first_line else reason


def _batched(space: gym.spaces.Box, k: int) -> gym.spaces.Box:
    """``space`` with a leading axis of ``k``."""
    return gym.spaces.Box(np.repeat(space.low[None], k, axis=0), np.repeat(space.high[None], k, axis=0),
                          dtype=space.dtype)


class EnvGroup(gym.Env):
    """k envs that a SubprocVecEnv worker steps as one: observations, actions and rewards carry a
    leading axis of k (``observation_space``, ``action_space``; the members' own spaces are
    ``single_observation_space`` and ``single_action_space``).

    An SB3 ``DummyVecEnv`` steps the members in turn and resets each member whose episode ends,
    recording SB3's ``terminal_observation`` and ``TimeLimit.truncated`` in that member's info. The
    group itself never terminates or truncates; ``step``'s info holds the members' dones (bool [k])
    under ``"member_dones"`` and their k info dicts under ``"member_infos"``.

    Seeds: member j starts from ``first_seed + j`` (the group of envs n0..n0+k-1 of a vector env
    seeded s gets first_seed = s + n0). ``reset(seed=s)`` reseeds member j with ``s * k + j``, so
    that SubprocVecEnv's own per-worker seeds (s, s + 1, ...) also give every member a distinct seed.
    ``spec`` is the members' (their time limit), ``render()`` renders member 0.
    """

    def __init__(self, member_fns: Sequence[Callable[[], gym.Env]], first_seed: int | None = None):
        self.members = DummyVecEnv(list(member_fns))
        self.k = self.members.num_envs
        if first_seed is not None:
            self.members.seed(first_seed)  # applied at the first reset
        self.single_observation_space = self.members.observation_space
        self.single_action_space = self.members.action_space
        self.observation_space = _batched(self.single_observation_space, self.k)
        self.action_space = _batched(self.single_action_space, self.k)
        first = self.members.envs[0]
        self.spec = first.spec
        self.render_mode = first.render_mode
        self.metadata = first.metadata

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self.members.seed(seed * self.k)
        if options:
            self.members.set_options(options)
        obs = self.members.reset()
        return obs, {"member_reset_infos": list(self.members.reset_infos)}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool, dict]:
        obs, rewards, dones, infos = self.members.step(actions)
        return obs, rewards, False, False, {"member_dones": dones, "member_infos": list(infos)}

    def render(self):
        return self.members.envs[0].render()

    def frame_or_reason(self) -> np.ndarray | str | None:
        return self.members.env_method("frame_or_reason", indices=[0])[0]

    def close(self) -> None:
        self.members.close()


def _make_group(member_fns: list[Callable[[], gym.Env]], first_seed: int) -> Callable[[], EnvGroup]:
    def thunk() -> EnvGroup:
        # Runs in the worker process. Ctrl-C and SIGTERM reach the whole process group; the
        # training script catches them, writes a checkpoint and then closes the workers, so they
        # must not die first.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        return EnvGroup(member_fns, first_seed)

    return thunk


# Worker envs not closed yet. Their workers ignore SIGTERM (_make_group), and multiprocessing's exit
# handler ends daemon children with SIGTERM and then joins them: without this set's own exit
# handler, a process that ends without close() (an uncaught exception) would wait for them forever.
# Weak references: an env dropped unclosed still ends its workers as before (their pipes close).
_open_worker_envs: weakref.WeakSet[SubprocVecEnv] = weakref.WeakSet()


def _kill_workers(venv: SubprocVecEnv) -> None:
    """Ends the workers without asking them (SIGKILL: they ignore SIGTERM), for a venv with a dead worker."""
    _open_worker_envs.discard(venv)
    for process in venv.processes:
        if process.exitcode is None:
            process.kill()
        process.join()
    for remote in venv.remotes:
        remote.close()
    venv.waiting, venv.closed = False, True


def _shut_down(venv: SubprocVecEnv) -> None:
    """Closes the workers; where one has died (SubprocVecEnv.close then raises on its pipe before it
    reaches the others), kills the rest."""
    _open_worker_envs.discard(venv)
    try:
        venv.close()
    except (EOFError, OSError):
        _kill_workers(venv)


def _shut_down_open_worker_envs() -> None:
    for venv in list(_open_worker_envs):
        _shut_down(venv)


def _close_at_exit(venv: SubprocVecEnv) -> None:
    _open_worker_envs.add(venv)
    # (re-)registered after multiprocessing's exit handler (imported by now), so it runs before it
    atexit.unregister(_shut_down_open_worker_envs)
    atexit.register(_shut_down_open_worker_envs)


# A worker's end of its pipe closes only as the worker exits, so once a pipe has broken its exit status comes at once;
# this bounds the wait for it all the same
_EXIT_WAIT_S = 60.0


def _worker_death(venv: SubprocVecEnv, env_id: str, num_envs: int) -> dict:
    """After a pipe to ``venv``'s workers broke: EnvWorkerDied's arguments for the worker that died (the first, where
    several did); every worker is ended."""
    processes = venv.processes
    multiprocessing.connection.wait([process.sentinel for process in processes], timeout=_EXIT_WAIT_S)
    dead = [i for i, process in enumerate(processes) if process.exitcode is not None]
    k = num_envs // len(processes)
    death = {"env_id": env_id, "num_workers": len(processes), "num_envs": num_envs}
    if dead:
        first = processes[dead[0]]
        death |= {"worker": dead[0], "pid": first.pid, "envs": range(dead[0] * k, (dead[0] + 1) * k),
                  "exitcode": first.exitcode, "also_died": tuple(dead[1:])}
    else:
        death |= {"worker": None, "pid": None, "envs": range(num_envs), "exitcode": None}
    _kill_workers(venv)
    return death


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
        num_workers: int | None = None,
        nan_injection_rate: float = 0.0,
    ):
        """``make_kwargs`` go to ``gymnasium.make`` for every env; ``num_workers`` must divide
        ``num_envs`` (None: :func:`envs.auto_num_workers`); ``nan_injection_rate``: see
        :class:`_EndNonFinite`."""
        self.num_workers = resolve_num_workers(num_envs, num_workers)
        self.envs_per_worker = num_envs // self.num_workers
        thunks = [_make_single(env_id, episode_length, render, make_kwargs or {}, nan_injection_rate)
                  for _ in range(num_envs)]
        if self.num_workers > 1:
            k = self.envs_per_worker
            groups = [_make_group(thunks[i * k:(i + 1) * k], seed + i * k) for i in range(self.num_workers)]
            self.envs = SubprocVecEnv(groups)
            _close_at_exit(self.envs)
            obs_space = self.envs.get_attr("single_observation_space", indices=[0])[0]
            space = self.envs.get_attr("single_action_space", indices=[0])[0]
        else:
            self.envs = DummyVecEnv(thunks)
            self.envs.seed(seed)  # env n gets seed + n, as in the groups
            obs_space, space = self.envs.observation_space, self.envs.action_space
        self.device = torch.device(device)
        self.num_envs = num_envs
        self.num_obs = int(np.prod(obs_space.shape))
        self.num_critic_obs = self.num_obs
        self.asymmetric_obs = False
        self.num_actions = int(np.prod(space.shape))
        self.action_low = torch.as_tensor(space.low, dtype=torch.float32).flatten()
        self.action_high = torch.as_tensor(space.high, dtype=torch.float32).flatten()
        spec = self.envs.get_attr("spec")[0]
        self.max_episode_length = int(spec.max_episode_steps) if spec and spec.max_episode_steps else 0
        self.episodes = EpisodeTracker(num_envs, self.device)
        self.nonfinite_resets = 0  # envs reset for a non-finite step since the env was built
        self.env_id = env_id
        self.death: dict | None = None  # EnvWorkerDied's arguments, once a worker has died

    @contextlib.contextmanager
    def _workers(self):
        """Around each call into the worker processes: a worker that died (a crash in MuJoCo, the out-of-memory
        killer) breaks its pipe, which SubprocVecEnv reports as an EOFError or BrokenPipeError naming no worker;
        this raises EnvWorkerDied instead, then and at every later call, with the other workers ended.

        Not restarted: a new worker could not go on exactly where the dead one was. Its envs' simulator states,
        their random generators and the step in flight died with it, and fresh envs would cut episodes short
        (neither terminated nor truncated by the task) and feed the run data an unbroken run never sees; and the
        cause (memory, a crash) is likely to strike again. The training state is intact, so the scripts stop as for
        a stop signal, with a checkpoint that a --resume continues from (with fresh envs, as every resume has)."""
        if self.death is not None:
            raise EnvWorkerDied(**self.death)
        try:
            yield
        except (EOFError, ConnectionError):
            if not isinstance(self.envs, SubprocVecEnv):
                raise
            self.death = _worker_death(self.envs, self.env_id, self.num_envs)
            raise EnvWorkerDied(**self.death) from None

    def _to_torch(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)

    def reset(self) -> tuple[torch.Tensor, torch.Tensor]:
        with self._workers():
            obs_np = self.envs.reset()
        obs = self._to_torch(obs_np.reshape(self.num_envs, self.num_obs))
        self.episodes = EpisodeTracker(self.num_envs, self.device)
        return obs, obs

    def step(self, actions: torch.Tensor):
        self.check_actions(actions)
        unit = actions.detach().float().cpu().clamp(-1.0, 1.0)
        scaled = self.action_low + (unit + 1.0) * 0.5 * (self.action_high - self.action_low)
        if self.num_workers > 1:  # [workers, envs per worker, ...] in and out, in env order
            with self._workers():
                obs_np, rewards_np, _, group_infos = self.envs.step(
                    scaled.numpy().reshape(self.num_workers, self.envs_per_worker, self.num_actions))
            obs_np = obs_np.reshape(self.num_envs, self.num_obs)
            rewards_np = rewards_np.reshape(self.num_envs)
            dones_np = np.concatenate([info["member_dones"] for info in group_infos])
            infos_list = [member for info in group_infos for member in info["member_infos"]]
        else:
            obs_np, rewards_np, dones_np, infos_list = self.envs.step(scaled.numpy())
        final_np = np.array(obs_np, dtype=np.float32, copy=True)
        time_outs_np = np.zeros(self.num_envs, dtype=bool)
        for i in np.flatnonzero(dones_np):
            time_outs_np[i] = infos_list[i].get("TimeLimit.truncated", False)
            if infos_list[i].get(NONFINITE, False):  # ended by _EndNonFinite: its reset observation
                self.nonfinite_resets += 1  # (final_np[i] is obs_np[i] already)
            else:
                final_np[i] = infos_list[i]["terminal_observation"]
        obs = self._to_torch(obs_np)
        final_obs = self._to_torch(final_np)
        # numeric per-step infos (reward terms and the like) become the contract's "log" entries
        log_keys = [k for k, v in infos_list[0].items() if _is_log_value(v) and k != "TimeLimit.truncated"]
        log = {k: self._to_torch([info.get(k, np.nan) for info in infos_list]) for k in log_keys}
        log["nonfinite_resets"] = torch.tensor(float(self.nonfinite_resets), device=self.device)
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
        with self._workers():
            frame = self.envs.env_method("frame_or_reason", indices=[0])[0]
        if isinstance(frame, str):
            raise NotImplementedError(frame)
        if frame is None:
            raise NotImplementedError("this env was made without render_mode='rgb_array'")
        return np.asarray(frame, dtype=np.uint8)

    def close(self) -> None:
        if isinstance(self.envs, SubprocVecEnv):
            _shut_down(self.envs)
        else:
            self.envs.close()
