"""Synthetic views of a calibration board through a known rig (tests and the benchmark).

Each image pixel is supersampled: the sample points are undistorted through the camera
model into rays (once per camera), each ray is intersected with the board plane, and the
board's printed pattern is looked up there; averaging the samples anti-aliases the edges,
so corners refine to a few hundredths of a pixel.

Frames: a board pose is ``x_cam = R @ x_board + t`` (metres) in the left camera's optical
frame; images are (H, W) uint8 grey.
"""

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.calibration.board import Board
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.stereo import StereoRig


@dataclass(frozen=True)
class BoardRenderConfig:
    """How the board looks.

    Attributes:
        supersampling: samples per pixel along each axis.
        px_per_square: resolution of the pattern texture the samples read (bilinear).
        margin_squares: white border around the pattern, in squares (detection needs one).
        dark, light: grey levels of the printed black and white.
        background: grey level off the board.
        noise_sigma: additive Gaussian noise, grey levels.
        seed: noise generator seed.
    """

    supersampling: int = 2
    px_per_square: int = 40
    margin_squares: float = 0.75
    dark: int = 35
    light: int = 215
    background: int = 110
    noise_sigma: float = 1.0
    seed: int = 0


@dataclass(frozen=True)
class BoardPose:
    """A board pose in the left camera's optical frame.

    Attributes:
        rotation: (3, 3) board frame to left optical frame.
        translation: (3,) the board origin in the left optical frame, metres.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def in_right(self, rig: StereoRig) -> 'BoardPose':
        """The same pose in the right camera's optical frame."""
        return BoardPose(rig.rotation @ self.rotation,
                         rig.rotation @ self.translation + rig.translation)


