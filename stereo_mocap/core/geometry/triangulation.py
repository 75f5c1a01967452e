"""Stereo triangulation: optimal correction, then linear triangulation, with its errors.

All 3D points are metres in the LEFT camera's optical frame (z forward, x right, y down); all
input pixels are the cameras' raw (distorted) pixels. Missing observations are NaN rows (inf
is treated the same) and come out as NaN rows; malformed input raises ``StereoMocapError``.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.epipolar import (
    checked_pixels,
    symmetric_epipolar_distance,
    undistorted_pixels,
)
from stereo_mocap.core.geometry.stereo import StereoRig

# Depth (m) at or below which a point counts as behind a camera; camera.project's threshold.
_MIN_DEPTH_M = 1e-9


@dataclass(frozen=True)
class Triangulation:
    """Triangulated stereo pairs.

    Attributes:
        points: (N, 3) float64 metres in the left optical frame. NaN for a missing input row
            and for a point flagged in ``behind``.
        reprojection_error_px: (N,) float64 mean over the two views of the distance between
            the projected point and the observed raw pixel; NaN where ``points`` is NaN.
        epipolar_residual_px: (N,) float64 symmetric epipolar distance of the observed pair
            (see ``epipolar.epipolar_residuals``); NaN only for missing input rows, so it
            stays available as a diagnostic for rejected points.
        behind: (N,) bool, True where both pixels were given but the rays meet at or behind
            either camera (or not at all: parallel rays). Always False for missing rows.
    """

    points: np.ndarray
    reprojection_error_px: np.ndarray
    epipolar_residual_px: np.ndarray
    behind: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: rows with a triangulated point (finite input, in front of both)."""
        return ~np.isnan(self.points[:, 0])


def _linear_triangulation(rig: StereoRig, left_normalised: np.ndarray,
                          right_normalised: np.ndarray) -> np.ndarray:
    """Homogeneous linear (DLT) triangulation on normalised coordinates.

    Args:
        rig: the stereo pair; the projections are [I | 0] and [R | T].
        left_normalised: (N, 2) undistorted normalised left coordinates, finite.
        right_normalised: (N, 2) the same for the right view.

    Returns:
        (N, 4) homogeneous points (unit norm, arbitrary sign), left optical frame.
    """
    p_left = np.hstack([np.eye(3), np.zeros((3, 1))])
    p_right = np.hstack([rig.rotation, rig.translation[:, None]])
    # Each view gives x P3 - P1 = 0 and y P3 - P2 = 0; normalised coordinates are O(1), so the
    # system is well conditioned without Hartley's pre-scaling.
    rows = [left_normalised[:, :1] * p_left[2] - p_left[0],
            left_normalised[:, 1:] * p_left[2] - p_left[1],
            right_normalised[:, :1] * p_right[2] - p_right[0],
            right_normalised[:, 1:] * p_right[2] - p_right[1]]
    system = np.stack(rows, axis=1)
    return np.linalg.svd(system)[2][:, -1, :]


