"""Export a checkpoint's policy as one file that needs no training code: ONNX or TorchScript.

    python scripts/export_policy.py runs/RUN/checkpoints/final.pt                # -> final.onnx
    python scripts/export_policy.py CHECKPOINT --format torchscript --out policy.pt
    python scripts/export_policy.py CHECKPOINT --menagerie-path ~/mujoco_menagerie  # a T1/G1 run

The exported file is a function from the raw actor observation, exactly as the env gives it
(float32 [batch, num_obs]), to the action in [-1, 1] (float32 [batch, num_actions]), with the
observation normaliser of training folded in (when the run had --obs-normalization):

- fast_td3.py: the deterministic actor, tanh(MLP(obs)).
- fast_sac.py: the deterministic action tanh(mean(obs)) of the squashed Gaussian.
- ppo_baseline.py: the Gaussian's mean, clamped to [-1, 1] as the script's act() clamps it.

Beside it, FILE.json (the same JSON is also inside the file: ONNX metadata "policy.json",
TorchScript extra file "policy.json") tells how to drive it: task, observation layout and size,
action size, scale and mapping onto the robot (default joint positions, for Playground
locomotion tasks ctrl = default + action * action_scale), control period, and the checkpoint's
counters and config. The env is built once (one copy, on the CPU) to read these and to check the
policy's sizes against it; the checkpoint's env options are used, with --menagerie-path taking
the place of a Menagerie path that does not exist here. Nothing is written when any of this fails.

Running an exported file needs only onnxruntime (or torch for TorchScript):

    import numpy as np, onnxruntime
    session = onnxruntime.InferenceSession("final.onnx")
    action = session.run(["action"], {"obs": obs[None].astype(np.float32)})[0][0]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python scripts/export_policy.py`: this checkout's modules
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

FORMATS = {"onnx": ".onnx", "torchscript": ".pt"}
METADATA_NAME = "policy.json"
INPUT_NAME, OUTPUT_NAME = "obs", "action"


class ExportError(ValueError):
    """Bad input (an unreadable checkpoint, an env that cannot be built, sizes that do not match);
    the message names the problem and the fix."""


# ----------------------------------------------------------------------------------------------
# The coupling with each algorithm script: one small function per script, from a checkpoint's
# config and agent state_dict ("modules") to the deterministic policy on *normalised*
# observations and the script's observation normaliser class. Everything else here only uses the
# checkpoint keys "algorithm", "config", "agent" (with "modules") and "counters".
# ----------------------------------------------------------------------------------------------


def _sub_state(modules: dict, prefix: str) -> dict:
    return {key[len(prefix):]: value for key, value in modules.items() if key.startswith(prefix)}


class _SacDeterministic(nn.Module):
    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.deterministic(obs)


class _PpoMean(nn.Module):
    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs).float().clamp(-1.0, 1.0)  # as PPO.act


def _fast_td3_policy(config: dict, modules: dict) -> tuple[nn.Module, type, str]:
    import fast_td3

    hidden = tuple(config["actor_hidden_dims"])
    num_obs = modules["actor.0.weight"].shape[1]  # the Actor is an nn.Sequential: Linear, ReLU, ..., Linear, Tanh
    num_actions = modules[f"actor.{2 * len(hidden)}.bias"].shape[0]
    actor = fast_td3.Actor(num_obs, num_actions, hidden, config["actor_init_scale"])
    actor.load_state_dict(_sub_state(modules, "actor."))
    return actor, fast_td3.RunningNorm, "deterministic actor tanh(MLP(obs)) of fast_td3.py"


def _fast_sac_policy(config: dict, modules: dict) -> tuple[nn.Module, type, str]:
    import fast_sac

    num_obs = modules["actor.trunk.0.weight"].shape[1]
    num_actions = modules["actor.mean_head.bias"].shape[0]
    actor = fast_sac.Actor(num_obs, num_actions, tuple(config["actor_hidden_dims"]), config["actor_init_scale"],
                           config["log_std_min"], config["log_std_max"])
    actor.load_state_dict(_sub_state(modules, "actor."))
    return _SacDeterministic(actor), fast_sac.RunningNorm, "deterministic action tanh(mean(obs)) of fast_sac.py"


def _ppo_policy(config: dict, modules: dict) -> tuple[nn.Module, type, str]:
    import ppo_baseline

    num_obs = modules["actor.net.0.weight"].shape[1]
    num_actions = modules["actor.log_std"].shape[0]
    actor = ppo_baseline.Actor(num_obs, num_actions, tuple(config["actor_hidden_dims"]), config["activation"],
                               config["init_noise_std"])
    actor.load_state_dict(_sub_state(modules, "actor."))
    return _PpoMean(actor), ppo_baseline.RunningNorm, "Gaussian mean of ppo_baseline.py, clamped to [-1, 1]"


POLICY_BUILDERS = {"fast_td3": _fast_td3_policy, "fast_sac": _fast_sac_policy, "ppo_baseline": _ppo_policy}
# env steps of a checkpoint's counters (fast_td3.py counts them; the others count iterations)
ENV_STEPS = {
    "fast_td3": lambda counters, config: counters["env_steps"],
    "fast_sac": lambda counters, config: counters["iteration"] * config["num_envs"],
    "ppo_baseline": lambda counters, config: counters["iteration"] * config["num_envs"] * config["num_steps_per_env"],
}
WRITERS = {tag: f"{tag}.py" for tag in POLICY_BUILDERS}  # a checkpoint's tag names the script that wrote it


class DeployedPolicy(nn.Module):
    """Raw observation -> action in [-1, 1]: the training normaliser (if any), then the policy."""

    def __init__(self, obs_norm: nn.Module | None, policy: nn.Module, num_obs: int, num_actions: int):
        super().__init__()
        self.obs_norm = obs_norm
        self.policy = policy
        self.num_obs, self.num_actions = num_obs, num_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.obs_norm is not None:
            obs = self.obs_norm(obs)
        return self.policy(obs)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint dict, or ExportError naming what is wrong with the file."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise ExportError(f"no such checkpoint: {path}; pass a file from <run>/checkpoints/") from None
    except Exception as error:
        raise ExportError(f"cannot read checkpoint {path} ({error}); pass a file from <run>/checkpoints/ "
                          "written by fast_td3.py, fast_sac.py or ppo_baseline.py") from None
    tag = checkpoint.get("algorithm") if isinstance(checkpoint, dict) else None
    if tag not in POLICY_BUILDERS:
        raise ExportError(f"{path} is not a checkpoint of fast_td3.py, fast_sac.py or ppo_baseline.py "
                          f"(its algorithm tag is {tag!r}); pass a file from <run>/checkpoints/")
    broken = [key for key in ("config", "agent", "counters") if not isinstance(checkpoint.get(key), dict)]
    if not broken and not isinstance(checkpoint["agent"].get("modules"), dict):
        broken = ["agent.modules"]
    if broken:
        raise ExportError(f"{path} is not a complete {WRITERS[tag]} checkpoint (no {', '.join(broken)}); "
                          "pass a file from <run>/checkpoints/")
    return checkpoint


def policy_of(checkpoint: dict, source: str = "the checkpoint") -> tuple[DeployedPolicy, dict]:
    """The deployable module of a checkpoint (eval mode, no gradients) and what it is."""
    tag, config, modules = checkpoint["algorithm"], checkpoint["config"], checkpoint["agent"]["modules"]
    try:
        policy, norm_class, description = POLICY_BUILDERS[tag](config, modules)
    except (KeyError, RuntimeError, TypeError) as error:  # a state_dict or config of another layout
        raise ExportError(f"{source}'s actor does not fit today's {WRITERS[tag]} Actor ({type(error).__name__}: "
                          f"{str(error).splitlines()[0]}); export it with the version of this repository "
                          "that wrote it") from None
    num_obs = int(modules["obs_norm.mean"].shape[0])
    num_actions = int(policy(torch.zeros(1, num_obs)).shape[1])
    if "obs_normalization" not in config:
        raise ExportError(f"{source}'s config has no obs_normalization; pass a checkpoint of this repository")
    obs_norm = None
    if config["obs_normalization"]:
        obs_norm = norm_class(num_obs)
        obs_norm.load_state_dict(_sub_state(modules, "obs_norm."))
    module = DeployedPolicy(obs_norm, policy, num_obs, num_actions).eval().requires_grad_(False)
    info = {
        "algorithm": tag,
        "policy": description,
        "normalizer": (f"folded in: (obs - mean) / (sqrt(var) + {obs_norm.eps}), the running statistics of "
                       f"{float(obs_norm.count):.0f} training observations" if obs_norm is not None
                       else "none (the run had --no-obs-normalization)"),
        "num_obs": num_obs,
        "num_actions": num_actions,
    }
    return module, info


# ----------------------------------------------------------------------------------------------
# What the env tells about driving the policy
# ----------------------------------------------------------------------------------------------


def env_options(config: dict, menagerie_path: str | None, suite: str) -> dict:
    """make_env options of the checkpoint's run: its env options, a Menagerie path that exists here
    (``menagerie_path`` first, then the run's own, else $MENAGERIE_PATH) and one worker. The physics
    backend and domain randomisation are left at their defaults: what is read from the env (sizes,
    default pose, action scale, control period) does not depend on them, and a run on MuJoCo Warp
    would otherwise need a GPU to be exported."""
    from envs import NEUTRAL_OPTIONS

    options = {key: config.get(key, neutral) for key, neutral in NEUTRAL_OPTIONS.items()}
    options.update(physics_impl=NEUTRAL_OPTIONS["physics_impl"], domain_randomization=False)
    saved = options["menagerie_path"]
    options["menagerie_path"] = menagerie_path if menagerie_path is not None else (
        saved if saved is not None and Path(saved).expanduser().is_dir() else None)
    options["num_workers"] = None if suite == "playground" else 1
    return options


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda item: item.tolist() if hasattr(item, "tolist") else str(item)))


def env_facts(env, task: str, suite: str) -> dict:
    """Observation layout, action mapping, default joint positions and control period of ``env``."""
    facts: dict[str, Any] = {"observation_layout": None, "action_scale": None, "action_mapping": None,
                             "joint_names": None, "default_joint_positions": None,
                             "control_period_s": None, "sim_dt": None, "n_substeps": None}
    if suite == "playground":
        import mujoco

        task_env = env.playground_env
        config = task_env._config
        facts["control_period_s"] = float(task_env.dt) * getattr(env, "action_repeat", 1)
        facts["sim_dt"] = float(task_env.sim_dt)
        facts["n_substeps"] = int(task_env.n_substeps)
        if "action_scale" in config:
            facts["action_scale"] = float(config.action_scale)
        model = task_env.mj_model
        joints = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
        facts["joint_names"] = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
        if hasattr(task_env, "_default_pose"):
            facts["default_joint_positions"] = np.asarray(task_env._default_pose, dtype=float).tolist()
            if facts["action_scale"] is not None:
                facts["action_mapping"] = ("position targets: ctrl = default_joint_positions + action * action_scale, "
                                           f"held for n_substeps = {facts['n_substeps']} physics steps of sim_dt")
    else:
        low, high = env.action_low.tolist(), env.action_high.tolist()
        facts["action_mapping"] = "env action = low + (action + 1) / 2 * (high - low)"
        facts["action_low"], facts["action_high"] = low, high
        facts["control_period_s"] = _gym_control_period(env)
    if task == "T1JoystickFlatTerrain":
        from envs.sim2sim_t1 import OBS_LAYOUT

        facts["observation_layout"] = layout_entries(OBS_LAYOUT)
    if task in KNOWN_LAYOUTS:
        facts["observation_layout"] = layout_entries(KNOWN_LAYOUTS[task])
    return facts


def layout_entries(layout) -> list[dict[str, Any]]:
    """[{name, start, size}] of a layout given as (name, size) pairs."""
    entries, start = [], 0
    for name, size in layout:
        entries.append({"name": name, "start": start, "size": size})
        start += size
    return entries


def _gym_control_period(env) -> float | None:
    """The env step in seconds: the gymnasium env's ``dt`` (MuJoCo envs, Pendulum), else 1 / its
    metadata's render_fps (gymnasium's convention for MuJoCo envs); None where it has neither."""
    with contextlib.suppress(Exception):  # the in-process DummyVecEnv of one worker
        unwrapped = env.envs.envs[0].unwrapped
        if getattr(unwrapped, "dt", None):
            return float(unwrapped.dt)
        fps = unwrapped.metadata.get("render_fps")
        return 1.0 / float(fps) if fps else None
    return None


# The observation layouts this file can tell, as (name, size) pairs.
KNOWN_LAYOUTS = {"Pendulum-v1": (("cos_theta", 1), ("sin_theta", 1), ("theta_dot", 1))}


def build_env(task: str, config: dict, menagerie_path: str | None, render: bool = False, num_envs: int = 1,
              seed: int = 0, action: str = "export", source: str = "the checkpoint"):
    """make_env of the checkpoint's task and options, or ExportError saying why it cannot be built."""
    from envs import EnvError, make_env, resolve_env

    note = ""
    try:
        canonical, suite = resolve_env(task)
        options = env_options(config, menagerie_path, suite)
        saved = config.get("menagerie_path")
        if saved is not None and options["menagerie_path"] is None:
            note = f" (the run's --menagerie-path {saved} does not exist here)"
        return make_env(canonical, num_envs, seed, "cpu", render=render, **options), canonical, suite
    except EnvError as error:
        raise ExportError(f"cannot {action} {source}: its env {task} cannot be built here{note}: {error}") from None


