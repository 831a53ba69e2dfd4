"""Put runs' evaluation curves next to the FastTD3 report's, and read both off at given times.

    python scripts/plot_curves.py --reference ../shared/reference/paper_curves/playground_result.json \
        --task T1JoystickFlatTerrain --run FastTD3=runs/t1/metrics.csv --run PPO=runs/t1_ppo/metrics.csv \
        --at 300 600 --out t1.png

``--reference`` is one of the report's curve files (``{task: {algorithm: curve}}``, or ``{task:
curve}`` for a single algorithm as in humanoidbench_result.json; a curve holds ``time``,
``env_step``, ``return`` and optionally ``return_min``/``return_max``). Each ``--run`` is a
metrics.csv of fast_td3.py, fast_sac.py or ppo_baseline.py; only its rows with an evaluation count.
``--x`` picks wall-clock seconds (the runs' ``wall_time_s``, which leaves evaluations out) or
environment steps. ``--at`` prints every curve's return at those x values, interpolated linearly
between its points (blank outside a curve's range), with the run's nearest evaluation beside it.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import typing
from pathlib import Path

import numpy as np

# (column in metrics.csv, key in the report's curves, axis label)
AXES = {"time": ("wall_time_s", "time", "wall-clock time (s)"), "steps": ("env_steps", "env_step", "environment steps")}


def fail(message: str) -> typing.NoReturn:
    raise SystemExit(f"plot_curves.py: error: {message}")


def reference_curves(path: Path, task: str) -> dict[str, dict[str, list[float]]]:
    """The report's curves for ``task``, by algorithm."""
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as error:
        fail(f"cannot read --reference {path}: {error.strerror}; pass one of the report's paper_curves/*.json")
    except json.JSONDecodeError as error:
        fail(f"--reference {path} is not JSON ({error}); pass one of the report's paper_curves/*.json")
    if not isinstance(data, dict):
        fail(f"--reference {path} is not a {{task: curves}} file; pass one of the report's paper_curves/*.json")
    if task not in data:
        fail(f"{path} has no task {task!r}; it has {', '.join(sorted(data))}: pass --task with one of them")
    entry = data[task]
    curves = {"FastTD3": entry} if isinstance(entry, dict) and "return" in entry else entry
    if not (isinstance(curves, dict) and all(isinstance(curve, dict) and {"time", "env_step", "return"} <= set(curve)
                                             for curve in curves.values())):
        fail(f"{path}: {task} does not hold curves (time, env_step and return lists); pass one of the report's "
             "paper_curves/*.json")
    return curves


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
    parser.add_argument("--reference", type=Path, required=True, help="one of the report's paper_curves/*.json")
    parser.add_argument("--task", required=True, help="the task's name in that file (T1JoystickFlatTerrain, ...)")
    parser.add_argument("--run", action="append", default=[], metavar="LABEL=METRICS_CSV",
                        help="a run to draw (repeatable)")
    parser.add_argument("--x", choices=sorted(AXES), default="time")
    parser.add_argument("--at", type=float, nargs="*", default=[], help="x values to read every curve off at")
    parser.add_argument("--out", type=Path, default=None, help="image file (PNG, PDF, SVG); none: no plot")
    args = parser.parse_args(argv)
    for spec in args.run:
        if "=" not in spec:
            parser.error(f"--run {spec!r}: write LABEL=PATH, for example FastTD3=runs/t1/metrics.csv")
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

    _, key, label = AXES[args.x]
    curves = {f"report: {name}": curve for name, curve in reference_curves(args.reference, args.task).items()}
    runs = {name: run_curve(Path(path)) for name, path in (spec.split("=", 1) for spec in args.run)}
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
        axes.set_title(args.task)
        axes.grid(alpha=0.3)
        axes.legend()
        figure.tight_layout()
        figure.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")
    return readings


if __name__ == "__main__":
    main()
