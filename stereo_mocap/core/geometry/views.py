"""Calibrated cameras placed in a world frame, for any number of views.

A ``CalibratedView`` is one camera's intrinsics (``PinholeCamera``) plus its world->camera
extrinsics in OpenCV's convention: a world point ``x_world`` (metres) is

    x_cam = R @ x_world + t

in the camera's optical frame (z forward, x right, y down). Its centre in the world is
``-R^T t``. Multi-camera calibrations (Pose2Sim, anipose, OpenCV ``calibrateCamera``
extrinsics) come in this form; ``stereo_rig`` turns two of them into the project's
``StereoRig`` and the left camera's pose in the world, which the stereo pipeline takes.
"""

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.stereo import StereoRig

# Tolerance on R R^T = I: calibration files store rotations as Rodrigues vectors or 6-8
# significant digits, so a matrix read from text is orthonormal to ~1e-7 at best.
_ORTHONORMAL_ATOL = 1e-6


def _checked_rotation(name: str, rotation) -> np.ndarray:
    r = np.array(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise CalibrationError(f'view {name!r}: rotation must be a finite 3x3 matrix, '
                               f'got shape {r.shape}')
    if not np.allclose(r @ r.T, np.eye(3), atol=_ORTHONORMAL_ATOL) or np.linalg.det(r) < 0:
        raise CalibrationError(f'view {name!r}: rotation is not a proper rotation '
                               f'(R R^T != I or det R < 0)')
    return r


@dataclass(frozen=True)
class CalibratedView:
    """One calibrated camera placed in the world frame.

    Attributes:
        name: the camera's name (e.g. the calibration file's section, ``'cam_01'``).
        camera: intrinsics and plumb_bob distortion; its pixels are the raw image's.
        rotation: (3, 3) R, world frame -> this camera's optical frame.
        translation: (3,) t, metres, so that ``x_cam = R @ x_world + t``.
    """

    name: str
    camera: PinholeCamera
    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        r = _checked_rotation(self.name, self.rotation)
        t = np.array(self.translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise CalibrationError(f'view {self.name!r}: translation must be a finite '
                                   f'3-vector (metres), got {t.size} values')
        if not isinstance(self.camera, PinholeCamera):
            raise CalibrationError(f'view {self.name!r}: camera must be a PinholeCamera, got '
                                   f'{type(self.camera).__name__}')
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, 'rotation', r)
        object.__setattr__(self, 'translation', t)

    @property
    def centre(self) -> np.ndarray:
        """(3,) the optical centre in the world frame, metres (``-R^T t``)."""
        return -self.rotation.T @ self.translation

    @property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4) ``K [R | t]``: world points (homogeneous) to UNDISTORTED pixels."""
        return self.camera.camera_matrix @ np.hstack([self.rotation, self.translation[:, None]])

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points (metres) -> (N, 3) points in this camera's optical frame."""
        points_world = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        return points_world @ self.rotation.T + self.translation

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points into this camera's raw (distorted) image.

        Args:
            points_world: (N, 3) metres, world frame.

        Returns:
            (N, 2) pixels; NaN rows for points at or behind the camera, or NaN input.
        """
        return self.camera.project(self.to_camera(points_world))

    def rays_world(self, pixels: np.ndarray) -> np.ndarray:
        """Unit viewing rays through raw pixels, as world-frame directions from ``centre``.

        Args:
            pixels: (N, 2) raw (distorted) pixels.

        Returns:
            (N, 3) unit vectors in the world frame; NaN rows for NaN pixels.
        """
        normalised = self.camera.undistort_pixels(pixels)
        rays = np.concatenate([normalised, np.ones((normalised.shape[0], 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays @ self.rotation     # R^T d row-wise: camera directions into the world


class PlacedRig(NamedTuple):
    """A stereo rig and where its left camera sits in the world.

    Attributes:
        rig: the pair, right camera relative to the left (``x_r = R x_l + T``).
        world_from_left: (3, 3) rotation (columns: the left optical axes in the world) and
            (3,) position of the left optical centre in the world, metres; a left-frame
            point is ``x_world = rotation @ x_left + position``. This is the
            ``world_from_left`` argument of the pipeline and the reconstructor.
    """

    rig: StereoRig
    world_from_left: tuple[np.ndarray, np.ndarray]

    def left_to_world(self, points_left: np.ndarray) -> np.ndarray:
        """(N, 3) metres, left optical frame -> (N, 3) metres, world frame (NaN stays NaN)."""
        rotation, position = self.world_from_left
        points_left = np.asarray(points_left, dtype=np.float64).reshape(-1, 3)
        return points_left @ rotation.T + position


def stereo_rig(left: CalibratedView, right: CalibratedView) -> PlacedRig:
    """The ``StereoRig`` of two views and the left camera's pose in the world.

    With ``x_l = R_l x_w + t_l`` and ``x_r = R_r x_w + t_r``, eliminating ``x_w`` gives
    ``x_r = (R_r R_l^T) x_l + (t_r - R_r R_l^T t_l)``: the rig's R and T.

    Args:
        left: the view whose optical frame the rig's points are expressed in.
        right: the other view.

    Returns:
        The rig (cameras ``left.camera`` and ``right.camera``) and ``world_from_left``.

    Raises:
        CalibrationError: the two views share their optical centre (no baseline).
    """
    rotation = right.rotation @ left.rotation.T
    translation = right.translation - rotation @ left.translation
    if np.linalg.norm(translation) <= 1e-9:
        raise CalibrationError(f'views {left.name!r} and {right.name!r} share their optical '
                               f'centre: no stereo baseline')
    rig = StereoRig(left.camera, right.camera, rotation, translation)
    return PlacedRig(rig, (left.rotation.T.copy(), left.centre))
