"""A user's session in the synthetic scene: real travel, one fixed rig, a calibration start.

A real session does not look like a treadmill in front of the cameras. The person walks where
the clip walks, the rig stands wherever it was put before the session (one pose for the whole
clip), and the session starts with the person standing still in an A-pose for the
calibration, then moving into the motion. This module builds those three pieces for
``SyntheticStereoScene`` (``scene.synthetic``); ``SceneConfig.realistic`` combines them with
the realistic render settings below.

Frames and units: world frame z up, metres (the scene's); the person starts at the origin
(horizontally) facing +x; the rig looks back along -x with parallel optical axes.

How the rig is placed (``fit_rig``), from every joint of every frame of the whole clip
(calibration start included):

- Orientation: fixed, looking along -x, optical axes horizontal, the left camera on world
  -y (as for the fixed rig). So the rig stands on the side the person faces in the first
  frame, and the start pose faces it.
- Distance along x: the smallest that (a) keeps every joint inside the horizontal field of
  view of both cameras, ``margin_px`` from the image border, (b) does the same vertically,
  and (c) keeps every joint at least ``min_distance_m`` in front of the cameras (depth along
  the optical axis). Each of (a) and (b) is a wedge containing a point set, which has a
  closed form (see ``fit_rig``); the nearest rig gives the largest marker blobs.
- Lateral offset (y) and height: the middle of the interval that keeps every joint inside
  both images at that distance, so the slack is shared between the two borders.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.rotations import (
    axis_rotation,
    matrix_to_quaternion,
    quaternion_to_matrix,
)
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.scene.motions import MotionClip
from stereo_mocap.core.scene.renderer import RenderOptions

# The realistic session's cameras and markers (issue 8): VGA, f = 600 px, B = 0.3 m, 2 cm
# markers, a slight defocus and sensor noise.
REALISTIC_WIDTH, REALISTIC_HEIGHT = 640, 480
REALISTIC_FOCAL_PX = 600.0
REALISTIC_BASELINE_M = 0.3
REALISTIC_RENDER = RenderOptions(marker_radius_m=0.02, blur_sigma_px=0.8, noise_sigma=3.0)
REALISTIC_HOLD_S = 1.0
REALISTIC_BLEND_S = 0.5

# The calibration A-pose: each arm 45 deg out from the body (halfway between hanging and the
# T-pose), elbows and legs straight.
A_POSE_ARM_FROM_BODY_DEG = 45.0
# Looking back along -x with z up: optical x (image right) is world +y, optical y is world -z.
_LOOKING_BACK = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def heading_rad(joints: np.ndarray) -> float:
    """The body's forward heading in the world, from its hip line.

    Args:
        joints: (16, 3) joint positions, metres, world frame (z up).

    Returns:
        Yaw of the forward direction about +z, radians (0 = facing +x).
    """
    left = joints[JOINT_INDEX['l_hip']] - joints[JOINT_INDEX['r_hip']]
    forward = np.cross(left, [0.0, 0.0, 1.0])
    return float(np.arctan2(forward[1], forward[0]))


def transform_clip(clip: MotionClip, yaw_rad: float, shift: np.ndarray) -> MotionClip:
    """The same clip turned about the world z axis, then shifted, as a whole.

    Args:
        clip: the motion.
        yaw_rad: rotation about +z through the world origin, radians.
        shift: (3,) or (F, 3) metres added after the turn (per frame if (F, 3)).
    """
    turn = axis_rotation('z', yaw_rad)
    shift = np.broadcast_to(np.asarray(shift, dtype=np.float64), (clip.num_frames, 3))
    rotations = clip.local_rotations.copy()
    rotations[:, 0] = turn @ rotations[:, 0]
    return MotionClip(clip.skeleton, clip.fps, clip.root_positions @ turn.T + shift, rotations,
                      clip.joint_positions @ turn.T + shift[:, None, :])


def place_travel(clip: MotionClip) -> MotionClip:
    """The clip with its real travel: first frame facing +x, its pelvis above the origin.

    Only a rotation about z and a horizontal shift of the whole clip, so the root trajectory
    keeps its shape, length and turns (``SceneConfig.bvh_placement='travel'``).
    """
    yaw = -heading_rad(clip.joint_positions[0])
    start = axis_rotation('z', yaw) @ clip.root_positions[0]
    return transform_clip(clip, yaw, [-start[0], -start[1], 0.0])


def a_pose_rotations(heading: float,
                     arm_from_body_deg: float = A_POSE_ARM_FROM_BODY_DEG) -> np.ndarray:
    """(16, 3, 3) local rotations of the calibration A-pose facing ``heading`` (rad).

    The pelvis is upright and turned by ``heading`` about +z; trunk, legs and elbows are
    straight (identity, as in the T-pose); each arm is lowered from the T-pose about the
    body's forward axis until it is ``arm_from_body_deg`` from hanging straight down (the
    motions' convention: a left-arm abduction of -90 deg hangs it down).
    """
    rotations = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    rotations[0] = axis_rotation('z', heading)
    lower = np.radians(90.0 - arm_from_body_deg)
    # The right arm mirrors the left: the same lowering is a positive rotation about x.
    rotations[JOINT_INDEX['l_shoulder']] = axis_rotation('x', -lower)
    rotations[JOINT_INDEX['r_shoulder']] = axis_rotation('x', lower)
    return rotations


def slerp_rotations(start: np.ndarray, end: np.ndarray, weight: float) -> np.ndarray:
    """Spherical linear interpolation between rotation matrices, along the shorter arc.

    Args:
        start: (..., 3, 3) rotations at weight 0.
        end: (..., 3, 3) rotations at weight 1.
        weight: 0-1.

    Returns:
        (..., 3, 3) rotations, a constant angular rate from ``start`` to ``end``.
    """
    q0, q1 = matrix_to_quaternion(start), matrix_to_quaternion(end)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)   # q and -q are the same rotation: take the short way
    dot = np.abs(dot)
    angle = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(angle)
    # Nearly equal rotations: the normalised linear blend is exact to rounding there.
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    a = np.where(small, 1.0 - weight, np.sin((1.0 - weight) * angle) / safe)
    b = np.where(small, weight, np.sin(weight * angle) / safe)
    q = a * q0 + b * q1
    return quaternion_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))


def smoothstep(s: np.ndarray) -> np.ndarray:
    """3 s^2 - 2 s^3 on [0, 1]: a blend weight that starts and ends at rest."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclass(frozen=True)
