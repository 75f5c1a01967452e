"""The tracker's motion model: constant velocity on the pose, joint limits, the pose prior.

State: a ``BodyPose`` (root position, root orientation, 21 angles) and its velocity, a (27,)
vector in the fit's parameter layout per second (m/s, rad/s about the world axes, rad/s per
angle). Prediction moves the pose by velocity x dt. A parameter that nothing measured in the
last frame (a limb hidden in both views, a twist about a straight limb) keeps a decaying share
of its velocity, so a hidden hand slows down instead of flying off.

The prior of the fit is that prediction with a standard deviation per parameter that grows
with the time step: it is what holds the unobserved parameters, and it is weak next to a
marker (a pixel at 3 m is about 5 mm).
"""

import math
from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.joint_angles import DOF_INDEX, DOF_NAMES, NUM_DOFS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.skeleton.fit import BodyPose
from stereo_mocap.core.skeleton.kinematics import DOFS, NUM_PARAMS, ROOT_POS, ROOT_ROT
from stereo_mocap.core.tunables import tunable

# Anatomical ranges, radians, generous (the fit must follow a dancer): the hinges are what
# matters, they bend one way only (a forearm bending backwards is the mirror solution).
_LIMITS_DEG = {
    'chest_y': (-40.0, 100.0), 'chest_x': (-50.0, 50.0), 'chest_z': (-70.0, 70.0),
    'neck_y': (-60.0, 80.0), 'neck_x': (-60.0, 60.0),
    'r_elbow_z': (-5.0, 165.0), 'l_elbow_z': (-165.0, 5.0),
    'r_knee_y': (-5.0, 165.0), 'l_knee_y': (-5.0, 165.0),
    'r_hip_y': (-140.0, 60.0), 'l_hip_y': (-140.0, 60.0),
    'r_hip_x': (-70.0, 40.0), 'l_hip_x': (-40.0, 70.0),
    'r_hip_z': (-70.0, 70.0), 'l_hip_z': (-70.0, 70.0),
}


def default_joint_limits() -> np.ndarray:
    """(21, 2) lower and upper bound of each angle, radians (shoulders: unbounded)."""
    limits = np.tile([-4.0 * math.pi, 4.0 * math.pi], (NUM_DOFS, 1))
    for name, (low, high) in _LIMITS_DEG.items():
        limits[DOF_INDEX[name]] = np.radians([low, high])
    return limits


@dataclass(frozen=True)
class MotionConfig:
    """Tunables of the motion model and the pose prior.

    Attributes:
        velocity_smoothing: weight of the newest velocity estimate (0-1].
        hidden_velocity_decay: share of its velocity an unobserved parameter keeps per frame.
        position_sigma_m: prior standard deviation of the root position per frame (at
            ``nominal_dt_s``), metres.
        rotation_sigma_rad: the same for the root orientation, radians.
        angle_sigma_rad: the same for every joint angle, radians.
        nominal_dt_s: the frame interval the sigmas are given for; they scale with the square
            root of the actual interval over this (a random-walk acceleration).
        max_speed: cap on the velocity of the root (m/s) and of any angle (rad/s); a fit that
            jumped is not a motion to extrapolate.
    """

    velocity_smoothing: float = tunable(0.7, 'weight of the newest velocity estimate (0-1]')
    hidden_velocity_decay: float = tunable(
        0.6, 'share of its velocity an unobserved parameter keeps per frame')
    position_sigma_m: float = tunable(
        0.15, 'prior standard deviation of the root position per frame (at ``nominal_dt_s``)', 'm')
    rotation_sigma_rad: float = tunable(0.5, 'the same for the root orientation', 'rad')
    angle_sigma_rad: float = tunable(1.0, 'the same for every joint angle', 'rad')
    nominal_dt_s: float = tunable(
        1.0 / 30.0, 'the frame interval the sigmas are given for; they scale with the square '
        'root of the actual interval over this (a random-walk acceleration)')
    max_speed: tuple[float, float] = tunable(
        (6.0, 25.0), 'cap on the velocity of the root (m/s) and of any angle (rad/s); a fit that '
        'jumped is not a motion to extrapolate')

    def __post_init__(self):
        if not 0.0 < self.velocity_smoothing <= 1.0 or not 0 <= self.hidden_velocity_decay <= 1:
            raise StereoMocapError('velocity_smoothing must be in (0, 1] and '
                                   'hidden_velocity_decay in [0, 1]')
        for name in ('position_sigma_m', 'rotation_sigma_rad', 'angle_sigma_rad',
                     'nominal_dt_s'):
            if not getattr(self, name) > 0:
                raise StereoMocapError(f'motion parameter {name} must be positive')


class MotionModel:
    """Constant-velocity prediction of the pose, with decay for unobserved parameters.

    Args:
        config: tunables.
        limits: (21, 2) joint limits, radians (``default_joint_limits()``).
    """

    def __init__(self, config: MotionConfig | None = None, limits: np.ndarray | None = None):
        self.config = config or MotionConfig()
        self.limits = default_joint_limits() if limits is None else np.asarray(limits)
        if self.limits.shape != (NUM_DOFS, 2):
            raise StereoMocapError(f'joint limits must be ({NUM_DOFS}, 2) radians '
                                   f'({", ".join(DOF_NAMES)})')
        self.velocity = np.zeros(NUM_PARAMS)

    def reset(self) -> None:
        """Forget the velocity."""
        self.velocity = np.zeros(NUM_PARAMS)

    def predict(self, pose: BodyPose, dt_s: float) -> BodyPose:
        """The pose ``dt_s`` seconds later, angles inside their limits."""
        moved = pose.moved(self.velocity * dt_s)
        return BodyPose(moved.root_position, moved.root_rotation,
                        np.clip(moved.dofs, self.limits[:, 0], self.limits[:, 1]))

    def prior_sigma(self, dt_s: float) -> np.ndarray:
        """(27,) standard deviation of each parameter about the prediction."""
        config = self.config
        scale = math.sqrt(max(dt_s, 1e-3) / config.nominal_dt_s)
        sigma = np.empty(NUM_PARAMS)
        sigma[ROOT_POS] = config.position_sigma_m * scale
        sigma[ROOT_ROT] = config.rotation_sigma_rad * scale
        sigma[DOFS] = config.angle_sigma_rad * scale
        return sigma

    def update(self, previous: BodyPose, fitted: BodyPose, dt_s: float,
               observed: np.ndarray) -> None:
        """Update the velocity from two consecutive fitted poses.

        Args:
            previous: last frame's fitted pose.
            fitted: this frame's.
            dt_s: time between them, seconds (> 0).
            observed: (27,) bool, parameters something measured this frame moves.
        """
        config = self.config
        measured = fitted.difference(previous) / max(dt_s, 1e-6)
        blended = (config.velocity_smoothing * measured
                   + (1.0 - config.velocity_smoothing) * self.velocity)
        velocity = np.where(observed, blended, self.velocity * config.hidden_velocity_decay)
        linear, angular = config.max_speed
        speed = np.linalg.norm(velocity[ROOT_POS])
        if speed > linear:
            velocity[ROOT_POS] *= linear / speed
        velocity[3:] = np.clip(velocity[3:], -angular, angular)
        self.velocity = velocity
