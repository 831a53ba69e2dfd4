"""The appendix's protections (issue #41): a run whose training diverges stops at its next row (or save) with the
newest checkpoint and writes none of the corrupt state; a kill -9 never costs the newest complete checkpoint nor
leaves torn metrics rows behind a resume; a full disk skips a periodic checkpoint with a warning and stops a last one
with the checkpoint to resume; a start that runs out of memory says what the replay buffer needs and what fits."""

import errno
import math
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import fast_td3
import ppo_baseline

REPO = Path(__file__).resolve().parents[1]
# 2 env steps an iteration; a row every 2 iterations, a checkpoint every 4 (env steps 8, 16, ...)
TINY = ["--env", "Pendulum-v1", "--device", "cpu", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16",
        "--num-envs", "2", "--num-eval-envs", "1", "--batch-size", "32", "--num-atoms", "11", "--buffer-size", "500",
        "--num-updates", "1", "--learning-starts", "2", "--log-interval", "2", "--eval-interval", "0",
        "--save-interval", "4"]


def tensors(state):
    if torch.is_tensor(state):
        yield state
    elif isinstance(state, dict):
        for value in state.values():
            yield from tensors(value)
    elif isinstance(state, (list, tuple)):
        for value in state:
            yield from tensors(value)


def assert_loads_finite(path: Path) -> None:
    agent = fast_td3.load_checkpoint(path)["agent"]
    floats = [t for t in tensors(agent) if t.is_floating_point()]
    assert floats and all(t.isfinite().all() for t in floats), path


def break_after(monkeypatch, updates: int, fault) -> None:
    """From the ``updates``-th critic update on, ``fault(agent, metrics)`` corrupts what it did."""
    original, calls = fast_td3.FastTD3.update_critic, []

    def update_critic(self, batch):
        metrics = original(self, batch)
        calls.append(1)
        return fault(self, metrics) if len(calls) >= updates else metrics

    monkeypatch.setattr(fast_td3.FastTD3, "update_critic", update_critic)


def test_a_loss_turning_non_finite_stops_at_its_row_without_a_checkpoint(tmp_path, monkeypatch):
    """The updates start at iteration 3; the 12th (iteration 14) returns a NaN critic loss: the row of iteration 14
    (env step 28) stops the run before that iteration's checkpoint step_28.pt; step_24.pt is the newest."""
    break_after(monkeypatch, 12, lambda agent, metrics: {**metrics, "critic_loss": torch.tensor(math.nan)})
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stopped:
        fast_td3.main([*TINY, "--total-steps", "1000", "--out", str(out)])
    newest = out / "checkpoints" / "step_24.pt"
    assert stopped.value.code == (  # a message: exit status 1
        f"fast_td3.py: error: critic_loss nan at env step 28: the training diverged; no checkpoint is written (its "
        f"state is corrupt); the newest checkpoint is {newest}: continue with python fast_td3.py --resume {newest}")
    assert sorted(path.name for path in (out / "checkpoints").iterdir()) == ["step_16.pt", "step_24.pt", "step_8.pt"]
    assert_loads_finite(newest)


def test_an_agent_with_non_finite_parameters_is_never_checkpointed(tmp_path, monkeypatch):
    """No rows (--log-interval 0): the 12th update's NaN weights reach the save at env step 32 (iteration 16)."""

    def nan_weights(agent, metrics):
        with torch.no_grad():
            next(agent.parameters()).fill_(math.nan)
        return metrics

    break_after(monkeypatch, 12, nan_weights)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stopped:
        fast_td3.main([*TINY, "--log-interval", "0", "--total-steps", "1000", "--out", str(out)])
    newest = out / "checkpoints" / "step_24.pt"
    assert stopped.value.code == (
        "fast_td3.py: error: the agent's parameters are non-finite at env step 32: the training diverged; step_32.pt "
        f"is not written; the newest checkpoint is {newest}: continue with python fast_td3.py --resume {newest}")
    assert sorted(path.name for path in (out / "checkpoints").iterdir()) == ["step_16.pt", "step_24.pt", "step_8.pt"]
    assert_loads_finite(newest)


def env_steps_column(path: Path) -> list[str]:
    return [line.split(",")[0] for line in path.read_text().splitlines()[1:]]