class CalibrationStart:
    """Frame counts of a clip's calibration start.

    Attributes:
        hold_frames: frames of the static A-pose, from frame 0.
        blend_frames: frames blending from the A-pose into the clip's first frame, after the
            hold; the clip's own first frame follows them.
    """

    hold_frames: int = 0
    blend_frames: int = 0

    @property
    def frames(self) -> int:
        """Frames before the clip's own first frame."""
        return self.hold_frames + self.blend_frames


def calibration_start_frames(fps: float, hold_s: float, blend_s: float) -> CalibrationStart:
    """Frame counts for a hold and a blend of these lengths (s); no hold means no start."""
    if not (np.isfinite(hold_s) and hold_s >= 0.0 and np.isfinite(blend_s) and blend_s >= 0.0):
        raise StereoMocapError(f'calibration_hold_s ({hold_s}) and calibration_blend_s '
                               f'({blend_s}) must be seconds >= 0')
    hold = int(round(hold_s * fps))
    if hold == 0:
        return CalibrationStart()
    return CalibrationStart(hold, int(round(blend_s * fps)))


def with_calibration_start(clip: MotionClip, start: CalibrationStart,
                           arm_from_body_deg: float = A_POSE_ARM_FROM_BODY_DEG) -> MotionClip:
    """The clip preceded by an A-pose hold and a blend into its first frame.

    The A-pose (``a_pose_rotations``) stands where the clip starts: its pelvis above the
    first frame's pelvis, facing the first frame's heading (hip line), its lower ankle at the
    height of the first frame's lower ankle (legs straight, so the feet are on that floor).
    Blend frame k (1-based, of n) has weight ``w = smoothstep(k / (n + 1))``: local rotations
    slerped (pelvis orientation included) and the root position lerped from the A-pose to the
    clip's first frame, so the motion starts and ends the blend at rest, and the clip's own
    first frame follows at w = 1.

    Ground truth stays exact: every added frame's rotations are the ones its joints come
    from. Hold frames' joints are the forward kinematics of their rotations. A BVH clip's
    joints are the BVH's own positions, which differ from our skeleton's forward kinematics
    by a fitting residual (``core/body/bvh.py``); so that the blend ends on them without a
    jump, blend frames' joints are the forward kinematics plus ``w`` times the first frame's
    residual (zero for procedural motions, whose joints are their forward kinematics).

    Args:
        clip: the motion (F frames).
        start: the hold and blend frame counts.
        arm_from_body_deg: the A-pose's arm angle from hanging down.

    Returns:
        A clip of ``start.frames + F`` frames at the same rate.
    """
    if start.frames == 0:
        return clip
    skeleton: Skeleton = clip.skeleton
    first_root = clip.root_positions[0]
    first_rotations = clip.local_rotations[0]
    first_joints = clip.joint_positions[0]
    pose = a_pose_rotations(heading_rad(first_joints), arm_from_body_deg)
    standing, _ = skeleton.forward_kinematics(np.zeros(3), pose)
    ankles = [JOINT_INDEX['l_ankle'], JOINT_INDEX['r_ankle']]
    root = np.array([first_root[0], first_root[1],
                     first_joints[ankles, 2].min() - standing[ankles, 2].min()])
    fitted_first, _ = skeleton.forward_kinematics(first_root, first_rotations)
    residual = first_joints - fitted_first

    weights = np.concatenate([np.zeros(start.hold_frames),
                              smoothstep(np.arange(1, start.blend_frames + 1)
                                         / (start.blend_frames + 1))])
    rotations = np.stack([slerp_rotations(pose, first_rotations, w) for w in weights])
    roots = root + weights[:, None] * (first_root - root)
    joints, _ = skeleton.forward_kinematics(roots, rotations)
    joints = joints + weights[:, None, None] * residual
    return MotionClip(skeleton, clip.fps,
                      np.concatenate([roots, clip.root_positions]),
                      np.concatenate([rotations, clip.local_rotations]),
                      np.concatenate([joints, clip.joint_positions]))


