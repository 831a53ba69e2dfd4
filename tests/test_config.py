"""hparams.yaml holds no stale entries, and each script resolves its layers as documented."""

import typing
from pathlib import Path

import pytest
import yaml

import fast_sac
import fast_td3
import ppo_baseline

SCRIPTS = {"fast_td3": fast_td3, "fast_sac": fast_sac, "ppo": ppo_baseline}
SPEC = yaml.safe_load((Path(__file__).resolve().parents[1] / "hparams.yaml").read_text())


def layers():
    yield "defaults", SPEC["defaults"]
    for name, layer in SPEC["suites"].items():
        yield f"suites.{name}", layer
    for name, layer in SPEC["tasks"].items():
        yield f"tasks.{name}", layer


def fields(module):
    return set(module.Args.__dataclass_fields__)


def test_every_plain_key_is_every_scripts_but_the_few_each_script_names():
    """A plain key that a script does not read stops it (a typo), so a script lists the plain keys
    only others read; the lists must be exactly what the file holds, neither short nor stale."""
    plain = set().union(*({k for k in layer if k not in SCRIPTS} for _, layer in layers()))
    for script, module in SCRIPTS.items():
        assert module.OTHER_SCRIPTS_PLAIN_KEYS == plain - fields(module), script
    assert ppo_baseline.OTHER_SCRIPTS_PLAIN_KEYS == {"save_buffer"}


def test_a_misspelled_plain_key_stops_every_script(tmp_path):
    spec = yaml.safe_load(yaml.safe_dump(SPEC))
    spec["tasks"]["Pendulum-v1"]["gama"] = 0.5
    path = tmp_path / "hparams.yaml"
    path.write_text(yaml.safe_dump(spec))
    for script, module in SCRIPTS.items():
        with pytest.raises(module.ConfigError) as raised:
            module.load_layers("Pendulum-v1", "gymnasium", path)
        name = "ppo_baseline" if script == "ppo" else script
        assert str(raised.value) == (f"hparams.yaml: tasks.Pendulum-v1 has keys ['gama'] that {name}.py does not "
                                     "read; fix their spelling, or move a key of one script into that script's section")


def test_a_misspelled_section_stops_every_script(tmp_path):
    """A mapping under a name that hparams.yaml's sections: list does not hold is a plain key, which no script reads."""
    spec = yaml.safe_load(yaml.safe_dump(SPEC))
    spec["tasks"]["Pendulum-v1"]["fast_tdd3"] = {"num_updates": 4}
    path = tmp_path / "hparams.yaml"
    path.write_text(yaml.safe_dump(spec))
    for script, module in SCRIPTS.items():
        with pytest.raises(module.ConfigError) as raised:
            module.load_layers("Pendulum-v1", "gymnasium", path)
        name = "ppo_baseline" if script == "ppo" else script
        assert str(raised.value) == (f"hparams.yaml: tasks.Pendulum-v1 has keys ['fast_tdd3'] that {name}.py does not "
                                     "read; fix their spelling, or move a key of one script into that script's section")
    assert set(SPEC["sections"]) == set(SCRIPTS)


def test_every_script_section_key_is_a_field_of_that_script():
    for where, layer in layers():
        for script, module in SCRIPTS.items():
            section = set(layer.get(script) or {})
            assert section <= fields(module), f"{where}.{script}: {sorted(section - fields(module))}"


def test_layers_resolve_in_order_with_the_script_section_winning():
    config = fast_td3.load_layers("LeapCubeReorient", "playground")
    assert config["num_envs"] == 1024 and config["buffer_size"] == 10240  # suite
    assert config["gamma"] == 0.99 and config["num_steps"] == 3 and config["use_cdq"] is False  # task
    assert config["batch_size"] == 32768  # defaults
    task_names = [name for name in SPEC["tasks"] if name.startswith(("T1", "G1"))]
    assert task_names == ["T1JoystickFlatTerrain", "T1JoystickRoughTerrain", "G1JoystickFlatTerrain",
                          "G1JoystickRoughTerrain"]


# Training length of the off-policy scripts in iterations, from the FastTD3 report's release (hparams.yaml cites it)
# (Playground: 150k base, humanoid joystick 100k, Go1 50k; HumanoidBench: 100k base and its overrides).
REPORT_ITERATIONS = {
    ("CartpoleBalance", "playground"): 150_000, ("CheetahRun", "playground"): 150_000,
    ("LeapCubeReorient", "playground"): 150_000, ("LeapCubeRotateZAxis", "playground"): 150_000,
    ("T1JoystickFlatTerrain", "playground"): 100_000, ("G1JoystickRoughTerrain", "playground"): 100_000,
    ("Go1JoystickFlatTerrain", "playground"): 50_000, ("Go1Getup", "playground"): 50_000,
    ("HBLike-H1Walk-v0", "humanoidbench"): 100_000, ("h1hand-walk-v0", "humanoidbench"): 100_000,
    ("h1hand-balance_simple-v0", "humanoidbench"): 200_000, ("h1hand-balance_hard-v0", "humanoidbench"): 1_000_000,
    ("h1hand-pole-v0", "humanoidbench"): 150_000, ("h1hand-truck-v0", "humanoidbench"): 500_000,
    ("h1hand-push-v0", "humanoidbench"): 1_000_000, ("h1hand-basketball-v0", "humanoidbench"): 250_000,
    ("h1hand-window-v0", "humanoidbench"): 250_000,
}