@pytest.mark.parametrize("torn", ["1", "1,0.5\r\n"], ids=["no-line-end", "too-few-fields"])
def test_a_torn_last_metrics_row_is_dropped_on_resume(tmp_path, capsys, torn):
    """A kill -9 as a row was appended leaves its start: "1" of "18,..." parses as env step 1, before the checkpoint."""
    out = tmp_path / "run"
    fast_td3.main([*TINY, "--total-steps", "16", "--out", str(out)])
    assert env_steps_column(out / "metrics.csv") == ["4", "8", "12", "16"]
    with open(out / "metrics.csv", "a", newline="") as f:
        f.write(torn)
    capsys.readouterr()
    fast_td3.main(["--resume", str(out / "checkpoints" / "step_8.pt"), "--total-steps", "16"])
    printed = capsys.readouterr().out
    assert "metrics.csv: dropped 1 rows cut short (a kill as they were written)" in printed
    assert "metrics.csv: dropped 2 rows logged after env step 8 (the checkpoint's)" in printed
    assert env_steps_column(out / "metrics.csv") == ["4", "8", "12", "16"]


KILLED_MID_WRITE = """
import os, signal, sys, torch
import fast_td3
save = torch.save
def save_half(state, f):  # half the file, then the kill
    save(state, f)
    f.flush()
    os.truncate(f.name, os.path.getsize(f.name) // 2)
    os.kill(os.getpid(), signal.SIGKILL)
torch.save = save_half
fast_td3.main(sys.argv[1:])
"""


