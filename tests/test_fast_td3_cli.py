"""fast_td3.py end to end: the run directory, resume, and every bad input stopping early."""

import csv
from pathlib import Path

import pytest
import torch

import fast_td3

REPO = Path(__file__).resolve().parents[1]
# --num-workers 1: the envs step in this process (worker processes take seconds to start; tests/test_gym_vec.py
# shows they give the same data)
TINY = ["--device", "cpu", "--num-envs", "2", "--num-eval-envs", "2", "--batch-size", "32", "--num-updates", "2",
        "--actor-hidden-dims", "16", "--critic-hidden-dims", "16", "--num-atoms", "11", "--buffer-size", "500",
        "--num-workers", "1"]


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_writes_metrics_and_checkpoint_then_resumes(tmp_path):
    out = tmp_path / "run"
    fast_td3.main(["--env", "Pendulum-v1", "--total-steps", "400", "--out", str(out), "--log-interval", "50",
                   "--eval-interval", "100", *TINY])
    rows = read_rows(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400]
    for key in ("wall_time_s", "eval_return", "critic_loss", "actor_loss", "env_steps_per_s", "q_mean"):
        assert key in rows[0]
    assert float(rows[-1]["eval_return"]) < 0  # Pendulum returns are negative: a real evaluation ran
    assert (out / "config.yaml").exists() and list(out.glob("events.out.tfevents.*"))
    final = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert final["counters"]["iteration"] == 200 and final["counters"]["env_steps"] == 400
    assert final["config"]["total_steps"] == 400
    assert final["counters"]["updates"] == 2 * (200 - 10)  # num_updates x iterations after learning_starts

    # continue to 600 steps in the same run directory
    fast_td3.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", "600"])
    rows = read_rows(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400, 500, 600]
    assert float(rows[-1]["wall_time_s"]) > float(rows[3]["wall_time_s"])  # clock carried over
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert resumed["counters"]["iteration"] == 300 and resumed["counters"]["env_steps"] == 600
    assert resumed["config"]["batch_size"] == 32  # the checkpoint's config, not hparams.yaml's
    # the buffer refills for learning_starts iterations, then updates continue
    assert resumed["counters"]["updates"] == final["counters"]["updates"] + 2 * (100 - 10)

    # a checkpoint written before a field existed resumes with hparams.yaml's value for its env
    del final["config"]["batch_size"]
    torch.save(final, out / "checkpoints" / "older.pt")
    args, _ = fast_td3.parse_args(["--resume", str(out / "checkpoints" / "older.pt")])
    assert args.batch_size == 256 and args.buffer_size == 500  # hparams.yaml's for Pendulum-v1; the checkpoint's


