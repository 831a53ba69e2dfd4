"""HumanoidBench's locomotion tasks on the H1 robot: stand, walk (1 m/s) and run (5 m/s).

Every locomotion reward is a product of scores in [0, 1], so one bad factor (fallen, flailing,
not moving) zeroes the step's reward, and an episode of 1000 steps returns at most 1000.
"""

from __future__ import annotations

import numpy as np

from envs.hblike.env import H1Env
from envs.hblike.rewards import tolerance

STAND_HEIGHT = 1.65  # head height (m) of an upright H1
FALLEN_PELVIS_HEIGHT = 0.2  # below this the robot is on the ground: the episode ends


class H1Locomotion(H1Env):
    """Shared terms: stay tall and upright with small actuator forces; end the episode on a fall."""

    def posture_terms(self) -> dict[str, float]:
        standing = tolerance(self.head_height(), bounds=(STAND_HEIGHT, np.inf), margin=STAND_HEIGHT / 4)
        upright = tolerance(
            self.torso_upright(), bounds=(0.9, np.inf), sigmoid="linear", margin=1.9, value_at_margin=0
        )
        # Per actuator 1 at zero force, 0 beyond 10 N m; averaged and squashed into [0.8, 1] so
        # large forces cost at most a fifth of the reward and never block learning to stand.
        force_score = tolerance(self.actuator_forces(), margin=10, value_at_margin=0, sigmoid="quadratic")
        small_control = (4.0 + float(np.mean(force_score))) / 5.0
        return {
            "standing": standing,
            "upright": upright,
            "stand_reward": standing * upright,
            "small_control": small_control,
        }

    def is_terminated(self) -> bool:
        return self.pelvis_height() < FALLEN_PELVIS_HEIGHT


class H1Stand(H1Locomotion):
    def compute_reward(self) -> tuple[float, dict[str, float]]:
        terms = self.posture_terms()
        # Standing still: horizontal centre-of-mass speed near zero (gaussian, 0.1 at 2 m/s).
        terms["dont_move"] = float(np.mean(tolerance(self.com_velocity()[:2], margin=2)))
        reward = terms["small_control"] * terms["stand_reward"] * terms["dont_move"]
        return reward, terms


class H1Move(H1Locomotion):
    """Move forward (+x) at ``move_speed`` m/s or faster; subclasses set the speed."""

    move_speed: float

    def compute_reward(self) -> tuple[float, dict[str, float]]:
        terms = self.posture_terms()
        speed = self.move_speed
        forward = tolerance(
            self.com_velocity()[0], bounds=(speed, np.inf), margin=speed, value_at_margin=0, sigmoid="linear"
        )
        # Weighted 5:1 against a constant so standing still still earns a sixth of the reward.
        terms["move"] = (5.0 * forward + 1.0) / 6.0
        reward = terms["small_control"] * terms["stand_reward"] * terms["move"]
        return reward, terms


class H1Walk(H1Move):
    move_speed = 1.0


class H1Run(H1Move):
    move_speed = 5.0
