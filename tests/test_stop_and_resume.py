"""What all three scripts share about stopping and resuming: SIGTERM writes a checkpoint to resume
from, --max-wall-time-s stops with a final evaluation and holds across resumes, a resume from an
earlier checkpoint drops the metrics rows (and TensorBoard events) past it, and a stop signal cuts
an evaluation short so that a preempted run checkpoints within its grace period (a final evaluation
cut short runs again on resume). Also what their progress bars show between evaluations."""

import csv
import itertools
import math
import re
import signal
import time
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import fast_sac
import fast_td3
import ppo_baseline
from envs import make_env
from envs.gym_vec import GymVecEnv

REPO = Path(__file__).resolve().parents[1]

# --num-workers 1: the envs step in this process (a worker process takes seconds to start, and nothing here
# depends on them; the SIGTERM test runs with them)
NETS = ["--device", "cpu", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16", "--num-workers", "1"]
OFF_POLICY = [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--batch-size", "32", "--num-atoms", "11",
              "--buffer-size", "500", "--num-updates", "1"]
# (module, its tiny flags, env steps per iteration): checkpoints every 4 iterations, rows every 2
SCRIPTS = [
    pytest.param(fast_td3, OFF_POLICY, 2, id="fast_td3"),
    pytest.param(fast_sac, OFF_POLICY, 2, id="fast_sac"),
    pytest.param(ppo_baseline, [*NETS, "--num-envs", "2", "--num-eval-envs", "1", "--num-steps-per-env", "8",
                                "--num-minibatches", "2", "--num-epochs", "1"], 16, id="ppo"),
]


def env_steps_column(path):
    with open(path) as f:
        return [int(row["env_steps"]) for row in csv.DictReader(f)]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_resuming_an_earlier_checkpoint_drops_the_rows_past_it(tmp_path, capsys, module, tiny, per_iteration):
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(12 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", "--save-interval", "4", *tiny])
    assert env_steps_column(out / "metrics.csv") == [per_iteration * i for i in range(2, 13, 2)]
    earlier = out / "checkpoints" / f"step_{4 * per_iteration}.pt"

    module.main(["--resume", str(earlier), "--total-steps", str(8 * per_iteration)])
    assert (f"metrics.csv: dropped 4 rows logged after env step {4 * per_iteration} (the checkpoint's); "
            "the resumed run logs them again") in capsys.readouterr().out
    assert env_steps_column(out / "metrics.csv") == [per_iteration * i for i in (2, 4, 6, 8)]
    events = EventAccumulator(str(out))
    events.Reload()
    assert [event.step for event in events.Scalars("wall_time_s")] == [per_iteration * i for i in (2, 4, 6, 8)]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_stop_signal_cuts_an_evaluation_short(monkeypatch, module, tiny, per_iteration):
    args = module.parse_args(["--env", "Pendulum-v1", *tiny])[0]
    agent_class = {fast_td3: "FastTD3", fast_sac: "FastSAC", ppo_baseline: "PPO"}[module]
    agent = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    envs = make_env("Pendulum-v1", 1, 0, "cpu")
    steps = []
    step = type(envs).step
    monkeypatch.setattr(type(envs), "step", lambda self, actions: (steps.append(1), step(self, actions))[1])
    _, length, _ = module.evaluate(agent, envs, False)
    assert len(steps) == 200 and length == 200  # Pendulum's episodes last 200 steps
    steps.clear()
    module.evaluate(agent, envs, False, [15])  # SIGTERM has arrived
    assert len(steps) == 1
    envs.close()


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_total_steps_count_whole_iterations_rounded_down_in_every_script(tmp_path, module, tiny, per_iteration):
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(3 * per_iteration - 1), "--out", str(out),
                 "--log-interval", "1", "--eval-interval", "0", "--save-interval", "0", *tiny])
    assert env_steps_column(out / "metrics.csv")[-1] == 2 * per_iteration  # fast_td3.py used to run a third


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_ctrl_c_while_the_envs_start_ends_with_one_line(tmp_path, capsys, monkeypatch, module, tiny, per_iteration):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # what Ctrl-C raises in the middle of a JAX compile or a worker start

    monkeypatch.setattr(module, "make_env", interrupted)
    with pytest.raises(SystemExit) as stop:
        try:
            module.main(["--env", "Pendulum-v1", "--out", str(tmp_path / "run"), *tiny])
        except KeyboardInterrupt:  # escaping, it would stop pytest itself
            pytest.fail("KeyboardInterrupt escaped main()")
    assert stop.value.code == 128 + signal.SIGINT
    name = "ppo_baseline" if module is ppo_baseline else module.ALGORITHM
    assert capsys.readouterr().err == (f"\n{name}.py: interrupted outside the training loop; checkpoints written "
                                       "so far are kept\n")
    monkeypatch.setattr(module, "load_checkpoint", interrupted)  # Ctrl-C while a checkpoint loads
    with pytest.raises(SystemExit) as stop:
        try:
            module.main(["--resume", str(tmp_path / "step_8.pt")])
        except KeyboardInterrupt:
            pytest.fail("KeyboardInterrupt escaped main()")
    assert stop.value.code == 128 + signal.SIGINT


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_an_evaluation_of_envs_without_a_time_limit_stops_at_1000_steps(monkeypatch, module, tiny, per_iteration):
    args = module.parse_args(["--env", "Pendulum-v1", *tiny])[0]
    agent_class = {fast_td3: "FastTD3", fast_sac: "FastSAC", ppo_baseline: "PPO"}[module]
    agent = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    envs = make_env("Pendulum-v1", 2, 0, "cpu", episode_length=5000)
    envs.max_episode_length = 0  # what a VecEnv reports for a task that has no time limit
    rewards = []
    step = type(envs).step
    monkeypatch.setattr(type(envs), "step",
                        lambda self, actions: (lambda out: (rewards.append(out[1]), out)[1])(step(self, actions)))
    mean_return, mean_length, _ = module.evaluate(agent, envs, False)
    assert len(rewards) == 1000 and mean_length == 1000  # neither env ended: both count at the cap
    assert mean_return == pytest.approx(torch.stack(rewards).sum(0).mean().item(), rel=1e-5)
    envs.close()


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_the_progress_bar_keeps_the_newest_evaluation_until_the_next(tmp_path, capsys, monkeypatch, module, tiny,
                                                                     per_iteration):
    """metrics.csv has an eval_return only in an evaluation's row; the bar keeps showing it."""
    returns = iter([1.5, 2.5])
    monkeypatch.setattr(module, "evaluate", lambda *args: (next(returns), 7.0, []))
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(4 * per_iteration), "--out", str(out),
                 "--log-interval", "1", "--eval-interval", "2", *tiny])
    with open(out / "metrics.csv") as f:
        assert [row["eval_return"] for row in csv.DictReader(f)] == ["nan", "1.5", "nan", "2.5"]
    # rows at iterations 1 to 4, evaluations at 2 and 4; tqdm redraws a bar with the same postfix
    shown = re.findall(r"eval=([^,\]\s]+)", capsys.readouterr().err)
    assert [value for value, _ in itertools.groupby(shown)] == ["nan", "1.5", "2.5"]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_final_evaluation_cut_short_runs_on_resume(tmp_path, monkeypatch, module, tiny, per_iteration):
    """SIGTERM during the final evaluation: the run checkpoints with its training done; the resume
    trains no further but evaluates, logs that row once and writes final.pt."""
    out = tmp_path / "run"
    evaluate = module.evaluate

    def stopped_during(*args):  # the last argument is the run's stop-signal list
        args[-1].append(signal.SIGTERM)
        return evaluate(*args)

    monkeypatch.setattr(module, "evaluate", stopped_during)  # --eval-interval 0: only the final one
    module.main(["--env", "Pendulum-v1", "--total-steps", str(4 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", *tiny])
    stopped = out / "checkpoints" / f"step_{4 * per_iteration}.pt"
    assert stopped.exists() and not (out / "checkpoints" / "final.pt").exists()
    monkeypatch.setattr(module, "evaluate", evaluate)

    module.main(["--resume", str(stopped)])
    final = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["counters"]
    assert final["iteration"] == torch.load(stopped, weights_only=False)["counters"]["iteration"] == 4
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["env_steps"]) == 4 * per_iteration and math.isfinite(float(rows[-1]["eval_return"]))
    assert [row for row in rows if math.isfinite(float(row["eval_return"] or "nan"))] == rows[-1:]
    assert not (out / "checkpoints" / "final.buffer").exists()  # it reached --total-steps: done, no buffer
    # final.pt's final evaluation is logged already: resumed without more steps, it is refused
    # before anything is written
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    final_pt = out / "checkpoints" / "final.pt"
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(final_pt)])
    expected = (f"nothing to train: {final_pt} is at {4 * per_iteration} env steps and --total-steps is "
                f"{4 * per_iteration}; pass a --total-steps of at least {5 * per_iteration} (one more iteration)"
                if module is fast_td3 else
                f"nothing to train: {final_pt} is at iteration 4 ({4 * per_iteration} env steps) and --total-steps is "
                f"{4 * per_iteration}; pass a --total-steps of at least {5 * per_iteration} (one more iteration)")
    assert stop.value.code == f"{module.__name__}.py: error: {expected} to continue"
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("module,tiny,per_iteration,save_buffer", [
    *[pytest.param(*script.values, flag, id=f"{script.id}-{flag}") for script in SCRIPTS[:2]
      for flag in ("always", "on_stop")],
    pytest.param(*SCRIPTS[2].values, None, id="ppo"),  # no replay buffer
])
def test_a_stop_on_a_periodic_save_writes_that_checkpoint_once(tmp_path, monkeypatch, module, tiny, per_iteration,
                                                               save_buffer):
    """With its replay buffer (the off-policy scripts); ppo_baseline.py wrote the checkpoint twice."""
    out = tmp_path / "run"
    evaluate, save_checkpoint = module.evaluate, module.save_checkpoint
    written = []

    def stopped_during(*args):  # the last argument is the run's stop-signal list
        args[-1].append(signal.SIGTERM)
        return evaluate(*args)

    monkeypatch.setattr(module, "evaluate", stopped_during)  # the evaluation at iteration 4
    monkeypatch.setattr(module, "save_checkpoint", lambda path, *a: (written.append(path.name),
                                                                     save_checkpoint(path, *a)))
    buffer_flags = []
    if save_buffer is not None:
        save_replay_buffer = module.save_replay_buffer
        monkeypatch.setattr(module, "save_replay_buffer", lambda path, *a: (
            written.append(path.with_suffix(".buffer").name), save_replay_buffer(path, *a)))
        buffer_flags = ["--save-buffer", save_buffer]
    module.main(["--env", "Pendulum-v1", "--total-steps", "10000", "--out", str(out), "--log-interval", "2",
                 "--eval-interval", "4", "--save-interval", "4", *buffer_flags, *tiny])
    name = f"step_{4 * per_iteration}"
    files = [f"{name}.pt"] + ([f"{name}.buffer"] if save_buffer is not None else [])
    assert written == files
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == sorted(files)


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_sigterm_writes_a_checkpoint_that_resumes(tmp_path, capsys, preempt, module, tiny, per_iteration):
    """SIGTERM to the whole process group (as `timeout` and clusters send it): the run stops after
    the iteration in flight, with its SubprocVecEnv workers still alive for a clean close. The
    off-policy scripts write their replay buffer beside that checkpoint, and resume updating at once."""
    out = tmp_path / "run"
    # SIGTERM comes once two rows are logged, i.e. at iteration 4 or later (how much later depends on
    # the machine's load): learning must start by then for the resumed iterations to update
    learning_starts = [] if module is ppo_baseline else ["--learning-starts", "2"]
    stdout = preempt(REPO / f"{module.__name__}.py", ["--env", "Pendulum-v1", "--total-steps", "10000000",
                                                      "--log-interval", "2", "--eval-interval", "0",
                                                      *learning_starts, *tiny, "--num-workers", "2"], out)
    checkpoints = list((out / "checkpoints").glob("step_*.pt"))
    assert len(checkpoints) == 1 and not (out / "checkpoints" / "final.pt").exists()
    assert f"stopped by SIGTERM; continue with --resume {checkpoints[0]}" in stdout
    stopped = torch.load(checkpoints[0], weights_only=False)["counters"]
    assert per_iteration * stopped["iteration"] == int(checkpoints[0].stem.removeprefix("step_"))
    assert per_iteration * stopped["iteration"] >= env_steps_column(out / "metrics.csv")[-1]

    stopped_buffer = checkpoints[0].with_suffix(".buffer")
    assert stopped_buffer.exists() == (module is not ppo_baseline)
    capsys.readouterr()

    module.main(["--resume", str(checkpoints[0]), "--total-steps", str(per_iteration * (stopped["iteration"] + 3))])
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["counters"]
    assert resumed["iteration"] == stopped["iteration"] + 3
    assert resumed["wall_time_s"] > stopped["wall_time_s"]
    if module is not ppo_baseline:
        assert f"replay buffer restored: {stopped['iteration']} steps of each of 2 envs" in capsys.readouterr().out
        # learning_starts (2) is past: every one of the 3 iterations updates (--num-updates 1)
        assert resumed["updates"] == stopped["updates"] + 3


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_max_wall_time_stops_with_a_final_evaluation(tmp_path, module, tiny, per_iteration):
    out = tmp_path / "run"
    # a row every iteration: logging must not push the clock past the budget unevaluated
    row = module.main(["--env", "Pendulum-v1", "--total-steps", "10000000", "--out", str(out),
                       "--max-wall-time-s", "4", "--log-interval", "1", "--eval-interval", "0", *tiny])
    final = torch.load(out / "checkpoints" / "final.pt", weights_only=False)["counters"]
    assert 4.0 <= final["wall_time_s"] < 30.0 and per_iteration * final["iteration"] < 10_000_000
    assert row["env_steps"] == per_iteration * final["iteration"] == env_steps_column(out / "metrics.csv")[-1]
    assert float(row["eval_return"]) < 0  # evaluated at the end (Pendulum returns are negative)
    # stopped short of --total-steps, an off-policy run keeps its buffer for a larger budget (on_stop)
    buffers = sorted(p.name for p in (out / "checkpoints").glob("*.buffer"))
    assert buffers == ([] if module is ppo_baseline else ["final.buffer"])
    # the budget counts across resumes: a resume under the same budget has nothing left to do
    final_pt = out / "checkpoints" / "final.pt"
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(final_pt)])
    assert stop.value.code.endswith(
        f"error: nothing to train: {final_pt} has trained for {final['wall_time_s']:.4g} s and --max-wall-time-s "
        "is 4; pass a larger --max-wall-time-s (or 0: no limit) to continue")
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_fresh_run_into_a_directory_that_holds_a_run_is_refused(tmp_path, capsys, module, tiny, per_iteration):
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out), *tiny])
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    with pytest.raises(SystemExit) as stop:
        module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out), *tiny])
    assert stop.value.code == (f"{module.__name__}.py: error: --out {out} already holds a run; continue it with "
                               f"--resume {out / 'checkpoints'}/<checkpoint>.pt, or pass a new --out")
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


