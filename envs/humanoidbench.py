"""The real HumanoidBench package (placeholder: lands with the HumanoidBench issue)."""

from __future__ import annotations

import re

_ID = re.compile(r"^h1(hand)?-[a-z_]+-v\d+$")


def is_humanoidbench_id(name: str) -> bool:
    return bool(_ID.match(name))


def ensure_installed(name: str) -> None:
    import importlib.util

    if importlib.util.find_spec("humanoid_bench") is None:
        from envs import EnvError

        raise EnvError(f"{name} needs the humanoid_bench package, which is not installed")
    import humanoid_bench  # noqa: F401
