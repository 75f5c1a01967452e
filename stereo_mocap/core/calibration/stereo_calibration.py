"""Stereo calibration: board corners in image pairs -> a StereoRig and its camera_info pair.

Steps: detect the board in every pair (``detect_views``), keep a diverse subset
(``views.select_views``), calibrate each camera alone on its own corners of the fitted views
(``cv2.calibrateCamera``), refine both cameras and their pose jointly on the corners both
found (``cv2.stereoCalibrate``; plumb_bob, or rational_polynomial with OpenCV's
``CALIB_RATIONAL_MODEL``), and check the result on the held-out views' epipolar error.
Rectification is ``StereoRig.rectification`` (``cv2.stereoRectify``), the one the
camera_info writer uses, so the right camera's P carries ``Tx = -fx' * B``.

Frames: ``x_r = R @ x_l + T`` (metres, optical frames, as ``StereoRig``); pixels are raw.
"""

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from stereo_mocap.core.calibration.board import (
    Board,
    BoardDetection,
    BoardDetector,
    DetectionConfig,
    common_corners,
)
from stereo_mocap.core.calibration.views import (
    ViewSelection,
    ViewSelectionConfig,
    select_views,
    view_features,
)
from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import (
    DISTORTION_MODELS,
    PLUMB_BOB,
    RATIONAL_POLYNOMIAL,
    PinholeCamera,
)
from stereo_mocap.core.geometry.camera_info_yaml import (
    CameraInfo,
    stereo_camera_infos,
    write_stereo_calibration,
)
from stereo_mocap.core.geometry.epipolar import epipolar_residuals
from stereo_mocap.core.geometry.stereo import StereoRig

# An image pair: a label (file names, frame number) and the two images, (H, W) or (H, W, 3).
ImagePair = tuple[str, np.ndarray, np.ndarray]
# progress(done, total): total is None when the input's length is unknown.
Progress = Callable[[int, int | None], None]


@dataclass(frozen=True)
class StereoCalibrationConfig:
    """Tunables of the calibration.

    Attributes:
        min_views: fewest views (board found in both cameras) the fit accepts; with fewer,
            focal length and distortion trade off against the board poses.
        distortion_model: 'plumb_bob' (k1, k2, p1, p2, k3) or 'rational_polynomial' (also
            k4, k5, k6 in the radial factor's denominator, all six radial terms fitted: for
            wide lenses whose distortion plumb_bob's polynomial cannot follow).
        radial_coefficients: plumb_bob radial terms fitted: 2 (k1, k2; k3 = 0, as ROS's
            camera_calibration does by default) or 3 (also k3, for wide lenses); not used
            by rational_polynomial.
        fix_tangential: keep p1 = p2 = 0.
        max_iterations: Levenberg-Marquardt iterations (mono and stereo).
        epsilon: Levenberg-Marquardt stop on the parameter change.
        left_name, right_name: the cameras' ``camera_name`` entries.
        detection: corner detection and refinement.
        selection: view selection and hold-out.
    """

    min_views: int = 8
    distortion_model: str = PLUMB_BOB
    radial_coefficients: int = 2
    fix_tangential: bool = False
    max_iterations: int = 100
    epsilon: float = 1e-9
    left_name: str = 'left'
    right_name: str = 'right'
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    selection: ViewSelectionConfig = field(default_factory=ViewSelectionConfig)

    def __post_init__(self):
        if self.distortion_model not in DISTORTION_MODELS:
            raise CalibrationError(
                f'distortion model {self.distortion_model!r}: expected '
                f'{" or ".join(map(repr, DISTORTION_MODELS))}')
        if self.radial_coefficients not in (2, 3):
            raise CalibrationError(
                f'radial coefficients {self.radial_coefficients!r}: expected 2 (k1, k2) or '
                f'3 (k1, k2, k3)')
        if self.min_views < 3:
            raise CalibrationError(f'min_views {self.min_views!r}: expected at least 3')

    @property
    def flags(self) -> int:
        """OpenCV calibration flags of the model fitted.

        plumb_bob: k1, k2, [k3], p1, p2; rational_polynomial: k1-k6, p1, p2.
        """
        if self.distortion_model == RATIONAL_POLYNOMIAL:
            return cv2.CALIB_RATIONAL_MODEL | self._tangential_flags
        return self.plumb_bob_flags

    @property
    def plumb_bob_flags(self) -> int:
        """OpenCV calibration flags of the plumb_bob fit (the rational model starts from it)."""
        flags = self._tangential_flags
        if self.radial_coefficients == 2:
            flags |= cv2.CALIB_FIX_K3
        return flags

    @property
    def _tangential_flags(self) -> int:
        return cv2.CALIB_ZERO_TANGENT_DIST if self.fix_tangential else 0

    @property
    def criteria(self) -> tuple[int, int, float]:
        """Levenberg-Marquardt termination criteria."""
        return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.max_iterations,
                self.epsilon)