def test_an_out_that_holds_another_scripts_run_names_that_script(tmp_path):
    out = tmp_path / "run"
    fast_sac.main(["--env", "Pendulum-v1", "--total-steps", "4", "--out", str(out), *OFF_POLICY])
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    for module, tiny, _ in [param.values for param in SCRIPTS]:
        with pytest.raises(SystemExit) as stop:
            module.main(["--env", "Pendulum-v1", "--out", str(out), *tiny])
        fix = "" if module is fast_sac else "python fast_sac.py "
        assert stop.value.code == (f"{module.__name__}.py: error: --out {out} already holds a run; continue it with "
                                   f"{fix}--resume {out / 'checkpoints'}/<checkpoint>.pt, or pass a new --out")
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_an_out_that_cannot_be_created_is_refused_before_the_envs_start(tmp_path, module, tiny, per_iteration):
    # it used to surface as mkdir's traceback once the envs were built
    blocker = tmp_path / "results.txt"
    blocker.write_text("a file, not a directory")
    with pytest.raises(SystemExit) as stop:
        module.main(["--env", "Pendulum-v1", "--out", str(blocker / "run"), *tiny])
    assert stop.value.code == (f"{module.__name__}.py: error: --out {blocker / 'run'} cannot be created: {blocker} "
                               "is not a writable directory; pass another --out")
    assert blocker.read_text() == "a file, not a directory"


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_wandb_asked_for_but_missing_is_refused_before_anything_is_written(tmp_path, monkeypatch, module, tiny,
                                                                           per_iteration):
    real_find_spec = module.importlib.util.find_spec  # wandb is an optional extra: absent as far as this test goes
    monkeypatch.setattr(module.importlib.util, "find_spec",
                        lambda name, *rest: None if name == "wandb" else real_find_spec(name, *rest))
    with pytest.raises(SystemExit) as stop:
        module.main(["--env", "Pendulum-v1", "--out", str(tmp_path / "run"), "--wandb-project", "mine", *tiny])
    assert stop.value.code == (f"{module.__name__}.py: error: --wandb-project needs wandb, which is not installed: "
                               "pip install -e '.[wandb]'")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_moved_run_resumes_where_it_now_is_and_never_into_another_run(tmp_path, capsys, module, tiny,
                                                                         per_iteration):
    """The checkpoint's config names the --out it was written to; a resume of a copy must not go
    back there (it rewrote the original's metrics.csv and final.pt), nor into a --out holding a run."""
    original, moved = tmp_path / "run", tmp_path / "moved"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(4 * per_iteration), "--out", str(original),
                 "--log-interval", "2", "--eval-interval", "0", "--save-interval", "2", *tiny])
    moved.mkdir()
    for path in original.rglob("*"):
        if path.is_file():
            (moved / path.relative_to(original)).parent.mkdir(parents=True, exist_ok=True)
            (moved / path.relative_to(original)).write_bytes(path.read_bytes())
    before = {path: path.read_bytes() for path in original.rglob("*") if path.is_file()}

    module.main(["--resume", str(moved / "checkpoints" / f"step_{2 * per_iteration}.pt"),
                 "--total-steps", str(6 * per_iteration)])
    assert f"-> {moved}" in capsys.readouterr().out
    assert env_steps_column(moved / "metrics.csv") == [per_iteration * i for i in (2, 4, 6)]
    assert {path: path.read_bytes() for path in original.rglob("*") if path.is_file()} == before

    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(moved / "checkpoints" / "final.pt"), "--out", str(original)])
    assert stop.value.code == (f"{module.__name__}.py: error: --out {original} already holds a run; continue it "
                               f"with --resume {original / 'checkpoints'}/<checkpoint>.pt, or pass a new --out")
    assert {path: path.read_bytes() for path in original.rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_checkpoint_kept_outside_a_run_directory_needs_an_out(tmp_path, capsys, module, tiny, per_iteration):
    """Its grandparent folder is no run directory of its own: resuming into it overwrote another
    run's metrics.csv there."""
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(tmp_path / "run"),
                 *tiny])
    downloads = tmp_path / "other_run" / "downloads"
    downloads.mkdir(parents=True)
    (tmp_path / "other_run" / "metrics.csv").write_text("env_steps,eval_return\n2,-1.0\n4,-0.5\n")
    copy = downloads / "model.pt"
    copy.write_bytes((tmp_path / "run" / "checkpoints" / "final.pt").read_bytes())
    before = {path: path.read_bytes() for path in (tmp_path / "other_run").rglob("*") if path.is_file()}
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(copy), "--total-steps", str(4 * per_iteration)])
    refusal = (f"{module.__name__}.py: error: {copy} is not in a run directory's checkpoints/ folder (beside its "
               "config.yaml), so there is no run to continue; pass --out DIR for the resumed run")
    assert stop.value.code == refusal
    # a folder merely named checkpoints/ is no run's either
    (tmp_path / "other_run" / "checkpoints").mkdir()
    named = tmp_path / "other_run" / "checkpoints" / "model.pt"
    named.write_bytes(copy.read_bytes())
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(named), "--total-steps", str(4 * per_iteration)])
    assert stop.value.code == (f"{module.__name__}.py: error: {named} is in a checkpoints/ folder without a "
                               "config.yaml beside it (every run writes one as it starts), so there is no run to "
                               "continue; pass --out DIR for the resumed run")
    named.unlink()
    (tmp_path / "other_run" / "checkpoints").rmdir()
    assert {path: path.read_bytes() for path in (tmp_path / "other_run").rglob("*") if path.is_file()} == before
    # nor may --out name that grandparent, which holds a run
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(copy), "--out", str(tmp_path / "other_run")])
    assert "already holds a run" in stop.value.code

    module.main(["--resume", str(copy), "--total-steps", str(4 * per_iteration), "--out", str(tmp_path / "resumed")])
    assert env_steps_column(tmp_path / "resumed" / "metrics.csv")[-1] == 4 * per_iteration
    assert {path: path.read_bytes() for path in (tmp_path / "other_run").rglob("*") if path.is_file()} == before


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_run_whose_checkpoints_folder_is_a_link_resumes_in_place(tmp_path, module, tiny, per_iteration):
    """Checkpoints moved to a scratch disk and linked back still belong to the run that links them."""
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", *tiny])
    (out / "checkpoints").rename(tmp_path / "scratch")
    (out / "checkpoints").symlink_to(tmp_path / "scratch", target_is_directory=True)
    module.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", str(4 * per_iteration)])
    assert env_steps_column(out / "metrics.csv") == [2 * per_iteration, 4 * per_iteration]
    assert not (tmp_path / "metrics.csv").exists()  # nothing beside the scratch folder