def check_sizes(env, task: str, num_obs: int, num_actions: int, source: str, hint: str) -> None:
    if (env.num_obs, env.num_actions) != (num_obs, num_actions):
        raise ExportError(f"{source} takes {num_obs} observations and gives {num_actions} actions, but {task} has "
                          f"{env.num_obs} observations and {env.num_actions} actions; {hint}")


def metadata_of(checkpoint: dict, info: dict, task: str, suite: str, facts: dict, fmt: str, file_name: str,
                checkpoint_path: str) -> dict:
    counters = checkpoint["counters"]
    try:
        step = int(ENV_STEPS[info["algorithm"]](counters, checkpoint["config"]))
    except (KeyError, TypeError):  # counters of another layout: the sidecar still has them all
        step = None
    layout = facts.pop("observation_layout")
    action = {"size": info["num_actions"], "range": [-1.0, 1.0], "scale": facts.pop("action_scale"),
              "mapping": facts.pop("action_mapping")}
    for key in ("action_low", "action_high"):
        if key in facts:
            action[key[len("action_"):]] = facts.pop(key)
    return _jsonable({
        "format": fmt,
        "file": file_name,
        "input": {"name": INPUT_NAME, "shape": ["batch", info["num_obs"]], "dtype": "float32"},
        "output": {"name": OUTPUT_NAME, "shape": ["batch", info["num_actions"]], "dtype": "float32"},
        "exported_from": str(Path(checkpoint_path).resolve()),
        "algorithm": info["algorithm"],
        "policy": info["policy"],
        "task": task,
        "suite": suite,
        "observation": {"size": info["num_obs"], "layout": layout, "normalizer": info["normalizer"]},
        "action": action,
        **facts,
        "step": step,
        "counters": counters,
        "config": checkpoint["config"],
    })


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def _write_onnx(module: DeployedPolicy, path: Path, metadata: dict) -> None:
    try:
        import onnx
    except ImportError:
        raise ExportError("--format onnx needs onnx and onnxruntime: pip install -e '.[deploy]' "
                          "(or pass --format torchscript)") from None
    example = torch.zeros(2, module.num_obs)
    buffer = io.BytesIO()
    with warnings_quiet():
        torch.onnx.export(module, (example,), buffer, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}}, dynamo=False)
    model = onnx.load_from_string(buffer.getvalue())
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_NAME, json.dumps(metadata)
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())


