"""scripts/reproduce.py: every script under one wall-clock budget, done runs skipped, partial runs
resumed from their newest checkpoint, SIGTERM passed on to the running script."""

import csv
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reproduce.py"
spec = importlib.util.spec_from_file_location("reproduce", SCRIPT)
reproduce = importlib.util.module_from_spec(spec)
spec.loader.exec_module(reproduce)

# --num-workers 1: each script's envs step in its own process (worker processes take seconds to start)
COMMON = ["--device", "cpu", "--num-envs", "2", "--num-eval-envs", "1", "--actor-hidden-dims", "16",
          "--critic-hidden-dims", "16", "--log-interval", "1", "--eval-interval", "0", "--num-workers", "1"]


def test_every_script_runs_to_the_budget_then_is_skipped_and_plotted(tmp_path, capsys):
    reference = tmp_path / "ref.json"
    reference.write_text(json.dumps({"Pendulum-v1": {"FastTD3": {"time": [0, 10], "env_step": [0, 1e4],
                                                                 "return": [-1500.0, -200.0]}}}))
    out = tmp_path / "repro"
    argv = ["--env", "Pendulum-v1", "--budget-s", "3", "--out", str(out), "--scripts", "fast_td3", "ppo_baseline",
            "--reference", str(reference), "--at", "1", "--", *COMMON]
    assert reproduce.main(argv) == 0
    for script in ("fast_td3", "ppo_baseline"):
        with open(out / script / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        assert 3.0 <= float(rows[-1]["wall_time_s"]) < 30.0  # stopped by the budget ...
        assert float(rows[-1]["eval_return"]) < 0  # ... with its final evaluation
        assert (out / script / "checkpoints" / "final.pt").exists()
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert "report: FastTD3" in capsys.readouterr().out

    assert reproduce.main(argv) == 0  # nothing left to do
    printed = capsys.readouterr().out
    assert f"reproduce: fast_td3 is done ({out / 'fast_td3' / 'checkpoints' / 'final.pt'})" in printed
    assert "reproduce: ppo_baseline is done" in printed


def test_a_partial_run_resumes_from_its_newest_checkpoint(tmp_path):
    checkpoints = tmp_path / "fast_td3" / "checkpoints"
    checkpoints.mkdir(parents=True)
    final = checkpoints / "final.pt"

    def write(path, iteration, budget, wall_time_s=None, env="Pendulum-v1", total_steps=10_000):
        """The parts of a checkpoint reproduce reads; by default one stopped by its budget."""
        wall_time_s = budget if wall_time_s is None else wall_time_s
        torch.save({"counters": {"iteration": iteration, "wall_time_s": wall_time_s},
                    "config": {"max_wall_time_s": budget, "env": env, "total_steps": total_steps}}, path)

    for steps in (9, 10, 2):
        write(checkpoints / f"step_{steps}.pt", steps, 60.0, wall_time_s=steps)
    command = reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 60, ["--seed", "2"])
    assert command[1:] == [str(SCRIPT.parents[1] / "fast_td3.py"), "--resume", str(checkpoints / "step_10.pt"),
                           "--max-wall-time-s", "60", "--seed", "2"]  # the flags after -- go on resume too

    write(final, 12, 60.0)
    spent = f"is done ({final}): it spent its budget of 60 s; pass a larger --budget-s for more"
    # config.yaml names the budget of the latest start, which may have died before any checkpoint
    (tmp_path / "fast_td3" / "config.yaml").write_text("max_wall_time_s: 90\n")
    assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 60, []) == spent
    assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 90, [])[2:] == [
        "--resume", str(final), "--max-wall-time-s", "90"]  # a larger budget continues it
    os.utime(final, (1, 1))  # older than the step checkpoints, as a copy in name order leaves it
    assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 60, []) == spent
    # ... and when that continuation is stopped, its step checkpoint is past final.pt
    later = checkpoints / "step_20.pt"
    write(later, 20, 90.0, wall_time_s=70.0)
    assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 90, [])[2:] == [
        "--resume", str(later), "--max-wall-time-s", "90"]
    later.unlink()

    # A run that reached its --total-steps before its budget (or had none) is done under any budget,
    # unless the flags raise its --total-steps: a larger budget alone would train it 0 steps.
    for budget in (0.0, 60.0):
        write(final, 12, budget, wall_time_s=41.5)
        done = (f"is done ({final}): it reached its --total-steps 10000 before its budget; pass -- --total-steps N "
                "for more")
        assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 1e9, []) == done
        for total_steps in ("10000", "1e5"):  # not more; not a number (refused by the script's own parser)
            assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 1e9,
                                         ["--total-steps", total_steps]) == done
        assert reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 60,
                                     ["--seed", "2", "--total-steps", "20000"])[2:] == [
            "--resume", str(final), "--max-wall-time-s", "60", "--seed", "2", "--total-steps", "20000"]

    # OUT holding another task's run is refused, whatever state it is in
    write(final, 12, 60.0, env="HalfCheetah-v5")
    with pytest.raises(SystemExit, match=rf"^reproduce: {re.escape(str(tmp_path / 'fast_td3'))} holds a run of "
                       r"HalfCheetah-v5, not Pendulum-v1; pass another --out, or --env HalfCheetah-v5 to continue it$"):
        reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 60, [])

    final.write_bytes(b"torn")
    with pytest.raises(SystemExit, match=rf"^reproduce: cannot read {re.escape(str(final))} "
                       rf"\(.*\); move {re.escape(str(tmp_path / 'fast_td3'))} aside to start fast_td3 again$"):
        reproduce.command_for("fast_td3", tmp_path / "fast_td3", "Pendulum-v1", 90, [])
    fresh = reproduce.command_for("fast_sac", tmp_path / "fast_sac", "Pendulum-v1", 60, ["--seed", "2"])
    assert fresh[2:] == ["--env", "Pendulum-v1", "--out", str(tmp_path / "fast_sac"), "--max-wall-time-s", "60",
                         "--seed", "2"]


