"""scripts/export_policy.py and scripts/play.py: the exported ONNX and TorchScript policies compute what
each script's own agent computes (normaliser included), the sidecar round-trips, play.py runs them,
and bad input gets one message naming the fix, with nothing written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

import fast_sac
import fast_td3
import ppo_baseline

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import export_policy  # noqa: E402
import play  # noqa: E402

NETS = ["--device", "cpu", "--actor-hidden-dims", "16", "16", "--critic-hidden-dims", "16", "--num-workers", "1"]
OFF_POLICY = [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--batch-size", "32", "--num-atoms", "11",
              "--buffer-size", "500", "--num-updates", "1"]
PPO = [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--num-steps-per-env", "8", "--num-minibatches", "2",
       "--num-epochs", "1"]
# (module, its tiny flags, total steps, the agent class)
SCRIPTS = {"fast_td3": (fast_td3, OFF_POLICY, 8, "FastTD3"), "fast_sac": (fast_sac, OFF_POLICY, 8, "FastSAC"),
           "ppo": (ppo_baseline, PPO, 16, "PPO")}
OBS_MEAN = torch.tensor([0.3, -0.2, 1.5])
OBS_STD = torch.tensor([0.5, 2.0, 3.0])


def agent_of(name: str, checkpoint: dict):
    """The script's own agent, loaded from the checkpoint: the reference the exports must match."""
    module, _, _, agent_class = SCRIPTS[name]
    agent = getattr(module, agent_class)(module.Args(**checkpoint["config"]), 3, 3, 1, "cpu")
    agent.load_full_state(checkpoint["agent"])
    return agent


def reference_actions(name: str, checkpoint: dict, obs: torch.Tensor) -> np.ndarray:
    agent = agent_of(name, checkpoint)
    return agent.act(agent.normalize(obs, obs)[0]).numpy()


def non_trivial(checkpoint: dict, seed: int) -> dict:
    """The checkpoint with normaliser statistics far from (0, 1) and actor weights large enough that the
    actions spread over [-1, 1] (a briefly trained actor still outputs near-zero actions)."""
    generator = torch.Generator().manual_seed(seed)
    modules = checkpoint["agent"]["modules"]
    modules["obs_norm.mean"] = OBS_MEAN.clone()
    modules["obs_norm.var"] = OBS_STD.clone() ** 2
    modules["obs_norm.count"] = torch.tensor(1234.0)
    for key, value in modules.items():
        if key.startswith("actor.") and key.endswith("weight"):
            modules[key] = torch.randn(value.shape, generator=generator) * 1.5 / value.shape[1] ** 0.5
    return checkpoint


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """One short Pendulum-v1 run of each script, its final.pt made non-trivial (see non_trivial)."""
    paths = {}
    for seed, (name, (module, tiny, steps, _)) in enumerate(SCRIPTS.items()):
        out = tmp_path_factory.mktemp(name)
        module.main(["--env", "Pendulum-v1", "--total-steps", str(steps), "--out", str(out), "--log-interval", "2",
                     "--eval-interval", "0", "--save-interval", "100", *tiny])
        path = out / "checkpoints" / "final.pt"
        torch.save(non_trivial(torch.load(path, weights_only=False), seed), path)
        paths[name] = path
    return paths


def observations(count: int = 1000) -> torch.Tensor:
    generator = torch.Generator().manual_seed(7)
    return OBS_MEAN + torch.randn(count, 3, generator=generator) * OBS_STD * 1.5


