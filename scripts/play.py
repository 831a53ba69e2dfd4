"""Run a policy in an env for some episodes: a checkpoint, or a file of scripts/export_policy.py.

    python scripts/play.py runs/RUN/checkpoints/final.pt --env Pendulum-v1
    python scripts/play.py final.onnx --env T1JoystickFlatTerrain --episodes 4 --num-envs 4 --video t1.mp4
    python scripts/play.py final_policy.pt --env HBLike-H1Walk-v0 --menagerie-path ~/mujoco_menagerie

POLICY is a checkpoint of fast_td3.py, fast_sac.py or ppo_baseline.py (its deterministic policy,
run with torch), an exported .onnx (run with onnxruntime) or an exported TorchScript .pt. The env
is built through envs.make_env with its default options (--episode-length, --menagerie-path
aside) on the CPU, with --num-envs copies; the first --episodes episodes to end are printed (return
and length each, then the means). --video writes env 0's frames as an MP4 where the env has a
renderer (without one, one line says why and the episodes go on).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parent
for folder in (SCRIPTS.parent, SCRIPTS):  # this checkout's modules, and export_policy beside this file
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from export_policy import ExportError, check_sizes, load_policy  # noqa: E402

FPS_DEFAULT = 50.0


def build(name: str, num_envs: int, seed: int, render: bool, episode_length: int | None,
          menagerie_path: str | None):
    from envs import EnvError, make_env, resolve_env

    try:
        canonical, suite = resolve_env(name)
        options = {"episode_length": episode_length, "menagerie_path": menagerie_path}
        if suite != "playground":
            options["num_workers"] = 1
        return make_env(canonical, num_envs, seed, "cpu", render=render, **options), canonical
    except EnvError as error:
        raise ExportError(f"cannot build --env {name}: {error}") from None


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> str:
    try:
        import imageio.v2 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
    except Exception as error:  # no imageio / ffmpeg: one line, imageio's own message runs to several
        reason = next(iter(str(error).splitlines()), type(error).__name__)
        return f"video skipped: cannot write {path} ({reason}); pip install -e '.[video]'"
    return f"wrote {path} ({len(frames)} frames at {fps:g} fps)"


def play(policy_path: str, env_name: str, episodes: int = 1, num_envs: int = 1, seed: int = 0,
         video: str | None = None, episode_length: int | None = None, menagerie_path: str | None = None,
         out=print) -> dict:
    """Runs the episodes; returns {"returns": [...], "lengths": [...], "video": path or None}."""
    if episodes < 1 or num_envs < 1:
        raise ExportError(f"--episodes and --num-envs must be positive, got {episodes} and {num_envs}")
    policy = load_policy(policy_path)
    env, task = build(env_name, num_envs, seed, video is not None, episode_length, menagerie_path)
    try:
        trained = f"pass --env {policy.task}, the task it was trained on" if policy.task else \
            "pass the --env it was trained on"
        check_sizes(env, task, policy.num_obs, policy.num_actions, policy_path, trained)
        control_period = policy.metadata.get("control_period_s")
        fps = 1.0 / control_period if control_period else FPS_DEFAULT
        frames: list[np.ndarray] = []
        record = video is not None
        returns: list[float] = []
        lengths: list[int] = []
        obs, _ = env.reset()
        # envs with no time limit would never end: cap them at 1000 steps
        cap = (env.max_episode_length or 1000) * (-(-episodes // num_envs) + 1)
        for _ in range(cap):
            if record:
                try:
                    frames.append(env.render())
                except NotImplementedError as reason:
                    out(f"video skipped: {reason}")
                    record, frames = False, []
            actions = torch.from_numpy(np.asarray(policy(obs.numpy()), dtype=np.float32))
            obs, _, dones, infos = env.step(actions)
            for i in np.flatnonzero(dones.numpy()):
                if len(returns) < episodes:
                    returns.append(float(infos["episode_return"][i]))
                    lengths.append(int(infos["episode_length"][i]))
                    out(f"episode {len(returns)}: return {returns[-1]:.2f}, length {lengths[-1]}")
            if len(returns) >= episodes:
                break
        if len(returns) < episodes:  # a cap reached with episodes still running: count them as they stand
            for i in range(min(num_envs, episodes - len(returns))):
                returns.append(float(infos["episode_return"][i]))
                lengths.append(int(infos["episode_length"][i]))
                out(f"episode {len(returns)}: return {returns[-1]:.2f}, length {lengths[-1]} (cut at {cap} steps)")
    finally:
        env.close()
    out(f"mean over {len(returns)} episodes: return {np.mean(returns):.2f}, length {np.mean(lengths):.1f}")
    written = None
    if record and frames:
        message = write_video(Path(video), frames, fps)
        out(message)
        written = video if message.startswith("wrote") else None
    return {"returns": returns, "lengths": lengths, "video": written}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="play.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", help="a checkpoint, an exported .onnx or an exported TorchScript .pt")
    parser.add_argument("--env", required=True, help="the task to run it in (its observation and action sizes "
                                                     "must be the policy's)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--num-envs", type=int, default=1, help="envs stepped together")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video", help="MP4 of env 0's episodes, where the env can render")
    parser.add_argument("--episode-length", type=int, help="override the task's episode length in env steps")
    parser.add_argument("--menagerie-path", help="MuJoCo Menagerie checkout for robot models (default: "
                                                 "$MENAGERIE_PATH)")
    args = parser.parse_args(argv)
    try:
        play(args.policy, args.env, args.episodes, args.num_envs, args.seed, args.video, args.episode_length,
             args.menagerie_path)
    except ExportError as error:
        print(f"play.py: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