def _write_torchscript(module: DeployedPolicy, path: Path, metadata: dict) -> None:
    with warnings_quiet():
        traced = torch.jit.trace(module, torch.zeros(2, module.num_obs), check_trace=False)
    torch.jit.save(traced, str(path), _extra_files={METADATA_NAME: json.dumps(metadata)})


@contextlib.contextmanager
def warnings_quiet():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def export(checkpoint_path: str | os.PathLike, fmt: str = "onnx", out: str | os.PathLike | None = None,
           menagerie_path: str | None = None) -> dict:
    """Writes the policy file and its FILE.json; returns the metadata. Raises ExportError (nothing
    written) for bad input."""
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    checkpoint = read_checkpoint(checkpoint_path)
    source = str(checkpoint_path)
    module, info = policy_of(checkpoint, source)
    task = str(checkpoint["config"].get("env", ""))
    env, canonical, suite = build_env(task, checkpoint["config"], menagerie_path, source=source)
    try:
        check_sizes(env, canonical, info["num_obs"], info["num_actions"], source,
                    "the env built here is not the one it was trained in (another version of its suite?); "
                    "export it with the versions it was trained with")
        facts = env_facts(env, canonical, suite)
    finally:
        env.close()
    path = Path(out) if out is not None else Path(checkpoint_path).with_suffix(FORMATS[fmt])
    if fmt == "torchscript" and out is None:
        path = path.with_name(path.stem + "_policy.pt")  # not over the checkpoint itself
    if path.resolve() == Path(checkpoint_path).resolve():
        raise ExportError(f"--out {path} is the checkpoint itself; pass another file name")
    sidecar = path.with_name(path.name + ".json")
    metadata = metadata_of(checkpoint, info, canonical, suite, facts, fmt, path.name, source)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp, tmp_sidecar = path.with_name(path.name + ".tmp"), sidecar.with_name(sidecar.name + ".tmp")
    try:
        (_write_onnx if fmt == "onnx" else _write_torchscript)(module, tmp, metadata)
        tmp_sidecar.write_text(json.dumps(metadata, indent=2) + "\n")
        os.replace(tmp, path)
        os.replace(tmp_sidecar, sidecar)
    finally:
        for leftover in (tmp, tmp_sidecar):
            leftover.unlink(missing_ok=True)
    return metadata


