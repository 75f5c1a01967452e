"""Calibration boards (chessboard, ChArUco) and their detection in one image.

Board frame: x along the board's columns, y along its rows, z = 0 on the board and pointing
away from a camera that sees the printed side (OpenCV's convention); metres. Corner ids number
the inner chessboard corners row by row from the corner next to the dark top-left square, so
an id names the same physical corner in every image and in both cameras.

Pixels are (u, v) with (0, 0) the centre of the top-left pixel, as in OpenCV.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.errors import CalibrationError

CHESSBOARD = 'chessboard'
CHARUCO = 'charuco'
BOARD_KINDS = (CHESSBOARD, CHARUCO)


@dataclass(frozen=True)
class DetectionConfig:
    """How corners are found and refined.

    Attributes:
        subpix_max_half_window_px: largest half-size of ``cornerSubPix``'s search window; the
            window also stays under a third of the corner spacing seen in the image, so it
            never reaches the next corner on a small board.
        subpix_iterations: ``cornerSubPix`` iteration limit.
        subpix_epsilon_px: ``cornerSubPix`` stops when a corner moves less than this.
        min_charuco_corners: a ChArUco view with fewer corners is dropped (a homography and a
            pose need a few points well spread, and fewer are usually one marker's guesses).
        fast_check: let ``findChessboardCorners`` reject an image quickly when it sees no
            board (saves most of the time on a video's board-less frames, but also rejects a
            board seen at a grazing angle: off for a board lying on the floor).
    """

    subpix_max_half_window_px: int = 6
    subpix_iterations: int = 50
    subpix_epsilon_px: float = 1e-3
    min_charuco_corners: int = 6
    fast_check: bool = True


@dataclass(frozen=True)
class BoardDetection:
    """The corners of one board found in one image.

    Attributes:
        ids: (M,) int corner ids, increasing; row i of ``Board.object_points``.
        image_points: (M, 2) float64 pixels (raw, distorted image).
    """

    ids: np.ndarray
    image_points: np.ndarray


@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    Attributes:
        kind: ``'chessboard'`` or ``'charuco'``.
        cols, rows: chessboard: inner corners per row and per column (a 10 x 7 squares board
            has 9 x 6); ChArUco: squares per row and per column.
        square_m: side of one square, metres.
        marker_m: ChArUco only: side of one ArUco marker, metres (< square_m).
        dictionary: ChArUco only: the ArUco dictionary's OpenCV name, e.g. ``'DICT_4X4_50'``.
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = 'DICT_4X4_50'

    def __post_init__(self):
        if self.kind not in BOARD_KINDS:
            raise CalibrationError(
                f'board kind {self.kind!r}: expected one of {", ".join(BOARD_KINDS)}')
        minimum = 2 if self.kind == CHESSBOARD else 3
        what = 'inner corners' if self.kind == CHESSBOARD else 'squares'
        if int(self.cols) < minimum or int(self.rows) < minimum:
            raise CalibrationError(
                f'{self.kind}: {self.cols} x {self.rows} {what}: expected at least '
                f'{minimum} x {minimum}')
        if not self.square_m > 0:
            raise CalibrationError(
                f'{self.kind}: square size {self.square_m!r} m: expected a positive length in '
                f'metres')
        if self.kind == CHESSBOARD and (self.cols + self.rows) % 2 == 0:
            # A board whose inner-corner counts are both even or both odd looks the same
            # after a half turn: the two cameras could number its corners in opposite orders.
            raise CalibrationError(
                f'chessboard {self.cols} x {self.rows} inner corners is symmetric under a '
                f'half turn, so its corners cannot be numbered the same way in both cameras: '
                f'use a board with one odd and one even count (e.g. 9 x 6)')
        if self.kind == CHARUCO:
            if not 0 < self.marker_m < self.square_m:
                raise CalibrationError(
                    f'charuco: marker size {self.marker_m!r} m: expected a positive size '
                    f'smaller than the square ({self.square_m:g} m)')
            if not hasattr(cv2.aruco, self.dictionary) or not self.dictionary.startswith(
                    'DICT_'):
                raise CalibrationError(
                    f'charuco: ArUco dictionary {self.dictionary!r} is not one of OpenCV\'s '
                    f'(e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)')
            markers = (self.cols * self.rows) // 2
            capacity = self.aruco_board().getDictionary().bytesList.shape[0]
            if markers > capacity:
                raise CalibrationError(
                    f'charuco: {self.cols} x {self.rows} squares need {markers} markers, '
                    f'{self.dictionary} has {capacity}: choose a larger dictionary')

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of inner corners."""
        if self.kind == CHESSBOARD:
            return int(self.cols), int(self.rows)
        return int(self.cols) - 1, int(self.rows) - 1

    @property
    def squares(self) -> tuple[int, int]:
        """(columns, rows) of squares."""
        cols, rows = self.corner_grid
        return cols + 1, rows + 1

    @property
    def object_points(self) -> np.ndarray:
        """(N, 3) float64 inner corners in the board frame, metres, row i = corner id i."""
        cols, rows = self.corner_grid
        x, y = np.meshgrid(np.arange(1, cols + 1), np.arange(1, rows + 1))
        points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
        # Measured from the outer corner of the dark top-left square, as OpenCV's ChArUco
        # board does, so both kinds share one frame.
        return points * float(self.square_m)

    def describe(self) -> str:
        """One line naming the board, e.g. for the report."""
        if self.kind == CHESSBOARD:
            return (f'chessboard, {self.cols} x {self.rows} inner corners, '
                    f'{1000 * self.square_m:g} mm squares')
        return (f'ChArUco, {self.cols} x {self.rows} squares, {1000 * self.square_m:g} mm '
                f'squares, {1000 * self.marker_m:g} mm markers, {self.dictionary}')

    def aruco_board(self):
        """The OpenCV ``cv2.aruco.CharucoBoard`` (ChArUco boards only)."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((int(self.cols), int(self.rows)), float(self.square_m),
                                      float(self.marker_m), dictionary)

    def pattern_image(self, px_per_square: int) -> np.ndarray:
        """The printed pattern without margin, (rows * px, cols * px) uint8, dark top-left.

        Pixel (i, j) covers board coordinates [j, j+1) x [i, i+1) in units of
        ``square_m / px_per_square``.
        """
        sq_cols, sq_rows = self.squares
        if self.kind == CHARUCO:
            return self.aruco_board().generateImage(
                (sq_cols * px_per_square, sq_rows * px_per_square), marginSize=0)
        col = np.arange(sq_cols * px_per_square) // px_per_square
        row = np.arange(sq_rows * px_per_square) // px_per_square
        light = (row[:, None] + col[None, :]) % 2 == 1
        return np.where(light, 255, 0).astype(np.uint8)


class BoardDetector:
    """Finds one board's corners in grey images (reused across images: ChArUco set-up once)."""

    def __init__(self, board: Board, config: DetectionConfig = DetectionConfig()):
        self.board = board
        self.config = config
        self._charuco = (cv2.aruco.CharucoDetector(board.aruco_board())
                         if board.kind == CHARUCO else None)
        # cornerSubPix's window must hold the corner's two edges and nothing else: a third
        # of the spacing on a chessboard; on ChArUco the markers come within
        # (square - marker) / 2 of the corner, and their edges pull it (a window of half
        # that gap measured best on synthetic views: 0.04-0.1 px median, max 0.2).
        self._window_share = 1.0 / 3.0
        if board.kind == CHARUCO:
            self._window_share = min(self._window_share,
                                     (board.square_m - board.marker_m) / (2 * board.square_m))

    def detect(self, image: np.ndarray) -> BoardDetection | None:
        """Corners of the board in one image.

        Args:
            image: (H, W) uint8 grey or (H, W, 3) BGR image.

        Returns:
            The detection, or None when the board is not found (for ChArUco: fewer than
            ``min_charuco_corners`` corners, or all on one line).
        """
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self._charuco is not None:
            return self._detect_charuco(grey)
        return self._detect_chessboard(grey)

    def _detect_chessboard(self, grey: np.ndarray) -> BoardDetection | None:
        cols, rows = self.board.corner_grid
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        if self.config.fast_check:
            flags |= cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(grey, (cols, rows), flags=flags)
        if not found:
            return None
        grid = corners.reshape(rows, cols, 2).astype(np.float64)
        grid = self._canonical_order(grey, grid)
        points = grid.reshape(-1, 2)
        return BoardDetection(np.arange(cols * rows), self._refine(grey, points))

    def _refine(self, grey: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(M, 2) corners refined by cornerSubPix, its window under a third of their spacing."""
        gaps = np.linalg.norm(points[:, None] - points[None], axis=2)
        spacing = gaps[~np.eye(len(points), dtype=bool)].min()
        half = int(np.clip(spacing * self._window_share, 2, self.config.subpix_max_half_window_px))
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                    self.config.subpix_iterations, self.config.subpix_epsilon_px)
        refined = cv2.cornerSubPix(grey, points.astype(np.float32).reshape(-1, 1, 2),
                                   (half, half), (-1, -1), criteria)
        return refined.reshape(-1, 2).astype(np.float64)

    @staticmethod
    def _canonical_order(grey: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """(rows, cols, 2) corners reordered so that id 0 is next to the dark corner square.

        findChessboardCorners may return the grid mirrored or turned by half a turn. A
        printed board seen from its front has x (along a row) and y (down a column) in
        the image's own handedness, which undoes a mirror; the corner squares' colours
        then tell the half turn apart (one odd and one even count make them differ).
        """
        along_row = grid[0, 1] - grid[0, 0]
        down_col = grid[1, 0] - grid[0, 0]
        if along_row[0] * down_col[1] - along_row[1] * down_col[0] < 0:
            grid = grid[:, ::-1]
        first = _outer_square_level(grey, grid[0, 0], grid[0, 1], grid[1, 0])
        last = _outer_square_level(grey, grid[-1, -1], grid[-1, -2], grid[-2, -1])
        if first > last:
            grid = grid[::-1, ::-1]
        return grid

    def _detect_charuco(self, grey: np.ndarray) -> BoardDetection | None:
        corners, ids, _, _ = self._charuco.detectBoard(grey)
        if ids is None or len(ids) < self.config.min_charuco_corners:
            return None
        ids = ids.reshape(-1).astype(np.int64)
        points = corners.reshape(-1, 2).astype(np.float64)
        if self.board.aruco_board().checkCharucoCornersCollinear(ids.astype(np.int32)):
            return None
        order = np.argsort(ids)
        # The detector places corners from the markers' local homographies (0.2-0.9 px off
        # on the synthetic views); the saddle point itself is found as for a chessboard.
        return BoardDetection(ids[order], self._refine(grey, points[order]))


def _outer_square_level(grey: np.ndarray, corner: np.ndarray, along: np.ndarray,
                        across: np.ndarray) -> float:
    """Mean grey level at the centre of the square diagonally outside a corner of the grid."""
    centre = corner - 0.5 * (along - corner) - 0.5 * (across - corner)
    radius = max(1, int(0.15 * min(np.linalg.norm(along - corner),
                                   np.linalg.norm(across - corner))))
    u, v = int(round(centre[0])), int(round(centre[1]))
    height, width = grey.shape
    patch = grey[max(0, v - radius):min(height, v + radius + 1),
                 max(0, u - radius):min(width, u + radius + 1)]
    return float(patch.mean()) if patch.size else 0.0


def common_corners(left: BoardDetection, right: BoardDetection
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The corners both cameras found in one stereo view.

    Returns:
        ids (K,), left pixels (K, 2) and right pixels (K, 2), row i the same corner.
    """
    ids, in_left, in_right = np.intersect1d(left.ids, right.ids, return_indices=True)
    return ids, left.image_points[in_left], right.image_points[in_right]
