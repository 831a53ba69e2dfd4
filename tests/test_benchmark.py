"""scripts/benchmark.py runs end to end at tiny sizes (no timing assertions: speed lives in notes)."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"


def load_benchmark():
    spec = importlib.util.spec_from_file_location("benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tiny_argv(out: Path, num_updates: int | None = None, policy_frequency: int | None = None,
              profile: bool = False) -> list[str]:
    """benchmark.py's arguments for Pendulum-v1 at sizes that run in seconds on CPU, the envs stepping
    in this process (--num-workers 1: worker processes take seconds to start); the update counts
    left as None take hparams.yaml's values."""
    argv = ["--env", "Pendulum-v1", "--num-envs", "2", "--repeats", "2", *(["--profile"] if profile else []),
            "--out", str(out), "--", "--device", "cpu", "--batch-size", "16", "--buffer-size", "50",
            "--actor-hidden-dims", "8", "--critic-hidden-dims", "8", "--num-atoms", "5", "--num-workers", "1"]
    for flag, value in (("--num-updates", num_updates), ("--policy-frequency", policy_frequency)):
        if value is not None:
            argv += [flag, str(value)]
    return argv


def pieces_alone(seconds: dict, critic_updates: float, actor_updates: float) -> float:
    """An iteration's cost if each piece cost what it costs timed alone (computed here by hand)."""
    return (seconds["env_step"] + seconds["policy"] + seconds["replay_insert"]
            + critic_updates * (seconds["replay_sample"] + seconds["critic_update"])
            + actor_updates * seconds["actor_update"])


def test_benchmark_smoke_on_cpu(tmp_path):
    benchmark = load_benchmark()
    out = tmp_path / "bench.json"
    reports = benchmark.main(tiny_argv(out, num_updates=4, policy_frequency=2))
    assert json.loads(out.read_text()) == reports
    report = reports[0]
    assert report["num_envs"] == 2 and report["card"] == "cpu"
    pieces = ("env_step", "policy", "replay_insert", "replay_sample", "critic_update", "actor_update", "updates",
              "iteration", "iteration_overlap")
    seconds = report["seconds"]
    for piece in pieces:
        assert seconds[piece] > 0
    # no CUDA-graph step to mark on CPU; and the floors are at float32, the precision CPU updates run in
    assert seconds["iteration_marked"] is None and "iteration_marked" not in report["floor_seconds"]
    assert report["ceilings"]["matmul_dtype"] == "float32"
    # 4 critic updates per iteration, an actor update after every 2nd
    assert report["pieces_sum_seconds"] == pytest.approx(pieces_alone(seconds, 4, 2))
    assert report["seconds"]["bare_physics"] is None  # not a Playground task
    # the overlapped iteration against the env step and the updates timed alone; its floor is the
    # longer of the two floors, the serial iteration's their sum
    alone = report["env_step_and_updates_seconds"]
    assert alone == {"sum": seconds["env_step"] + seconds["updates"],
                     "max": max(seconds["env_step"], seconds["updates"])}
    floors = report["floor_seconds"]
    assert floors["iteration_overlap"] == max(seconds["env_step"], floors["updates"])
    assert floors["iteration"] == pytest.approx(seconds["env_step"] + floors["updates"])
    # the floor of the critic update follows the layer sizes: (3+1) x 8 + 8 x 5 multiply-adds per critic
    critic_forward = 2 * 2 * (4 * 8 + 8 * 5)
    actor_forward = 2 * (3 * 8 + 8 * 1)
    expected_flops = 16 * (actor_forward + 4 * critic_forward)
    assert abs(report["floor_seconds"]["critic_update"] * report["ceilings"]["matmul_flops"] - expected_flops) < 1e-3
    assert report["iterations_per_s"] > 0
    # the throughput issue's yardstick: the env step as measured plus 4 critic and 2 actor update floors
    floors = report["floor_seconds"]
    assert report["env_step_and_update_floors_seconds"] == pytest.approx(
        seconds["env_step"] + 4 * floors["critic_update"] + 2 * floors["actor_update"])