# ----------------------------------------------------------------------------------------------
# Loading any policy file (for play.py and sim2sim.py)
# ----------------------------------------------------------------------------------------------


@dataclass
class LoadedPolicy:
    """A policy file of any kind as a numpy function: float32 [batch, num_obs] -> [batch, num_actions]."""

    kind: str  # checkpoint, onnx or torchscript
    num_obs: int
    num_actions: int
    task: str | None
    metadata: dict  # the embedded JSON (exported files) or {"config": ..., "counters": ...} (checkpoints)
    run: Any

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.run(np.asarray(obs, dtype=np.float32).reshape(-1, self.num_obs))


def _is_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any("/code/" in name for name in archive.namelist())


def load_policy(path: str | os.PathLike) -> LoadedPolicy:
    """A checkpoint, an exported .onnx or an exported TorchScript .pt, as a LoadedPolicy."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"no such policy file: {path}; pass a checkpoint, an .onnx or a TorchScript .pt")
    if path.suffix == ".onnx":
        try:
            import onnxruntime
        except ImportError:
            raise ExportError("running an .onnx policy needs onnxruntime: pip install -e '.[deploy]'") from None
        try:
            session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as error:
            raise ExportError(f"cannot read {path} as ONNX ({str(error).splitlines()[0]}); pass a file written "
                              "by scripts/export_policy.py") from None
        metadata = json.loads(session.get_modelmeta().custom_metadata_map.get(METADATA_NAME, "{}"))
        shape_in, shape_out = session.get_inputs()[0].shape, session.get_outputs()[0].shape
        name_in = session.get_inputs()[0].name
        return LoadedPolicy("onnx", int(shape_in[-1]), int(shape_out[-1]), metadata.get("task"), metadata,
                            lambda obs: session.run(None, {name_in: obs})[0])
    if _is_torchscript(path):
        extra = {METADATA_NAME: ""}
        with warnings_quiet():  # torch 2.10+ calls TorchScript deprecated; it is what the issue asks for
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        metadata = json.loads(extra[METADATA_NAME] or "{}")
        num_obs = metadata.get("observation", {}).get("size")
        if num_obs is None:
            raise ExportError(f"{path} has no {METADATA_NAME} inside; export it with scripts/export_policy.py")

        def run_script(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return module(torch.from_numpy(obs)).numpy()

        return LoadedPolicy("torchscript", int(num_obs), int(metadata["action"]["size"]), metadata.get("task"),
                            metadata, run_script)
    checkpoint = read_checkpoint(path)
    module, info = policy_of(checkpoint, str(path))

    def run_module(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return module(torch.from_numpy(obs)).numpy()

    return LoadedPolicy("checkpoint", info["num_obs"], info["num_actions"], checkpoint["config"].get("env"),
                        {"config": checkpoint["config"], "counters": checkpoint["counters"], **info}, run_module)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="export_policy.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a checkpoint of fast_td3.py, fast_sac.py or ppo_baseline.py")
    parser.add_argument("--format", choices=sorted(FORMATS), default="onnx")
    parser.add_argument("--out", help="the policy file (default: beside the checkpoint, CHECKPOINT.onnx or "
                                      "CHECKPOINT_policy.pt); its sidecar is OUT.json")
    parser.add_argument("--menagerie-path", help="MuJoCo Menagerie checkout for robot models, where the run's "
                                                 "own does not exist here (default: $MENAGERIE_PATH)")
    args = parser.parse_args(argv)
    try:
        metadata = export(args.checkpoint, args.format, args.out, args.menagerie_path)
    except ExportError as error:
        print(f"export_policy.py: error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    written = out or Path(args.checkpoint).with_name(metadata["file"])
    print(f"wrote {written} ({metadata['format']}: {metadata['observation']['size']} observations -> "
          f"{metadata['action']['size']} actions in [-1, 1], {metadata['task']}, step {metadata['step']}) "
          f"and {written}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