@pytest.mark.parametrize("script", ["fast_td3", "fast_sac"])
def test_off_policy_runs_last_as_many_iterations_as_the_report(script):
    for (env, suite), iterations in REPORT_ITERATIONS.items():
        config = SCRIPTS[script].load_layers(env, suite)
        assert config["total_steps"] == iterations * config["num_envs"], (env, config["num_envs"])


def test_every_script_gets_a_complete_config_for_each_suite():
    for module in SCRIPTS.values():
        for env, suite in (("Pendulum-v1", "gymnasium"), ("T1JoystickFlatTerrain", "playground"),
                           ("HBLike-H1Walk-v0", "humanoidbench")):
            config = module.check_types({**module.load_layers(env, suite), "env": env}, "hparams.yaml")
            module.Args(**config)


def test_a_config_from_before_num_workers_still_resumes():
    # Checkpoints store the config; those written before --num-workers existed lack it.
    for module in SCRIPTS.values():
        config = {**module.load_layers("Pendulum-v1", "gymnasium"), "env": "Pendulum-v1"}
        del config["num_workers"]
        assert module.Args(**module.check_types(config, "checkpoint old.pt")).num_workers is None


def test_a_broken_hparams_yaml_is_named_not_a_traceback(tmp_path):
    text = (Path(__file__).resolve().parents[1] / "hparams.yaml").read_text()
    path = tmp_path / "hparams.yaml"
    path.write_text(text.replace("  num_envs: ", "  num_envs: [", 1))  # an unclosed list
    for module in SCRIPTS.values():
        with pytest.raises(module.ConfigError, match=r"^hparams\.yaml is not valid YAML \(.*line \d+.*\); fix it "
                                                     r"\(`git diff hparams\.yaml` shows what changed\)$"):
            module.load_layers("Pendulum-v1", "gymnasium", path)
    spec = yaml.safe_load(text)
    spec["tasks"]["Pendulum-v1"] = [1]  # a list where a mapping belongs (a lost indentation)
    path.write_text(yaml.safe_dump(spec))
    for module in SCRIPTS.values():
        with pytest.raises(module.ConfigError) as error:
            module.load_layers("Pendulum-v1", "gymnasium", path)
        assert str(error.value) == ("hparams.yaml: tasks.Pendulum-v1 must map keys to values, not be a list; "
                                    "check its indentation")


def test_a_number_that_yaml_reads_as_text_and_a_bool_for_an_int_are_named(tmp_path):
    spec = yaml.safe_load(yaml.safe_dump(SPEC))
    path = tmp_path / "hparams.yaml"
    for module in SCRIPTS.values():
        spec["tasks"]["Pendulum-v1"] = {"gamma": "9e-1"}  # what PyYAML makes of `gamma: 9e-1`
        path.write_text(yaml.safe_dump(spec))
        with pytest.raises(module.ConfigError) as error:
            module.check_types(module.load_layers("Pendulum-v1", "gymnasium", path), "hparams.yaml")
        assert str(error.value) == ("hparams.yaml: gamma must be <class 'float'>, got '9e-1'; YAML reads 3e-4 or "
                                    "1.0e3 as text: write 3.0e-4 or 1.0e+3")
        assert [yaml.safe_load(f"x: {text}")["x"] for text in ("9e-1", "1.0e3", "3.0e-4", "1.0e+3")] == [
            "9e-1", "1.0e3", 3.0e-4, 1000.0]  # what the fix says, checked against PyYAML itself
        spec["tasks"]["Pendulum-v1"] = {"episode_length": True}  # ppo_baseline.py once took it for 1
        path.write_text(yaml.safe_dump(spec))
        with pytest.raises(module.ConfigError, match=r"^hparams\.yaml: episode_length must be int \| None, got True$"):
            module.check_types(module.load_layers("Pendulum-v1", "gymnasium", path), "hparams.yaml")


def test_compile_mode_is_one_torch_knows_and_a_typo_is_refused_before_any_env_starts(tmp_path):
    from torch._inductor import list_mode_options

    spec = yaml.safe_load(yaml.safe_dump(SPEC))
    spec["tasks"]["Pendulum-v1"]["compile_mode"] = "reduce_overhead"
    path = tmp_path / "hparams.yaml"
    path.write_text(yaml.safe_dump(spec))
    for module in SCRIPTS.values():
        choices = typing.get_args(typing.get_type_hints(module.Args)["compile_mode"])
        assert set(choices) <= set(list_mode_options())  # torch.compile(mode=...) raises on any other
        with pytest.raises(module.ConfigError) as error:
            module.check_types(module.load_layers("Pendulum-v1", "gymnasium", path), "hparams.yaml")
        assert str(error.value).startswith("hparams.yaml: compile_mode must be typing.Literal['default', ")
        assert str(error.value).endswith("got 'reduce_overhead'")


def test_inf_is_accepted_only_where_it_means_no_limit():
    for module in SCRIPTS.values():
        args, _ = module.parse_args(["--env", "Pendulum-v1", "--max-wall-time-s", "inf", "--max-grad-norm", "inf"])
        assert args.max_wall_time_s == args.max_grad_norm == float("inf")
        for flag in ("--max-grad-norm", "--max-wall-time-s"):
            with pytest.raises(module.ConfigError):
                module.parse_args(["--env", "Pendulum-v1", flag, "nan"])
        with pytest.raises(module.ConfigError, match=r"^--gamma must be a finite number, got inf$"):
            module.parse_args(["--env", "Pendulum-v1", "--gamma", "inf"])