def test_benchmark_counts_actor_updates_across_iterations(tmp_path):
    # 2 critic updates per iteration, an actor update every 4th: one every other iteration, as
    # fast_td3.py runs them, so half an actor update per iteration (not 2 // 4 = 0)
    benchmark = load_benchmark()
    # under --amp on the updates run in bf16 (CPU autocast), and the floors are at the bf16 matmul rate
    report = benchmark.main(tiny_argv(tmp_path / "bench.json", num_updates=2, policy_frequency=4) + ["--amp", "on"])[0]
    assert report["ceilings"]["matmul_dtype"] == "bfloat16"
    seconds, floors = report["seconds"], report["floor_seconds"]
    assert report["pieces_sum_seconds"] == pytest.approx(pieces_alone(seconds, 2, 0.5))
    assert report["env_step_and_update_floors_seconds"] == pytest.approx(
        seconds["env_step"] + 2 * floors["critic_update"] + 0.5 * floors["actor_update"])


def test_benchmark_profile_on_cpu(tmp_path, capsys):
    benchmark = load_benchmark()
    out = tmp_path / "bench.json"
    reports = benchmark.main(tiny_argv(out, profile=True))
    profile = json.loads(out.read_text())[0]["profile"]
    assert profile == reports[0]["profile"] and set(profile) == {"critic_update", "actor_update", "iteration",
                                                                       "iteration_overlap"}
    for summary in profile.values():
        assert summary["kernels"] and summary["distinct_kernels"] >= len(summary["kernels"])
        assert summary["wall_ms"] > 0 and summary["busy_ms"] > 0 and summary["launches"] > 0
        for kernel in summary["kernels"]:
            assert 0 < kernel["share"] <= 1 and kernel["ms"] > 0 and kernel["calls"] > 0
    assert "profile critic_update" in capsys.readouterr().out


def test_bad_sizes_stop_before_timing_and_a_failing_size_keeps_the_ones_before(tmp_path, capsys, monkeypatch):
    benchmark = load_benchmark()
    out = tmp_path / "bench.json"
    argv = tiny_argv(out)
    sizes = argv.index("--num-envs") + 1
    with pytest.raises(SystemExit):
        benchmark.main([*argv[:sizes + 1], "0", *argv[sizes + 1:]])  # --num-envs 2 0
    assert "benchmark.py: error: --num-envs must be positive, got 0" in capsys.readouterr().err
    assert not out.exists()
    folder = tmp_path / "results"  # written to only once every size is timed: it used to fail there
    folder.mkdir()
    with pytest.raises(SystemExit):
        benchmark.main([*argv[:argv.index("--out") + 1], str(folder), *argv[argv.index("--out") + 2:]])
    assert (f"benchmark.py: error: --out {folder} is a directory; pass a file name, for example "
            f"{folder / 'bench.json'}") in capsys.readouterr().err

    real = benchmark.benchmark

    def out_of_memory_at_4(args, repeats, profile):
        if args.num_envs == 4:  # as the replay buffer's check on a card without room for it
            raise benchmark.fast_td3.ConfigError("the replay buffer (4 envs x 50 steps) needs 9.0 GiB")
        return real(args, repeats, profile)

    monkeypatch.setattr(benchmark, "benchmark", out_of_memory_at_4)
    with pytest.raises(SystemExit) as stop:
        benchmark.main([*argv[:sizes + 1], "4", *argv[sizes + 1:]])  # --num-envs 2 4
    assert stop.value.code == (f"benchmark.py: error: --num-envs 4: the replay buffer (4 envs x 50 steps) needs "
                               f"9.0 GiB; {out} holds the sizes before it")
    assert [report["num_envs"] for report in json.loads(out.read_text())] == [2]


def test_table_figures_keep_their_digits_and_columns_at_any_size():
    number = load_benchmark().number
    assert [number(x, 3) for x in (0.61, 0.0001098, 4.2e-9)] == ["0.610", "1.10e-04", "4.20e-09"]
    assert [number(x, 2) for x in (22.657, 9999.0, 109846.0)] == ["22.66", "9999.00", "1.10e+05"]
