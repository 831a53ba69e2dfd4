"""MuJoCo Playground tasks (MJX physics on JAX) as a :class:`envs.base.VecEnv`.

All ``num_envs`` copies step in one jitted, vmapped JAX function on the training device; its
outputs reach torch through DLPack, without copies. The episode bookkeeping lives in that same
function rather than in Playground's wrappers, because those drop what the contract needs:

- Playground's brax/torch wrappers overwrite the observation of a finished env with the reset
  one, so the last observation of the episode is lost. Here each step keeps the observation it
  reached (``final_obs``/``final_critic_obs``) and only then selects the reset state.
- The brax auto-reset replays one cached first state by default; here every finished env gets a
  fresh ``env.reset`` from its own key.
- Truncation (the episode-length limit) is told apart from termination (the task's ``done``),
  so only truncated episodes are bootstrapped through.
- An env whose observation or reward turns non-finite, or whose qpos/qvel/qacc leaves MuJoCo's bound
  (:mod:`envs.base`, "Non-finite steps"), is terminated and reset within the same function: MJX
  steps NaN states on (Playground's T1 sets ``done`` for a NaN qpos/qvel, but that step's
  observation is NaN), and no suite's task can be trusted to notice.

Observations: a task whose observation is a dict with ``"state"`` (actor) and
``"privileged_state"`` (critic) gives asymmetric observations; a task with one array gives the
same tensor to both.

The tensors returned alias JAX's output buffers (DLPack shares memory): treat them as read-only
and copy before changing one in place. Each step returns new buffers, so keeping them is safe.

Importing ``mujoco_playground`` takes ~10 s (JAX and every task), so this module imports it only
inside the functions that need it.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import importlib.util
import os
import weakref
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import torch

from envs import EnvError, user_cache_dir
from envs.base import VecEnv
from envs.menagerie import menagerie_dir, missing_message

ALIASES = {
    "T1JoystickRough": "T1JoystickRoughTerrain",
    "T1JoystickFlat": "T1JoystickFlatTerrain",
    "G1JoystickRough": "G1JoystickRoughTerrain",
    "G1JoystickFlat": "G1JoystickFlatTerrain",
}

# FastTD3's tuned reward scales for the T1/G1 joystick tasks (HPARAMS.md); every other scale keeps
# Playground's value.
TUNED_REWARD_TASKS = (
    "T1JoystickFlatTerrain",
    "T1JoystickRoughTerrain",
    "G1JoystickFlatTerrain",
    "G1JoystickRoughTerrain",
)
TUNED_REWARD_SCALES = {
    "energy": -5e-5,
    "action_rate": -0.1,
    "torques": -1e-3,
    "pose": -1.0,
    "tracking_ang_vel": 1.25,
    "tracking_lin_vel": 1.25,
    "feet_phase": 1.0,
    "ang_vel_xy": -0.3,
    "orientation": -5.0,
}

# Task-name prefix -> the Menagerie folder its robot is loaded from (for the error message and
# for checking a given Menagerie path). Longer prefixes first: "PandaRobotiq" before "Panda".
MENAGERIE_ROBOTS = (
    ("T1", "booster_t1"),
    ("G1", "unitree_g1"),
    ("H1", "unitree_h1"),
    ("Go1", "unitree_go1"),
    ("Spot", "boston_dynamics_spot"),
    ("BerkeleyHumanoid", "berkeley_humanoid"),
    ("Apollo", "apptronik_apollo"),
    ("Op3", "robotis_op3"),
    ("Barkour", "google_barkour_vb"),
    ("Leap", "leap_hand"),
    ("PandaRobotiq", "franka_emika_panda"),
    ("Panda", "franka_emika_panda"),
    ("Aloha", "aloha"),
    ("Aero", "tetheria_aero_hand_open"),
)

PHYSICS_IMPLS = ("jax", "warp")


# MuJoCo Playground's task names (registry.ALL_ENVS) in the version below, so that a name is looked up without
# importing Playground (JAX and every task, ~10 s): a misspelt --env is refused in a second or two.
# tests/test_playground.py checks them against the installed registry; with another version installed, the
# registry itself is asked.
REGISTRY_VERSION = "0.2.0"
REGISTRY_TASKS = (
    "AcrobotSwingup", "AcrobotSwingupSparse", "BallInCup", "CartpoleBalance", "CartpoleBalanceSparse",
    "CartpoleSwingup", "CartpoleSwingupSparse", "CheetahRun", "FingerSpin", "FingerTurnEasy", "FingerTurnHard",
    "FishSwim", "HopperHop", "HopperStand", "HumanoidStand", "HumanoidWalk", "HumanoidRun", "PendulumSwingup",
    "PointMass", "ReacherEasy", "ReacherHard", "SwimmerSwimmer6", "WalkerRun", "WalkerStand", "WalkerWalk",
    "ApolloJoystickFlatTerrain", "BarkourJoystick", "BerkeleyHumanoidJoystickFlatTerrain",
    "BerkeleyHumanoidJoystickRoughTerrain", "G1JoystickFlatTerrain", "G1JoystickRoughTerrain",
    "Go1JoystickFlatTerrain", "Go1JoystickRoughTerrain", "Go1Getup", "Go1Handstand", "Go1Footstand",
    "H1InplaceGaitTracking", "H1JoystickGaitTracking", "Op3Joystick", "SpotFlatTerrainJoystick", "SpotGetup",
    "SpotJoystickGaitTracking", "T1JoystickFlatTerrain", "T1JoystickRoughTerrain", "AlohaHandOver",
    "AlohaSinglePegInsertion", "PandaPickCube", "PandaPickCubeOrientation", "PandaPickCubeCartesian",
    "PandaOpenCabinet", "PandaRobotiqPushCube", "LeapCubeReorient", "LeapCubeRotateZAxis", "AeroCubeRotateZAxis",
)


def _installed_version() -> str | None:
    """The installed Playground's version, read from its metadata without importing it (None: not installed)."""
    if importlib.util.find_spec("mujoco_playground") is None:
        return None
    try:
        return importlib.metadata.version("playground")
    except importlib.metadata.PackageNotFoundError:
        return None


