"""The 16-joint human skeleton: joint names, tree, rest pose, bone lengths, forward kinematics.

Frames: the body frame follows REP 103 (x forward, y left, z up). The rest pose is a T-pose
(legs straight down, arms straight out to the sides), and a joint's local rotation is the
rotation of its frame relative to its parent's frame; all rotations are the identity at rest.
A joint's rotation moves its children: the paper's eq. 8,
``p = T_root R_root T_hip R_hip T_knee R_knee T_ankle P0``, is ``forward_kinematics`` below.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.errors import StereoMocapError

JOINT_NAMES: tuple[str, ...] = (
    'pelvis',                                  # the root
    'chest', 'neck', 'head',
    'r_shoulder', 'r_elbow', 'r_wrist',
    'l_shoulder', 'l_elbow', 'l_wrist',
    'r_hip', 'r_knee', 'r_ankle',
    'l_hip', 'l_knee', 'l_ankle',
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

# Parent of each joint (index into JOINT_NAMES); -1 for the root. Parents precede children.
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 1, 4, 5, 1, 7, 8, 0, 10, 11, 0, 13, 14)

# (parent, child) index pairs: the 15 rigid body segments.
SEGMENTS: tuple[tuple[int, int], ...] = tuple(
    (parent, child) for child, parent in enumerate(PARENTS) if parent >= 0)

DEFAULT_BODY_HEIGHT_M = 1.75

# Heights above the floor and widths as fractions of body height H, from Drillis, Contini &
# Bluestein (1964), "Body segment parameters", Artificial Limbs 8(1), as reproduced in
# D. A. Winter, "Biomechanics and Motor Control of Human Movement", 4th ed. (2009), fig. 4.1:
# hip (greater trochanter) 0.530 H, knee 0.285 H, ankle 0.039 H, chest (nipple) 0.720 H,
# shoulder 0.818 H, chin 0.870 H, shoulder width 0.259 H, hip width 0.191 H, upper arm
# 0.186 H, forearm 0.146 H.
_HIP_HEIGHT = 0.530
_KNEE_HEIGHT = 0.285
_ANKLE_HEIGHT = 0.039
_CHEST_HEIGHT = 0.720
_SHOULDER_HEIGHT = 0.818
_CHIN_HEIGHT = 0.870
_SHOULDER_WIDTH = 0.259
_HIP_WIDTH = 0.191
_UPPER_ARM = 0.186
_FOREARM = 0.146
# Our choices (not in the table): the pelvis marker sits 0.05 H above the hip joint centres
# (the CMU skeletons put their Hips joint about that far above the thighs, and it keeps
# pelvis-hip-hip a proper triangle for the root orientation); the hip joint centres are half
# the bi-trochanteric width apart; the head marker is midway between chin and vertex.
_PELVIS_ABOVE_HIPS = 0.05
_HIP_JOINT_HALF_SPACING = _HIP_WIDTH / 4.0
_HEAD_HEIGHT = (_CHIN_HEIGHT + 1.0) / 2.0


def _rest_positions_for_height(height_m: float) -> np.ndarray:
    """T-pose joint positions (16, 3), metres, body frame, origin on the floor below the pelvis."""
    h = height_m
    pelvis_z = (_HIP_HEIGHT + _PELVIS_ABOVE_HIPS) * h
    shoulder_y = _SHOULDER_WIDTH / 2.0 * h
    hip_y = _HIP_JOINT_HALF_SPACING * h
    elbow_y = shoulder_y + _UPPER_ARM * h
    wrist_y = elbow_y + _FOREARM * h
    by_name = {
        'pelvis': (0.0, 0.0, pelvis_z),
        'chest': (0.0, 0.0, _CHEST_HEIGHT * h),
        'neck': (0.0, 0.0, _SHOULDER_HEIGHT * h),
        'head': (0.0, 0.0, _HEAD_HEIGHT * h),
        'r_shoulder': (0.0, -shoulder_y, _SHOULDER_HEIGHT * h),
        'r_elbow': (0.0, -elbow_y, _SHOULDER_HEIGHT * h),
        'r_wrist': (0.0, -wrist_y, _SHOULDER_HEIGHT * h),
        'l_shoulder': (0.0, shoulder_y, _SHOULDER_HEIGHT * h),
        'l_elbow': (0.0, elbow_y, _SHOULDER_HEIGHT * h),
        'l_wrist': (0.0, wrist_y, _SHOULDER_HEIGHT * h),
        'r_hip': (0.0, -hip_y, _HIP_HEIGHT * h),
        'r_knee': (0.0, -hip_y, _KNEE_HEIGHT * h),
        'r_ankle': (0.0, -hip_y, _ANKLE_HEIGHT * h),
        'l_hip': (0.0, hip_y, _HIP_HEIGHT * h),
        'l_knee': (0.0, hip_y, _KNEE_HEIGHT * h),
        'l_ankle': (0.0, hip_y, _ANKLE_HEIGHT * h),
    }
    return np.array([by_name[name] for name in JOINT_NAMES], dtype=np.float64)


@dataclass(frozen=True)
class Skeleton:
    """A person's skeleton: the fixed segment offsets of the 16-joint tree.

    Attributes:
        offsets: (16, 3) float64, metres. ``offsets[j]`` is joint j's rest-pose position
            relative to its parent, in the parent's frame; ``offsets[0]`` (the root) is zero.
        pelvis_height: metres, the pelvis height above the floor in the rest pose.
    """

    offsets: np.ndarray
    pelvis_height: float

    def __post_init__(self):
        offsets = np.asarray(self.offsets, dtype=np.float64)
        if offsets.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(offsets)):
            raise StereoMocapError(
                f'skeleton offsets must be a finite ({NUM_JOINTS}, 3) array in metres, '
                f'got shape {offsets.shape}')
        lengths = np.linalg.norm(offsets[1:], axis=1)
        if np.any(lengths <= 0.0):
            short = [JOINT_NAMES[i + 1] for i in np.flatnonzero(lengths <= 0.0)]
            raise StereoMocapError(f'skeleton segments ending at {short} have zero length')
        offsets = offsets.copy()
        offsets[0] = 0.0
        offsets.setflags(write=False)
        object.__setattr__(self, 'offsets', offsets)

    @classmethod
    def from_height(cls, height_m: float = DEFAULT_BODY_HEIGHT_M) -> 'Skeleton':
        """Default proportions (Drillis-Contini fractions) scaled to a body height in metres."""
        if not np.isfinite(height_m) or not 0.5 <= height_m <= 2.5:
            raise StereoMocapError(
                f'body height {height_m!r} m is outside 0.5-2.5 m: give the height in metres')
        return cls.from_rest_positions(_rest_positions_for_height(height_m))

    @classmethod
    def from_rest_positions(cls, rest_positions: np.ndarray) -> 'Skeleton':
        """Build from T-pose joint positions (16, 3), metres, body frame, floor at z = 0."""
        rest = np.asarray(rest_positions, dtype=np.float64)
        if rest.shape != (NUM_JOINTS, 3):
            raise StereoMocapError(f'rest positions must be ({NUM_JOINTS}, 3), got {rest.shape}')
        offsets = np.zeros_like(rest)
        for parent, child in SEGMENTS:
            offsets[child] = rest[child] - rest[parent]
        return cls(offsets=offsets, pelvis_height=float(rest[0, 2]))

    @property
    def bone_lengths(self) -> np.ndarray:
        """(16,) metres: the length of the segment ending at each joint (0 for the root)."""
        return np.linalg.norm(self.offsets, axis=1)

    def rest_positions(self) -> np.ndarray:
        """(16, 3) T-pose joint positions, metres, body frame, pelvis at (0, 0, pelvis_height)."""
        identity = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3))
        positions, _ = self.forward_kinematics(np.array([0.0, 0.0, self.pelvis_height]), identity)
        return positions

    def forward_kinematics(self, root_position: np.ndarray,
                           local_rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions and orientations from the root translation and local rotations.

        Args:
            root_position: (..., 3) metres, the pelvis position in the target frame.
            local_rotations: (..., 16, 3, 3). Entry 0 is the root's orientation in the target
                frame; entry j > 0 is joint j's rotation relative to its parent's frame.

        Returns:
            positions: (..., 16, 3) metres in the target frame.
            global_rotations: (..., 16, 3, 3) each joint's frame in the target frame.
        """
        root_position = np.asarray(root_position, dtype=np.float64)
        local = np.asarray(local_rotations, dtype=np.float64)
        if local.shape[-3:] != (NUM_JOINTS, 3, 3) or root_position.shape[-1:] != (3,):
            raise StereoMocapError(
                f'forward kinematics needs root_position (..., 3) and local_rotations '
                f'(..., {NUM_JOINTS}, 3, 3); got {root_position.shape} and {local.shape}')
        batch = np.broadcast_shapes(root_position.shape[:-1], local.shape[:-3])
        positions = np.empty(batch + (NUM_JOINTS, 3))
        rotations = np.empty(batch + (NUM_JOINTS, 3, 3))
        positions[..., 0, :] = root_position
        rotations[..., 0, :, :] = local[..., 0, :, :]
        for parent, child in SEGMENTS:
            parent_rotation = rotations[..., parent, :, :]
            positions[..., child, :] = positions[..., parent, :] + np.einsum(
                '...ij,j->...i', parent_rotation, self.offsets[child])
            rotations[..., child, :, :] = parent_rotation @ local[..., child, :, :]
        return positions, rotations