class BoardRenderer:
    """Renders one board into one camera; the camera's rays are computed once."""

    def __init__(self, board: Board, camera: PinholeCamera,
                 config: BoardRenderConfig = BoardRenderConfig()):
        self.board = board
        self.camera = camera
        self.config = config
        s = config.supersampling
        # Sample j of the supersampled grid sits at pixel (j - (s - 1) / 2) / s, so that
        # INTER_AREA's s x s block average is exactly the pixel's area.
        u = (np.arange(camera.width * s) - (s - 1) / 2.0) / s
        v = (np.arange(camera.height * s) - (s - 1) / 2.0) / s
        uu, vv = np.meshgrid(u, v)
        normalised = camera.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], axis=1))
        self._rays = np.concatenate([normalised, np.ones((normalised.shape[0], 1))],
                                    axis=1).astype(np.float32)
        margin = int(round(config.margin_squares * config.px_per_square))
        pattern = board.pattern_image(config.px_per_square)
        texture = np.where(pattern > 127, config.light, config.dark).astype(np.uint8)
        self._texture = cv2.copyMakeBorder(texture, margin, margin, margin, margin,
                                           cv2.BORDER_CONSTANT, value=config.light)
        self._margin_px = margin
        self._rng = np.random.default_rng(config.seed)

    def render(self, pose: BoardPose) -> np.ndarray:
        """(H, W) uint8 image of the board at ``pose`` (in this camera's optical frame)."""
        r = np.asarray(pose.rotation, dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        # One (N, 3) @ (3, 3) product gives each ray's components along the board's normal
        # and its two in-plane axes; float32 halves the memory traffic of 1.2 M rays.
        along = self._rays @ np.stack([r[:, 2], r[:, 0], r[:, 1]], axis=1).astype(np.float32)
        with np.errstate(divide='ignore', invalid='ignore'):
            depth = np.float32(r[:, 2] @ t) / along[:, 0]
        hits = (depth > 0) & np.isfinite(depth)
        scale = self.config.px_per_square / self.board.square_m
        # Texture pixel k covers board [k, k+1) in texture units: its centre is k + 0.5.
        offset = self._margin_px - 0.5
        map_xy = (depth[:, None] * along[:, 1:] - (t @ r[:, :2]).astype(np.float32)) * scale
        map_xy += offset
        map_xy[~hits] = -1e6
        s = self.config.supersampling
        shape = (self.camera.height * s, self.camera.width * s)
        map_x = np.ascontiguousarray(map_xy[:, 0]).reshape(shape)
        map_y = np.ascontiguousarray(map_xy[:, 1]).reshape(shape)
        fine = cv2.remap(self._texture, map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=self.config.background)
        image = cv2.resize(fine.astype(np.float32), self.camera.size,
                           interpolation=cv2.INTER_AREA)
        if self.config.noise_sigma > 0:
            image = image + self._rng.normal(0.0, self.config.noise_sigma, image.shape)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def distorted_rig(rig: StereoRig, focal_px: float, principal_offset_px: tuple[float, float],
                  left_distortion, right_distortion) -> StereoRig:
    """A copy of ``rig`` with new focal length, principal points and distortion.

    Args:
        rig: the geometry (R, T) and image size to keep.
        focal_px: fx = fy of both cameras, pixels.
        principal_offset_px: (du, dv) added to the image centre, pixels (right camera: -du).
        left_distortion: (5,) plumb_bob (k1, k2, p1, p2, k3) or (8,) rational_polynomial
            (k1, k2, p1, p2, k3, k4, k5, k6) of the left camera.
        right_distortion: the same for the right camera.
    """
    cameras = []
    for camera, distortion, sign in ((rig.left, left_distortion, 1.0),
                                     (rig.right, right_distortion, -1.0)):
        k = np.array([[focal_px, 0.0, (camera.width - 1) / 2 + sign * principal_offset_px[0]],
                      [0.0, focal_px, (camera.height - 1) / 2 + principal_offset_px[1]],
                      [0.0, 0.0, 1.0]])
        cameras.append(dataclasses.replace(camera, camera_matrix=k, distortion=distortion))
    return dataclasses.replace(rig, left=cameras[0], right=cameras[1])


def random_board_poses(rig: StereoRig, board: Board, count: int, seed: int = 0,
                       distance_m: tuple[float, float] = (0.7, 1.5),
                       max_tilt_deg: float = 35.0, margin_px: float = 12.0
                       ) -> list[BoardPose]:
    """Board poses seen whole by both cameras, varied in position, distance and tilt.

    Args:
        rig: the stereo rig (left optical frame is the reference).
        board: the board (its corners, plus a square of margin, must stay in both images).
        count: how many poses.
        seed: random generator seed.
        distance_m: range of the board centre's depth, metres.
        max_tilt_deg: largest tilt about the board's x and y axes, degrees.
        margin_px: the board's corners stay this far inside both images.

    Returns:
        ``count`` poses in the left optical frame.
    """
    rng = np.random.default_rng(seed)
    sq_cols, sq_rows = board.squares
    size = np.array([sq_cols, sq_rows]) * board.square_m
    outline = np.array([[0, 0, 0], [size[0], 0, 0], [size[0], size[1], 0], [0, size[1], 0]],
                       dtype=np.float64)
    grid = np.linspace(0, 1, 5)
    border = np.concatenate([outline[:1] + (outline[1:2] - outline[:1]) * grid[:, None],
                             outline[1:2] + (outline[2:3] - outline[1:2]) * grid[:, None],
                             outline[2:3] + (outline[3:4] - outline[2:3]) * grid[:, None],
                             outline[3:4] + (outline[:1] - outline[3:4]) * grid[:, None]])
    centre_board = np.array([size[0] / 2, size[1] / 2, 0.0])
    mid = rig.right_centre / 2
    poses = []
    for _ in range(200 * count):
        if len(poses) == count:
            break
        depth = rng.uniform(*distance_m)
        # Aim at points spread over the overlap of the two views at that depth.
        direction = np.array([rng.uniform(-0.45, 0.45), rng.uniform(-0.35, 0.35), 1.0])
        centre = mid + direction * depth
        rotation = (axis_rotation('z', np.radians(rng.uniform(-20, 20)))
                    @ axis_rotation('x', np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg)))
                    @ axis_rotation('y', np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg))))
        pose = BoardPose(rotation, centre - rotation @ centre_board)
        points = border @ pose.rotation.T + pose.translation
        left, right = rig.project(points)
        if (np.all(rig.left.contains(left, margin_px))
                and np.all(rig.right.contains(right, margin_px))):
            poses.append(pose)
    if len(poses) < count:
        raise ValueError(f'only {len(poses)} of {count} board poses fit both views')
    return poses


def floor_board_pose(board: Board, world_from_left: tuple[np.ndarray, np.ndarray]
                     ) -> BoardPose:
    """The pose of a board lying printed side up on the floor, in the left optical frame.

    Its corner grid is centred on the world origin (z = 0 is the floor), its x axis along
    the world's x.

    Args:
        board: the board.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world (z up).
    """
    rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
    flip = np.diag([1.0, -1.0, -1.0])         # the world's axes in the board frame, and back
    centre = board.object_points.mean(axis=0)
    return BoardPose(rotation.T @ flip, -rotation.T @ (flip @ centre + position))


def render_stereo_views(rig: StereoRig, board: Board, poses: list[BoardPose],
                        config: BoardRenderConfig = BoardRenderConfig()
                        ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(left, right) (H, W) uint8 images of the board at each pose."""
    left = BoardRenderer(board, rig.left, config)
    right = BoardRenderer(board, rig.right, dataclasses.replace(config, seed=config.seed + 1))
    return [(left.render(pose), right.render(pose.in_right(rig))) for pose in poses]