# the last value: the checkpoint's (hparams.yaml's for Pendulum-v1), as it would be typed
@pytest.mark.parametrize("module,tiny,per_iteration,flags,saved", [
    pytest.param(*SCRIPTS[0].values, ["--actor-init-scale", "0.37"], "--actor-init-scale 0.01", id="fast_td3"),
    pytest.param(*SCRIPTS[1].values, ["--actor-init-scale", "0.37"], "--actor-init-scale 0.01", id="fast_sac"),
    pytest.param(*SCRIPTS[2].values, ["--init-noise-std", "0.37"], "--init-noise-std 1.0", id="ppo"),
    # not an initialisation flag, but the scale of the returns the critics learnt
    pytest.param(*SCRIPTS[0].values, ["--reward-normalization"], "--no-reward-normalization",
                 id="fast_td3-reward-normalization"),
    pytest.param(*SCRIPTS[1].values, ["--reward-normalization"], "--no-reward-normalization",
                 id="fast_sac-reward-normalization"),
    # the actor's log-std head maps onto [--log-std-min, --log-std-max]: new bounds, another policy
    pytest.param(*SCRIPTS[1].values, ["--log-std-max", "2.0"], "--log-std-max 0.0", id="fast_sac-log-std-max"),
])
def test_an_initialisation_flag_cannot_change_on_resume(tmp_path, module, tiny, per_iteration, flags, saved):
    """It only sets a new run's first weights; a resumed run's come from its checkpoint, so a new
    value used to be ignored without a word."""
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out), *tiny])
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(out / "checkpoints" / "final.pt"), *flags])
    assert stop.value.code == (f"{module.__name__}.py: error: {flags[0]} cannot change on resume (the checkpoint "
                               f"has {saved}); start a new run instead")


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS[1:])
def test_sac_and_ppo_keep_num_envs_on_resume(tmp_path, module, tiny, per_iteration):
    """Their counters count iterations, and num_envs turns them into env steps (fast_td3.py counts env
    steps and accepts a new --num-envs: tests/test_fast_td3_cli.py)."""
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out), *tiny])
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(out / "checkpoints" / "final.pt"), "--num-envs", "4"])
    assert "--num-envs cannot change " in stop.value.code and "start a new run instead" in stop.value.code


