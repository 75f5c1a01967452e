"""Rotation helpers: axis rotations, quaternions (ROS x, y, z, w order), best-fit rotations.

All rotation matrices are proper (det +1) and act on column vectors: ``v_parent = R @ v_child``.
Functions broadcast over leading dimensions where their docstring says ``(..., 3, 3)``.
"""

import numpy as np

from stereo_mocap.core.errors import StereoMocapError

_AXES = {'x': 0, 'y': 1, 'z': 2}


def axis_rotation(axis: str, angle_rad) -> np.ndarray:
    """Rotation about a principal axis.

    Args:
        axis: ``'x'``, ``'y'`` or ``'z'``.
        angle_rad: scalar or array of shape (...), radians, right-handed.

    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    if axis not in _AXES:
        raise StereoMocapError(f'unknown rotation axis {axis!r}: use one of x, y, z')
    angle = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i = _AXES[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_to_matrix(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """Compose rotations about moving axes in the given order (the BVH convention).

    ``order='zyx'`` gives ``Rz(a0) @ Ry(a1) @ Rx(a2)``.

    Args:
        angles_rad: (..., len(order)) radians, one column per letter of ``order``.
        order: axis letters, e.g. ``'zyx'``.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for column, axis in enumerate(order):
        out = out @ axis_rotation(axis, angles[..., column])
    return out


def matrix_to_quaternion(rotations: np.ndarray) -> np.ndarray:
    """Convert rotation matrices to unit quaternions in ROS order (x, y, z, w), with w >= 0.

    Args:
        rotations: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) unit quaternions.
    """
    m = np.asarray(rotations, dtype=np.float64)
    # Shepperd's method: pick the largest of the four squared components for stability.
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    squares = np.stack([
        1.0 + 2.0 * m[..., 0, 0] - trace,
        1.0 + 2.0 * m[..., 1, 1] - trace,
        1.0 + 2.0 * m[..., 2, 2] - trace,
        1.0 + trace,
    ], axis=-1)
    best = np.argmax(squares, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # Each branch computes all four components from the off-diagonal sums and differences.
    candidates = np.stack([
        np.stack([squares[..., 0], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0],
                  m[..., 2, 1] - m[..., 1, 2]], axis=-1),
        np.stack([m[..., 0, 1] + m[..., 1, 0], squares[..., 1], m[..., 1, 2] + m[..., 2, 1],
                  m[..., 0, 2] - m[..., 2, 0]], axis=-1),
        np.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], squares[..., 2],
                  m[..., 1, 0] - m[..., 0, 1]], axis=-1),
        np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1], squares[..., 3]], axis=-1),
    ], axis=-2)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """Convert quaternions in ROS order (x, y, z, w) to rotation matrices.

    Args:
        quaternions: (..., 4), need not be normalised (must be non-zero).

    Returns:
        (..., 3, 3) rotation matrices.
    """
    q = np.asarray(quaternions, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def best_fit_rotation(source: np.ndarray, target: np.ndarray,
                      weights: np.ndarray | None = None) -> np.ndarray:
    """Solve Wahba's problem: the rotation R minimising ``sum w_k |R @ source_k - target_k|^2``.

    Args:
        source: (..., N, 3) vectors in the rotated (child) frame.
        target: (..., N, 3) the same vectors in the reference (parent) frame.
        weights: (..., N) non-negative weights, or None for all ones.

    Returns:
        (..., 3, 3) proper rotations (reflections are excluded by the SVD sign fix).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if weights is None:
        weights = np.ones(source.shape[:-1])
    b = np.einsum('...n,...ni,...nj->...ij', weights, target, source)
    u, _, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0.0, 1.0, d)
    correction = np.broadcast_to(np.eye(3), b.shape).copy()
    correction[..., 2, 2] = d
    return u @ correction @ vt
