"""The rig's pose in the world from a calibration board lying on the floor.

The board lies printed side up in view of both cameras. Its corners, found in both images of
every pair, are triangulated with the calibrated rig and averaged per corner over the pairs
(the board does not move); the board's own grid is fitted to them rigidly (Kabsch), and that
pose refined on the corners' pixels in both images (least squares on the raw reprojection
error: the images fix the board's tilt far better than the depth of triangulated corners a
few metres away, whose errors are correlated). The world frame is the board's: the floor is
its surface, z up out of it, the origin the centre of its inner-corner grid, x along its rows
(from corner 0 along the first row: the board's x axis), y = z x x.

Frames: the board frame is ``board.py``'s (x along a row, y down a column, z into the board);
``world_from_left`` is the (3, 3) rotation and (3,) position (m) of the left optical frame in
the world, ``x_world = R x_left + t``.
"""

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from stereo_mocap.core.body.rotations import best_fit_rotation
from stereo_mocap.core.calibration.board import (
    Board,
    BoardDetector,
    DetectionConfig,
    common_corners,
)
from stereo_mocap.core.calibration.stereo_calibration import ImagePair, Progress
from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import triangulate

#: World axes in the board frame: x the board's x, z out of the printed side (-z of the
#: board), y = z x x (-y of the board).
_WORLD_FROM_BOARD = np.diag([1.0, -1.0, -1.0])
#: Fewest corners, seen in both cameras, that fix the board's pose.
MIN_CORNERS = 6


@dataclass(frozen=True)
class FloorWorld:
    """The world frame found from a floor board.

    Attributes:
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world.
        pairs: image pairs read.
        used_pairs: pairs with the board found in both cameras.
        corners: corners fitted (seen in both cameras in at least one pair).
        residual_rms_m: RMS distance of the averaged triangulated corners from the fitted
            board grid, metres.
        reprojection_rms_px: RMS reprojection error of the fitted grid in both cameras,
            raw pixels, over every used pair's corners.
    """

    world_from_left: tuple[np.ndarray, np.ndarray]
    pairs: int
    used_pairs: int
    corners: int
    residual_rms_m: float
    reprojection_rms_px: float


def world_from_floor_board(pairs: Iterable[ImagePair], board: Board, rig: StereoRig,
                           progress: Progress | None = None,
                           total: int | None = None) -> FloorWorld:
    """Find the world frame of a board lying on the floor.

    Args:
        pairs: (label, left image, right image) per pair; images (H, W) grey or BGR, the
            rig's size.
        board: the board on the floor.
        rig: the calibrated rig (``calibrate``'s left.yaml / right.yaml).
        progress: called as ``progress(done, total)`` after each pair.
        total: the number of pairs, if known.

    Raises:
        CalibrationError: no pair, images of another size than the rig's, or the board not
            found in both cameras of any pair (or with fewer than ``MIN_CORNERS`` corners).
    """
    # Seen from a camera a few metres away the floor board is strongly foreshortened.
    detector = BoardDetector(board, DetectionConfig(fast_check=False))
    sums = np.zeros((len(board.object_points), 3))
    counts = np.zeros(len(board.object_points))
    detections = []
    read = 0
    size = (rig.left.width, rig.left.height)
    for label, left_image, right_image in pairs:
        read += 1
        for side, image in (('left', left_image), ('right', right_image)):
            if (image.shape[1], image.shape[0]) != size:
                raise CalibrationError(
                    f'{label}: the {side} image is {image.shape[1]}x{image.shape[0]}, the '
                    f'calibration {size[0]}x{size[1]}: use the cameras at the resolution '
                    f'they were calibrated at')
        left, right = detector.detect(left_image), detector.detect(right_image)
        if left is not None and right is not None:
            ids, left_px, right_px = common_corners(left, right)
            if len(ids) >= MIN_CORNERS:
                points = triangulate(rig, left_px, right_px)
                good = points.valid
                np.add.at(sums, ids[good], points.points[good])
                np.add.at(counts, ids[good], 1.0)
                detections.append((ids, left_px, right_px))
        if progress is not None:
            progress(read, total)
    if read == 0:
        raise CalibrationError('no image pairs to find the floor board in: the input is empty')
    seen = counts > 0
    if not detections or np.count_nonzero(seen) < MIN_CORNERS:
        raise CalibrationError(
            f'the floor board ({board.describe()}) was not found in both cameras in any of '
            f'the {read} pairs: lay it flat on the floor where both cameras see all of it, '
            f'and check the board arguments')
    measured = sums[seen] / counts[seen, None]
    grid = board.object_points[seen]
    # Kabsch: left = rotation @ board + translation.
    grid_mean, measured_mean = grid.mean(axis=0), measured.mean(axis=0)
    rotation = best_fit_rotation(grid - grid_mean, measured - measured_mean)
    translation = measured_mean - rotation @ grid_mean
    rotation, translation = _refined(rig, board, rotation, translation, detections)
    residual = measured - (grid @ rotation.T + translation)
    reprojection = float(np.sqrt(np.mean(
        _reprojection(rig, board, rotation, translation, detections) ** 2) * 2.0))

    centre = board.object_points.mean(axis=0)              # the world origin, board frame
    world_rotation = _WORLD_FROM_BOARD @ rotation.T
    world_position = -_WORLD_FROM_BOARD @ centre - world_rotation @ translation
    return FloorWorld((world_rotation, world_position), read, len(detections),
                      int(np.count_nonzero(seen)),
                      float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1)))), reprojection)


def _reprojection(rig: StereoRig, board: Board, rotation: np.ndarray,
                  translation: np.ndarray, detections) -> np.ndarray:
    """(2 N * 2,) raw-pixel residuals (u, v) of the board grid at a pose, both cameras."""
    out = []
    for ids, left_px, right_px in detections:
        points = board.object_points[ids] @ rotation.T + translation
        left_proj, right_proj = rig.project(points)
        out += [(left_proj - left_px).ravel(), (right_proj - right_px).ravel()]
    return np.concatenate(out)


def _refined(rig: StereoRig, board: Board, rotation: np.ndarray, translation: np.ndarray,
             detections) -> tuple[np.ndarray, np.ndarray]:
    """The board pose (left = R board + t) refined on the detected corners of both views."""
    def residuals(params):
        return _reprojection(rig, board, Rotation.from_rotvec(params[:3]).as_matrix()
                             @ rotation, params[3:], detections)

    fit = least_squares(residuals, np.concatenate([np.zeros(3), translation]), method='lm')
    return Rotation.from_rotvec(fit.x[:3]).as_matrix() @ rotation, fit.x[3:]