def run_bad(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        fast_td3.main(argv)
    captured = capsys.readouterr()
    code = exit_info.value.code
    return code if isinstance(code, str) else captured.err


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--num-envs", "0"], "--num-envs must be positive, got 0"),
        (["--batch-size", "5000", "--buffer-size", "100"],
         "--batch-size 5000 is larger than the replay buffer holds (buffer_size x num_envs = 400)"),
        (["--v-min", "5", "--v-max", "5"], "--v-min (5.0) must be below --v-max (5.0)"),
        (["--num-steps", "0"], "--num-steps must be at least 1, got 0"),
        (["--learning-starts", "-5"], "--learning-starts must be >= 0, got -5"),
        (["--max-wall-time-s", "-1"], "--max-wall-time-s must be >= 0 (0: no limit), got -1.0"),
        (["--domain-randomization"], "--domain-randomization True is not supported by gymnasium envs"),
        (["--seed", "-1"], "--seed must be in [0, 2**32), got -1"),
        (["--episode-length", "0"], "--episode-length must be positive (or unset for the task's own), got 0"),
        (["--critic-hidden-dims", "-3", "4"], "hidden dims must be positive"),
        (["--weight-decay", "-1"], "--weight-decay must be >= 0, got -1.0"),
        (["--max-grad-norm", "-1"], "--max-grad-norm must be >= 0 (0: no clipping), got -1.0"),
        (["--actor-init-scale", "-1"], "--actor-init-scale must be >= 0, got -1.0"),
        (["--eval-interval", "5000", "--render-interval", "3000"],
         "--render-interval 3000 must be a multiple of --eval-interval 5000: videos are recorded at evaluations"),
        (["--noise-clip", "-0.5"], "--policy-noise and --noise-clip must be >= 0, got 0.001 and -0.5"),
        # min(lrs) >= 0 let a NaN through when it was not the first; NaN actions then crashed the projection
        (["--actor-lr-end", "nan"], "--actor-lr-end must be a finite number, got nan"),
        (["--v-min", "-inf"], "--v-min must be a finite number, got -inf"),
        (["--std-max", "inf"], "--std-max must be a finite number, got inf"),
        (["--num-workers", "3"], "--num-workers 3 does not divide --num-envs 4 (every worker steps the same number"),
    ],
)
def test_impossible_values_stop_before_anything_is_written(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--num-envs", "4", "--out", str(out), *extra], capsys)
    assert message in text
    assert not out.exists()


def test_unknown_env_suggests_close_matches(tmp_path, capsys):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulm-v1", "--out", str(out)], capsys)
    assert text.startswith("fast_td3.py: error: unknown env 'Pendulm-v1'. Did you mean: Pendulum-v1")
    assert not out.exists()


def test_unknown_flag_and_wrong_type_are_named(tmp_path, capsys):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--num-env", "4", "--out", str(out)], capsys)
    assert "Unrecognized options: --num-env" in text and "--num-envs" in text
    text = run_bad(["--env", "Pendulum-v1", "--num-envs", "many", "--out", str(out)], capsys)
    assert "Error parsing --num-envs" in text and "'many'" in text
    assert not out.exists()


def test_bad_hparams_file_entries_are_named(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    bad = tmp_path / "hparams.yaml"
    original = (REPO / "hparams.yaml").read_text()
    bad.write_text(original.replace("    num_updates: 2\n", "    num_updates: 2\n    num_updatez: 3\n", 1))
    monkeypatch.setattr(fast_td3, "HPARAMS_PATH", bad)
    text = run_bad(["--env", "Pendulum-v1", "--out", str(out)], capsys)
    assert text == "fast_td3.py: error: hparams.yaml: defaults.fast_td3 has unknown keys ['num_updatez']; remove them"
    bad.write_text(original.replace("  seed: 1\n", "  seed: lots\n", 1))
    text = run_bad(["--env", "HalfCheetah-v5", "--out", str(out)], capsys)
    assert text == "fast_td3.py: error: hparams.yaml: seed must be <class 'int'>, got 'lots'"
    assert not out.exists()


def test_corrupt_checkpoint_is_refused_and_left_alone(tmp_path, capsys):
    bad = tmp_path / "final.pt"
    bad.write_bytes(b"not a checkpoint at all")
    text = run_bad(["--resume", str(bad)], capsys)
    # pickle's own words ("invalid load key, 'n'") are no help: the file and what to pass instead
    assert text == (f"fast_td3.py: error: {bad} is not a readable fast_td3.py checkpoint; pass a checkpoints/*.pt "
                    "written by fast_td3.py")
    assert bad.read_bytes() == b"not a checkpoint at all"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final.pt"]
    notes, truncated = tmp_path / "notes.txt", tmp_path / "truncated.pt"
    notes.write_text("lr 3e-4 looked best\n")
    torch.save({"algorithm": "fast_td3", "config": {}}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:100])  # a copy cut short
    for path in (notes, truncated):
        assert run_bad(["--resume", str(path)], capsys) == (
            f"fast_td3.py: error: {path} is not a readable fast_td3.py checkpoint; pass a checkpoints/*.pt written by "
            "fast_td3.py")
    assert run_bad(["--resume", str(tmp_path / "missing.pt")], capsys) == (
        f"fast_td3.py: error: {tmp_path / 'missing.pt'} is not a readable fast_td3.py checkpoint (there is no such "
        "file); pass a checkpoints/*.pt written by fast_td3.py")
    old_version = tmp_path / "old.pt"
    torch.save({"algorithm": "fast_td3", "config": {"env": "Pendulum-v1", "num_updatez": 2}, "agent": {},
                "counters": {"env_steps": 0}, "rng": {}}, old_version)
    text = run_bad(["--resume", str(old_version)], capsys)
    assert text == f"fast_td3.py: error: checkpoint {old_version}: unknown key 'num_updatez'; remove it"
    other = tmp_path / "other.pt"
    torch.save({"weights": 1}, other)
    text = run_bad(["--resume", str(other)], capsys)
    assert text == f"fast_td3.py: error: {other} is not a fast_td3.py checkpoint; pass a file from <run>/checkpoints/"
    torch.save({"algorithm": "ppo_baseline", "config": {}}, other)  # what ppo_baseline.py writes at the top level
    text = run_bad(["--resume", str(other)], capsys)
    assert text == (f"fast_td3.py: error: {other} was written by ppo_baseline.py, not fast_td3.py; "
                    f"resume it with python ppo_baseline.py --resume {other}")


def test_incomplete_or_misfitting_checkpoint_is_refused_and_left_alone(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    fast_td3.main(["--env", "Pendulum-v1", "--total-steps", "100", "--out", str(out), "--save-buffer", "never", *TINY])
    saved = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    incomplete = out / "checkpoints" / "incomplete.pt"
    torch.save({key: value for key, value in saved.items() if key not in ("counters", "rng")}, incomplete)
    misfit = out / "checkpoints" / "misfit.pt"
    # networks for a 4-dimensional observation (Pendulum's has 3): only the agent built for the env finds it
    modules = saved["agent"]["modules"]
    bad_key = next(key for key, value in modules.items() if value.ndim == 2 and value.shape[1] == 3)
    modules[bad_key] = torch.zeros(modules[bad_key].shape[0], 4)
    torch.save(saved, misfit)
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    text = run_bad(["--resume", str(incomplete)], capsys)
    assert text == (f"fast_td3.py: error: {incomplete} is not a complete fast_td3.py checkpoint (no counters, rng); "
                    "pass a file from <run>/checkpoints/")
    del saved["counters"]["env_steps"]
    torch.save(saved, incomplete)
    before[incomplete] = incomplete.read_bytes()
    text = run_bad(["--resume", str(incomplete)], capsys)
    assert text.endswith("is not a complete fast_td3.py checkpoint (no counters.env_steps); "
                         "pass a file from <run>/checkpoints/")
    text = run_bad(["--resume", str(misfit)], capsys)
    assert text.startswith(f"fast_td3.py: error: checkpoint {misfit} does not load into Pendulum-v1's agent "
                           f"(Error(s) in loading state_dict for FastTD3: size mismatch for {bad_key}: ")
    assert text.endswith("); resume a checkpoint fast_td3.py wrote for this env, or start a new run")
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before

    def out_of_memory(agent, state):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    # out of memory while loading is a RuntimeError too, but not a checkpoint that does not fit: it says so
    monkeypatch.setattr(fast_td3.FastTD3, "load_full_state", out_of_memory)
    monkeypatch.setattr(fast_td3, "free_memory", lambda device: 2**30)
    text = run_bad(["--resume", str(misfit)], capsys)
    assert text == ("fast_td3.py: error: out of memory (CUDA out of memory. Tried to allocate 2.00 GiB); the replay "
                    "buffer (2 envs x 500 steps) needs 0.0 GiB of the 1.0 GiB free on cpu; use fewer --num-envs")
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


def test_resume_refuses_a_different_architecture_and_accepts_more_envs(tmp_path, capsys):
    out = tmp_path / "run"
    fast_td3.main(["--env", "Pendulum-v1", "--total-steps", "100", "--out", str(out), "--save-buffer", "always",
                   *TINY])
    checkpoint = str(out / "checkpoints" / "final.pt")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["final.buffer", "final.pt"]
    text = run_bad(["--resume", checkpoint, "--critic-hidden-dims", "32"], capsys)
    # the checkpoint's value as it would be typed
    assert text == ("fast_td3.py: error: --critic-hidden-dims cannot change on resume (the checkpoint has "
                    "--critic-hidden-dims 16); start a new run instead")
    # the networks learnt on normalised observations: raw ones would be nonsense to them
    text = run_bad(["--resume", checkpoint, "--no-obs-normalization"], capsys)
    assert text == ("fast_td3.py: error: --obs-normalization cannot change on resume (the checkpoint has "
                    "--obs-normalization); start a new run instead")
    row = fast_td3.main(["--resume", checkpoint, "--num-envs", "4", "--total-steps", "200", "--save-buffer", "never"])
    assert row["env_steps"] == 200 and row["iteration"] == 75  # 50 iterations of 2 envs, then 25 of 4
    assert ("replay buffer not restored (its obs has shape (2, 50, 3), this run's (4, 50, 3)): it refills from empty"
            in capsys.readouterr().out)
    # final.pt was written again without a buffer: the 2-env one must not pair with it any more
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["final.pt"]
    # 200 is no multiple of 3: whole iterations from there, and never past --total-steps (not 212)
    row = fast_td3.main(["--resume", checkpoint, "--num-envs", "3", "--total-steps", "210", "--save-buffer", "never"])
    assert row["env_steps"] == 209 and row["iteration"] == 78


def test_corrupt_replay_buffer_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "run"
    fast_td3.main(["--env", "Pendulum-v1", "--total-steps", "40", "--out", str(out), *TINY])
    checkpoints = out / "checkpoints"
    metrics = (out / "metrics.csv").read_text()
    bad = checkpoints / "final.buffer"
    bad.write_bytes(b"truncated")
    text = run_bad(["--resume", str(checkpoints / "final.pt"), "--total-steps", "80"], capsys)
    assert text == (f"fast_td3.py: error: {bad} is not a fast_td3.py replay buffer; "
                    "delete it to resume with an empty buffer")
    torch.save({"weights": 1}, bad)
    text = run_bad(["--resume", str(checkpoints / "final.pt"), "--total-steps", "80"], capsys)
    assert text == (f"fast_td3.py: error: {bad} is not a fast_td3.py replay buffer; "
                    "delete it to resume with an empty buffer")
    assert (out / "metrics.csv").read_text() == metrics
    assert sorted(p.name for p in checkpoints.iterdir()) == ["final.buffer", "final.pt"]


def test_missing_env_says_what_to_pass(capsys):
    assert run_bad([], capsys) == (
        "fast_td3.py: error: pass --env NAME (for example --env T1JoystickRough) or --resume CHECKPOINT"
    )


def test_a_target_actor_switched_on_at_resume_starts_from_the_actor(tmp_path):
    """Without --use-target-actor the target actor never moves from the first weights; switched on
    at resume, it used to give next actions of that untrained policy until the lerp caught up."""
    out = tmp_path / "run"
    fast_td3.main(["--env", "Pendulum-v1", "--total-steps", "40", "--learning-starts", "2", "--out", str(out),
                   "--eval-interval", "0", *TINY])
    first = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["agent"]["modules"]
    actor_keys = [key for key in first if key.startswith("actor.")]
    assert any(not torch.equal(first[key], first[f"target_{key}"]) for key in actor_keys)  # the actor learnt

    # a tiny tau: after one more iteration the target actor is (almost) what it was at the resume
    fast_td3.main(["--resume", str(out / "checkpoints" / "final.pt"), "--use-target-actor", "--tau", "1e-6",
                   "--total-steps", "42"])
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["agent"]["modules"]
    for key in actor_keys:
        torch.testing.assert_close(resumed[f"target_{key}"], first[key], atol=1e-5, rtol=0)
