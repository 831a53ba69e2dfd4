"""Menagerie's Unitree H1, rebuilt in code into HumanoidBench's position-controlled "h1" robot.

Menagerie ships H1 with torque motors; HumanoidBench drives it with one PD position actuator per
hinge joint and simulates it with its own solver settings. Editing Menagerie's files through
``mujoco.MjSpec`` (instead of shipping a modified XML copy) keeps the robot's geometry, masses and
joint properties exactly Menagerie's, and makes every HumanoidBench change visible in one place.
The floor, lights and the "home" keyframe come from Menagerie's scene.xml.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco

from envs.menagerie import menagerie_dir, missing_message

ROBOT = "unitree_h1"

# HumanoidBench integrates at 500 Hz and acts at 50 Hz.
TIMESTEP = 0.002
FRAME_SKIP = 10


@dataclass(frozen=True)
class ActuatorGains:
    kp: float  # position gain, N m / rad
    kv: float  # velocity (damping) gain, N m s / rad
    force_limit: float  # symmetric actuator force range, N m


# Gains by joint group, keyed by the joint-name suffix shared by the left and right joints.
GAINS = {
    "hip_yaw": ActuatorGains(200, 5, 200),
    "hip_roll": ActuatorGains(200, 5, 200),
    "hip_pitch": ActuatorGains(200, 5, 200),
    "knee": ActuatorGains(300, 6, 300),
    "ankle": ActuatorGains(40, 2, 40),
    "torso": ActuatorGains(300, 6, 200),
    "shoulder_pitch": ActuatorGains(100, 2, 40),
    "shoulder_roll": ActuatorGains(100, 2, 40),
    "shoulder_yaw": ActuatorGains(100, 2, 18),
    "elbow": ActuatorGains(100, 2, 18),
}

# Position-target ranges (rad) per joint. They are HumanoidBench's, not Menagerie's joint ranges:
# they coincide except for hip pitch, whose target range is wider than the joint's +-1.57 limit.
CONTROL_RANGES = {
    "left_hip_yaw": (-0.43, 0.43),
    "left_hip_roll": (-0.43, 0.43),
    "left_hip_pitch": (-3.14, 2.53),
    "left_knee": (-0.26, 2.05),
    "left_ankle": (-0.87, 0.52),
    "right_hip_yaw": (-0.43, 0.43),
    "right_hip_roll": (-0.43, 0.43),
    "right_hip_pitch": (-3.14, 2.53),
    "right_knee": (-0.26, 2.05),
    "right_ankle": (-0.87, 0.52),
    "torso": (-2.35, 2.35),
    "left_shoulder_pitch": (-2.87, 2.87),
    "left_shoulder_roll": (-0.34, 3.11),
    "left_shoulder_yaw": (-1.3, 4.45),
    "left_elbow": (-1.25, 2.61),
    "right_shoulder_pitch": (-2.87, 2.87),
    "right_shoulder_roll": (-3.11, 0.34),
    "right_shoulder_yaw": (-4.45, 1.3),
    "right_elbow": (-1.25, 2.61),
}

# Reward sites: (name, body, position in the body frame).
SITES = (
    ("head", "torso_link", (0.0, 0.0, 0.7)),
    ("left_foot", "left_ankle_link", (0.0, 0.0, -0.05)),
    ("right_foot", "right_ankle_link", (0.0, 0.0, -0.05)),
    ("left_hand", "left_elbow_link", (0.31, 0.0, -0.01)),
    ("right_hand", "right_elbow_link", (0.31, 0.0, -0.01)),
)

COM_VELOCITY_SENSOR = "center_of_mass_velocity"
HOME_KEY = "home"


def gains_for(joint_name: str) -> ActuatorGains:
    group = joint_name.removeprefix("left_").removeprefix("right_")
    return GAINS[group]


def scene_file(menagerie_path: str | os.PathLike | None) -> str:
    """Menagerie's unitree_h1/scene.xml under ``menagerie_path`` (None: $MENAGERIE_PATH); EnvError
    naming the fix when there is none (cheap: the envs module asks it before starting workers)."""
    from envs import EnvError

    menagerie = menagerie_dir(menagerie_path, ROBOT)
    if menagerie is None:
        raise EnvError(missing_message(ROBOT))
    scene = os.path.join(menagerie, ROBOT, "scene.xml")
    if not os.path.isfile(scene):
        raise EnvError(f"{scene} does not exist; give a MuJoCo Menagerie checkout with {ROBOT}/scene.xml")
    return scene


def load_scene(menagerie_path: str | os.PathLike | None) -> mujoco.MjSpec:
    """Menagerie's unitree_h1/scene.xml (robot + floor + "home" key) as an editable spec."""
    return mujoco.MjSpec.from_file(scene_file(menagerie_path))


def to_humanoidbench(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """Converts the Menagerie H1 spec in place to HumanoidBench's "h1"/"pos" robot; returns it."""
    _set_simulation_options(spec)
    _use_position_actuators(spec)
    for name, body, pos in SITES:
        spec.body(body).add_site(name=name, pos=pos)
    # The pelvis subtree is the whole robot, so its linear velocity is the centre-of-mass velocity
    # the locomotion rewards ask for.
    spec.add_sensor(
        name=COM_VELOCITY_SENSOR,
        type=mujoco.mjtSensor.mjSENS_SUBTREELINVEL,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        objname="pelvis",
    )
    return spec


def _set_simulation_options(spec: mujoco.MjSpec) -> None:
    # Set explicitly even where they equal MuJoCo's defaults: the suite must not change behaviour
    # when Menagerie's files or MuJoCo's defaults change.
    option = spec.option
    option.timestep = TIMESTEP
    option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    option.iterations = 100
    option.ls_iterations = 50
    option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    # Euler damping treats joint damping implicitly (stable with Menagerie's damped joints);
    # it is on unless disabled, so clear the disable bit.
    option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


def _use_position_actuators(spec: mujoco.MjSpec) -> None:
    # Menagerie has one motor per hinge joint, named after the joint. Turning each into a position
    # actuator in place keeps the actuator order (and so the action layout) Menagerie's.
    from envs import EnvError

    hinges = sorted(j.name for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE)
    actuated = sorted(a.target for a in spec.actuators)
    if not hinges == actuated == sorted(CONTROL_RANGES):
        # A Menagerie revision that renames or adds joints must fail here, not train a wrong robot.
        raise EnvError(
            f"unexpected {ROBOT} model: hinge joints {hinges} and motor targets {actuated} should both "
            f"be HumanoidBench's H1 joints {sorted(CONTROL_RANGES)}"
        )
    for actuator in spec.actuators:
        gains = gains_for(actuator.target)
        actuator.set_to_position(kp=gains.kp, kv=gains.kv)
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.ctrlrange = CONTROL_RANGES[actuator.target]
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.forcerange = (-gains.force_limit, gains.force_limit)
