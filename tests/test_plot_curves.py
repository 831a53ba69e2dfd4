"""scripts/plot_curves.py: curves read off by linear interpolation, the image written, bad input named."""

import csv
import importlib.util
import json
import math
import re
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("plot_curves", Path(__file__).resolve().parents[1] / "scripts" /
                                              "plot_curves.py")
plot_curves = importlib.util.module_from_spec(spec)
spec.loader.exec_module(plot_curves)


def write_metrics(path, rows):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, ["env_steps", "wall_time_s", "eval_return", "train_return"])
        writer.writeheader()
        writer.writerows(rows)


@pytest.fixture
def files(tmp_path):
    reference = tmp_path / "ref.json"
    curve = {"time": [0.0, 100.0, 200.0], "env_step": [0.0, 1e6, 2e6], "return": [0.0, 10.0, 30.0],
             "return_min": [0.0, 8.0, 25.0], "return_max": [0.0, 12.0, 35.0]}
    reference.write_text(json.dumps({"Task": {"FastTD3": curve, "PPO": {**curve, "return": [0.0, 1.0, 2.0]}}}))
    metrics = tmp_path / "metrics.csv"
    write_metrics(metrics, [  # evaluations at 50 s and 150 s; the rows between have none
        {"env_steps": 400000, "wall_time_s": 50.0, "eval_return": 4.0, "train_return": 1.0},
        {"env_steps": 800000, "wall_time_s": 100.0, "eval_return": "nan", "train_return": 2.0},
        {"env_steps": 1200000, "wall_time_s": 150.0, "eval_return": 20.0, "train_return": 3.0},
    ])
    return reference, metrics


def test_curves_are_read_off_by_linear_interpolation_and_plotted(files, tmp_path, capsys):
    reference, metrics = files
    out = tmp_path / "plot.png"
    readings = plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"ours={metrics}",
                                 "--at", "75", "150", "250", "--out", str(out)])
    assert readings["report: FastTD3"][:2] == [7.5, 20.0] and math.isnan(readings["report: FastTD3"][2])
    assert readings["report: PPO"][:2] == [0.75, 1.5]
    assert readings["ours"][:2] == [8.0, 20.0] and math.isnan(readings["ours"][2])  # 4 + 16 x 25 / 100
    assert "ours: nearest evaluation to 75 is 4.00 at 50 s, 400,000 env steps" in capsys.readouterr().out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    readings = plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"ours={metrics}",
                                 "--x", "steps", "--at", "1e6"])
    assert readings["report: FastTD3"] == [10.0] and readings["ours"] == [16.0]  # 4 + 16 x 0.6 / 0.8


def test_a_single_algorithm_file_and_bad_input_are_named(files, tmp_path):
    reference, metrics = files
    single = tmp_path / "single.json"
    single.write_text(json.dumps({"h1hand_walk": json.loads(reference.read_text())["Task"]["FastTD3"]}))
    assert plot_curves.main(["--reference", str(single), "--task", "h1hand_walk", "--at", "50"]) == {
        "report: FastTD3": [5.0]}
    with pytest.raises(SystemExit, match=r"has no task 'Tsk'; it has Task"):
        plot_curves.main(["--reference", str(reference), "--task", "Tsk", "--at", "0"])
    empty = tmp_path / "empty.csv"
    write_metrics(empty, [{"env_steps": 10, "wall_time_s": 1.0, "eval_return": "nan", "train_return": 0.0}])
    with pytest.raises(SystemExit, match="has no evaluation rows"):
        plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"x={empty}", "--at", "0"])
    twice = tmp_path / "twice.csv"
    write_metrics(twice, [{"env_steps": s, "wall_time_s": t, "eval_return": -1.0, "train_return": 0.0}
                          for s, t in ((10, 1.0), (20, 2.0), (10, 1.0))])
    with pytest.raises(SystemExit, match=r"env_steps goes backwards \(two runs in one file\?\)"):
        plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"x={twice}", "--at", "0"])


