"""Procedural motions for the synthetic scene: walks, fast arm waves, a full turn, squat/jump.

Every motion is a pure function of time and a seed, returned as a ``MotionClip``: the root
(pelvis) trajectory and every joint's local rotation, with joint positions from the
skeleton's forward kinematics, so the ground truth is exact by construction.

Frames: world z up; the person starts at the origin facing +x, which is where the scene puts
the cameras (see ``scene.synthetic``). Angle conventions in the body frame (x forward, y
left, z up), for the T-pose rest pose:

- hip flexion (thigh forward) is a negative rotation about y; knee flexion a positive one;
- arm abduction is a rotation about x (left arm: -90 deg hangs it down, +90 deg raises it);
  the right arm mirrors it; arm flexion (forward swing) is about y after the abduction;
- elbow flexion is about the upper arm's z axis (left: negative, right: positive).
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError


@dataclass(frozen=True)
class MotionClip:
    """A motion sampled at a fixed rate, with its exact ground truth.

    Attributes:
        skeleton: the person performing it.
        fps: frames per second.
        root_positions: (F, 3) pelvis position, metres, world frame (z up).
        local_rotations: (F, 16, 3, 3) entry 0 the pelvis orientation in the world, entry j
            joint j's rotation in its parent's frame.
        joint_positions: (F, 16, 3) metres, world frame.
    """

    skeleton: Skeleton
    fps: float
    root_positions: np.ndarray
    local_rotations: np.ndarray
    joint_positions: np.ndarray

    @property
    def num_frames(self) -> int:
        """Number of frames F."""
        return int(self.joint_positions.shape[0])

    @classmethod
    def from_rotations(cls, skeleton: Skeleton, fps: float, root_positions: np.ndarray,
                       local_rotations: np.ndarray) -> 'MotionClip':
        """Build a clip whose joint positions are the forward kinematics of its rotations."""
        positions, _ = skeleton.forward_kinematics(root_positions, local_rotations)
        return cls(skeleton, fps, root_positions, local_rotations, positions)


class _PoseBuilder:
    """Accumulates per-joint local rotations for F frames (identity until set)."""

    def __init__(self, num_frames: int):
        self.rotations = np.broadcast_to(np.eye(3), (num_frames, NUM_JOINTS, 3, 3)).copy()

    def rotate(self, joint: str, axis: str, angle_rad: np.ndarray) -> None:
        """Post-multiply joint's local rotation by a rotation about one of its own axes."""
        j = JOINT_INDEX[joint]
        self.rotations[:, j] = self.rotations[:, j] @ axis_rotation(axis, angle_rad)

    def arms(self, abduction_l, abduction_r, flexion_l=0.0, flexion_r=0.0,
             elbow_l=0.0, elbow_r=0.0) -> None:
        """Set both arms: abduction from the T-pose (rad, 0 = horizontal, -pi/2 = down).

        Flexion swings the arm forward (positive) about the body's left axis; elbow flexion
        bends the forearm forward (positive). Right-arm values are given with the same sign
        meaning as the left and mirrored here.
        """
        # Flexion about y is applied in the parent frame, then abduction about x.
        self.rotate('l_shoulder', 'y', -np.asarray(flexion_l))
        self.rotate('l_shoulder', 'x', np.asarray(abduction_l))
        self.rotate('r_shoulder', 'y', -np.asarray(flexion_r))
        self.rotate('r_shoulder', 'x', -np.asarray(abduction_r))
        self.rotate('l_elbow', 'z', -np.asarray(elbow_l))
        self.rotate('r_elbow', 'z', np.asarray(elbow_r))

    def legs(self, hip_flexion_l, hip_flexion_r, knee_l, knee_r) -> None:
        """Set both legs: hip flexion (thigh forward, rad) and knee flexion (rad)."""
        self.rotate('l_hip', 'y', -np.asarray(hip_flexion_l))
        self.rotate('r_hip', 'y', -np.asarray(hip_flexion_r))
        self.rotate('l_knee', 'y', np.asarray(knee_l))
        self.rotate('r_knee', 'y', np.asarray(knee_r))


def _leg_drop(skeleton: Skeleton, thigh_rad: np.ndarray, shank_rad: np.ndarray) -> np.ndarray:
    """Pelvis drop (m) when the thigh and the shank lean by these angles from vertical."""
    thigh = skeleton.bone_lengths[JOINT_INDEX['l_knee']]
    shank = skeleton.bone_lengths[JOINT_INDEX['l_ankle']]
    return thigh * (1.0 - np.cos(thigh_rad)) + shank * (1.0 - np.cos(shank_rad))