def known_names() -> list[str]:
    if _installed_version() == REGISTRY_VERSION:
        return list(REGISTRY_TASKS) + list(ALIASES)
    try:
        from mujoco_playground import registry
    except ImportError:
        return list(ALIASES)
    return list(registry.ALL_ENVS) + list(ALIASES)


def canonical_name(name: str) -> str | None:
    if name in ALIASES:
        return ALIASES[name]
    return name if name in known_names() else None


def needs_menagerie(name: str) -> bool:
    """Whether task ``name`` loads its robot from Menagerie (the DM Control suite ships its models)."""
    import mujoco_playground

    # Playground's locomotion and manipulation loaders clone Menagerie; the DM Control suite's don't.
    return name in mujoco_playground.locomotion.ALL_ENVS + mujoco_playground.manipulation.ALL_ENVS


def menagerie_robot(name: str) -> str | None:
    """The Menagerie folder task ``name`` loads its robot from, where this module knows it."""
    for prefix, robot in MENAGERIE_ROBOTS:
        if name.startswith(prefix):
            return robot
    return None


def _warp_importable() -> bool:
    try:
        import warp  # noqa: F401
    except (ImportError, RuntimeError):  # RuntimeError: installed but no usable CUDA driver
        return False
    return True


def task_config(
    name: str,
    *,
    episode_length: int | None = None,
    push_perturbations: bool = False,
    tuned_reward: bool = False,
    physics_impl: str = "jax",
):
    """Playground's default config of task ``name`` with this project's options applied."""
    from mujoco_playground import registry

    config = registry.get_default_config(name)

    if physics_impl not in PHYSICS_IMPLS:
        raise EnvError(f"--physics-impl {physics_impl!r}: choose one of {', '.join(PHYSICS_IMPLS)}")
    if physics_impl == "warp" and not _warp_importable():
        raise EnvError("--physics-impl warp needs NVIDIA Warp (pip install warp-lang); or use jax")
    if "impl" in config:
        # Playground 0.2.0 defaults nearly every task to MuJoCo Warp; this project runs MJX-JAX
        # unless asked, since that is what the FastTD3 results were obtained with.
        config.impl = physics_impl
    elif physics_impl != "jax":
        raise EnvError(f"{name} has no physics-impl setting; it always runs on MJX-JAX")

    if episode_length is not None:
        if episode_length < 1:
            raise EnvError(f"--episode-length must be at least 1, got {episode_length}")
        config.episode_length = int(episode_length)

    if "push_config" in config:
        config.push_config.enable = bool(push_perturbations)
    elif push_perturbations:
        raise EnvError(f"{name} has no push perturbations; leave --push-perturbations off")

    if tuned_reward:
        if name not in TUNED_REWARD_TASKS:
            raise EnvError(
                f"--tuned-reward only exists for the T1/G1 joystick tasks ({', '.join(TUNED_REWARD_TASKS)}),"
                f" not {name}"
            )
        config.reward_config.scales.update(TUNED_REWARD_SCALES)
    return config


