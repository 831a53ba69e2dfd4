"""Sim-to-sim check of a T1JoystickFlatTerrain policy: Playground (MJX) and plain MuJoCo, side by side.

    python scripts/sim2sim.py final.onnx --episodes 16 --menagerie-path ~/mujoco_menagerie
    python scripts/sim2sim.py runs/RUN/checkpoints/final.pt --episodes 64 --device cuda --json gap.json

POLICY is a checkpoint, an exported .onnx or an exported TorchScript .pt (scripts/export_policy.py)
of a T1JoystickFlatTerrain run. It runs one episode in each of --episodes Playground envs (MJX,
with Playground's random velocity commands, the observation noise of training and no pushes), then
the same episodes, from the same start states and commands, in plain MuJoCo on the CPU
(envs/sim2sim_t1.py: mujoco.MjData, the task's PD control and observation in numpy), and prints
survival time and velocity-tracking error of both as a Markdown table. --video writes an MP4 of
the first plain-MuJoCo episode where MuJoCo can render (MUJOCO_GL=egl on a headless host).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parent
for folder in (SCRIPTS.parent, SCRIPTS):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

import numpy as np  # noqa: E402
from export_policy import ExportError, check_sizes, load_policy  # noqa: E402

from envs.sim2sim_t1 import SUPPORTED_TASKS, Sim2SimError, T1MujocoSim, check_supported, compare, table  # noqa: E402


def mujoco_video(policy, env, path: str, seed: int, out=print) -> None:
    """Renders the first plain-MuJoCo episode from a fresh start; one line instead where it cannot."""
    import mujoco
    from play import write_video

    sim = T1MujocoSim.from_playground(env.playground_env, seed=seed)
    try:
        renderer = mujoco.Renderer(sim.model, height=240, width=320)
    except Exception as error:
        out(f"video skipped: no OpenGL backend for MuJoCo rendering (try MUJOCO_GL=egl): "
            f"{str(error).splitlines()[0] if str(error) else type(error).__name__}")
        return
    frames = []
    obs = sim.reset()
    camera = "track" if mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0 else -1
    for _ in range(env.max_episode_length):
        renderer.update_scene(sim.data, camera=camera)
        frames.append(np.asarray(renderer.render(), dtype=np.uint8))
        obs, fell, _ = sim.step(policy(obs[None])[0])
        if fell:
            break
    renderer.close()
    out(write_video(Path(path), frames, 1.0 / sim.control.ctrl_dt))


def run(policy_path: str, episodes: int = 4, episode_length: int | None = None, seed: int = 0,
        device: str = "cpu", menagerie_path: str | None = None, json_path: str | None = None,
        video: str | None = None, out=print) -> dict:
    from envs import EnvError, make_env

    if episodes < 1:
        raise ExportError(f"--episodes must be positive, got {episodes}")
    policy = load_policy(policy_path)
    if policy.task is None:
        raise ExportError(f"{policy_path} does not say which task it is for; export it with "
                          "scripts/export_policy.py, which records it")
    check_supported(policy.task, policy_path)
    task = SUPPORTED_TASKS[0]
    try:
        env = make_env(task, episodes, seed, device, episode_length=episode_length, menagerie_path=menagerie_path)
    except EnvError as error:
        raise ExportError(f"cannot build {task}: {error}") from None
    try:
        check_sizes(env, task, policy.num_obs, policy.num_actions, policy_path,
                    f"pass a policy trained on {task} with this Playground version")
        report = compare(policy, env, seed=seed)
        if video is not None:
            mujoco_video(policy, env, video, seed, out)
    finally:
        env.close()
    out(table(report))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(report, indent=2) + "\n")
        out(f"wrote {json_path}")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim2sim.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", help="a checkpoint, an exported .onnx or an exported TorchScript .pt")
    parser.add_argument("--episodes", type=int, default=4, help="episodes in each simulator (MJX envs)")
    parser.add_argument("--episode-length", type=int, help="control steps per episode (default: the task's 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="where the MJX side runs (cpu or cuda)")
    parser.add_argument("--menagerie-path", help="MuJoCo Menagerie checkout (default: $MENAGERIE_PATH)")
    parser.add_argument("--json", help="also write the full report (per-episode figures, gains) here")
    parser.add_argument("--video", help="MP4 of one plain-MuJoCo episode")
    args = parser.parse_args(argv)
    try:
        run(args.policy, args.episodes, args.episode_length, args.seed, args.device, args.menagerie_path,
            args.json, args.video)
    except (ExportError, Sim2SimError) as error:
        print(f"sim2sim.py: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
