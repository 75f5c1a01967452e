"""A calibrated stereo pair: both cameras' intrinsics and the pose of the right camera.

Convention (OpenCV ``stereoCalibrate``): a point ``x_l`` in the left optical frame is
``x_r = R @ x_l + T`` in the right optical frame. For the paper's parallel-axis rig with the
right camera ``B`` metres to the left camera's right, ``R = I`` and ``T = (-B, 0, 0)``.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import PinholeCamera


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix ``[v]x`` with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass(frozen=True)
class StereoRig:
    """Two cameras and the rigid transform between them.

    Attributes:
        left, right: the cameras' intrinsics.
        rotation: (3, 3) R, left optical frame to right optical frame.
        translation: (3,) T, metres, so that ``x_r = R @ x_l + T``.
    """

    left: PinholeCamera
    right: PinholeCamera
    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise CalibrationError('stereo rotation must be a finite 3x3 matrix')
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise CalibrationError('stereo rotation is not a proper rotation (R R^T != I)')
        if t.shape != (3,) or not np.all(np.isfinite(t)) or np.linalg.norm(t) <= 0:
            raise CalibrationError('stereo translation must be a finite non-zero 3-vector (m)')
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, 'rotation', r)
        object.__setattr__(self, 'translation', t)

    @classmethod
    def parallel(cls, width: int = 640, height: int = 480, focal_px: float = 500.0,
                 baseline_m: float = 0.3) -> 'StereoRig':
        """The paper's rig: identical ideal cameras, parallel optical axes, horizontal baseline."""
        return cls.converged(width, height, focal_px, baseline_m, vergence_deg=0.0)

    @classmethod
    def converged(cls, width: int = 640, height: int = 480, focal_px: float = 500.0,
                  baseline_m: float = 0.3, vergence_deg: float = 10.0) -> 'StereoRig':
        """Identical ideal cameras; the right one is turned ``vergence_deg`` towards the left.

        The right camera's centre sits ``baseline_m`` along the left camera's x axis; its
        optical axis is rotated about the (shared) y axis so the two axes converge in front.
        """
        if not baseline_m > 0:
            raise CalibrationError(f'baseline {baseline_m!r} m must be positive')
        left = PinholeCamera.ideal(width, height, focal_px, name='left')
        right = PinholeCamera.ideal(width, height, focal_px, name='right')
        # Right camera orientation in the left frame: a yaw of -vergence about y.
        right_in_left = axis_rotation('y', -np.radians(vergence_deg))
        centre = np.array([baseline_m, 0.0, 0.0])
        rotation = right_in_left.T
        return cls(left, right, rotation, -rotation @ centre)

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres, metres."""
        return float(np.linalg.norm(self.translation))

    @property
    def right_centre(self) -> np.ndarray:
        """(3,) the right camera's optical centre in the left optical frame, metres."""
        return -self.rotation.T @ self.translation

    @property
    def essential_matrix(self) -> np.ndarray:
        """(3, 3) E with ``y_r^T E y_l = 0`` for normalised coordinates ``y = (x/z, y/z, 1)``."""
        return skew(self.translation) @ self.rotation

    @property
    def fundamental_matrix(self) -> np.ndarray:
        """(3, 3) F with ``p_r^T F p_l = 0`` for undistorted pixels ``p = (u, v, 1)``.

        Scaled so that ``|F|_F = 1``.
        """
        f = (np.linalg.inv(self.right.camera_matrix).T @ self.essential_matrix
             @ np.linalg.inv(self.left.camera_matrix))
        return f / np.linalg.norm(f)

    def left_to_right(self, points_left: np.ndarray) -> np.ndarray:
        """(N, 3) points from the left optical frame to the right optical frame (metres)."""
        points_left = np.asarray(points_left, dtype=np.float64).reshape(-1, 3)
        return points_left @ self.rotation.T + self.translation

    def project(self, points_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) points in the left optical frame into both images.

        Returns:
            (N, 2) left pixels and (N, 2) right pixels (distorted); NaN behind a camera.
        """
        return self.left.project(points_left), self.right.project(self.left_to_right(points_left))

    def rectification(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rectifying rotations and projections, as ROS camera_info carries them.

        Returns:
            R1, R2: (3, 3) rotations from each camera's frame to its rectified frame.
            P1, P2: (3, 4) rectified projections; ``P2[0, 3] = -fx' * B`` for a horizontal rig.
        """
        r1, r2, p1, p2, *_ = cv2.stereoRectify(
            self.left.camera_matrix, self.left.distortion,
            self.right.camera_matrix, self.right.distortion,
            self.left.size, self.rotation, self.translation.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
        return r1, r2, p1, p2

    @classmethod
    def from_rectification(cls, left: PinholeCamera, right: PinholeCamera,
                           r1: np.ndarray, r2: np.ndarray, p2: np.ndarray) -> 'StereoRig':
        """Recover R, T from camera_info rectification data (the inverse of ``rectification``).

        In the rectified frames the right camera is a pure translation ``t = P2'^-1 P2[:, 3]``
        of the left one, so ``R = R2^T R1`` and ``T = R2^T t``.
        """
        r1, r2, p2 = (np.asarray(m, dtype=np.float64) for m in (r1, r2, p2))
        t_rect = np.linalg.solve(p2[:, :3], p2[:, 3])
        return cls(left, right, r2.T @ r1, r2.T @ t_rect)