def test_the_scripts_task_names_find_the_reports_curve_and_a_run_of_another_task_is_noted(files, tmp_path, capsys):
    reference, metrics = files
    curve = json.loads(reference.read_text())["Task"]["FastTD3"]
    playground = tmp_path / "playground.json"
    playground.write_text(json.dumps({name: {"FastTD3": curve} for name in ("T1JoystickFlatTerrain",
                                                                            "G1JoystickFlatTerrain")}))
    (tmp_path / "config.yaml").write_text("env: G1JoystickFlatTerrain\nseed: 1\n")  # the run of metrics.csv
    readings = plot_curves.main(["--reference", str(playground), "--task", "T1JoystickFlat", "--run",
                                 f"ours={metrics}", "--at", "75"])
    assert readings == {"report: FastTD3": [7.5], "ours": [8.0]}
    out = capsys.readouterr().out
    assert f"--task T1JoystickFlat: the report's curve of it in {playground} is T1JoystickFlatTerrain\n" in out
    assert f"note: {metrics} is a run of G1JoystickFlatTerrain, not of T1JoystickFlatTerrain" in out
    plot_curves.main(["--reference", str(playground), "--task", "G1JoystickFlat", "--run", f"ours={metrics}",
                      "--at", "75"])
    assert "note:" not in capsys.readouterr().out

    humanoidbench = tmp_path / "humanoidbench.json"
    humanoidbench.write_text(json.dumps({"h1hand_walk": curve, "h1hand_sit_simple": curve}))
    (tmp_path / "config.yaml").write_text("env: HBLike-H1Walk-v0\n")
    for task, name, noted in (("h1hand-sit_simple-v0", "h1hand_sit_simple", True),
                              ("HBLike-H1Walk-v0", "h1hand_walk", False)):
        plot_curves.main(["--reference", str(humanoidbench), "--task", task, "--run", f"ours={metrics}",
                          "--at", "75"])
        out = capsys.readouterr().out
        assert f"--task {task}: the report's curve of it in {humanoidbench} is {name}" in out
        assert ("HBLike's H1 has none, 19 actions" in out) == task.startswith("HBLike-")
        assert (f"note: {metrics} is a run of HBLike-H1Walk-v0, not of {name}" in out) == noted
    with pytest.raises(SystemExit, match=r"has no task 'HBLike-H1Run-v0'; it has h1hand_sit_simple, h1hand_walk"):
        plot_curves.main(["--reference", str(humanoidbench), "--task", "HBLike-H1Run-v0", "--at", "0"])


def test_a_row_cut_short_is_skipped_and_unreadable_files_are_named(files, tmp_path, capsys):
    reference, metrics = files
    torn = tmp_path / "torn.csv"
    # a crash (or a copy of a metrics.csv being written) cut the last row inside eval_return
    torn.write_text(metrics.read_text() + "1600000,200.0,-96")
    readings = plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"ours={torn}",
                                 "--at", "150", "200"])
    assert readings["ours"][0] == 20.0 and math.isnan(readings["ours"][1])  # the torn -96 is not a point
    assert f"{torn}: skipped 1 unreadable rows" in capsys.readouterr().out
    cases = {  # (file content, message)
        "not_json.json": ("time,return\n", "is not JSON"),
        "a_list.json": ("[1, 2]", "is not a {task: curves} file"),
        "no_curves.json": ('{"Task": {"FastTD3": [1]}}', "Task does not hold curves"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_text(content)
        with pytest.raises(SystemExit, match=re.escape(message)):
            plot_curves.main(["--reference", str(tmp_path / name), "--task", "Task", "--at", "0"])
    with pytest.raises(SystemExit, match=re.escape("cannot read --reference")):
        plot_curves.main(["--reference", str(tmp_path / "missing.json"), "--task", "Task", "--at", "0"])
    (tmp_path / "other.csv").write_text("step,return\n1,2\n")
    with pytest.raises(SystemExit, match=re.escape("lacks the columns env_steps, eval_return, wall_time_s")):
        plot_curves.main(["--reference", str(reference), "--task", "Task", "--run", f"x={tmp_path / 'other.csv'}",
                          "--at", "0"])


def test_repeated_labels_and_an_unwritable_image_are_refused_before_reading(files, tmp_path, capsys):
    reference, metrics = files
    (tmp_path / "plots.png").mkdir()  # a folder named like an image: savefig failed on it after all the reading
    for argv, message in (
        (["--run", f"a={metrics}", "--run", f"a={metrics}", "--at", "0"], "--run labels must differ"),
        ([], "nothing to do: pass --at X [X ...] to read the curves off, --out FILE to plot them, or both"),
        (["--out", str(tmp_path / "plot.pngg")], "the file name must end in one of"),
        (["--out", str(tmp_path / "no" / "plot.png")], "is not a directory; create it or pass another --out"),
        (["--out", str(tmp_path / "plots.png")], f"--out {tmp_path / 'plots.png'} is a directory; pass a file name, "
                                                 f"for example {tmp_path / 'plots.png' / 'curves.png'}"),
    ):
        with pytest.raises(SystemExit):
            plot_curves.main(["--reference", str(tmp_path / "never_read.json"), "--task", "Task", *argv])
        assert message in capsys.readouterr().err


def test_the_reports_curves_shipped_in_the_repository_are_the_default_reference(capsys):
    readings = plot_curves.main(["--task", "T1JoystickFlat", "--at", "336.3940926118889", "672.7881852237778"])
    assert readings["report: FastTD3"] == pytest.approx([17.497735182444256, 23.35838508605957])  # its 2nd, 3rd points
    assert set(readings) == {"report: FastTD3", "report: PPO"}
    assert (f"the report's curve of it in {plot_curves.REFERENCE / 'playground_result.json'} is "
            "T1JoystickFlatTerrain") in capsys.readouterr().out
    assert plot_curves.default_reference("HBLike-H1Walk-v0") == plot_curves.REFERENCE / "humanoidbench_result.json"
    assert plot_curves.default_reference("Isaac-Velocity-Flat-G1-v0") == plot_curves.REFERENCE / "isaaclab_result.json"
    assert plot_curves.default_reference("Pendulum-v1") is None
    with pytest.raises(SystemExit):
        plot_curves.main(["--task", "Pendulum-v1", "--at", "0"])
    assert (f"no file in {plot_curves.REFERENCE} has a curve of 'Pendulum-v1'; pass --reference FILE"
            in capsys.readouterr().err)