def _gait(pose: _PoseBuilder, phase: np.ndarray, amplitude: float) -> np.ndarray:
    """Add a walking gait at the given phase (rad); returns the pelvis vertical bob (m)."""
    hip = np.radians(25.0) * amplitude * np.sin(phase)
    # The knee flexes most in the swing phase, while the thigh moves forward.
    def knee(leg_phase):
        return np.radians(5.0 + 50.0 * amplitude * np.clip(np.sin(leg_phase + 1.2), 0, None) ** 2)

    knee_l, knee_r = knee(phase), knee(phase + np.pi)
    pose.legs(hip, -hip, knee_l, knee_r)
    # Arms swing against the legs on the same side.
    elbow = np.radians(15.0) + 0.4 * np.abs(hip)
    pose.arms(np.radians(-78.0), np.radians(-78.0), flexion_l=-0.8 * hip, flexion_r=0.8 * hip,
              elbow_l=elbow, elbow_r=elbow)
    return 0.02 * amplitude * np.cos(2.0 * phase)


def _heading(yaw_rad: np.ndarray) -> np.ndarray:
    return axis_rotation('z', yaw_rad)


def walk_in_place(skeleton: Skeleton, t: np.ndarray, rng: np.random.Generator) -> tuple:
    """Walking on the spot, facing the cameras, with a slight sway of the heading."""
    frequency = 0.9 * rng.uniform(0.9, 1.1)
    phase = 2.0 * np.pi * frequency * t + rng.uniform(0, 2 * np.pi)
    pose = _PoseBuilder(t.size)
    bob = _gait(pose, phase, amplitude=rng.uniform(0.9, 1.1))
    pose.rotations[:, 0] = _heading(np.radians(6.0) * np.sin(phase + 0.5))
    root = np.zeros((t.size, 3))
    root[:, 2] = skeleton.pelvis_height + bob - 0.01
    return root, pose.rotations


def walk_across(skeleton: Skeleton, t: np.ndarray, rng: np.random.Generator) -> tuple:
    """Walking across the view, side-on to the cameras, from one edge of the scene to the other.

    The person turns around at each end of a 2.4 m track (walking speed about 0.8 m/s), so a
    clip of any length stays in view.
    """
    speed = 0.8 * rng.uniform(0.9, 1.1)
    half_track = 1.2
    stride = 1.3 * skeleton.bone_lengths[JOINT_INDEX['l_knee']] / 0.43  # one gait cycle, m
    distance = speed * t + rng.uniform(0.0, 2.0 * half_track)
    # Triangle wave: position along the track and the walking direction (+1 towards +y).
    lap = np.mod(distance, 4.0 * half_track)
    direction = np.where(lap < 2.0 * half_track, 1.0, -1.0)
    position = np.where(direction > 0, lap - half_track, 3.0 * half_track - lap)
    phase = 2.0 * np.pi * distance / stride
    pose = _PoseBuilder(t.size)
    bob = _gait(pose, phase, amplitude=1.0)
    pose.rotations[:, 0] = _heading(np.where(direction > 0, np.pi / 2, -np.pi / 2))
    root = np.zeros((t.size, 3))
    root[:, 1] = position
    root[:, 2] = skeleton.pelvis_height + bob - 0.01
    return root, pose.rotations


def arm_wave(skeleton: Skeleton, t: np.ndarray, rng: np.random.Generator) -> tuple:
    """Fast arm swings facing the cameras.

    The right arm sweeps up and down in the frontal plane at about 1.6 Hz (wrist image speed
    above 30 px/frame at 3 m, 30 fps, f = 500 px); the left arm swings forward and back.
    """
    f_right = 1.6 * rng.uniform(0.95, 1.1)
    f_left = 1.1 * rng.uniform(0.9, 1.1)
    phase_r = 2.0 * np.pi * f_right * t + rng.uniform(0, 2 * np.pi)
    phase_l = 2.0 * np.pi * f_left * t + rng.uniform(0, 2 * np.pi)
    pose = _PoseBuilder(t.size)
    abduction_r = np.radians(10.0) + np.radians(70.0) * np.sin(phase_r)
    flexion_l = np.radians(60.0) * np.sin(phase_l)
    pose.arms(np.radians(-60.0), abduction_r, flexion_l=flexion_l,
              elbow_l=np.radians(30.0), elbow_r=np.radians(10.0))
    pose.legs(np.radians(5.0), np.radians(5.0), np.radians(8.0), np.radians(8.0))
    root = np.zeros((t.size, 3))
    root[:, 2] = skeleton.pelvis_height - _leg_drop(skeleton, np.radians(5.0), np.radians(3.0))
    return root, pose.rotations


