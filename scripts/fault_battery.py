"""A fault battery: each fault injected into real runs of fast_td3.py (subprocesses, tiny CPU sizes), and what became
of the run and of what it had already written.

    python scripts/fault_battery.py [--cases nan_injected,kill9] [--kills 20] [--seed S] [--out DIR] [--json FILE]

Each case is a plain function ``case(work_dir, **options) -> {case, passed, what_happened, checks: [{check, ok}]}``
(``passed`` None: not run here); tests/test_fault_battery.py runs the CPU cases. The table at the end lists every
case; the exit status is 1 where any case failed. See docs/faults.md.
"""

from __future__ import annotations

import argparse
import csv
import errno
import hashlib
import json
import math
import os
import random
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "fast_td3.py"
# the tests' CPU sizes: one worker process, tiny networks, a few iterations of 2 envs
TINY = ["--device", "cpu", "--actor-hidden-dims", "8", "--critic-hidden-dims", "8", "--num-envs", "2",
        "--num-workers", "1", "--num-eval-envs", "1", "--batch-size", "16", "--num-atoms", "5", "--buffer-size", "64",
        "--num-updates", "1", "--learning-starts", "2", "--eval-interval", "0"]
LOSSES = ("critic_loss", "q_mean", "critic_grad_norm", "actor_loss", "actor_grad_norm")
BLOWUP_ID = "FaultBattery/InvertedPendulumBlowUp-v0"  # registered only in the nan_blowup case's training process
TIMEOUT = 300  # s for any one run: far beyond what these sizes take, however loaded the machine


# ===== Helpers =====


class Checks(list):
    def add(self, ok, check: str) -> bool:
        self.append({"check": check, "ok": bool(ok)})
        return bool(ok)


def result(case: str, checks: Checks, what_happened: str) -> dict:
    return {"case": case, "passed": bool(checks) and all(c["ok"] for c in checks), "what_happened": what_happened,
            "checks": list(checks)}


def child_env() -> dict:
    """The training processes' environment: this repository (and scripts/, for the blow-up env) importable."""
    path = os.pathsep.join(p for p in (str(REPO), str(REPO / "scripts"), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def td3(*flags) -> list[str]:
    return [sys.executable, str(SCRIPT), *map(str, flags)]


def run(command: list[str], preexec_fn=None, timeout: float = TIMEOUT) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, env=child_env(), cwd=REPO, timeout=timeout,
                          preexec_fn=preexec_fn)


def start(command: list[str], log: Path) -> subprocess.Popen:
    """A training process in a session of its own (its env workers with it), output to ``log``."""
    with open(log, "a") as f:
        return subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, env=child_env(), cwd=REPO,
                                start_new_session=True)


