"""Train several algorithms on one task under the same wall-clock budget, resumably, then plot them
next to the FastTD3 report's curves.

    python scripts/reproduce.py --env T1JoystickFlat --budget-s 1200 --out runs/t1_repro \\
        --scripts fast_td3 ppo_baseline

Each script runs in ``OUT/<script>`` with ``--max-wall-time-s BUDGET`` (its ``wall_time_s`` clock:
compiles count, evaluations do not), one after the other. Run the same command again after an
interruption: a script whose furthest checkpoint is ``checkpoints/final.pt`` is done and skipped
(continued with a larger ``--budget-s``, or, where it reached its ``--total-steps`` first, with a
larger ``-- --total-steps``), one whose furthest is a ``step_*.pt`` resumes from it, one that
never wrote a checkpoint is moved aside and starts again, the rest start. OUT's runs must be of
``--env``. SIGTERM or Ctrl-C is passed on to the running script, which writes a checkpoint and
stops (exit status 0); reproduce then stops too, with the status a shell gives a command that
signal stopped (128 + its number: 143, 130). A script that fails stops it with the script's
status. Flags after ``--`` go to every script, when it starts and when it resumes (they must be
flags all of them know, for example ``--seed 2``; a resumed script refuses those it cannot change).
Then it writes ``OUT/curves.png`` and prints every curve read off at the ``--at`` times (see
scripts/plot_curves.py), against ``--reference``: by default the report's curve file in
reference/paper_curves/ that has the task (none has, for example, gymnasium tasks: then no plot).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = ("fast_td3", "fast_sac", "ppo_baseline")
LABELS = {"fast_td3": "FastTD3", "fast_sac": "FastSAC", "ppo_baseline": "PPO"}


def command_for(script: str, run_dir: Path, env: str, budget_s: float, extra: list[str]) -> list[str] | str:
    """The command that continues ``script``'s run of ``env`` (a canonical name) in ``run_dir`` up to
    ``budget_s``, with the ``extra`` flags; or, where there is nothing left to do, a line saying so:
    its furthest checkpoint is a final.pt written under this budget or a larger one, or one that
    reached its --total-steps before its budget while ``extra`` raises no --total-steps."""
    checkpoints = run_dir / "checkpoints"
    base = [sys.executable, str(REPO / f"{script}.py")]
    final = checkpoints / "final.pt"
    partial = sorted(checkpoints.glob("step_*.pt"), key=lambda p: int(p.stem.removeprefix("step_")))
    if not final.exists() and not partial:
        return [*base, "--env", env, "--out", str(run_dir), "--max-wall-time-s", str(budget_s), *extra]
    furthest = final if final.exists() else partial[-1]
    saved = saved_state(furthest, run_dir, script)
    # A finished run continued under a larger budget and stopped again leaves a step_*.pt past
    # its final.pt: it goes on from there. (Iterations, not file times: a copy reorders those.)
    if furthest == final and partial:
        later = saved_state(partial[-1], run_dir, script)
        if later["iteration"] > saved["iteration"]:
            furthest, saved = partial[-1], later
    if saved["env"] != env:
        raise SystemExit(f"reproduce: {run_dir} holds a run of {saved['env']}, not {env}; pass another --out, "
                         f"or --env {saved['env']} to continue it")
    resume = [*base, "--resume", str(furthest), "--max-wall-time-s", str(budget_s), *extra]
    if furthest != final:
        return resume
    if saved["wall_time_s"] < saved["budget"]:  # it stopped at its --total-steps, not at its budget
        flags = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
        flags.add_argument("--total-steps", default=None)  # a malformed value is the script's parser's to refuse
        total_steps = flags.parse_known_args(extra)[0].total_steps
        with contextlib.suppress(TypeError, ValueError):
            if int(total_steps) > saved["total_steps"]:
                return resume
        return (f"is done ({final}): it reached its --total-steps {saved['total_steps']} before its budget; "
                "pass -- --total-steps N for more")
    if budget_s > saved["budget"]:  # a larger budget continues the finished run
        return resume
    return f"is done ({final}): it spent its budget of {saved['budget']:g} s; pass a larger --budget-s for more"


def saved_state(checkpoint: Path, run_dir: Path, script: str) -> dict:
    """What ``command_for`` reads from a checkpoint: its ``iteration`` and ``wall_time_s``, and the
    run's ``env``, ``total_steps`` and ``budget`` (its --max-wall-time-s; inf where it had none).
    Read from the checkpoint itself: config.yaml is rewritten as soon as a run starts, so after a
    continuation that died early it names a budget that was never reached."""
    import torch

    try:
        loaded = torch.load(checkpoint, map_location="cpu", weights_only=False)
        counters, config = loaded["counters"], loaded["config"]
        return {"iteration": int(counters["iteration"]), "wall_time_s": float(counters["wall_time_s"]),
                "env": config["env"], "total_steps": int(config["total_steps"]),
                "budget": float(config["max_wall_time_s"] or math.inf)}
    except Exception as error:  # unreadable, truncated, or not one of the scripts' checkpoints
        raise SystemExit(f"reproduce: cannot read {checkpoint} ({type(error).__name__}: {error}); "
                         f"move {run_dir} aside to start {script} again") from None


def run(command: list[str]) -> int:
    """Runs ``command``, passing SIGTERM and SIGINT on to it; returns its exit status (128 + N when
    a signal N stopped it, as a shell reports it)."""
    received: list[int] = []
    process: list[subprocess.Popen] = []

    def forward(signum, frame):
        received.append(signum)
        if process:
            process[0].send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        process.append(subprocess.Popen(command))
        if received:  # arrived while it was starting
            process[0].send_signal(received[0])
        status = process[0].wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if status < 0:  # killed by signal -status
        return 128 - status
    return 128 + received[0] if received and status == 0 else status


def load_script(name: str):
    """scripts/plot_curves.py or an algorithm file, imported as a module."""
    path = REPO / "scripts" / f"{name}.py" if name == "plot_curves" else REPO / f"{name}.py"
    # under a name of its own, so that it never replaces a module the caller imported
    spec = importlib.util.spec_from_file_location(f"reproduce_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses (and tyro) look a class's module up there
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(prog="reproduce.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="the task, as the scripts take it (T1JoystickFlat, ...)")
    parser.add_argument("--budget-s", type=float, required=True, help="wall_time_s budget of every script")
    parser.add_argument("--out", type=Path, required=True, help="one run directory per script goes in here")
    parser.add_argument("--scripts", nargs="+", choices=SCRIPTS, default=["fast_td3", "ppo_baseline"],
                        help="the scripts to run, one after the other (default: fast_td3 ppo_baseline)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="one of the report's paper_curves/*.json (default: the one in reference/paper_curves/ "
                             "that has the task; none has it: no plot)")
    parser.add_argument("--task", default=None,
                        help="the task's name in --reference (default: --env, read as plot_curves.py --task reads it)")
    parser.add_argument("--at", type=float, nargs="*", default=None,
                        help="times to read the curves off at (default: half the budget and the budget)")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.budget_s) and args.budget_s > 0):
        parser.error(f"--budget-s must be a positive number of seconds, got {args.budget_s:g}")

    # Everything that can be refused is refused before the first script trains, not after the budget.
    from envs import EnvError, resolve_env

    try:
        env = resolve_env(args.env)[0]
    except EnvError as error:
        parser.error(str(error))
    task = args.task or env
    plot_curves = load_script("plot_curves")
    reference = args.reference
    if reference is None:  # the report's curves shipped in reference/paper_curves/, where one has the task
        reference = plot_curves.default_reference(task)
        if reference is None:
            print(f"reproduce: no plot: {plot_curves.REFERENCE} has no curve of {task} (pass --reference FILE)")
        elif importlib.util.find_spec("matplotlib") is None:
            print(f"reproduce: no plot against {reference}: that needs matplotlib (pip install -e '.[plots]')")
            reference = None
    if reference is not None:
        try:
            plot_curves.reference_curves(reference, task)
        except SystemExit as stop:  # its message, under this script's name
            parser.error(str(stop.code).removeprefix("plot_curves.py: error: "))
        if importlib.util.find_spec("matplotlib") is None:
            parser.error("--reference needs matplotlib for the plot: pip install -e '.[plots]'")
        if (args.out / "curves.png").is_dir():
            parser.error(f"{args.out / 'curves.png'} is a directory, where the plot goes; move it aside")
    commands = {}
    for script in args.scripts:
        run_dir = args.out / script
        if (run_dir / "metrics.csv").exists() and not any((run_dir / "checkpoints").glob("*.pt")):
            # stopped before its first checkpoint (killed, out of memory): nothing to resume from
            aside = run_dir.with_name(f"{script}.abandoned-{time.strftime('%Y%m%d-%H%M%S')}")
            run_dir.rename(aside)
            print(f"reproduce: {script} has no checkpoint to resume from; moved it to {aside}, starting again")
        commands[script] = command = command_for(script, run_dir, env, args.budget_s, extra)
        # Its flags are parsed here first, the extra ones too on resume, and for a finished run as well
        # (a misspelt --total-steps would leave it finished without a word).
        flags = command[2:] if isinstance(command, list) else [
            "--resume", str(run_dir / "checkpoints" / "final.pt"), *extra]
        module = load_script(script)
        try:
            module.parse_args(flags)
        except (module.ConfigError, EnvError) as error:
            if isinstance(error, module.NothingToTrain):
                if isinstance(command, list):  # a resume the script finds nothing to train in: done too,
                    # in this script's flags (the --max-wall-time-s the script names is --budget-s here)
                    final = run_dir / "checkpoints" / "final.pt"
                    commands[script] = (
                        f"is done ({final}): it has trained past --budget-s {args.budget_s:g} s already; pass a "
                        "larger --budget-s for more" if error.flag == "--max-wall-time-s" else
                        f"is done ({final}): it reached its --total-steps; pass -- --total-steps N for more")
                continue  # a finished run: skipped below
            print(f"reproduce: {script}.py: error: {error}", file=sys.stderr)
            return 2
        except SystemExit as stop:  # an unknown or malformed flag, reported by the script's parser
            return stop.code if isinstance(stop.code, int) else 2

    for script, command in commands.items():
        if isinstance(command, str):
            print(f"reproduce: {script} {command}")
            continue
        print(f"reproduce: {' '.join(command[1:])}", flush=True)
        status = run(command)
        if status in (128 + signal.SIGTERM, 128 + signal.SIGINT):
            name = signal.Signals(status - 128).name
            print(f"reproduce: {script} stopped by {name}; run the same command again to continue from its "
                  "newest checkpoint")
            return status
        if status != 0:
            print(f"reproduce: {script} failed (exit status {status}); fix the error above, then run the same "
                  "command again (finished scripts are skipped)")
            return status

    if reference is not None:
        runs = [f"{LABELS[s]} (here)={args.out / s / 'metrics.csv'}" for s in args.scripts]
        at = args.at if args.at is not None else [args.budget_s / 2, args.budget_s]
        plot_curves.main(["--reference", str(reference), "--task", task, *[f"--run={r}" for r in runs],
                          "--at", *map(str, at), "--out", str(args.out / "curves.png")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