def turn_around(skeleton: Skeleton, t: np.ndarray, rng: np.random.Generator) -> tuple:
    """A full 360 deg turn on the spot (stepping gently), arms held away from the body.

    One turn takes about 6 s; longer clips keep turning. Each limb passes behind the body
    in one view or both: the self-occlusion case.
    """
    turn_period = 6.0 * rng.uniform(0.9, 1.1)
    direction = rng.choice([-1.0, 1.0])
    yaw = direction * 2.0 * np.pi * t / turn_period
    pose = _PoseBuilder(t.size)
    phase = 2.0 * np.pi * 1.0 * t
    bob = _gait(pose, phase, amplitude=0.35)
    # Override the gait's arms: held out at 45 deg below horizontal, elbows slightly bent.
    pose.rotations[:, [JOINT_INDEX[j] for j in
                       ('l_shoulder', 'r_shoulder', 'l_elbow', 'r_elbow')]] = np.eye(3)
    pose.arms(np.radians(-45.0), np.radians(-45.0), elbow_l=np.radians(20.0),
              elbow_r=np.radians(20.0))
    pose.rotations[:, 0] = _heading(yaw)
    root = np.zeros((t.size, 3))
    root[:, 2] = skeleton.pelvis_height + bob - 0.01
    return root, pose.rotations


def squat_jump(skeleton: Skeleton, t: np.ndarray, rng: np.random.Generator) -> tuple:
    """A deep squat, then a counter-movement jump, repeating every 3.2 s, facing the cameras."""
    period = 3.2 * rng.uniform(0.95, 1.05)
    jump_height = 0.25 * rng.uniform(0.9, 1.1)
    gravity = 9.81
    flight = 2.0 * np.sqrt(2.0 * jump_height / gravity)
    s = np.mod(t, period)
    # 0-1.4 s: squat down and up (thighs to 70 deg); 1.4-1.9 s: dip for the jump (35 deg);
    # then flight, landing and standing.
    squat = np.where(s < 1.4, np.radians(70.0) * np.sin(np.pi * s / 1.4) ** 2, 0.0)
    dip_phase = np.clip((s - 1.4) / 0.5, 0.0, 1.0)
    squat = squat + np.where((s >= 1.4) & (s < 1.9), np.radians(35.0) * np.sin(np.pi * dip_phase),
                             0.0)
    airborne = (s >= 1.9) & (s < 1.9 + flight)
    tau = s - 1.9
    lift = np.where(airborne, 0.5 * gravity * tau * (flight - tau), 0.0)
    pose = _PoseBuilder(t.size)
    pose.legs(squat, squat, 2.0 * squat, 2.0 * squat)
    pose.rotate('chest', 'y', 0.6 * squat)  # lean forward to keep balance
    # Arms reach forward in the squat and swing up during the jump.
    swing = np.where(airborne, np.radians(150.0) * np.sin(np.pi * tau / flight), 0.0)
    pose.arms(np.radians(-80.0), np.radians(-80.0), flexion_l=1.1 * squat + swing,
              flexion_r=1.1 * squat + swing, elbow_l=np.radians(10.0), elbow_r=np.radians(10.0))
    root = np.zeros((t.size, 3))
    root[:, 2] = skeleton.pelvis_height - _leg_drop(skeleton, squat, squat) + lift
    return root, pose.rotations


MotionFunction = Callable[[Skeleton, np.ndarray, np.random.Generator], tuple]

MOTIONS: dict[str, MotionFunction] = {
    'walk': walk_in_place,
    'walk_across': walk_across,
    'arm_wave': arm_wave,
    'turn': turn_around,
    'squat_jump': squat_jump,
}


def make_motion(name: str, skeleton: Skeleton, fps: float, duration_s: float,
                seed: int = 0) -> MotionClip:
    """Sample a procedural motion.

    Args:
        name: one of ``MOTIONS``.
        skeleton: the person.
        fps: frame rate, frames per second.
        duration_s: clip length, seconds (at least one frame).
        seed: makes the motion's small variations (speeds, phases, amplitudes) reproducible.

    Returns:
        The clip, ``ceil(duration_s * fps)`` frames.
    """
    if name not in MOTIONS:
        raise StereoMocapError(
            f'unknown motion {name!r}: choose one of {", ".join(sorted(MOTIONS))} '
            f'or give a BVH file')
    if not fps > 0 or not duration_s > 0:
        raise StereoMocapError(f'fps ({fps}) and duration_s ({duration_s}) must be positive')
    num_frames = max(1, int(np.ceil(duration_s * fps - 1e-9)))
    t = np.arange(num_frames) / fps
    rng = np.random.default_rng(seed)
    root, rotations = MOTIONS[name](skeleton, t, rng)
    return MotionClip.from_rotations(skeleton, fps, root, rotations)