# (flags of the first run, flags given with --resume, what the resumed run's final.pt must hold)
OPTIMISER_FLAGS = {
    "fast_td3": (["--weight-decay", "0.1"], ["--weight-decay", "0.0"],
                 lambda agent: [agent[name]["param_groups"][0]["weight_decay"]
                                for name in ("critic_optimizer", "actor_optimizer")] == [0.0, 0.0]),
    "fast_sac": (["--weight-decay", "0.1", "--alpha-lr", "0.0003"], ["--weight-decay", "0.0", "--alpha-lr", "0.5"],
                 lambda agent: [agent[name]["param_groups"][0]["weight_decay"]
                                for name in ("critic_optimizer", "actor_optimizer")] == [0.0, 0.0]
                 and float(agent["alpha_optimizer"]["param_groups"][0]["lr"]) == 0.5),
    "ppo_baseline": (["--schedule", "fixed", "--learning-rate", "0.001"], ["--learning-rate", "1e-05"],
                     lambda agent: float(agent["optimizer"]["param_groups"][0]["lr"]) == pytest.approx(1e-5)),
}


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_optimiser_flags_given_with_resume_take_effect(tmp_path, module, tiny, per_iteration):
    """The checkpoint's optimiser state brings Adam's moments; its settings used to override the flags
    (config.yaml said --weight-decay 0.0 while the optimiser kept 0.1)."""
    first, again, holds = OPTIMISER_FLAGS[module.__name__]
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(out), *tiny, *first])
    assert not holds(torch.load(out / "checkpoints" / "final.pt", weights_only=False)["agent"])
    module.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", str(4 * per_iteration), *again])
    assert holds(torch.load(out / "checkpoints" / "final.pt", weights_only=False)["agent"])


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_key_first_logged_later_widens_the_metrics_header(tmp_path, module, tiny, per_iteration):
    """A metric an edited update returns, or one a resumed run of a newer version logs, gets a column
    (it was dropped from metrics.csv without a word: the first row fixed the columns)."""
    args = module.parse_args(["--env", "Pendulum-v1", *tiny])[0]
    logger = module.MetricsLogger(tmp_path, args)
    logger.log({"env_steps": 1, "critic_loss": 0.5})
    logger.log({"env_steps": 2, "critic_loss": 0.25, "td_error": 3.0})
    logger.log({"env_steps": 3, "td_error": 4.0})
    logger.close()
    with open(tmp_path / "metrics.csv", newline="") as f:
        assert list(csv.reader(f)) == [["env_steps", "critic_loss", "td_error"], ["1", "0.5", ""],
                                       ["2", "0.25", "3.0"], ["3", "", "4.0"]]
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert [(event.step, event.value) for event in events.Scalars("td_error")] == [(2, 3.0), (3, 4.0)]


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_env_steps_per_s_leaves_checkpoint_writes_out(tmp_path, monkeypatch, module, tiny, per_iteration):
    """As wall_time_s does: a row after a periodic checkpoint read as a collapse of the rate (with
    multi-GB replay buffers written beside it, by orders of magnitude)."""
    # The run's clock (time.perf_counter) runs on made-up time, so that no load on the machine moves the
    # rates: each step of the 2 envs takes step_s, each checkpoint write pause_s, the rest next to nothing.
    step_s, pause_s, made_up = 100.0, 1e6, [0.0]
    perf_counter = time.perf_counter
    monkeypatch.setattr(time, "perf_counter", lambda: perf_counter() + made_up[0])

    def taking(seconds, function):
        def run(*args, **kwargs):
            made_up[0] += seconds
            return function(*args, **kwargs)
        return run

    monkeypatch.setattr(GymVecEnv, "step", taking(step_s, GymVecEnv.step))
    monkeypatch.setattr(module, "save_checkpoint", taking(pause_s, module.save_checkpoint))
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(12 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", "--save-interval", "4", *tiny])
    with open(out / "metrics.csv") as f:
        rates = [float(row["env_steps_per_s"]) for row in csv.DictReader(f)]
    # 2 env steps per step_s in every row (at most: the real time comes on top); the rows after the writes
    # at iterations 4 and 8 would show 2 iterations per pause
    assert len(rates) == 6 and all(1 / step_s < rate <= 2 / step_s for rate in rates), rates


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_resume_stopped_while_it_starts_leaves_the_metrics_as_they_were(tmp_path, monkeypatch, module, tiny,
                                                                          per_iteration):
    """The rows past the checkpoint are dropped by the resumed run's first row, not as it starts: a
    Ctrl-C during the first reset (a Playground compile takes minutes) dropped them, and the run's
    later checkpoints, still there, lost their curve."""
    out = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(8 * per_iteration), "--out", str(out),
                 "--log-interval", "2", "--eval-interval", "0", "--save-interval", "4", *tiny])
    metrics = (out / "metrics.csv").read_bytes()
    events = sorted(p.name for p in out.glob("events.out.tfevents.*"))

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(GymVecEnv, "reset", interrupted)
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(out / "checkpoints" / f"step_{4 * per_iteration}.pt")])
    assert stop.value.code == 128 + signal.SIGINT
    assert (out / "metrics.csv").read_bytes() == metrics
    assert sorted(p.name for p in out.glob("events.out.tfevents.*")) == events