def _correct_matches(rig: StereoRig, left_undistorted_px: np.ndarray,
                     right_undistorted_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hartley-Sturm optimal correction: the nearest pair (in pixels) that satisfies F exactly.

    Returns:
        (N, 2) corrected left and (N, 2) corrected right undistorted pixels.
    """
    left, right = cv2.correctMatches(rig.fundamental_matrix,
                                     np.ascontiguousarray(left_undistorted_px)[None],
                                     np.ascontiguousarray(right_undistorted_px)[None])
    return left.reshape(-1, 2), right.reshape(-1, 2)


def _to_normalised(camera_matrix: np.ndarray, undistorted_px: np.ndarray) -> np.ndarray:
    k = camera_matrix
    y = (undistorted_px[:, 1] - k[1, 2]) / k[1, 1]
    x = (undistorted_px[:, 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
    return np.stack([x, y], axis=1)


def triangulate(rig: StereoRig, left_px: np.ndarray, right_px: np.ndarray,
                optimal: bool = True) -> Triangulation:
    """Triangulate corresponding left/right pixels.

    Each view is undistorted with its own camera. With ``optimal`` the pair is first moved to
    the nearest pair that satisfies the epipolar constraint exactly (Hartley & Sturm's optimal
    correction, ``cv2.correctMatches``, in undistorted pixels); the two rays then intersect,
    and the linear (DLT) solution is their intersection. The correction minimises the image
    error in undistorted pixels, a close stand-in for raw pixels away from strong distortion.
    Without it, plain DLT on the observed pair; on a near-parallel rig the two give the same
    3D error to ~1e-4 relative, while the correction lowers the mean reprojection error.

    The first-order depth error is ``Z^2 sigma_d / (f B)`` for a disparity error ``sigma_d``:
    ~6 mm per 0.1 px of disparity at 3 m with f = 500 px, B = 0.3 m.

    Args:
        rig: the calibrated stereo pair.
        left_px: (N, 2) raw left pixels.
        right_px: (N, 2) raw right pixels, row i paired with ``left_px`` row i.
        optimal: apply the optimal correction before the linear solve.

    Returns:
        Points in the left optical frame with per-row reprojection error, epipolar residual
        and the ``behind`` flag (see ``Triangulation``).

    Raises:
        StereoMocapError: wrong shapes or row counts.

    Example:
        >>> rig = StereoRig.parallel(640, 480, 500.0, 0.3)
        >>> result = triangulate(rig, [[369.5, 239.5]], [[319.5, 239.5]])
        >>> result.points.round(6).tolist()
        [[0.3, 0.0, 3.0]]
    """
    left_px = checked_pixels('left_px', left_px)
    right_px = checked_pixels('right_px', right_px)
    if left_px.shape != right_px.shape:
        raise StereoMocapError(f'left_px {left_px.shape} and right_px {right_px.shape} must '
                               f'have the same number of rows')
    count = left_px.shape[0]
    left_ideal = undistorted_pixels(rig.left, left_px)
    right_ideal = undistorted_pixels(rig.right, right_px)
    residual = symmetric_epipolar_distance(rig.fundamental_matrix, left_ideal, right_ideal)
    points = np.full((count, 3), np.nan)
    behind = np.zeros(count, dtype=bool)
    # Undistortion maps a non-finite row, or one it cannot invert, to NaN in either view.
    given = ~np.isnan(left_ideal[:, 0]) & ~np.isnan(right_ideal[:, 0])
    if np.any(given):
        left_fix, right_fix = left_ideal[given], right_ideal[given]
        if optimal:
            left_fix, right_fix = _correct_matches(rig, left_fix, right_fix)
        homogeneous = _linear_triangulation(
            rig, _to_normalised(rig.left.camera_matrix, left_fix),
            _to_normalised(rig.right.camera_matrix, right_fix))
        w = homogeneous[:, 3]
        # |w| ~ 0 is a point at infinity (parallel rays): no position, flag it with the rest.
        finite_w = np.abs(w) > 1e-15
        solved = np.full((homogeneous.shape[0], 3), np.nan)
        solved[finite_w] = homogeneous[finite_w, :3] / w[finite_w, None]
        depth_right = rig.left_to_right(solved)[:, 2]
        with np.errstate(invalid='ignore'):
            in_front = (solved[:, 2] > _MIN_DEPTH_M) & (depth_right > _MIN_DEPTH_M)
        solved[~in_front] = np.nan
        points[given] = solved
        behind[given] = ~in_front
    left_proj, right_proj = rig.project(points)
    reprojection = 0.5 * (np.linalg.norm(left_proj - left_px, axis=1)
                          + np.linalg.norm(right_proj - right_px, axis=1))
    for array in (points, reprojection, residual, behind):
        array.setflags(write=False)
    return Triangulation(points, reprojection, residual, behind)