def _point_playground_at_menagerie(name: str, menagerie_path: str | os.PathLike | None) -> str | None:
    """Makes Playground load robots from the given Menagerie instead of cloning its own copy, and
    returns the Menagerie folder the task will load from (None for a task without a robot model).

    Playground reads ``mjx_env.MENAGERIE_PATH`` when a task is built (and clones into it when it
    does not exist), so setting it first is enough. The setting is process-wide.
    """
    if not needs_menagerie(name):
        return None
    from etils import epath
    from mujoco_playground._src import mjx_env

    robot = menagerie_robot(name)
    given = menagerie_dir(menagerie_path, robot)
    if given is not None:
        mjx_env.MENAGERIE_PATH = epath.Path(given)
    elif not mjx_env.MENAGERIE_PATH.exists():
        # Playground would start a git clone here, which fails or hangs on offline clusters.
        raise EnvError(missing_message(robot or "robot"))
    return str(mjx_env.MENAGERIE_PATH)


def default_compilation_cache_dir() -> str:
    """Where compiled resets and steps are kept between runs unless JAX is told elsewhere."""
    return user_cache_dir("jax")


def _keep_compilations_between_runs() -> None:
    """Turns on JAX's persistent compilation cache (default_compilation_cache_dir()) where nothing
    configured one. A humanoid's reset and step take minutes to compile and seconds to load: a
    tiny T1 PPO run on 2 CPU cores takes 137 s cold and 42 s with the cache warm. A
    JAX_COMPILATION_CACHE_DIR (or jax.config) the user set wins; JAX_ENABLE_COMPILATION_CACHE=false
    turns caching off."""
    import jax

    if jax.config.jax_enable_compilation_cache and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", default_compilation_cache_dir())


def _jax_device_for(device: torch.device):
    """The JAX device that shares memory with torch ``device``, so DLPack hands over without copies."""
    import jax

    if device.type == "cpu":
        return jax.devices("cpu")[0]
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        try:
            gpus = jax.devices("gpu")
        except RuntimeError as error:
            raise EnvError(
                f"training on {device} but JAX has no GPU backend ({error}); "
                "install JAX's CUDA plugin, e.g. jax[cuda13]"
            ) from None
        return gpus[index]
    raise EnvError(f"MuJoCo Playground envs run on cpu or cuda devices, not {device}")


@contextlib.contextmanager
def _physics_model(env, mjx_model):
    """Lets ``env`` trace its reset/step with ``mjx_model`` (one env's randomised model).

    Playground tasks read their physics model from ``env.unwrapped._mjx_model``; swapping it while
    JAX traces is how Playground's own domain-randomisation wrapper vmaps over models.
    """
    base = env.unwrapped
    nominal = base._mjx_model
    base._mjx_model = mjx_model
    try:
        yield
    finally:
        base._mjx_model = nominal


class _Carry(NamedTuple):
    """What one jitted step hands to the next (leaves batched over envs but the last)."""

    env_state: Any  # Playground's mjx_env.State
    reset_key: Any  # per-env PRNG key for the next automatic reset
    episode_steps: Any  # int32, steps taken in the current episode
    episode_return: Any  # float32, reward summed over the current episode
    nonfinite_resets: Any  # int32 [], envs reset for a non-finite step since the env was built


class _Observations(NamedTuple):
    actor: Any
    critic: Any  # the same array as ``actor`` for tasks without privileged observations


class _StepOutput(NamedTuple):
    obs: _Observations  # after the automatic reset
    final_obs: _Observations  # before it
    rewards: Any
    dones: Any
    time_outs: Any
    episode_return: Any
    episode_length: Any
    metrics: Any  # float32 [N, len(metric_names)]
    nonfinite_resets: Any  # float32 [], the carry's count, for infos["log"]


# nan_injection_rate's draws: each env's reset key folded with this (the bytes of "NaN")
_INJECTION_STREAM = 0x4E614E