@pytest.mark.parametrize("module,tiny,per_iteration", SCRIPTS)
def test_a_run_copied_without_its_config_yaml_says_how_to_continue_it(tmp_path, module, tiny, per_iteration):
    """--out naming the checkpoint's own run was refused as "already holds a run; continue it with
    --resume <that run>/checkpoints/<checkpoint>.pt", the command just given."""
    run = tmp_path / "run"
    module.main(["--env", "Pendulum-v1", "--total-steps", str(2 * per_iteration), "--out", str(run), *tiny])
    (run / "config.yaml").unlink()
    final = run / "checkpoints" / "final.pt"
    with pytest.raises(SystemExit) as stop:
        module.main(["--resume", str(final), "--total-steps", str(4 * per_iteration), "--out", str(run)])
    assert stop.value.code == (f"{module.__name__}.py: error: --out {run} holds {final}'s run but no config.yaml, so "
                               f"it cannot be told from another run's folder; put back {run / 'config.yaml'} (the "
                               "resumed run rewrites it) to continue there, or pass a new --out")
    (run / "config.yaml").write_text("")
    module.main(["--resume", str(final), "--total-steps", str(4 * per_iteration)])
    assert env_steps_column(run / "metrics.csv")[-1] == 4 * per_iteration


class FakeCudaGenerator:
    """Stands in for one GPU's generator in torch.cuda.default_generators (this machine has none)."""

    def __init__(self, state):
        self.state = state

    def get_state(self):
        return self.state

    def set_state(self, state):
        self.state = state