def run_exported(path: Path, fmt: str, obs: torch.Tensor) -> np.ndarray:
    if fmt == "onnx":
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return session.run(["action"], {"obs": obs.numpy()})[0]
    with torch.no_grad():
        return torch.jit.load(str(path))(obs).numpy()


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize("name", list(SCRIPTS))
def test_the_exported_policy_computes_the_scripts_own_actions(checkpoints, tmp_path, name, fmt):
    out = tmp_path / f"policy{export_policy.FORMATS[fmt]}"
    export_policy.export(checkpoints[name], fmt, out)
    obs = observations()
    expected = reference_actions(name, torch.load(checkpoints[name], weights_only=False), obs)
    actions = run_exported(out, fmt, obs)
    assert actions.shape == (1000, 1) and actions.dtype == np.float32
    assert np.abs(actions - expected).max() <= 1e-5
    # not a vacuous match: the actions spread over [-1, 1] and the normaliser matters
    assert actions.min() >= -1.0 and actions.max() <= 1.0 and actions.std() > 0.2
    agent = agent_of(name, torch.load(checkpoints[name], weights_only=False))
    assert np.abs(agent.act(obs).numpy() - expected).max() > 0.05


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_without_obs_normalization_no_normaliser_is_folded_in(checkpoints, tmp_path, name):
    checkpoint = torch.load(checkpoints[name], weights_only=False)
    checkpoint["config"]["obs_normalization"] = False  # its statistics stay in the state_dict, unused
    source = tmp_path / "raw.pt"
    torch.save(checkpoint, source)
    metadata = export_policy.export(source, "onnx", tmp_path / "raw.onnx")
    obs = observations()
    actions = run_exported(tmp_path / "raw.onnx", "onnx", obs)
    assert np.abs(actions - reference_actions(name, checkpoint, obs)).max() <= 1e-5
    assert metadata["observation"]["normalizer"] == "none (the run had --no-obs-normalization)"


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_the_sidecar_round_trips(checkpoints, tmp_path, fmt):
    checkpoint = torch.load(checkpoints["ppo"], weights_only=False)
    out = tmp_path / f"policy{export_policy.FORMATS[fmt]}"
    metadata = export_policy.export(checkpoints["ppo"], fmt, out)
    sidecar = json.loads(Path(f"{out}.json").read_text())
    assert sidecar == metadata
    if fmt == "onnx":
        embedded = {p.key: p.value for p in onnx.load(str(out)).metadata_props}[export_policy.METADATA_NAME]
    else:
        extra = {export_policy.METADATA_NAME: ""}
        torch.jit.load(str(out), _extra_files=extra)
        embedded = extra[export_policy.METADATA_NAME]
    assert json.loads(embedded) == sidecar
    assert export_policy.load_policy(out).metadata == sidecar
    # the config comes back as the script's Args, the counters and step as saved
    config = {key: tuple(value) if isinstance(value, list) else value for key, value in sidecar["config"].items()}
    assert ppo_baseline.Args(**config) == ppo_baseline.Args(**checkpoint["config"])
    assert sidecar["counters"] == checkpoint["counters"]
    assert sidecar["step"] == checkpoint["counters"]["iteration"] * 2 * 8  # iterations x envs x steps per env
    assert (sidecar["format"], sidecar["file"], sidecar["algorithm"], sidecar["task"]) == (
        fmt, out.name, "ppo_baseline", "Pendulum-v1")
    assert sidecar["observation"]["size"] == 3 and sidecar["action"]["size"] == 1
    assert [entry["name"] for entry in sidecar["observation"]["layout"]] == ["cos_theta", "sin_theta", "theta_dot"]
    assert sidecar["observation"]["normalizer"].startswith("folded in: (obs - mean) / (sqrt(var) + 0.01)")
    assert (sidecar["action"]["low"], sidecar["action"]["high"], sidecar["control_period_s"]) == ([-2.0], [2.0], 0.05)
    assert sidecar["default_joint_positions"] is None  # a gymnasium task has none to tell


def test_the_default_output_sits_beside_the_checkpoint(checkpoints, capsys):
    assert export_policy.main([str(checkpoints["fast_td3"]), "--format", "torchscript"]) == 0
    written = checkpoints["fast_td3"].with_name("final_policy.pt")
    assert written.is_file() and Path(f"{written}.json").is_file()
    assert f"wrote {written} (torchscript: 3 observations -> 1 actions in [-1, 1], Pendulum-v1, step 8)" \
        in capsys.readouterr().out