# (task, config, num_envs, device, Menagerie, nan_injection_rate) -> the env whose compiled reset and step others reuse
_COMPILED: weakref.WeakValueDictionary[tuple, PlaygroundVecEnv] = weakref.WeakValueDictionary()


class PlaygroundVecEnv(VecEnv):
    """``num_envs`` copies of Playground task ``name`` (a canonical registry name)."""

    def __init__(
        self,
        name: str,
        num_envs: int,
        seed: int,
        device: torch.device | str = "cpu",
        *,
        episode_length: int | None = None,
        domain_randomization: bool = False,
        push_perturbations: bool = False,
        tuned_reward: bool = False,
        physics_impl: str = "jax",
        menagerie_path: str | os.PathLike | None = None,
        nan_injection_rate: float = 0.0,
    ):
        # JAX grabs 75% of the GPU at its first use unless told otherwise, which would starve torch
        # (networks, replay buffer) on the same card. The variable is read when JAX starts its GPU
        # backend, so it must be set before any JAX array exists; importing Playground (as
        # canonical_name does) creates none, building the task below is the first use.
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        import jax
        import jax.numpy as jnp
        from mujoco_playground import registry

        self.name = name
        self.num_envs = int(num_envs)
        if not 0.0 <= nan_injection_rate <= 1.0:
            raise EnvError(f"nan_injection_rate is a probability per env and step, in [0, 1]; got {nan_injection_rate}")
        self.nan_injection_rate = float(nan_injection_rate)  # a constant of the traced step
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        if physics_impl == "warp" and self.device.type != "cuda":
            raise EnvError("--physics-impl warp runs on NVIDIA GPUs only; use jax on cpu")
        config = task_config(
            name,
            episode_length=episode_length,
            push_perturbations=push_perturbations,
            tuned_reward=tuned_reward,
            physics_impl=physics_impl,
        )
        randomizer = registry.get_domain_randomizer(name) if domain_randomization else None
        if domain_randomization and randomizer is None:
            raise EnvError(f"{name} has no domain randomizer in Playground; leave --domain-randomization off")
        menagerie_in_use = _point_playground_at_menagerie(name, menagerie_path)

        _keep_compilations_between_runs()
        self.jax_device = _jax_device_for(self.device)
        # Arrays the task creates while it is built (its model, constants) land on this device.
        with jax.default_device(self.jax_device):
            self.playground_env = registry.load(name, config=config)
            self._env_key, randomizer_key = jax.random.split(
                jax.device_put(jax.random.PRNGKey(seed), self.jax_device)
            )
            if randomizer is None:
                self._reset_batch = jax.vmap(self.playground_env.reset)
                self._physics_step_batch = jax.vmap(self.playground_env.step)
            else:
                models, model_axes = randomizer(
                    self.playground_env.mjx_model, jax.random.split(randomizer_key, self.num_envs)
                )
                self._reset_batch = self._vmap_over_models(self.playground_env.reset, models, model_axes, 1)
                self._physics_step_batch = self._vmap_over_models(
                    self.playground_env.step, models, model_axes, 2
                )
        self.action_repeat = int(config.get("action_repeat", 1))
        # Playground counts episode_length in physics control steps; each of our steps takes
        # action_repeat of them.
        self.max_episode_length = -(-int(config.episode_length) // self.action_repeat)
        self.num_actions = int(self.playground_env.action_size)

        # --- The state type the jitted step sees, fixed once so it compiles once. ---
        # Playground's reset and step return the same pytree but not always the same leaf types:
        # T1/G1 reset builds metrics with jnp.zeros (float32) while step writes Python-scalar
        # products into them (weak float32). Fed reset's state and then its own output, a jitted
        # step would see two input types and compile twice (~1 min each for a humanoid on CPU).
        # Both our reset and our step therefore cast the Playground state to the types the step
        # produces, as plain (strong) dtypes.
        keys = jax.ShapeDtypeStruct((self.num_envs, 2), jnp.uint32)
        reset_shapes = jax.eval_shape(self._reset_batch, keys)
        actions = jax.ShapeDtypeStruct((self.num_envs, self.num_actions), jnp.float32)
        step_shapes = jax.eval_shape(self._physics_step_batch, reset_shapes, actions)
        if jax.tree.structure(reset_shapes) != jax.tree.structure(step_shapes):
            raise EnvError(f"{name}: reset and step return differently structured states; cannot auto-reset")
        self._state_dtypes = jax.tree.map(lambda leaf: leaf.dtype, step_shapes)
        self.raw_state_shapes = (reset_shapes, step_shapes)  # kept for the tests of this trap

        obs_shapes = self._split_obs(step_shapes.obs)
        for part in obs_shapes:
            if len(part.shape) != 2:
                raise EnvError(
                    f"{name} has {part.shape[1:]}-shaped observations; only flat vectors are supported"
                )
        self.num_obs = int(obs_shapes.actor.shape[1])
        self.num_critic_obs = int(obs_shapes.critic.shape[1])
        self.asymmetric_obs = obs_shapes.critic is not obs_shapes.actor
        # Reward terms with one value per env go to infos["log"], stacked into one array so that a
        # step hands torch one tensor for all of them.
        self.metric_names = sorted(
            key for key, leaf in step_shapes.metrics.items() if leaf.shape == (self.num_envs,)
        )

        # Envs of one task, configuration, size and device (a run's training and evaluation envs)
        # share one compiled reset and step. JAX would compile a second env's again, and even its
        # persistent cache misses: it lowers the same program with other private-function names.
        # The seed only enters as a key, an argument. Randomised models are per-seed constants
        # inside the functions, so domain randomisation never shares.
        share_key = None if randomizer is not None else (
            name, str(config), self.num_envs, str(self.jax_device), menagerie_in_use, self.nan_injection_rate,
        )
        owner = _COMPILED.get(share_key) if share_key is not None else None
        if owner is None:
            # a Python side effect, so it counts traces (= compilations) of the step, not calls
            self._step_trace_count = [0]
            # No buffer donation: the tensors handed to torch alias the outputs of these functions.
            self._jitted_reset = jax.jit(self._reset_all)
            self._jitted_step = jax.jit(self._step_all)
            if share_key is not None:
                _COMPILED[share_key] = self
        else:
            self._step_trace_count = owner._step_trace_count
            self._jitted_reset, self._jitted_step = owner._jitted_reset, owner._jitted_step
        self._carry: _Carry | None = None
        self._renderer = None

    @property
    def step_traces(self) -> int:
        """How often the step was traced (= compiled), by this env or the envs it shares it with."""
        return self._step_trace_count[0]

    # --- JAX side (traced) ---

    def _vmap_over_models(self, function, models, model_axes, num_batched_args):
        """vmap ``function`` (reset or step of one env) with env i running on ``models`` i."""
        import jax

        def with_model(model, *args):
            with _physics_model(self.playground_env, model):
                return function(*args)

        batched = jax.vmap(with_model, in_axes=(model_axes,) + (0,) * num_batched_args)
        return lambda *args: batched(models, *args)

    def _as_step_types(self, env_state):
        import jax

        return jax.tree.map(lambda leaf, dtype: leaf.astype(dtype), env_state, self._state_dtypes)

    def _split_obs(self, obs) -> _Observations:
        if isinstance(obs, Mapping):
            if "state" not in obs:
                raise EnvError(f"{self.name} has dict observations without a 'state' entry: {sorted(obs)}")
            return _Observations(obs["state"], obs.get("privileged_state", obs["state"]))
        return _Observations(obs, obs)

    def _reset_all(self, key):
        import jax
        import jax.numpy as jnp

        next_key, reset_keys, later_keys = jax.random.split(key, 3)
        env_state = self._as_step_types(self._reset_batch(jax.random.split(reset_keys, self.num_envs)))
        carry = _Carry(
            env_state=env_state,
            reset_key=jax.random.split(later_keys, self.num_envs),
            episode_steps=jnp.zeros(self.num_envs, jnp.int32),
            episode_return=jnp.zeros(self.num_envs, jnp.float32),
            nonfinite_resets=jnp.zeros((), jnp.int32),  # reset() carries the previous count over
        )
        return next_key, carry, self._split_obs(env_state.obs)

    def _healthy(self, state):
        """bool [N]: the env's observations (every leaf) and reward are finite, and its qpos, qvel and
        qacc within mjMAXVAL = 1e10, the bound past which CPU MuJoCo calls a state broken
        (mj_checkPos, mj_checkVel, mj_checkAcc) and MJX, which checks nothing, steps on: CartPole
        with a qvel of 1e11 runs on with finite observations for steps, at velocities no task
        has, a few steps from inf and NaN in float32."""
        import jax
        import jax.numpy as jnp
        import mujoco

        healthy = jnp.isfinite(state.reward)
        for leaf in jax.tree.leaves(state.obs):
            healthy &= jnp.isfinite(leaf).reshape(self.num_envs, -1).all(axis=1)
        for name in ("qpos", "qvel", "qacc"):
            physics = getattr(state.data, name, None)
            if physics is not None:  # |NaN| < x is false too
                healthy &= (jnp.abs(physics) < mujoco.mjMAXVAL).reshape(self.num_envs, -1).all(axis=1)
        return healthy

    def _inject_nan(self, state, reset_key):
        """``state`` with the observations of a random nan_injection_rate of the envs set to NaN
        (fault injection). The draws come from each env's reset key folded with a constant, so the
        keys of resets, and so every env that is not hit, stay as without injection."""
        import jax
        import jax.numpy as jnp

        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(reset_key, _INJECTION_STREAM)
        hit = jax.vmap(jax.random.uniform)(keys) < self.nan_injection_rate

        def poison(leaf):
            if not jnp.issubdtype(leaf.dtype, jnp.floating):
                return leaf
            return jnp.where(hit.reshape(hit.shape + (1,) * (leaf.ndim - 1)), jnp.nan, leaf).astype(leaf.dtype)

        return state.replace(obs=jax.tree.map(poison, state.obs))

    def _physics_step(self, env_state, actions):
        """One agent step: ``action_repeat`` Playground steps with the same action, rewards summed."""
        import jax
        import jax.numpy as jnp

        first = self._as_step_types(self._physics_step_batch(env_state, actions))
        if self.action_repeat == 1:
            return first

        def repeat(state, _):
            state = self._as_step_types(self._physics_step_batch(state, actions))
            return state, (state.reward, state.done)

        last, (rewards, dones) = jax.lax.scan(repeat, first, length=self.action_repeat - 1)
        # Like Playground's brax wrapper the env keeps stepping after a mid-repeat termination; the
        # agent step counts as terminated if any of its physics steps was.
        return last.replace(
            reward=first.reward + rewards.sum(axis=0), done=jnp.maximum(first.done, dones.max(axis=0))
        )

    def _step_all(self, carry: _Carry, actions):
        import jax
        import jax.numpy as jnp

        self._step_trace_count[0] += 1
        stepped = self._physics_step(carry.env_state, jnp.clip(actions, -1.0, 1.0))
        if self.nan_injection_rate > 0:  # traced only when asked for: the plain step is unchanged
            stepped = self._inject_nan(stepped, carry.reset_key)
        # envs.base, "Non-finite steps": a broken env terminates with reward 0 and is reset below;
        # its final observation becomes that reset's. jnp.where, not arithmetic: 0 * NaN is NaN.
        healthy = self._healthy(stepped)
        rewards = jnp.where(healthy, stepped.reward, 0.0).astype(jnp.float32)

        episode_steps = carry.episode_steps + 1
        episode_return = carry.episode_return + rewards
        terminated = (stepped.done > 0.5) | ~healthy
        reached_limit = episode_steps >= self.max_episode_length
        dones = terminated | reached_limit
        time_outs = reached_limit & ~terminated

        # Every env computes a fresh reset (vmap has no per-env branches); finished envs take it.
        key_pairs = jax.vmap(jax.random.split)(carry.reset_key)
        fresh = self._as_step_types(self._reset_batch(key_pairs[:, 0]))

        def where(envs):
            def select(reset_leaf, stepped_leaf):
                mask = envs.reshape(envs.shape + (1,) * (stepped_leaf.ndim - 1))
                return jnp.where(mask, reset_leaf, stepped_leaf)

            return select

        next_state = jax.tree.map(where(dones), fresh, stepped)
        nonfinite_resets = carry.nonfinite_resets + jnp.sum(~healthy, dtype=jnp.int32)
        next_carry = _Carry(
            env_state=next_state,
            reset_key=key_pairs[:, 1],
            episode_steps=jnp.where(dones, 0, episode_steps),
            episode_return=jnp.where(dones, 0.0, episode_return),
            nonfinite_resets=nonfinite_resets,
        )
        if self.metric_names:
            metrics = jnp.stack(
                [stepped.metrics[key].astype(jnp.float32) for key in self.metric_names], axis=1
            )
            metrics = jnp.where(healthy[:, None], metrics, 0.0)
        else:
            metrics = jnp.zeros((self.num_envs, 0), jnp.float32)
        output = _StepOutput(
            obs=self._split_obs(next_state.obs),
            final_obs=self._split_obs(jax.tree.map(where(~healthy), fresh.obs, stepped.obs)),
            rewards=rewards,
            dones=dones,
            time_outs=time_outs,
            episode_return=episode_return,
            episode_length=episode_steps,
            metrics=metrics,
            nonfinite_resets=nonfinite_resets.astype(jnp.float32),
        )
        return next_carry, output

    # --- torch side ---

    def _observations_to_torch(self, obs: _Observations) -> tuple[torch.Tensor, torch.Tensor]:
        actor = torch.from_dlpack(obs.actor)
        critic = torch.from_dlpack(obs.critic) if self.asymmetric_obs else actor
        return actor, critic

    @property
    def env_state(self):
        """Playground's batched state of the current step (after automatic resets)."""
        if self._carry is None:
            raise RuntimeError("call reset() first")
        return self._carry.env_state

    def reset(self) -> tuple[torch.Tensor, torch.Tensor]:
        previous = self._carry
        if self._step_trace_count[0] == 0 and previous is None:  # before the compile, not after: it is slow
            import jax

            cache = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
            print(f"{self.name}: compiling {self.num_envs} envs' reset and step with JAX, or loading them from "
                  f"{cache or 'nowhere (the compilation cache is off)'}: a humanoid's first compile on a "
                  "machine takes minutes", flush=True)
        self._env_key, self._carry, obs = self._jitted_reset(self._env_key)
        if previous is not None:  # the count runs over resets (the same array type: no new compile)
            self._carry = self._carry._replace(nonfinite_resets=previous.nonfinite_resets)
        return self._observations_to_torch(obs)

    def step(self, actions: torch.Tensor):
        import jax

        if self._carry is None:
            raise RuntimeError("call reset() before step()")
        self.check_actions(actions)  # before the jitted step, which would trace the wrong shape
        # A private contiguous copy, so that the caller changing its tensor in place cannot race
        # JAX reading it asynchronously.
        actions = actions.detach().to(device=self.device, dtype=torch.float32)
        actions = actions.clone(memory_format=torch.contiguous_format)
        self._carry, out = self._jitted_step(self._carry, jax.dlpack.from_dlpack(actions))
        obs, critic_obs = self._observations_to_torch(out.obs)
        final_obs, final_critic_obs = self._observations_to_torch(out.final_obs)
        metrics = torch.from_dlpack(out.metrics)
        infos = {
            "critic_obs": critic_obs,
            "time_outs": torch.from_dlpack(out.time_outs),
            "final_obs": final_obs,
            "final_critic_obs": final_critic_obs,
            "episode_return": torch.from_dlpack(out.episode_return),
            "episode_length": torch.from_dlpack(out.episode_length).long(),  # JAX has no int64 here
            "log": {key: metrics[:, column] for column, key in enumerate(self.metric_names)}
            | {"nonfinite_resets": torch.from_dlpack(out.nonfinite_resets)},
        }
        return obs, torch.from_dlpack(out.rewards), torch.from_dlpack(out.dones), infos

    def render(self) -> np.ndarray:
        import jax
        import mujoco

        model = self.playground_env.mj_model  # nominal model: randomised parameters don't show
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(model, height=240, width=320)
            except Exception as error:  # mujoco raises FatalError (or others) without an OpenGL backend
                message = str(error).splitlines()[0] if str(error) else type(error).__name__
                raise NotImplementedError(
                    f"no OpenGL backend for MuJoCo rendering (try MUJOCO_GL=egl): {message}"
                ) from None
        physics = self.env_state.data
        qpos, qvel, mocap_pos, mocap_quat = jax.device_get(
            (physics.qpos[0], physics.qvel[0], physics.mocap_pos[0], physics.mocap_quat[0])
        )
        data = mujoco.MjData(model)
        data.qpos, data.qvel = qpos, qvel
        if model.nmocap:
            data.mocap_pos, data.mocap_quat = mocap_pos, mocap_quat
        mujoco.mj_forward(model, data)
        camera = "track" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0 else -1
        self._renderer.update_scene(data, camera=camera)
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    def close(self) -> None:
        self._carry = None  # frees the batched state's device memory
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