def test_sigterm_reaches_the_running_script_and_stops_the_rest(tmp_path):
    out = tmp_path / "repro"
    process = subprocess.Popen(
        [sys.executable, str(SCRIPT), "--env", "Pendulum-v1", "--budget-s", "600", "--out", str(out), "--scripts",
         "fast_td3", "ppo_baseline", "--", *COMMON], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = out / "fast_td3" / "metrics.csv"
    deadline = time.monotonic() + 240
    while not metrics.exists() or len(metrics.read_text().splitlines()) < 3:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[1][-2000:]
        time.sleep(0.5)
    process.send_signal(signal.SIGTERM)  # to reproduce.py alone, as `timeout` does
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert len(list((out / "fast_td3" / "checkpoints").glob("step_*.pt"))) == 1
    assert ("reproduce: fast_td3 stopped by SIGTERM; run the same command again to continue from its newest "
            "checkpoint") in stdout
    assert not (out / "ppo_baseline").exists()


def test_a_child_killed_by_a_signal_reports_128_plus_the_signal():
    kill_self = "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"
    assert reproduce.run([sys.executable, "-c", kill_self]) == 128 + signal.SIGKILL
    assert reproduce.run([sys.executable, "-c", "raise SystemExit(3)"]) == 3


def test_a_run_without_any_checkpoint_is_moved_aside_and_started_again(tmp_path, capsys):
    out = tmp_path / "repro"
    (out / "fast_td3" / "checkpoints").mkdir(parents=True)
    (out / "fast_td3" / "metrics.csv").write_text("env_steps,wall_time_s\n4,1.0\n")  # killed before a checkpoint
    assert reproduce.main(["--env", "Pendulum-v1", "--budget-s", "2", "--out", str(out), "--scripts", "fast_td3",
                           "--", *COMMON]) == 0
    (aside,) = out.glob("fast_td3.abandoned-*")
    assert (aside / "metrics.csv").read_text() == "env_steps,wall_time_s\n4,1.0\n"  # kept, untouched
    printed = capsys.readouterr().out
    assert f"reproduce: fast_td3 has no checkpoint to resume from; moved it to {aside}" in printed
    # no --reference, and none of the report's curve files shipped in reference/paper_curves/ has the task
    assert "reproduce: no plot: " in printed and "has no curve of Pendulum-v1 (pass --reference FILE)" in printed
    assert not (out / "curves.png").exists()
    assert (out / "fast_td3" / "checkpoints" / "final.pt").exists()


def test_bad_flags_and_a_task_missing_from_the_reference_stop_before_any_training(tmp_path, capsys):
    out = tmp_path / "repro"
    base = ["--env", "Pendulum-v1", "--budget-s", "60", "--out", str(out), "--scripts", "fast_td3", "ppo_baseline"]
    # ppo_baseline.py has no --batch-size: it used to be refused after fast_td3 had trained for the budget
    assert reproduce.main([*base, "--", *COMMON, "--batch-size", "64"]) == 2
    assert "Unrecognized options: --batch-size" in capsys.readouterr().err
    assert reproduce.main([*base, "--", *COMMON, "--v-min", "5", "--v-max", "1"]) == 2
    assert "reproduce: fast_td3.py: error: --v-min (5.0) must be below --v-max (1.0)" in capsys.readouterr().err
    reference = tmp_path / "ref.json"
    reference.write_text(json.dumps({"h1hand_walk": {"time": [0], "env_step": [0], "return": [0.0]}}))
    with pytest.raises(SystemExit):  # under reproduce's name, with the flag that fixes it
        reproduce.main([*base, "--reference", str(reference), "--", *COMMON])
    assert (f"reproduce.py: error: {reference} has no task 'Pendulum-v1'; it has h1hand_walk: pass --task with one "
            "of them") in capsys.readouterr().err
    assert not out.exists()
    (out / "curves.png").mkdir(parents=True)  # found out only by the plot, after the whole budget
    with pytest.raises(SystemExit):
        reproduce.main([*base, "--reference", str(reference), "--task", "h1hand_walk", "--", *COMMON])
    assert (f"reproduce.py: error: {out / 'curves.png'} is a directory, where the plot goes; move it aside"
            in capsys.readouterr().err)
    assert sorted(path.name for path in out.iterdir()) == ["curves.png"]
    # without --reference, the plot is against the shipped curve file that has the task (h1hand_walk for HBLike's)
    with pytest.raises(SystemExit):
        reproduce.main(["--env", "HBLike-H1Walk-v0", "--budget-s", "60", "--out", str(out), "--scripts", "fast_td3"])
    assert f"{out / 'curves.png'} is a directory, where the plot goes" in capsys.readouterr().err


def test_a_resumed_run_gets_the_flags_too_and_must_be_of_the_env(tmp_path, capsys):
    """Once OUT held a run, a new --env and the flags after -- were ignored without a word."""
    out = tmp_path / "repro"
    base = ["--budget-s", "60", "--out", str(out), "--scripts", "fast_td3"]
    assert reproduce.main(["--env", "Pendulum-v1", *base, "--", *COMMON, "--total-steps", "8"]) == 0
    assert "is done" not in capsys.readouterr().out
    assert reproduce.main(["--env", "Pendulum-v1", *base, "--", *COMMON, "--total-steps", "8"]) == 0
    final = out / "fast_td3" / "checkpoints" / "final.pt"
    assert (f"reproduce: fast_td3 is done ({final}): it reached its --total-steps 8 before its budget; pass -- "
            "--total-steps N for more") in capsys.readouterr().out
    assert reproduce.main(["--env", "Pendulum-v1", *base, "--", *COMMON, "--total-steps", "8", "--bogus", "3"]) == 2
    assert "Unrecognized options: --bogus" in capsys.readouterr().err
    assert reproduce.main(["--env", "Pendulum-v1", *base, "--", *COMMON, "--total-steps", "1e4"]) == 2
    assert "reproduce.py [--total-steps" not in capsys.readouterr().err  # the script's parser answers, not a stand-in
    with pytest.raises(SystemExit) as stop:
        reproduce.main(["--env", "HalfCheetah-v5", *base, "--", *COMMON])
    assert stop.value.code == (f"reproduce: {out / 'fast_td3'} holds a run of Pendulum-v1, not HalfCheetah-v5; pass "
                               "another --out, or --env Pendulum-v1 to continue it")
    assert reproduce.main(["--env", "Pendulum-v1", *base, "--", *COMMON, "--total-steps", "12"]) == 0
    assert torch.load(final, weights_only=False)["counters"]["env_steps"] == 12


def test_a_resume_the_script_finds_nothing_to_train_in_is_done_in_reproduces_flags(tmp_path, capsys):
    """A final.pt that met --total-steps and its budget at once, or went past a budget it is now given,
    made reproduce stop with the script's NothingToTrain (naming --max-wall-time-s, which reproduce
    sets itself), and later scripts never ran."""
    out = tmp_path / "repro"
    final = out / "fast_td3" / "checkpoints" / "final.pt"
    base = ["--env", "Pendulum-v1", "--out", str(out), "--scripts", "fast_td3"]
    assert reproduce.main([*base, "--budget-s", "60", "--", *COMMON, "--total-steps", "2"]) == 0
    # as if its one iteration had taken 61 s: past its 60 s budget as it reached --total-steps
    checkpoint = torch.load(final, weights_only=False)
    checkpoint["counters"]["wall_time_s"] = 61.0
    torch.save(checkpoint, final)
    before = final.read_bytes()
    capsys.readouterr()
    assert reproduce.main([*base, "--budget-s", "100", "--", *COMMON, "--total-steps", "2"]) == 0
    assert (f"reproduce: fast_td3 is done ({final}): it reached its --total-steps; pass -- --total-steps N for "
            "more") in capsys.readouterr().out
    # a budget above the run's own but below what it trained: nothing left under it either
    assert reproduce.main([*base, "--budget-s", "60.5", "--", *COMMON, "--total-steps", "1000"]) == 0
    assert (f"reproduce: fast_td3 is done ({final}): it has trained past --budget-s 60.5 s already; pass a larger "
            "--budget-s for more") in capsys.readouterr().out
    assert final.read_bytes() == before
