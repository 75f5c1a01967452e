"""Forward kinematics of the 16-joint body with its analytic Jacobian.

The body's pose is the root (pelvis) position and orientation in the world plus the 21 joint
angles of ``body.joint_angles.DOF_NAMES`` (the JointState DOFs: hinge knees and elbows, no
twist of the neck). A small change of pose is a parameter vector ``delta`` of
``NUM_PARAMS`` = 27 entries, laid out as:

============ ===== =============================================================
slice        size  meaning
============ ===== =============================================================
``ROOT_POS`` 3     root translation, metres, world frame
``ROOT_ROT`` 3     root rotation increment, radians, about the world x, y, z axes
``DOFS``     21    the joint angles, radians, ``DOF_NAMES`` order
============ ===== =============================================================

The root orientation itself is a rotation matrix (no Euler singularity); only its increment
is three numbers: ``R_root <- expm([delta]x) @ R_root``.

Jacobian. A DOF of joint j turns everything below j about an axis through joint j's centre,
so the derivative of a descendant m's position is ``w x (p_m - p_j)``, with ``w`` the DOF's
axis in the world (the joint's parent frame moved by the earlier angles of its Euler chain).
This is exact and costs one cross product per (DOF, descendant) pair.
"""

import math

import numpy as np

from stereo_mocap.core.body.joint_angles import JOINT_AXES, JOINT_DOF_SLICES, NUM_DOFS
from stereo_mocap.core.body.skeleton import NUM_JOINTS, PARENTS, Skeleton

NUM_PARAMS = 6 + NUM_DOFS
ROOT_POS = slice(0, 3)
ROOT_ROT = slice(3, 6)
DOFS = slice(6, NUM_PARAMS)

_AXIS = {'x': 0, 'y': 1, 'z': 2}
_EYE = np.eye(3)


def _descendants() -> np.ndarray:
    """(16, 16) bool: ``out[j, m]`` is True when joint m is j or below j."""
    out = np.eye(NUM_JOINTS, dtype=bool)
    for m in range(NUM_JOINTS):
        parent = PARENTS[m]
        while parent >= 0:
            out[parent, m] = True
            parent = PARENTS[parent]
    return out


DESCENDANTS = _descendants()
# The joint each DOF belongs to, and its place in that joint's Euler chain.
DOF_JOINT = np.array([j for j, axes in enumerate(JOINT_AXES) for _ in axes], dtype=np.intp)
DOF_AXIS = tuple(_AXIS[a] for axes in JOINT_AXES for a in axes)
# (21, 16) bool: which joints each DOF moves (its joint's strict descendants).
DOF_MOVES = DESCENDANTS[DOF_JOINT] & ~np.eye(NUM_JOINTS, dtype=bool)[DOF_JOINT]
# (16, 27) bool: which parameters move each joint (for "is this DOF observed").
PARAM_MOVES_JOINT = np.concatenate(
    [np.ones((NUM_JOINTS, 6), dtype=bool), DOF_MOVES.T], axis=1)


