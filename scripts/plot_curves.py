"""Put runs' evaluation curves next to the FastTD3 report's, and read both off at given times.

    python scripts/plot_curves.py --task T1JoystickFlat --run FastTD3=runs/t1/metrics.csv \\
        --run PPO=runs/t1_ppo/metrics.csv --at 300 600 --out t1.png

``--reference`` is one of the report's curve files (``{task: {algorithm: curve}}``, or ``{task:
curve}`` for a single algorithm as in humanoidbench_result.json; a curve holds ``time``,
``env_step``, ``return`` and optionally ``return_min``/``return_max``); by default, the file of
reference/paper_curves/ (the report's release, shipped here) that has ``--task``. ``--task`` is the file's
name for the task or the name a script trains it under (T1JoystickFlat, h1hand-walk-v0;
HBLike-H1Walk-v0 is read against the report's h1hand_walk). Each ``--run`` is a metrics.csv of
fast_td3.py, fast_sac.py or ppo_baseline.py; only its rows with an evaluation count, and a run
whose config.yaml names another task is drawn with a note saying so.
``--x`` picks wall-clock seconds (the runs' ``wall_time_s``, which leaves evaluations out) or
environment steps. ``--at`` prints every curve's return at those x values, interpolated linearly
between its points (blank outside a curve's range), with the run's nearest evaluation beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import typing
from pathlib import Path

import numpy as np
import yaml

# The report's released curve files (reference/README.md), --reference's default.
REFERENCE = Path(__file__).resolve().parents[1] / "reference" / "paper_curves"

# (column in metrics.csv, key in the report's curves, axis label)
AXES = {"time": ("wall_time_s", "time", "wall-clock time (s)"), "steps": ("env_steps", "env_step", "environment steps")}


def fail(message: str) -> typing.NoReturn:
    raise SystemExit(f"plot_curves.py: error: {message}")


HBLIKE_CAVEAT = (" (HumanoidBench's H1 with hands, 61 actions; HBLike's H1 has none, 19 actions, so it is a "
                 "comparison of like tasks, not of one task)")


def report_task(task: str, report_tasks: typing.Iterable[str]) -> str | None:
    """The name the report's curve file gives ``task``, or None. Besides the file's own names, this
    takes what the scripts take: Playground's short aliases (T1JoystickFlat), HumanoidBench ids
    (h1hand-walk-v0 is the report's h1hand_walk) and the HumanoidBench-like ids (HBLike-H1Walk-v0:
    the report trained h1hand_walk, HumanoidBench's H1 with hands)."""
    from envs.playground import ALIASES

    report_tasks = set(report_tasks)
    if task in report_tasks:
        return task
    candidates = [ALIASES.get(task, task)]
    if match := re.fullmatch(r"(\w+?)-(\w+)-v\d+", task):  # HumanoidBench: robot-task-v0 -> robot_task
        candidates.append(f"{match[1]}_{match[2]}")
    if match := re.fullmatch(r"HBLike-H1(\w+)-v\d+", task):
        candidates.append(f"h1hand_{match[1].lower()}")
    return next((name for name in candidates if name in report_tasks), None)


def default_reference(task: str) -> Path | None:
    """The file of reference/paper_curves/ that has a curve of ``task`` (:func:`report_task`), or None."""
    for path in sorted(REFERENCE.glob("*.json")):
        with open(path) as f:
            if report_task(task, json.load(f)) is not None:
                return path
    return None


def run_task(metrics: Path) -> str | None:
    """The env of the run whose metrics.csv is ``metrics``, from the config.yaml every run writes
    beside it; None when there is none to read."""
    try:
        with open(metrics.parent / "config.yaml") as f:
            env = yaml.safe_load(f).get("env")
    except (OSError, yaml.YAMLError, AttributeError):
        return None
    return env if isinstance(env, str) else None


def reference_curves(path: Path, task: str) -> tuple[str, dict[str, dict[str, list[float]]]]:
    """The file's name for ``task`` (:func:`report_task`) and the report's curves of it, by algorithm."""
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as error:
        fail(f"cannot read --reference {path}: {error.strerror}; pass one of the report's paper_curves/*.json")
    except json.JSONDecodeError as error:
        fail(f"--reference {path} is not JSON ({error}); pass one of the report's paper_curves/*.json")
    if not isinstance(data, dict):
        fail(f"--reference {path} is not a {{task: curves}} file; pass one of the report's paper_curves/*.json")
    name = report_task(task, data)
    if name is None:
        fail(f"{path} has no task {task!r}; it has {', '.join(sorted(data))}: pass --task with one of them")
    if name != task:
        print(f"plot_curves.py: --task {task}: the report's curve of it in {path} is {name}"
              + (HBLIKE_CAVEAT if task.startswith("HBLike-") else ""))
    entry = data[name]
    curves = {"FastTD3": entry} if isinstance(entry, dict) and "return" in entry else entry
    if not (isinstance(curves, dict) and all(isinstance(curve, dict) and {"time", "env_step", "return"} <= set(curve)
                                             for curve in curves.values())):
        fail(f"{path}: {name} does not hold curves (time, env_step and return lists); pass one of the report's "
             "paper_curves/*.json")
    return name, curves


def run_curve(path: Path) -> dict[str, list[float]]:
    """A run's evaluation rows as a curve: (time, env_step, return). Rows cut short (a crash, or a
    copy of a metrics.csv that was being written) are skipped with a notice."""
    curve: dict[str, list[float]] = {"time": [], "env_step": [], "return": []}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = sorted({"env_steps", "wall_time_s", "eval_return"} - set(reader.fieldnames or []))
            rows = list(reader)
    except OSError as error:
        fail(f"cannot read --run {path}: {error.strerror}; pass a run's metrics.csv")
    if missing:
        fail(f"{path} lacks the columns {', '.join(missing)}; pass a metrics.csv of fast_td3.py, fast_sac.py or "
             "ppo_baseline.py")
    unreadable = 0
    for row in rows:
        try:  # DictReader fills a short row's missing fields with None and files a long row's extras under None
            if None in row or None in row.values():
                raise ValueError
            value = float(row["eval_return"] or "nan")
            time, steps = float(row["wall_time_s"]), float(row["env_steps"])
        except ValueError:
            unreadable += 1
            continue
        if math.isfinite(value):
            curve["time"].append(time)
            curve["env_step"].append(steps)
            curve["return"].append(value)
    if unreadable:
        print(f"plot_curves.py: {path}: skipped {unreadable} unreadable rows (cut short by a crash or a copy "
              "mid-write?)")
    if not curve["return"]:
        fail(f"{path} has no evaluation rows (eval_return is empty in every row)")
    if any(later < earlier for earlier, later in zip(curve["env_step"], curve["env_step"][1:])):
        fail(f"{path}: env_steps goes backwards (two runs in one file?); keep one run per metrics.csv")
    return curve


def read_off(curve: dict[str, list[float]], key: str, x: float) -> float:
    """The curve's return at ``x``, linear between its points; nan outside its range."""
    xs = curve[key]
    if not xs[0] <= x <= xs[-1]:
        return float("nan")
    return float(np.interp(x, xs, curve["return"]))


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    parser = argparse.ArgumentParser(prog="plot_curves.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", type=Path, default=None,
                        help="one of the report's paper_curves/*.json (default: the one in reference/paper_curves/ "
                             "that has --task)")
    parser.add_argument("--task", required=True,
                        help="the task's name in that file, or a script's (T1JoystickFlat, HBLike-H1Walk-v0, ...)")
    parser.add_argument("--run", action="append", default=[], metavar="LABEL=METRICS_CSV",
                        help="a run to draw (repeatable)")
    parser.add_argument("--x", choices=sorted(AXES), default="time")
    parser.add_argument("--at", type=float, nargs="*", default=[], help="x values to read every curve off at")
    parser.add_argument("--out", type=Path, default=None, help="image file (PNG, PDF, SVG); none: no plot")
    args = parser.parse_args(argv)
    for spec in args.run:
        if "=" not in spec:
            parser.error(f"--run {spec!r}: write LABEL=PATH, for example FastTD3=runs/t1/metrics.csv")
    if not args.at and args.out is None:
        parser.error("nothing to do: pass --at X [X ...] to read the curves off, --out FILE to plot them, or both")
    labels = [spec.split("=", 1)[0] for spec in args.run]
    if len(set(labels)) < len(labels):
        parser.error(f"--run labels must differ (each is a curve's name); {labels} repeats one")
    if args.out is not None:  # checked before any reading, so a typo costs nothing
        from matplotlib.backend_bases import FigureCanvasBase

        formats = FigureCanvasBase.get_supported_filetypes()
        if args.out.suffix.lstrip(".").lower() not in formats:
            endings = ", ".join("." + ending for ending in sorted(formats))
            parser.error(f"--out {args.out}: the file name must end in one of {endings}")
        folder = args.out.absolute().parent
        if not folder.is_dir():
            parser.error(f"--out {args.out}: {folder} is not a directory; create it or pass another --out")
        if args.out.is_dir():
            parser.error(f"--out {args.out} is a directory; pass a file name, for example {args.out / 'curves.png'}")

    if args.reference is None:
        args.reference = default_reference(args.task)
        if args.reference is None:
            parser.error(f"no file in {REFERENCE} has a curve of {args.task!r}; pass --reference FILE")
    _, key, label = AXES[args.x]
    task, report = reference_curves(args.reference, args.task)
    curves = {f"report: {name}": curve for name, curve in report.items()}
    runs = {name: run_curve(Path(path)) for name, path in (spec.split("=", 1) for spec in args.run)}
    for spec in args.run:  # a run of another task still plots: the note only says so
        path = Path(spec.split("=", 1)[1])
        env = run_task(path)
        if env is not None and report_task(env, [task]) is None:
            print(f"plot_curves.py: note: {path} is a run of {env}, not of {task}")
    curves.update(runs)

    readings = {name: [read_off(curve, key, x) for x in args.at] for name, curve in curves.items()}
    if args.at:
        width = max(len(name) for name in curves)
        print(f"{'return at ' + args.x:<{width}}  " + "  ".join(f"{x:>10g}" for x in args.at))
        for name, values in readings.items():
            print(f"{name:<{width}}  " + "  ".join(f"{v:>10.2f}" if math.isfinite(v) else f"{'':>10}" for v in values))
        for name, curve in runs.items():
            for x in args.at:
                i = int(np.argmin(np.abs(np.asarray(curve[key]) - x)))
                print(f"{name}: nearest evaluation to {x:g} is {curve['return'][i]:.2f} at "
                      f"{curve['time'][i]:.0f} s, {curve['env_step'][i]:,.0f} env steps")

    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(figsize=(7, 4.5))
        for name, curve in curves.items():
            (line,) = axes.plot(curve[key], curve["return"], label=name, linestyle="--" if name in runs else "-",
                                marker="o" if name in runs else None, markersize=3)
            if "return_min" in curve and "return_max" in curve:
                axes.fill_between(curve[key], curve["return_min"], curve["return_max"], alpha=0.15,
                                  color=line.get_color())
        axes.set_xlabel(label)
        axes.set_ylabel("evaluation return")
        axes.set_title(task)
        axes.grid(alpha=0.3)
        axes.legend()
        figure.tight_layout()
        figure.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")
    return readings


if __name__ == "__main__":
    main()