@dataclass(frozen=True)
class RigPlacement:
    """Where the rig stands for a scene, and how the person's whole clip sits in its view.

    Attributes:
        world_from_left: (3, 3) world-from-left-optical rotation.
        left_position: (3,) left optical centre in the world, metres.
        distance_m: horizontal distance from the clip's first pelvis position to the middle
            of the two optical centres, metres.
        camera_height_m: optical centres' height above the floor, metres.
        nearest_m, farthest_m: smallest and largest depth of any joint of any frame along the
            left optical axis, metres.
    """

    world_from_left: np.ndarray
    left_position: np.ndarray
    distance_m: float
    camera_height_m: float
    nearest_m: float
    farthest_m: float


def describe_rig(world_from_left: np.ndarray, left_position: np.ndarray, rig: StereoRig,
                 joints_world: np.ndarray) -> RigPlacement:
    """A rig pose with the distances it sees a clip at.

    Args:
        world_from_left: (3, 3) rotation, left optical frame to world.
        left_position: (3,) left optical centre in the world, metres.
        rig: the stereo pair (for the right optical centre).
        joints_world: (F, 16, 3) every frame's joints, metres, world frame.
    """
    centre = left_position + 0.5 * world_from_left @ rig.right_centre
    depth = ((joints_world.reshape(-1, 3) - left_position) @ world_from_left)[:, 2]
    return RigPlacement(world_from_left.copy(), np.asarray(left_position, dtype=np.float64),
                        float(np.linalg.norm(centre[:2] - joints_world[0, 0, :2])),
                        float(centre[2]), float(depth.min()), float(depth.max()))


