"""Where MuJoCo Menagerie (robot models) lives: an explicit path, else $MENAGERIE_PATH.

Offline clusters cannot clone Menagerie, so every suite that loads a Menagerie robot takes its
path from here instead of downloading it.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "MENAGERIE_PATH"


def menagerie_dir(explicit: str | os.PathLike | None = None, robot: str | None = None) -> Path | None:
    """The Menagerie folder from ``explicit`` or $MENAGERIE_PATH (None when neither is set).

    Raises EnvError when a given path does not exist or lacks ``robot``.
    """
    from envs import EnvError

    given = explicit if explicit is not None else os.environ.get(ENV_VAR)
    if given is None or str(given) == "":
        return None
    path = Path(given).expanduser()
    source = "--menagerie-path" if explicit is not None else f"${ENV_VAR}"
    if not path.is_dir():
        raise EnvError(f"{source} points to {path}, which is not a folder; give a MuJoCo Menagerie checkout")
    if robot is not None and not (path / robot).is_dir():
        raise EnvError(f"{source} points to {path}, which has no {robot}/ folder; give a MuJoCo Menagerie checkout")
    return path


def missing_message(robot: str) -> str:
    return (
        f"this task needs MuJoCo Menagerie's {robot} model and no Menagerie path is set. Clone "
        "https://github.com/google-deepmind/mujoco_menagerie (or copy it from a machine with network) "
        f"and pass --menagerie-path DIR or set {ENV_VAR}=DIR"
    )