@dataclass(frozen=True)
class DetectedViews:
    """The board's corners in every image pair read.

    Attributes:
        image_size: (width, height) pixels, the same for every image of both cameras.
        labels: (P,) one label per pair (file names or frame numbers).
        left, right: (P,) each pair's detection per camera, None where not found.
    """

    image_size: tuple[int, int]
    labels: tuple[str, ...]
    left: tuple[BoardDetection | None, ...]
    right: tuple[BoardDetection | None, ...]

    @property
    def both(self) -> tuple[int, ...]:
        """Indices of the pairs with the board found in both cameras (4+ common corners)."""
        return tuple(i for i, (a, b) in enumerate(zip(self.left, self.right, strict=True))
                     if a is not None and b is not None and len(common_corners(a, b)[0]) >= 4)


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated rig and how well it fits.

    Attributes:
        rig: the cameras (K, D of the configured model, pixels) and ``x_r = R @ x_l + T``
            (metres).
        board: the board used.
        views: every pair's detections.
        selection: indices into ``views.both`` of the fitted and held-out views.
        rms_left_mono, rms_right_mono: each camera calibrated alone, RMS reprojection, px.
        rms_left, rms_right: each camera's RMS reprojection in the joint (stereo) fit, px.
        rms_stereo: the joint fit's RMS over both cameras, px.
        per_view_error: (F, 2) RMS reprojection per fitted view (rows as
            ``selection.fit``), left and right, px.
        held_out_epipolar_px: (K,) symmetric epipolar distance of every corner common to
            both cameras in the held-out views, undistorted pixels.
    """

    rig: StereoRig
    board: Board
    views: DetectedViews
    selection: ViewSelection
    rms_left_mono: float
    rms_right_mono: float
    rms_left: float
    rms_right: float
    rms_stereo: float
    per_view_error: np.ndarray
    held_out_epipolar_px: np.ndarray

    @property
    def camera_infos(self) -> tuple[CameraInfo, CameraInfo]:
        """The rectified camera_info pair; the right P has ``Tx = -fx' * B``."""
        return stereo_camera_infos(self.rig)

    def fit_view_indices(self) -> tuple[int, ...]:
        """Indices into ``views`` (image pairs) of the fitted views."""
        both = self.views.both
        return tuple(both[i] for i in self.selection.fit)

    def held_out_view_indices(self) -> tuple[int, ...]:
        """Indices into ``views`` (image pairs) of the held-out views."""
        both = self.views.both
        return tuple(both[i] for i in self.selection.held_out)

    def write_camera_infos(self, left_path, right_path) -> None:
        """Write the camera_info YAML pair (camera_calibration format)."""
        write_stereo_calibration(self.rig, left_path, right_path)