def fit_rig(joints_world: np.ndarray, rig: StereoRig, margin_px: float = 20.0,
            min_distance_m: float = 2.0) -> RigPlacement:
    """Place one fixed rig so that every joint of every frame is inside both images.

    The rig looks along -x with parallel, horizontal optical axes (see the module
    docstring). With a joint at world (x, y, z) and the rig's middle at (X, Y, h), the joint's
    depth is X - x and it projects inside a camera's image with the margin when
    ``-a_l (X - x) <= y - Y_cam <= a_r (X - x)`` horizontally (``a_l = (c_x - margin) / f``,
    ``a_r = (W - 1 - margin - c_x) / f``) and likewise vertically for ``h - z``. For a given
    X the admissible Y (or h) is an interval whose ends move linearly with X, so the smallest
    X at which the interval is not empty has a closed form; X is the largest of the
    horizontal, the vertical and the ``min_distance_m`` bounds, and Y and h are the middles of
    their intervals there.

    Args:
        joints_world: (F, 16, 3) joints of every frame, metres, world frame (z up).
        rig: the stereo pair; parallel optical axes (no vergence), the two cameras' image
            size and intrinsics equal (the synthetic rig).
        margin_px: least distance of a projected joint centre from the image border, pixels.
        min_distance_m: least depth of any joint in front of the cameras, metres.

    Returns:
        The placement (pose for ``SyntheticStereoScene.world_from_left`` / ``left_position``).

    Raises:
        StereoMocapError: the rig is converged, or the margin leaves no image.
    """
    if not np.allclose(rig.rotation, np.eye(3), atol=1e-9):
        raise StereoMocapError('fit_rig needs a parallel rig (vergence_deg = 0)')
    k = rig.left.camera_matrix
    width, height = rig.left.width, rig.left.height
    left_of_centre = (k[0, 2] - margin_px) / k[0, 0]
    right_of_centre = (width - 1 - margin_px - k[0, 2]) / k[0, 0]
    above_centre = (k[1, 2] - margin_px) / k[1, 1]
    below_centre = (height - 1 - margin_px - k[1, 2]) / k[1, 1]
    if min(left_of_centre, right_of_centre, above_centre, below_centre) <= 0.0:
        raise StereoMocapError(f'a margin of {margin_px} px leaves no image of '
                               f'{width} x {height} px')
    baseline = rig.baseline_m
    points = np.asarray(joints_world, dtype=np.float64).reshape(-1, 3)
    x, y, z = points.T
    # Horizontal: the left camera sits at Y - B/2, the right at Y + B/2 (optical x = world +y),
    # so both see the joint when Y lies in [y - a_r (X - x) + B/2, y + a_l (X - x) - B/2].
    slope_h = left_of_centre + right_of_centre
    x_horizontal = (np.max(y + right_of_centre * x) - np.min(y - left_of_centre * x)
                    + baseline) / slope_h
    # Vertical: optical y = h - z (image down), so h lies in [z - a_t (X - x), z + a_b (X - x)].
    slope_v = above_centre + below_centre
    x_vertical = (np.max(z + above_centre * x) - np.min(z - below_centre * x)) / slope_v
    x_rig = max(x_horizontal, x_vertical, float(x.max()) + min_distance_m)
    depth = x_rig - x
    lateral = 0.5 * (np.max(y - right_of_centre * depth) + np.min(y + left_of_centre * depth))
    camera_height = 0.5 * (np.max(z - above_centre * depth) + np.min(z + below_centre * depth))
    left_position = np.array([x_rig, lateral - 0.5 * baseline, camera_height])
    return describe_rig(_LOOKING_BACK.copy(), left_position, rig,
                        np.asarray(joints_world, dtype=np.float64).reshape(-1, NUM_JOINTS, 3))
