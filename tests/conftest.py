"""Shared test setup: JAX's persistent compilation cache in a temporary folder, for this process and
the scripts the tests run as subprocesses, so that the tests never write to the user's
~/.cache/fast_td3 and a compilation lowered the same way again is loaded, not redone; where the
robot models come from (the ``menagerie_path`` fixture); the one compiled T1 env of the session
(``t1_flat``); and how pytest-xdist spreads the tests over its workers (``--dist loadgroup``, see
pytest_collection_modifyitems)."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

# The Menagerie robots the tests load: T1 (Playground) and H1 (HBLike).
ROBOTS = ("booster_t1", "unitree_h1")
MISSING = ("robot models not found: set MENAGERIE_PATH=<MuJoCo Menagerie checkout> or pass --menagerie-path DIR "
           f"(the tests load its {'/ and '.join(ROBOTS)}/ folders)")


def pytest_addoption(parser):
    parser.addoption("--menagerie-path", metavar="DIR", default=None,
                     help="MuJoCo Menagerie checkout for the tests that load robot models "
                          "(default: $MENAGERIE_PATH, else MuJoCo Playground's own copy if it has the robots)")


_needing_models: set[str] = set()  # the tests that failed for want of robot models


def pytest_runtest_logreport(report):
    if report.failed and MISSING in report.longreprtext:
        _needing_models.add(report.nodeid)


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_terminal_summary(terminalreporter):
    # the message once, in full, last (the short summary above cuts its lines at the terminal's width)
    yield
    if _needing_models:
        terminalreporter.write_sep("=", f"tests without robot models: {len(_needing_models)}", red=True)
        terminalreporter.write_line(MISSING)


def playground_menagerie() -> Path | None:
    """MuJoCo Playground's own Menagerie (which Playground clones when online), where it already
    holds the robots; looking never starts a clone."""
    try:
        from mujoco_playground._src import mjx_env
    except ImportError:
        return None
    path = Path(mjx_env.MENAGERIE_PATH)
    return path if all((path / robot).is_dir() for robot in ROBOTS) else None


@pytest.fixture(scope="session")
def menagerie_path(request) -> Path:
    """The Menagerie folder the robot tests load from: --menagerie-path, else $MENAGERIE_PATH, else
    Playground's own copy. Without any, each test that needs it fails with the one MISSING message."""
    for source, given in (("--menagerie-path", request.config.getoption("--menagerie-path")),
                          ("MENAGERIE_PATH", os.environ.get("MENAGERIE_PATH"))):
        if given:
            path = Path(given).expanduser().resolve()
            lacking = [robot for robot in ROBOTS if not (path / robot).is_dir()]
            if lacking:
                pytest.fail(f"{source} is {path}, which has no {'/ or '.join(lacking)}/ folder; {MISSING}",
                            pytrace=False)
            return path
    path = playground_menagerie()
    if path is None:
        pytest.fail(MISSING, pytrace=False)
    return path


# The T1 env the Playground and sim-to-sim tests share (tests/test_playground.py, tests/test_sim2sim.py):
# MJX compiles a T1 reset and step in a minute or two on 2 CPU cores, so the session builds one.
T1_TASK, T1_NUM_ENVS, T1_EPISODE = "T1JoystickFlatTerrain", 2, 30
T1_GROUP = "t1"  # the xdist group of the tests that use it, so that one worker holds it
# Groups to start first, heaviest first, so that no long one is left to run alone at the end; the
# others follow in collection order.
HEAVY_GROUPS = (T1_GROUP, "test_playground.py", "test_playground_train.py", "test_stop_and_resume.py")


def pytest_collection_modifyitems(config, items):
    """pytest-xdist's loadgroup sends the tests of one xdist_group to one worker. Each test without a
    group of its own gets its file's, as loadfile would (its module fixtures are built once); a test
    that uses ``t1_flat`` gets T1_GROUP, wherever it lives (the worker that built the env runs it)."""
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            fixtures = getattr(item, "fixturenames", ())
            item.add_marker(pytest.mark.xdist_group(T1_GROUP if "t1_flat" in fixtures else item.path.name))

    def rank(item):
        mark = next(item.iter_markers("xdist_group"))
        group = mark.args[0] if mark.args else mark.kwargs.get("name")
        return HEAVY_GROUPS.index(group) if group in HEAVY_GROUPS else len(HEAVY_GROUPS)

    items.sort(key=rank)  # stable: each group keeps its order


@pytest.fixture(scope="session")
def t1_flat(menagerie_path):
    """T1JoystickFlatTerrain, T1_NUM_ENVS copies of T1_EPISODE-step episodes, on the CPU: built and
    compiled once per session. Each test that uses it starts with its own reset(); envs of the same
    configuration built while it lives (an algorithm script's, sim2sim.py's) share its compiled
    reset and step."""
    from envs import make_env

    env = make_env(T1_TASK, T1_NUM_ENVS, 0, "cpu", episode_length=T1_EPISODE, menagerie_path=str(menagerie_path))
    yield env
    env.close()


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache(tmp_path_factory):
    import jax

    cache_dir = str(tmp_path_factory.mktemp("jax_cache"))
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # scripts the tests run as subprocesses use it too, rather than the user's ~/.cache/fast_td3
    previous = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache_dir
    yield
    if previous is None:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = previous


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    # The test networks are tiny; torch's intra-op threads would only fight the SubprocVecEnv
    # workers for the two CPU cores (about 10x slower here). Results are the same.
    import torch

    torch.set_num_threads(1)


@pytest.fixture
def preempt():
    """Runs an algorithm script in its own process group until metrics.csv has two rows, then sends
    SIGTERM to the whole group (as `timeout` and cluster schedulers do) and returns the script's
    stdout once it has exited with status 0. (tests/test_stop_and_resume.py's SIGTERM test is also
    the test that each script runs as a script: `python fast_sac.py ...`, with its env workers.)"""

    def run(script, argv, out, timeout_s=240):
        process = subprocess.Popen([sys.executable, str(script), *argv, "--out", str(out)],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        deadline = time.monotonic() + timeout_s

        def rows():
            with open(out / "metrics.csv") as f:
                return list(csv.DictReader(f))

        while not (out / "metrics.csv").exists() or len(rows()) < 2:
            if process.poll() is not None or time.monotonic() > deadline:
                process.kill()
                pytest.fail(f"{script} ended or stalled before two metrics rows:\n{process.communicate()[1][-2000:]}")
            time.sleep(0.5)
        os.killpg(process.pid, signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=120)
        assert process.returncode == 0, stderr[-2000:]
        return stdout

    return run