def pretend_gpus(monkeypatch, states):
    """torch.cuda's own get/set_rng_state, against one fake generator per state, CUDA initialised."""
    generators = tuple(FakeCudaGenerator(state) for state in states)
    for module in (torch.cuda, torch.cuda.random):
        monkeypatch.setattr(module, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "default_generators", generators)
    return generators


@pytest.mark.parametrize("module", [fast_td3, fast_sac, ppo_baseline])
def test_a_checkpoint_from_a_node_with_more_gpus_restores_the_training_gpus_state(monkeypatch, module):
    cuda_1 = torch.device("cuda", 1)
    pretend_gpus(monkeypatch, [torch.full((8,), 10, dtype=torch.uint8), torch.full((8,), 11, dtype=torch.uint8)])
    saved = module.rng_state(cuda_1)
    assert torch.equal(saved["cuda"], torch.full((8,), 11, dtype=torch.uint8))  # cuda:1's, and only it
    assert module.rng_state(torch.device("cpu"))["cuda"] is None  # a CPU run draws nothing on a GPU

    (only_gpu,) = pretend_gpus(monkeypatch, [torch.zeros(8, dtype=torch.uint8)])
    cuda_0 = torch.device("cuda", 0)
    module.restore_rng(saved, cuda_0)
    assert torch.equal(only_gpu.state, saved["cuda"])