def kill9(process: subprocess.Popen) -> None:
    """SIGKILL to the training process, then to what it leaves of its session (its env workers)."""
    try:
        os.kill(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def last_line(text: str) -> str:
    """The last line of ``text`` that is not a progress bar's (tqdm redraws its bar after \\r)."""
    lines = [line for line in re.split(r"[\r\n]+", text) if line.strip() and not re.search(r"\d+%\|", line)]
    return lines[-1] if lines else ""


def tail(text: str, n: int = 600) -> str:
    return " ".join(text[-n:].split())


def metrics(run_dir: Path) -> tuple[list[str], list[list[str]]]:
    """metrics.csv's header and rows (as written: a torn row is shorter)."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    return (rows[0], rows[1:]) if rows else ([], [])


def number(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def check_metrics(checks: Checks, run_dir: Path, last_env_steps: int | None = None) -> list[dict]:
    """Every row whole, env_steps strictly increasing (no row twice); the rows as dicts."""
    header, rows = metrics(run_dir)
    checks.add(header and header[0] == "env_steps", f"metrics.csv has a header starting with env_steps ({header[:3]})")
    torn = [i for i, row in enumerate(rows) if len(row) != len(header)]
    checks.add(not torn, f"metrics.csv: every one of its {len(rows)} rows has the header's {len(header)} fields "
                         f"(torn: rows {torn[:5]})")
    steps = [number(row[0]) for row in rows if row]
    checks.add(rows and all(b > a for a, b in zip(steps, steps[1:])),
               f"metrics.csv: env_steps strictly increasing, none twice ({len(steps)} rows, last {steps[-1:]})")
    if last_env_steps is not None:
        checks.add(steps[-1:] == [last_env_steps], f"metrics.csv's last row is at env step {last_env_steps}")
    return [dict(zip(header, row)) for row in rows]


def load(path: Path) -> dict:
    import torch

    return torch.load(path, map_location="cpu", weights_only=False)


def loads_as_checkpoint(path: Path) -> str | None:
    """None where fast_td3.load_checkpoint loads ``path`` (with the buffer beside it), else why not."""
    sys.path.insert(0, str(REPO))
    import fast_td3

    try:
        fast_td3.load_checkpoint(path)
        return None
    except Exception as error:  # noqa: BLE001 - the reason is the finding
        return f"{type(error).__name__}: {error}"
    except SystemExit as error:
        return str(error)


def non_finite_tensors(tree, prefix: str = "") -> list[str]:
    import torch

    if isinstance(tree, torch.Tensor):
        return [prefix] if tree.is_floating_point() and not tree.isfinite().all() else []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else ()
    return [name for key, value in items for name in non_finite_tensors(value, f"{prefix}.{key}")]


def check_finite_run(checks: Checks, run_dir: Path, proc: subprocess.CompletedProcess) -> list[dict]:
    """The run completed; metrics whole; every loss finite; final.pt's parameters and optimiser states finite."""
    checks.add(proc.returncode == 0, f"the run exits 0 (got {proc.returncode}: {tail(proc.stderr, 300)})")
    final = run_dir / "checkpoints" / "final.pt"
    if not checks.add(final.exists(), "checkpoints/final.pt written"):
        return []
    rows = check_metrics(checks, run_dir)
    bad = [(row["env_steps"], key) for row in rows for key in LOSSES if not math.isfinite(number(row.get(key)))]
    checks.add(rows and not bad, f"every loss column ({', '.join(LOSSES)}) finite in every row (not: {bad[:4]})")
    broken = non_finite_tensors(load(final)["agent"])
    checks.add(not broken, f"final.pt's parameters, targets, normalisers, optimiser states finite (not: {broken[:4]})")
    return rows


def checkpoints(run_dir: Path) -> list[Path]:
    return sorted((run_dir / "checkpoints").glob("*.pt"))


def newest_complete(run_dir: Path) -> tuple[Path | None, int]:
    """The checkpoint of most env steps that loads, and its env steps (one that does not load fails a check)."""
    best, steps = None, -1
    for path in checkpoints(run_dir):
        try:
            with_steps = load(path)["counters"]["env_steps"]
        except Exception:  # noqa: BLE001
            continue
        if with_steps > steps:
            best, steps = path, with_steps
    return best, steps


def inode_of(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except OSError:
        return None


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ===== The blow-up env (nan_blowup): InvertedPendulum whose motor is 1e12 times too strong now and then =====


def make_blowup_env(every: int = 7, **kwargs):
    """gymnasium's InvertedPendulum-v5, every ``every``-th step of which runs with its actuator gear multiplied by
    1e12: MuJoCo warns "Nan, Inf or huge value in QACC" and restarts its simulation; the gear is restored after."""
    import gymnasium as gym

    class BlowUp(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.steps, self.blow_ups = 0, 0

        def step(self, action):
            self.steps += 1
            if self.steps % every:
                return self.env.step(action)
            model = self.env.unwrapped.model
            gear = model.actuator_gear.copy()
            model.actuator_gear[:, 0] *= 1e12
            action = action if abs(float(action[0])) > 1e-3 else action + 0.5  # a force, however small the action
            try:
                self.blow_ups += 1
                return self.env.step(action)
            finally:
                model.actuator_gear[:] = gear

    return BlowUp(gym.make("InvertedPendulum-v5", **kwargs).unwrapped)


def train_with_blowup_env(argv: list[str]) -> None:
    """fast_td3.main with BLOWUP_ID registered (the env workers make it from the spec's entry point)."""
    import gymnasium as gym

    gym.register(BLOWUP_ID, entry_point="fault_battery:make_blowup_env", max_episode_steps=1000)
    sys.path.insert(0, str(REPO))
    import fast_td3

    fast_td3.main(argv)


# ===== The cases =====


def nan_injected(work: Path, seed: int = 0, **_) -> dict:
    """--nan-injection-rate: observations turn NaN in the env workers; the run ends and resets those envs."""
    checks, out = Checks(), work / "run"
    proc = run(td3("--env", "InvertedPendulum-v5", *TINY, "--nan-injection-rate", "0.1", "--total-steps", "80",
                   "--log-interval", "4", "--seed", seed, "--out", out))
    rows = check_finite_run(checks, out, proc)
    resets = [number(row.get("env/nonfinite_resets")) for row in rows]
    checks.add(resets and max(resets) > 0, f"env/nonfinite_resets > 0 in metrics.csv (last {resets[-1:]})")
    return result("nan_injected", checks, f"rate 0.1 over 40 iterations of 2 envs: exit {proc.returncode}, "
                                          f"env/nonfinite_resets reached {max(resets, default=math.nan):g}")


def nan_blowup(work: Path, seed: int = 0, **_) -> dict:
    """A real MuJoCo model driven to blow up (forces 1e12 times too strong every 7th step of each env)."""
    checks, out = Checks(), work / "run"
    launcher = ("import sys; sys.path.insert(0, sys.argv.pop(1)); import fault_battery; "
                "fault_battery.train_with_blowup_env(sys.argv[1:])")
    proc = run([sys.executable, "-c", launcher, str(REPO / "scripts"), "--env", BLOWUP_ID, *TINY, "--total-steps", "80",
                "--log-interval", "4", "--seed", str(seed), "--out", str(out)])
    rows = check_finite_run(checks, out, proc)
    resets = [number(row.get("env/nonfinite_resets")) for row in rows]
    # each of the 2 training envs blows up at its 7th, 14th, ... step: 5 times each in 40 steps
    checks.add(resets and max(resets) >= 5, f"env/nonfinite_resets counts the blow-ups (last {resets[-1:]}, >= 5)")
    warned = "Nan, Inf or huge value" in proc.stdout + proc.stderr
    return result("nan_blowup", checks, f"InvertedPendulum with a 1e12x motor every 7th step, 40 iterations: exit "
                                        f"{proc.returncode}, env/nonfinite_resets {max(resets, default=math.nan):g}"
                                        f"{', MuJoCo warned of a huge QACC' if warned else ''}")


def children(pid: int) -> dict[int, str]:
    """{pid: command line} of ``pid``'s child processes (from /proc)."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                found[int(stat.parent.name)] = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):  # ended meanwhile
            continue
    return found


def wait_for(condition, process: subprocess.Popen | None, timeout: float = TIMEOUT, poll: float = 0.2) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if (process is not None and process.poll() is not None) or time.monotonic() > deadline:
            return condition()
        time.sleep(poll)
    return True


def rows_logged(run_dir: Path) -> int:
    try:
        return len(metrics(run_dir)[1])
    except (OSError, IndexError):
        return 0


def worker_sigkill(work: Path, seed: int = 0, **_) -> dict:
    """A 2-worker run, one worker SIGKILLed once two rows are logged (the run is set for 10M steps: mid-run)."""
    checks, out, log = Checks(), work / "run", work / "run.log"
    flags = [*TINY, "--num-workers", "2", "--total-steps", "10000000", "--log-interval", "2"]
    process = start(td3("--env", "Pendulum-v1", *flags, "--seed", seed, "--out", out), log)
    killed = None
    try:
        if not checks.add(wait_for(lambda: rows_logged(out) >= 2, process), "the run logs two metrics rows"):
            return result("worker_sigkill", checks, f"no rows: {tail(log.read_text())}")
        # SubprocVecEnv starts its workers from a forkserver, the run's child; the eval env steps in the run itself
        servers = [pid for pid, command in children(process.pid).items() if "multiprocessing.forkserver" in command]
        workers = sorted(children(servers[0])) if len(servers) == 1 else []
        if not checks.add(len(workers) == 2, f"two env worker processes under the run's forkserver ({workers})"):
            return result("worker_sigkill", checks, "workers not found")
        killed = workers[1]
        before = metrics(out)[1]
        os.kill(killed, signal.SIGKILL)
        process.wait(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            kill9(process)
    output = log.read_text()
    message = last_line(output)
    checks.add(process.returncode == 1, f"the run exits 1 (got {process.returncode})")
    checks.add("Traceback" not in output, "no traceback, a message")
    checks.add(f"(pid {killed})" in message and "was killed by SIGKILL" in message and "EnvWorker" not in message
               and "--resume" in message, f"the last line names the worker, SIGKILL and the --resume: {message!r}")
    found = checkpoints(out)
    one = len(found) == 1 and found[0].name.startswith("step_") and found[0].with_suffix(".buffer").exists()
    if not checks.add(one, f"one step_*.pt with its .buffer ({[p.name for p in found]})"):
        return result("worker_sigkill", checks, message)
    stopped = load(found[0])["counters"]
    checks.add(str(found[0]) in message, "the message's --resume names that checkpoint")
    target = 2 * (stopped["iteration"] + 3)
    resumed = run(td3("--resume", found[0], "--total-steps", target))
    checks.add(resumed.returncode == 0, f"--resume exits 0 ({resumed.returncode}: {tail(resumed.stderr, 300)})")
    checks.add(f"replay buffer restored: {stopped['iteration']}" in resumed.stdout,
               "the resume restores the replay buffer written at the stop")
    final = out / "checkpoints" / "final.pt"
    if checks.add(final.exists(), "final.pt written"):
        counters = load(final)["counters"]
        checks.add(counters["iteration"] == stopped["iteration"] + 3 and counters["updates"] == stopped["updates"] + 3,
                   f"final.pt: 3 iterations and updates past the stop ({counters['iteration']}, {counters['updates']})")
    check_metrics(checks, out, target)
    kept = [r for r in before if number(r[0]) <= stopped["env_steps"]]
    after = metrics(out)[1][: len(kept)]
    checks.add(kept and after == kept, f"the {len(kept)} rows logged up to the stop are kept as they were")
    return result("worker_sigkill", checks, f"worker pid {killed} SIGKILLed at iteration >= 4: exit "
                                            f"{process.returncode} with {message!r}; resumed from {found[0].name} "
                                            f"to env step {target}, exit {resumed.returncode}")


CAUGHT = {"checkpoint": "as checkpoints were written (a *.tmp seen)",
          "metrics": "as metrics.csv was written (a *.tmp seen)"}
MISSED = "just after metrics.csv was rewritten (its *.tmp missed)"


def catch_write(out: Path, mode: str, before: set, inode: int | None, process: subprocess.Popen) -> str | None:
    """Polls (every 0.5 ms) for a *.tmp not in ``before`` (checkpoints/ or metrics.tmp); which kill it is, or None
    where the run ended first. metrics.csv is rewritten once a start (a new file: another inode than ``inode``, the
    one before the start), so that window can be missed."""
    pattern = "checkpoints/*.tmp" if mode == "checkpoint" else "metrics.tmp"
    deadline = time.monotonic() + TIMEOUT
    while process.poll() is None and time.monotonic() < deadline:
        if set(out.glob(pattern)) - before:
            return CAUGHT[mode]
        if mode == "metrics" and inode is not None and inode_of(out / "metrics.csv") not in (inode, None):
            return MISSED
        time.sleep(0.0005)
    return None


def kill9_case(work: Path, kills: int = 20, seed: int = 0, **_) -> dict:
    """kill -9 of the training process at ``kills`` seeded moments, at random or as a checkpoint, its replay buffer or
    metrics.csv is being written (a *.tmp seen), each followed by --resume from the newest complete checkpoint."""
    rng = random.Random(seed)
    checks, out, log = Checks(), work / "run", work / "runs.log"
    # a checkpoint and a 2.6 MB replay buffer every iteration: writes are most of the run's time
    flags = [*TINY, "--buffer-size", "20000", "--total-steps", "1000000", "--log-interval", "1", "--save-interval", "1",
             "--save-buffer", "always"]
    # every 5th the moment metrics.csv is rewritten (the first row after a start), half the rest as a checkpoint or
    # its replay buffer is being written
    modes = ["metrics" if i % 5 == 4 else "checkpoint" if i % 2 else "random" for i in range(kills)]
    rng.shuffle(modes)
    counts = dict.fromkeys(("at a random moment", CAUGHT["checkpoint"], CAUGHT["metrics"], MISSED,
                            "with a *.tmp left behind"), 0)
    left_kinds: dict[str, int] = {}
    previous, all_loaded, monotone, continued = -1, True, True, True
    for i, mode in enumerate(modes):
        newest, steps = newest_complete(out) if out.exists() else (None, -1)
        if newest is not None:
            if why := loads_as_checkpoint(newest):
                all_loaded = checks.add(False, f"kill {i}: the newest complete checkpoint {newest.name} loads ({why})")
            monotone &= steps >= previous
            previous = steps
        command = (td3("--env", "Pendulum-v1", *flags, "--seed", seed, "--out", out) if newest is None else
                   td3("--resume", newest, "--total-steps", "1000000"))
        tmps_before, inode = set(out.glob("**/*.tmp")) if out.exists() else set(), inode_of(out / "metrics.csv")
        process = start(command, log)
        try:
            if newest is None:  # the first kill comes once there is a checkpoint to resume
                if not wait_for(lambda: bool(checkpoints(out)), process, poll=0.05):
                    checks.add(False, f"kill {i}: the first run writes a checkpoint ({tail(log.read_text())})")
                    break
            if mode == "random":
                time.sleep(rng.uniform(0.0, 3.0))  # start-up (imports, envs) takes ~2 s of it
                counts["at a random moment"] += 1
            else:
                caught = catch_write(out, mode, tmps_before, inode, process)
                if not caught:
                    checks.add(False, f"kill {i}: a {mode} write seen before the run ended ({tail(log.read_text())})")
                    break
                counts[caught] += 1
        finally:
            kill9(process)
        if process.returncode != -signal.SIGKILL:
            checks.add(False, f"kill {i}: the process was alive to be killed (exit {process.returncode})")
        if left := set(out.glob("**/*.tmp")) - tmps_before:
            counts["with a *.tmp left behind"] += 1
            for path in left:  # step_N.tmp, step_N.buffer.tmp, metrics.tmp
                kind = "metrics.tmp" if path.name == "metrics.tmp" else re.sub(r"step_\d+|final", "<ckpt>", path.name)
                left_kinds[kind] = left_kinds.get(kind, 0) + 1
        if newest is not None:  # checkpoints written since carry on from the resumed one's counters
            resumed = load(newest)["counters"]
            for path in checkpoints(out):
                counters = load(path)["counters"]
                if path.stat().st_mtime > newest.stat().st_mtime and counters["env_steps"] > resumed["env_steps"]:
                    continued &= counters["wall_time_s"] >= resumed["wall_time_s"]
    broken = [f"{p.name}: {why}" for p in checkpoints(out) if (why := loads_as_checkpoint(p))]
    checks.add(not broken, f"every one of the {len(checkpoints(out))} *.pt files loads: no *.tmp promoted over a good "
                           f"file, no torn checkpoint (not: {broken[:3]})")
    checks.add(all_loaded, "before every resume the newest complete checkpoint loaded")
    checks.add(monotone, "the newest complete checkpoint never went back (env steps non-decreasing over the kills)")
    checks.add(continued, "checkpoints written after a resume carry on the resumed one's counters (wall_time_s)")
    newest, steps = newest_complete(out)
    target = steps + 20
    final = run(td3("--resume", newest, "--total-steps", target))
    checks.add(final.returncode == 0, f"the last --resume ({newest.name}) runs to env step {target} and exits 0 "
                                      f"({final.returncode}: {tail(final.stderr, 300)})")
    final_pt = out / "checkpoints" / "final.pt"
    checks.add(final_pt.exists() and load(final_pt)["counters"]["env_steps"] == target, "final.pt at that env step")
    rows = check_metrics(checks, out, target)
    checks.add(all(number(row["iteration"]) * 2 == number(row["env_steps"]) for row in rows),
               "every row's iteration is env_steps / 2 (no row from another branch of the run)")
    left = ", ".join(f"{v} {k}" for k, v in sorted(left_kinds.items())) or "none"
    kinds = ", ".join(f"{v} {k}" for k, v in counts.items())
    return result("kill9", checks, f"{kills} kills ({kinds}; left: {left}); the newest checkpoint reached env step "
                                   f"{steps}; the last resume exit {final.returncode}")


def full_disk(work: Path, seed: int = 0, **_) -> dict:
    """A run resumed with RLIMIT_FSIZE below a checkpoint's size (SIGXFSZ ignored: writes fail with EFBIG): its
    periodic checkpoints and its final one cannot be written."""
    checks, out = Checks(), work / "run"
    first = run(td3("--env", "Pendulum-v1", *TINY, "--total-steps", "20", "--log-interval", "5", "--save-interval", "5",
                    "--seed", seed, "--out", out))
    good = out / "checkpoints" / "final.pt"
    if not checks.add(first.returncode == 0 and good.exists(), f"a first run writes final.pt ({first.returncode})"):
        return result("full_disk", checks, tail(first.stderr))
    before = {path: sha256(path) for path in checkpoints(out)}
    size = good.stat().st_size
    limit = size // 2  # above metrics.csv, config.yaml and the TensorBoard events of these rows, below a checkpoint

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = run(td3("--resume", good, "--total-steps", "40", "--log-interval", "2", "--save-interval", "2"),
               preexec_fn=limited)
    output, message, efbig = proc.stdout + proc.stderr, last_line(proc.stderr), os.strerror(errno.EFBIG)
    checks.add(proc.returncode not in (0, None) and proc.returncode > 0,
               f"the run exits non-zero, not by a signal (got {proc.returncode})")
    checks.add("Traceback" not in output, f"a message, not a traceback ({tail(proc.stderr, 300)})")
    warnings = [line for line in re.split(r"[\r\n]+", output) if "warning" in line.lower() and "step_" in line]
    checks.add(warnings, f"a warning line naming a failed periodic checkpoint (step_*.pt) ({warnings[:1]})")
    checks.add(message.startswith("fast_td3.py: error:") and str(good) in message,
               f"the last line is the script's error message naming the last good checkpoint {good}: {message!r}")
    checks.add(efbig in message or "EFBIG" in message or "File too large" in message or "write" in message.lower(),
               f"that message says a write failed (this run's {efbig!r}; torch.save may report it as a RuntimeError)")
    rows = check_metrics(checks, out)
    checks.add(rows and number(rows[-1]["env_steps"]) == 40, "training went on past the failed periodic checkpoints "
                                                             "to env step 40 (metrics.csv)")
    kept = {path: sha256(path) for path in before if path.exists()}
    checks.add(kept == before, f"the checkpoints written before ({', '.join(p.name for p in before)}) are unchanged")
    checks.add(loads_as_checkpoint(good) is None, f"{good.name} still loads")
    extra = sorted(p.name for p in set(checkpoints(out)) - set(before))
    checks.add(not extra, f"no checkpoint half-written under a *.pt name ({extra})")
    return result("full_disk", checks, f"resumed with files limited to {limit} bytes (a checkpoint is {size}): exit "
                                       f"{proc.returncode}, last line {message!r}")


def oom_gpu(work: Path, **_) -> dict:
    """Far too large requests on the GPU: a replay buffer of 1e10 steps per env, and 2**27 Playground envs."""
    import torch

    if not torch.cuda.is_available():
        return {"case": "oom_gpu", "passed": None, "what_happened": "not run: needs a CUDA device", "checks": []}
    checks, happened = Checks(), []
    for name, flags in {
        "buffer": ["--env", "InvertedPendulum-v5", "--num-envs", "1024", "--buffer-size", str(10**10)],
        "envs": ["--env", "CartpoleBalance", "--num-envs", str(2**27), "--buffer-size", "8"],
    }.items():
        out = work / name
        proc = run(td3(*flags, "--device", "cuda", "--total-steps", str(2**28), "--out", out))
        message = last_line(proc.stderr)
        checks.add(proc.returncode > 0, f"{name}: exits non-zero, not by a signal ({proc.returncode})")
        checks.add("Traceback" not in proc.stderr, f"{name}: a message, not a traceback ({tail(proc.stderr, 300)})")
        checks.add(not out.exists() or not any(out.iterdir()), f"{name}: nothing written in the run dir")
        happened.append(f"{name}: exit {proc.returncode}, {message!r}")
    return result("oom_gpu", checks, "; ".join(happened))


CASES = {"nan_injected": nan_injected, "nan_blowup": nan_blowup, "worker_sigkill": worker_sigkill,
         "kill9": kill9_case, "full_disk": full_disk, "oom_gpu": oom_gpu}
CPU_CASES = [name for name in CASES if name != "oom_gpu"]


def run_case(name: str, work: Path, **options) -> dict:
    """CASES[name] in ``work`` (made empty); an exception of the battery itself is a failed case, with its trace."""
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    began = time.monotonic()
    try:
        outcome = CASES[name](work, **options)
    except Exception:  # noqa: BLE001
        outcome = {"case": name, "passed": False, "what_happened": "the battery failed: " + traceback.format_exc(),
                   "checks": []}
    outcome["seconds"] = round(time.monotonic() - began, 1)
    return outcome


def verdict(outcome: dict) -> str:
    return "not run" if outcome["passed"] is None else "passed" if outcome["passed"] else "FAILED"


def table(results: list[dict]) -> str:
    lines = [f"{'case':<16} {'result':<8} {'s':>6}  what happened"]
    for r in results:
        lines.append(f"{r['case']:<16} {verdict(r):<8} {r.get('seconds', 0):>6}  {r['what_happened']}")
        lines += [f"{'':<16}   failed check: {c['check']}" for c in r["checks"] if not c["ok"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], prog="fault_battery.py")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    parser.add_argument("--kills", type=int, default=20, help="kill -9 moments of the kill9 case")
    parser.add_argument("--seed", type=int, default=0, help="the runs' --seed and the kill9 moments' generator")
    parser.add_argument("--out", help="work directory, kept (default: a temporary one, removed)")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)
    names = [name.strip() for name in args.cases.split(",") if name.strip()]
    if unknown := [name for name in names if name not in CASES]:
        parser.error(f"unknown case(s) {', '.join(unknown)}; the cases are {', '.join(CASES)}")
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fault_battery_"))
    try:
        results = []
        for name in names:
            print(f"{name} ...", flush=True)
            results.append(run_case(name, root / name, kills=args.kills, seed=args.seed))
            print(f"{name}: {verdict(results[-1])}", flush=True)
    finally:
        if not args.out:
            shutil.rmtree(root, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    return 1 if any(r["passed"] is False for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