def detect_views(pairs: Iterable[ImagePair], board: Board,
                 config: DetectionConfig | None = None,
                 progress: Progress | None = None, total: int | None = None) -> DetectedViews:
    """Detect the board in every image pair.

    Args:
        pairs: (label, left image, right image) per pair; images (H, W) grey or BGR.
        board: the board to find.
        config: detection tunables (None: the defaults).
        progress: called as ``progress(done, total)`` after each pair.
        total: the number of pairs, if known (for the progress).

    Raises:
        CalibrationError: no pairs, or image sizes differ between the cameras or within one
            camera (the message names the images).
    """
    detector = BoardDetector(board, config or DetectionConfig())
    labels, left, right = [], [], []
    size = None
    first_label = None
    for label, left_image, right_image in pairs:
        left_size = (left_image.shape[1], left_image.shape[0])
        right_size = (right_image.shape[1], right_image.shape[0])
        if left_size != right_size:
            raise CalibrationError(
                f'{label}: image sizes differ between the cameras: left '
                f'{left_size[0]}x{left_size[1]}, right {right_size[0]}x{right_size[1]}; '
                f'both cameras must be calibrated at the resolution they will run at')
        if size is None:
            size, first_label = left_size, label
        elif left_size != size:
            raise CalibrationError(
                f'{label}: image size {left_size[0]}x{left_size[1]} differs from '
                f'{size[0]}x{size[1]} of the first pair ({first_label}): every image of a '
                f'camera must have the same size')
        labels.append(str(label))
        left.append(detector.detect(left_image))
        right.append(detector.detect(right_image))
        if progress is not None:
            progress(len(labels), total)
    if size is None:
        raise CalibrationError('no image pairs to calibrate from: the input is empty')
    return DetectedViews(size, tuple(labels), tuple(left), tuple(right))


def calibrate_stereo(views: DetectedViews, board: Board,
                     config: StereoCalibrationConfig = StereoCalibrationConfig()
                     ) -> StereoCalibration:
    """Select views, calibrate both cameras and their pose, and check held-out views.

    Args:
        views: the detections (``detect_views``).
        board: the board they are of.
        config: the calibration's tunables.

    Returns:
        The calibration.

    Raises:
        CalibrationError: the board was never found in one camera, fewer than
            ``config.min_views`` pairs show it in both, or the rig is not a horizontal pair
            with the right camera on the right.
    """
    _check_found(views, board, config)
    both = views.both
    features = np.array([view_features(views.left[i], views.right[i], views.image_size)
                         for i in both])
    selection = select_views(features, config.selection, config.min_views)
    if len(selection.fit) < config.min_views:
        raise CalibrationError(
            f'only {len(selection.fit)} distinct views with the board in both cameras '
            f'(of {len(both)} found); at least {config.min_views} are needed: move the '
            f'board to more places, distances and tilts')
    fit = [both[i] for i in selection.fit]
    size = views.image_size
    objects = board.object_points.astype(np.float32)

    mono = []
    for detections in (views.left, views.right):
        object_points = [objects[detections[i].ids] for i in fit]
        image_points = [detections[i].image_points.astype(np.float32) for i in fit]
        mono.append(_calibrate_camera(object_points, image_points, size, config))

    object_points, left_points, right_points = [], [], []
    for i in fit:
        ids, left_px, right_px = common_corners(views.left[i], views.right[i])
        object_points.append(objects[ids])
        left_points.append(left_px.astype(np.float32))
        right_points.append(right_px.astype(np.float32))
    # The Extended variant is the one whose Python binding returns the per-view errors.
    result = cv2.stereoCalibrateExtended(
        object_points, left_points, right_points, mono[0][1], mono[0][2], mono[1][1],
        mono[1][2], size, np.eye(3), np.zeros((3, 1)),
        flags=config.flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=config.criteria)
    rms_stereo, k1, d1, k2, d2, rotation, translation = result[:7]
    per_view = np.asarray(result[-1], dtype=np.float64).reshape(-1, 2)
    counts = np.array([len(p) for p in object_points], dtype=np.float64)
    rms_cameras = np.sqrt((counts[:, None] * per_view ** 2).sum(axis=0) / counts.sum())

    # OpenCV returns at least the model's coefficients (more, zero, after a mono fit).
    count = DISTORTION_MODELS[config.distortion_model]
    left = PinholeCamera(size[0], size[1], k1, np.asarray(d1).reshape(-1)[:count],
                         name=config.left_name)
    right = PinholeCamera(size[0], size[1], k2, np.asarray(d2).reshape(-1)[:count],
                          name=config.right_name)
    rig = StereoRig(left, right, _orthonormal(rotation), np.asarray(translation).reshape(3))
    _check_horizontal(rig)

    held_out = []
    for i in selection.held_out:
        _, left_px, right_px = common_corners(views.left[both[i]], views.right[both[i]])
        held_out.append(epipolar_residuals(rig, left_px, right_px))
    epipolar = np.concatenate(held_out) if held_out else np.zeros(0)
    return StereoCalibration(
        rig=rig, board=board, views=views, selection=selection,
        rms_left_mono=float(mono[0][0]), rms_right_mono=float(mono[1][0]),
        rms_left=float(rms_cameras[0]), rms_right=float(rms_cameras[1]),
        rms_stereo=float(rms_stereo), per_view_error=per_view,
        held_out_epipolar_px=epipolar)