def rotation_from_vector(vector: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a rotation vector (axis times angle, radians): Rodrigues' formula."""
    angle = float(np.linalg.norm(vector))
    if angle < 1e-12:
        return _EYE.copy()
    k = np.asarray(vector, dtype=np.float64) / angle
    kx = np.array(((0.0, -k[2], k[1]), (k[2], 0.0, -k[0]), (-k[1], k[0], 0.0)))
    return _EYE + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis times angle, radians, angle in [0, pi]) of a rotation."""
    cosine = min(1.0, max(-1.0, (np.trace(rotation) - 1.0) / 2.0))
    angle = math.acos(cosine)
    axis = np.array((rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]))
    norm = float(np.linalg.norm(axis))
    if angle < 1e-9:
        return 0.5 * axis
    if norm < 1e-9:
        # 180 deg: the axis is the eigenvector of the symmetric part.
        values, vectors = np.linalg.eigh((rotation + rotation.T) / 2.0)
        return vectors[:, int(np.argmax(values))] * angle
    return axis / norm * angle


def _levels() -> tuple[np.ndarray, ...]:
    """Joints grouped by depth in the tree (root excluded), so each level is one batch."""
    depth = np.zeros(NUM_JOINTS, dtype=int)
    for j in range(1, NUM_JOINTS):
        depth[j] = depth[PARENTS[j]] + 1
    return tuple(np.flatnonzero(depth == d) for d in range(1, depth.max() + 1))


_LEVELS = _levels()
_PARENT = np.array([max(p, 0) for p in PARENTS])
# Each DOF's place in its joint's Euler chain (0, 1, 2) and the previous DOF of that chain.
_DOF_RANK = np.array([k - JOINT_DOF_SLICES[DOF_JOINT[k]].start for k in range(NUM_DOFS)])
_DOF_AXIS_ARRAY = np.array(DOF_AXIS)
# For building every axis rotation at once: which matrix entries hold c, s, -s, 1.
_I, _J = (_DOF_AXIS_ARRAY + 1) % 3, (_DOF_AXIS_ARRAY + 2) % 3
_K = np.arange(NUM_DOFS)
# The joints that have DOFs, and the last DOF of each one's chain.
_JOINTS_WITH_DOFS = np.array([j for j, axes in enumerate(JOINT_AXES) if axes])
_LAST_DOF = np.array([JOINT_DOF_SLICES[j].stop - 1 for j in _JOINTS_WITH_DOFS])
_SECOND = np.flatnonzero(_DOF_RANK >= 1)
_THIRD = np.flatnonzero(_DOF_RANK == 2)


def _axis_rotations(angles: np.ndarray) -> np.ndarray:
    """(21, 3, 3) the rotation of every DOF about its own axis (``DOF_AXIS``)."""
    c, s = np.cos(angles), np.sin(angles)
    out = np.zeros((NUM_DOFS, 3, 3))
    out[_K, _DOF_AXIS_ARRAY, _DOF_AXIS_ARRAY] = 1.0
    out[_K, _I, _I] = c
    out[_K, _J, _J] = c
    out[_K, _I, _J] = -s
    out[_K, _J, _I] = s
    return out


class BodyKinematics:
    """Joint positions of one person's skeleton and their derivatives w.r.t. the pose.

    The tree is evaluated level by level (four batched products for the 16 joints) rather
    than joint by joint: the fit calls this a dozen times a frame.

    Args:
        skeleton: the person's segment offsets (rest pose a T-pose).
    """

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self._offsets = np.array(skeleton.offsets)

    def _local(self, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations (16, 3, 3) and each DOF's chain prefix (21, 3, 3).

        The prefix of a DOF is the product of the earlier rotations of its joint's chain (the
        identity for the first): the DOF's axis in the world is ``G_parent @ prefix @ e``.
        """
        rotations = _axis_rotations(np.asarray(dofs, dtype=np.float64))
        prefix = np.broadcast_to(_EYE, (NUM_DOFS, 3, 3)).copy()
        prefix[_SECOND] = rotations[_SECOND - 1]
        prefix[_THIRD] = prefix[_THIRD - 1] @ rotations[_THIRD - 1]
        local = np.broadcast_to(_EYE, (NUM_JOINTS, 3, 3)).copy()
        local[_JOINTS_WITH_DOFS] = prefix[_LAST_DOF] @ rotations[_LAST_DOF]
        return local, prefix

    def forward(self, root_position: np.ndarray, root_rotation: np.ndarray,
                dofs: np.ndarray, jacobian: bool = False):
        """Joint positions (and, optionally, their Jacobian) of a pose.

        Args:
            root_position: (3,) metres, world.
            root_rotation: (3, 3) the pelvis frame in the world.
            dofs: (21,) radians, ``DOF_NAMES`` order.
            jacobian: also return the derivative of every joint position.

        Returns:
            positions: (16, 3) metres, world frame.
            frames: (16, 3, 3) every joint's frame in the world.
            jac: (16, 3, 27) d positions / d parameters (module docstring), only if asked.
        """
        local, prefix = self._local(dofs)
        positions = np.empty((NUM_JOINTS, 3))
        frames = np.empty((NUM_JOINTS, 3, 3))
        positions[0] = root_position
        frames[0] = root_rotation
        for level in _LEVELS:
            parent_frames = frames[_PARENT[level]]
            positions[level] = positions[_PARENT[level]] + np.einsum(
                'jab,jb->ja', parent_frames, self._offsets[level])
            frames[level] = parent_frames @ local[level]
        if not jacobian:
            return positions, frames
        jac = np.zeros((NUM_JOINTS, 3, NUM_PARAMS))
        jac[:, :, ROOT_POS] = _EYE
        relative = positions - positions[0]
        # d p / d(rotation about world axis a) = e_a x (p - p_root).
        jac[:, 0, 4] = relative[:, 2]
        jac[:, 0, 5] = -relative[:, 1]
        jac[:, 1, 3] = -relative[:, 2]
        jac[:, 1, 5] = relative[:, 0]
        jac[:, 2, 3] = relative[:, 1]
        jac[:, 2, 4] = -relative[:, 0]
        # Each DOF's axis in the world: its joint's parent frame, turned by the chain prefix.
        axes_world = np.einsum('kab,kb->ka', frames[_PARENT[DOF_JOINT]] @ prefix,
                               _EYE[_DOF_AXIS_ARRAY])
        lever = positions[None, :, :] - positions[DOF_JOINT][:, None, :]     # (21, 16, 3)
        a = axes_world[:, None, :]
        moved = np.empty_like(lever)
        moved[..., 0] = a[..., 1] * lever[..., 2] - a[..., 2] * lever[..., 1]
        moved[..., 1] = a[..., 2] * lever[..., 0] - a[..., 0] * lever[..., 2]
        moved[..., 2] = a[..., 0] * lever[..., 1] - a[..., 1] * lever[..., 0]
        moved *= DOF_MOVES[:, :, None]
        jac[:, :, DOFS] = moved.transpose(1, 2, 0)
        return positions, frames, jac

    def local_rotations(self, root_rotation: np.ndarray, dofs: np.ndarray) -> np.ndarray:
        """(16, 3, 3) entry 0 the root orientation, entry j joint j's rotation in its parent."""
        local, _ = self._local(dofs)
        local[0] = root_rotation
        return local