def test_play_runs_an_exported_pendulum_policy(checkpoints, tmp_path, capsys):
    export_policy.export(checkpoints["fast_sac"], "onnx", tmp_path / "pendulum.onnx")
    video = tmp_path / "pendulum.mp4"
    assert play.main([str(tmp_path / "pendulum.onnx"), "--env", "Pendulum-v1", "--episodes", "3", "--num-envs", "2",
                      "--video", str(video)]) == 0
    lines = capsys.readouterr().out.splitlines()
    episodes = [line for line in lines if line.startswith("episode ")]
    assert [line.split(":")[0] for line in episodes] == ["episode 1", "episode 2", "episode 3"]
    assert all(line.endswith("length 200") for line in episodes)  # Pendulum's episodes last 200 steps
    returns = [float(line.split("return ")[1].split(",")[0]) for line in episodes]
    assert f"mean over 3 episodes: return {np.mean(returns):.2f}, length 200.0" in lines
    # without a renderer (Pendulum's needs pygame) one line says why and the episodes still ran
    assert video.is_file() or any(line.startswith("video skipped: ") for line in lines)


def test_play_runs_a_checkpoint_itself(checkpoints, capsys):
    result = play.play(str(checkpoints["fast_td3"]), "Pendulum-v1", episodes=1)
    exported = export_policy.load_policy(checkpoints["fast_td3"])
    assert exported.kind == "checkpoint" and result["lengths"] == [200]


@pytest.fixture(scope="module")
def hblike_policy(tmp_path_factory, menagerie_path) -> Path:
    """A (random) FastTD3 policy for HBLike-H1Walk-v0, saved by fast_td3.save_checkpoint and exported."""
    folder = tmp_path_factory.mktemp("hblike")
    args, _ = fast_td3.parse_args(["--env", "HBLike-H1Walk-v0", "--menagerie-path", str(menagerie_path),
                                   *OFF_POLICY])
    from envs import make_env

    env = make_env("HBLike-H1Walk-v0", 1, 0, "cpu", menagerie_path=str(menagerie_path), num_workers=1)
    sizes = env.num_obs, env.num_critic_obs, env.num_actions
    env.close()
    agent = fast_td3.FastTD3(args, *sizes, "cpu")
    agent.obs_norm.update(torch.randn(64, sizes[0]) * 2 + 1)
    checkpoint = folder / "checkpoints" / "step_0.pt"
    fast_td3.save_checkpoint(checkpoint, agent, args, {"iteration": 0, "env_steps": 0, "updates": 0,
                                                       "wall_time_s": 0.0})
    export_policy.export(checkpoint, "torchscript", folder / "h1.pt")
    return folder / "h1.pt"


def test_play_runs_an_exported_hblike_policy_and_records_it(hblike_policy, tmp_path, menagerie_path):
    video = tmp_path / "h1.mp4"
    # a process of its own: MuJoCo picks its OpenGL backend (EGL here, headless) when first imported
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "play.py"), str(hblike_policy), "--env",
                             "HBLike-H1Walk-v0", "--episode-length", "10", "--video", str(video),
                             "--menagerie-path", str(menagerie_path)],
                            capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "egl"}, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("episode 1: return ") and lines[0].endswith("length 10")
    assert lines[1].startswith("mean over 1 episodes: return ")
    if video.is_file():
        assert lines[2] == f"wrote {video} (10 frames at 50 fps)" and video.stat().st_size > 0
    else:
        assert lines[2].startswith("video skipped: ")


def test_the_hblike_sidecar(hblike_policy):
    sidecar = json.loads(Path(f"{hblike_policy}.json").read_text())
    assert (sidecar["task"], sidecar["suite"], sidecar["observation"]["size"], sidecar["action"]["size"]) == \
        ("HBLike-H1Walk-v0", "humanoidbench", 51, 19)
    assert sidecar["control_period_s"] == pytest.approx(0.02)  # 500 Hz physics, frame skip 10
    assert sidecar["step"] == 0 and sidecar["config"]["env"] == "HBLike-H1Walk-v0"


# --- bad input: one message each, naming the problem and the fix; nothing written ---