def test_a_kill_as_a_checkpoint_is_written_leaves_the_previous_one_to_resume(tmp_path):
    """final.pt of a run extended by a resume is written again: killed mid-write, the older final.pt is intact and
    resumes past the half-written final.tmp beside it."""
    out = tmp_path / "run"
    fast_td3.main([*TINY, "--total-steps", "16", "--out", str(out)])
    final = out / "checkpoints" / "final.pt"
    before = final.read_bytes()
    killed = subprocess.run([sys.executable, "-c", KILLED_MID_WRITE, "--resume", str(final), "--total-steps", "24"],
                            capture_output=True, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert final.read_bytes() == before and (out / "checkpoints" / "final.tmp").exists()
    assert fast_td3.main(["--resume", str(final), "--total-steps", "24"])["env_steps"] == 24
    assert fast_td3.load_checkpoint(final)["counters"]["env_steps"] == 24


def fail_writing(monkeypatch, name: str) -> None:
    """torch.save of checkpoints/``name`` writes part of the file, then the disk is full."""
    save = torch.save

    def save_or_fail(state, f):
        if Path(f.name).name == name:
            f.write(b"half a checkpoint")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return save(state, f)

    monkeypatch.setattr(torch, "save", save_or_fail)


def test_a_periodic_checkpoint_on_a_full_disk_is_skipped_with_a_warning(tmp_path, capsys, monkeypatch):
    fail_writing(monkeypatch, "step_16.tmp")
    out = tmp_path / "run"
    fast_td3.main([*TINY, "--total-steps", "32", "--out", str(out)])
    checkpoints = out / "checkpoints"
    assert (f"warning: cannot write {checkpoints / 'step_16.pt'} ([Errno 28] No space left on device); training goes "
            f"on and the newest checkpoint {checkpoints / 'step_8.pt'} is intact") in capsys.readouterr().out
    assert sorted(path.name for path in checkpoints.iterdir()) == ["final.pt", "step_24.pt", "step_8.pt"]
    assert_loads_finite(checkpoints / "step_8.pt")


@pytest.mark.parametrize("name", ["final.tmp", "final.buffer.tmp"])
def test_a_last_checkpoint_on_a_full_disk_stops_with_the_one_to_resume(tmp_path, monkeypatch, name):
    """final.pt, or its replay buffer, fails."""
    fail_writing(monkeypatch, name)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stopped:
        fast_td3.main([*TINY, "--total-steps", "16", "--save-buffer", "always", "--out", str(out)])
    checkpoints = out / "checkpoints"
    failed, newest = (checkpoints / "final.pt", checkpoints / "step_8.pt") if name == "final.tmp" else (
        checkpoints / "final.buffer", checkpoints / "final.pt")
    assert stopped.value.code == (
        f"fast_td3.py: error: cannot write {failed} ([Errno 28] No space left on device); the newest checkpoint is "
        f"{newest}: continue with python fast_td3.py --resume {newest} once {out} has room (free disk space) and is "
        "writable")
    assert not list(checkpoints.glob("*.tmp"))
    assert_loads_finite(newest)



def test_checkpoints_too_large_for_the_file_system_leave_the_older_ones(tmp_path):
    """A real write failure: a resumed run whose files may not pass 20 kB (a checkpoint is ~45 kB) fails with EFBIG in
    torch.save: its periodic checkpoint is skipped with a warning, its final.pt leaves the older final.pt intact."""
    out = tmp_path / "run"
    fast_td3.main([*TINY, "--total-steps", "16", "--out", str(out)])
    final = out / "checkpoints" / "final.pt"
    before = final.read_bytes()

    def limit_file_size():  # SIGXFSZ ignored (Python's default too): a write past the limit fails with EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, resource.RLIM_INFINITY))

    limited = subprocess.run([sys.executable, "fast_td3.py", "--resume", str(final), "--total-steps", "32"], cwd=REPO,
                             capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                             preexec_fn=limit_file_size)
    assert limited.returncode == 1, limited.stderr[-2000:]
    assert (f"warning: cannot write {out / 'checkpoints' / 'step_24.pt'} ([Errno 27] File too large); training goes "
            f"on and the newest checkpoint {final} is intact") in limited.stdout
    assert limited.stderr.strip().splitlines()[-1] == (
        f"fast_td3.py: error: cannot write {final} ([Errno 27] File too large); the newest checkpoint is {final}: "
        f"continue with python fast_td3.py --resume {final} once {out} has room (free disk space) and is writable")
    assert final.read_bytes() == before
    assert sorted(path.name for path in (out / "checkpoints").iterdir()) == ["final.pt", "step_8.pt"]
    assert fast_td3.main(["--resume", str(final), "--total-steps", "32"])["env_steps"] == 32


WRITE_ASIDE_LIMITED = """
import resource, signal, sys, torch
from pathlib import Path
import fast_td3
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, resource.RLIM_INFINITY))
try:
    fast_td3.write_aside({"weights": torch.zeros(100_000)}, Path(sys.argv[1]), Path(sys.argv[1] + ".tmp"))
except OSError as error:
    print(repr(error))
"""


def test_a_write_past_the_file_size_limit_raises_its_oserror_and_leaves_nothing(tmp_path):
    """Where the limit is passed inside torch's zip writer, torch raises a RuntimeError ("unexpected pos"); the
    OSError (EFBIG) behind it is what write_aside raises, as for a full disk (ENOSPC)."""
    written = subprocess.run([sys.executable, "-c", WRITE_ASIDE_LIMITED, str(tmp_path / "state.pt")], cwd=REPO,
                             capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert written.stdout.strip() == "OSError(27, 'File too large')", written.stderr[-2000:]
    assert not list(tmp_path.iterdir())

OUT_OF_MEMORY = ("CUDA out of memory. Tried to allocate 0.45 GiB. GPU 0 has a total capacity of 79.19 GiB of which "
                 "0.30 GiB is free. Of the allocated memory 78.2 GiB is allocated by PyTorch")


def test_a_start_out_of_memory_says_what_the_replay_buffer_needs_and_what_fits(tmp_path, monkeypatch):
    """The buffer passes the check against the free memory (3 GiB, said), then its allocation runs out of memory."""
    zeros = torch.zeros

    def zeros_or_out_of_memory(*size, **kwargs):
        if torch.Size(size if isinstance(size[0], int) else size[0]).numel() > 10**8:
            raise torch.OutOfMemoryError(OUT_OF_MEMORY)
        return zeros(*size, **kwargs)

    monkeypatch.setattr(torch, "zeros", zeros_or_out_of_memory)
    monkeypatch.setattr(fast_td3, "free_memory", lambda device: 3 * 2**30)
    with pytest.raises(SystemExit) as stopped:
        fast_td3.main([*TINY, "--buffer-size", "20000000", "--out", str(tmp_path / "run")])
    needed = 2 * 20_000_000 * (4 * (3 + 3 + 3 + 3 + 1 + 1) + 2)  # bytes: float32 obs x 4, action, reward; 2 flags
    assert stopped.value.code == (
        f"fast_td3.py: error: out of memory (CUDA out of memory. Tried to allocate 0.45 GiB); the replay buffer (2 "
        f"envs x 20000000 steps) needs 2.2 GiB but cpu has 3.0 GiB free; lower --buffer-size to at most "
        f"{int(20_000_000 * 1.5 * 2**30 / needed)} or --num-envs to at most 1 (half the free memory: the rest is for "
        "the networks and envs)")


def test_a_start_out_of_memory_without_a_replay_buffer_says_to_use_fewer_envs(tmp_path, monkeypatch):
    def out_of_memory(*args, **kwargs):
        raise torch.OutOfMemoryError(OUT_OF_MEMORY)

    monkeypatch.setattr(ppo_baseline, "PPO", out_of_memory)
    with pytest.raises(SystemExit) as stopped:
        ppo_baseline.main(["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "2", "--num-eval-envs", "1",
                           "--out", str(tmp_path / "run")])
    assert stopped.value.code == ("ppo_baseline.py: error: out of memory (CUDA out of memory. Tried to allocate 0.45 "
                                  "GiB); use fewer --num-envs")