def _calibrate_camera(object_points: list[np.ndarray], image_points: list[np.ndarray],
                      size: tuple[int, int], config: StereoCalibrationConfig
                      ) -> tuple[float, np.ndarray, np.ndarray]:
    """One camera alone: (RMS reprojection px, K (3, 3), D as OpenCV returns it).

    The rational model is fitted from the plumb_bob fit (k4 = k5 = k6 = 0 to start): from
    OpenCV's own start its six radial terms can settle in a poor minimum (seen on a
    rendered wide lens: 1.3 px RMS and f 14 % off, where plumb_bob gave 0.4 px), and
    from plumb_bob's optimum, a point of the rational family, it can only improve on it.
    """
    rms, k, d, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None,
                                          flags=config.plumb_bob_flags,
                                          criteria=config.criteria)
    if config.distortion_model == PLUMB_BOB:
        return rms, k, d
    start = np.zeros(DISTORTION_MODELS[RATIONAL_POLYNOMIAL])
    start[:5] = np.asarray(d).reshape(-1)[:5]
    rms, k, d, _, _ = cv2.calibrateCamera(object_points, image_points, size, k, start,
                                          flags=config.flags | cv2.CALIB_USE_INTRINSIC_GUESS,
                                          criteria=config.criteria)
    return rms, k, d


def _check_found(views: DetectedViews, board: Board, config: StereoCalibrationConfig) -> None:
    pairs = len(views.labels)
    found = {'left': sum(d is not None for d in views.left),
             'right': sum(d is not None for d in views.right)}
    hint = (f'check the board arguments ({board.describe()}; a chessboard counts inner '
            f'corners, a ChArUco board squares) and that the images show the whole board')
    if found['left'] == 0 and found['right'] == 0:
        raise CalibrationError(f'board not found in any of the {pairs} image pairs in either '
                               f'camera: {hint}')
    for side, other in (('left', 'right'), ('right', 'left')):
        if found[side] == 0:
            raise CalibrationError(
                f'board never found in the {side} camera (0 of {pairs} images; found in '
                f'{found[other]} {other} images): {hint}')
    both = len(views.both)
    if both < config.min_views:
        raise CalibrationError(
            f'too few views: the board was found in both cameras in {both} of {pairs} image '
            f'pairs (left {found["left"]}, right {found["right"]}); at least '
            f'{config.min_views} are needed: take more pairs with the whole board in view of '
            f'both cameras')


def _orthonormal(rotation: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(np.asarray(rotation, dtype=np.float64))
    return u @ vt


def _check_horizontal(rig: StereoRig) -> None:
    """Raise unless the right camera sits to the right of the left one (``Tx < 0``)."""
    _, _, _, p2 = rig.rectification()
    tx, ty = p2[0, 3], p2[1, 3]
    if abs(ty) > abs(tx):
        raise CalibrationError(
            f'the cameras are stacked vertically (rectified Ty = {ty:g}, Tx = {tx:g}): the '
            f'triangulator and camera_info pairs expect a horizontal rig')
    if tx > 0:
        raise CalibrationError(
            f'the right camera is to the left of the left camera (rectified '
            f"Tx = -fx' * B = {tx:g} > 0): swap the left and right inputs")


def with_names(config: StereoCalibrationConfig, left: str, right: str
               ) -> StereoCalibrationConfig:
    """A copy of ``config`` with other camera names."""
    return dataclasses.replace(config, left_name=left, right_name=right)