def files_in(folder: Path) -> list[str]:
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*"))


def test_an_export_whose_env_cannot_be_built_says_why(checkpoints, tmp_path, monkeypatch, capsys):
    checkpoint = torch.load(checkpoints["fast_td3"], weights_only=False)
    checkpoint["config"].update(env="HBLike-H1Walk-v0", menagerie_path="/gpu-host/mujoco_menagerie")
    source = tmp_path / "h1.pt"
    torch.save(checkpoint, source)
    monkeypatch.delenv("MENAGERIE_PATH", raising=False)
    before = files_in(tmp_path)
    assert export_policy.main([str(source)]) == 2
    assert capsys.readouterr().err == (
        f"export_policy.py: error: cannot export {source}: its env HBLike-H1Walk-v0 cannot be built here (the "
        "run's --menagerie-path /gpu-host/mujoco_menagerie does not exist here): this task needs MuJoCo "
        "Menagerie's unitree_h1 model and no Menagerie path is set. Clone "
        "https://github.com/google-deepmind/mujoco_menagerie (or copy it from a machine with network) and pass "
        "--menagerie-path DIR or set MENAGERIE_PATH=DIR\n")
    assert files_in(tmp_path) == before


def test_an_export_of_an_unknown_env_says_so(checkpoints, tmp_path, capsys):
    checkpoint = torch.load(checkpoints["fast_sac"], weights_only=False)
    checkpoint["config"]["env"] = "Pendulum-v9"
    source = tmp_path / "renamed.pt"
    torch.save(checkpoint, source)
    assert export_policy.main([str(source), "--out", str(tmp_path / "out.onnx")]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"export_policy.py: error: cannot export {source}: its env Pendulum-v9 cannot be "
                            "built here: unknown env 'Pendulum-v9'. Did you mean: ")
    assert files_in(tmp_path) == ["renamed.pt"]


def test_an_export_into_an_env_of_other_sizes_says_so(checkpoints, tmp_path, capsys):
    checkpoint = torch.load(checkpoints["ppo"], weights_only=False)
    checkpoint["config"]["env"] = "MountainCarContinuous-v0"  # 2 observations, not Pendulum's 3
    source = tmp_path / "car.pt"
    torch.save(checkpoint, source)
    assert export_policy.main([str(source)]) == 2
    assert capsys.readouterr().err == (
        f"export_policy.py: error: {source} takes 3 observations and gives 1 actions, but MountainCarContinuous-v0 "
        "has 2 observations and 1 actions; the env built here is not the one it was trained in (another version "
        "of its suite?); export it with the versions it was trained with\n")
    assert files_in(tmp_path) == ["car.pt"]


def test_play_refuses_a_policy_of_other_sizes(checkpoints, tmp_path, capsys):
    export_policy.export(checkpoints["fast_td3"], "onnx", tmp_path / "pendulum.onnx")
    capsys.readouterr()
    before = files_in(tmp_path)
    assert play.main([str(tmp_path / "pendulum.onnx"), "--env", "MountainCarContinuous-v0",
                      "--video", str(tmp_path / "car.mp4")]) == 2
    assert capsys.readouterr().err == (
        f"play.py: error: {tmp_path / 'pendulum.onnx'} takes 3 observations and gives 1 actions, but "
        "MountainCarContinuous-v0 has 2 observations and 1 actions; pass --env Pendulum-v1, the task it was "
        "trained on\n")
    assert files_in(tmp_path) == before


def test_a_file_that_is_no_checkpoint_says_so(tmp_path, capsys):
    source = tmp_path / "notes.pt"
    torch.save({"weights": torch.zeros(2)}, source)
    assert export_policy.main([str(source)]) == 2
    assert capsys.readouterr().err == (
        f"export_policy.py: error: {source} is not a checkpoint of fast_td3.py, fast_sac.py or ppo_baseline.py "
        "(its algorithm tag is None); pass a file from <run>/checkpoints/\n")
    assert files_in(tmp_path) == ["notes.pt"]
