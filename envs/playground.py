"""MuJoCo Playground tasks (placeholder: lands with the Playground issue)."""

from __future__ import annotations

ALIASES = {
    "T1JoystickRough": "T1JoystickRoughTerrain",
    "T1JoystickFlat": "T1JoystickFlatTerrain",
    "G1JoystickRough": "G1JoystickRoughTerrain",
    "G1JoystickFlat": "G1JoystickFlatTerrain",
}


def known_names() -> list[str]:
    try:
        from mujoco_playground import registry
    except ImportError:
        return list(ALIASES)
    return list(registry.ALL_ENVS) + list(ALIASES)


def canonical_name(name: str) -> str | None:
    if name in ALIASES:
        return ALIASES[name]
    return name if name in known_names() else None
