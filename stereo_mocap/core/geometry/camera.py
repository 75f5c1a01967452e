"""A single calibrated camera: pinhole intrinsics with plumb_bob or rational_polynomial distortion.

The two distortion models of ROS camera_info that OpenCV's pinhole functions take as they are:
``plumb_bob`` (Brown-Conrady, 5 coefficients k1, k2, p1, p2, k3) and ``rational_polynomial``
(8 coefficients k1, k2, p1, p2, k3, k4, k5, k6: the radial factor is a ratio of two cubics in
r^2, OpenCV's ``CALIB_RATIONAL_MODEL``, for wide lenses). The model is told by the number of
coefficients, as in OpenCV's distortion vector.

Frames and units: points are in the camera's optical frame (REP 103: z forward, x right,
y down), metres; pixels are (u, v) with (0, 0) the centre of the top-left pixel, as in OpenCV
and ROS camera_info.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.errors import CalibrationError

PLUMB_BOB = 'plumb_bob'
RATIONAL_POLYNOMIAL = 'rational_polynomial'
#: The distortion models and their number of coefficients (camera_info ``distortion_model``).
DISTORTION_MODELS = {PLUMB_BOB: 5, RATIONAL_POLYNOMIAL: 8}
#: Each model's coefficient names, in OpenCV's (and camera_info's ``D``) order.
DISTORTION_NAMES = {PLUMB_BOB: ('k1', 'k2', 'p1', 'p2', 'k3'),
                    RATIONAL_POLYNOMIAL: ('k1', 'k2', 'p1', 'p2', 'k3', 'k4', 'k5', 'k6')}
# With K = I, OpenCV's EPS test is on the normalised reprojection error: 1e-12 is ~1e-9 px.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _undistort_normalized(distorted: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Invert the distortion on (N, 2) distorted normalised coordinates (K = I).

    ``distortion`` is OpenCV's vector: 5 coefficients (plumb_bob) or 8 (rational_polynomial).

    OpenCV 4 (ROS's python3-opencv) iterates to convergence in ``undistortPointsIter``;
    OpenCV 5 dropped that function and takes the criteria in ``undistortPoints`` instead.
    """
    src = np.ascontiguousarray(distorted, dtype=np.float64).reshape(-1, 1, 2)
    identity = np.eye(3)
    if hasattr(cv2, 'undistortPointsIter'):
        result = cv2.undistortPointsIter(src, identity, distortion, None, None,
                                         _UNDISTORT_CRITERIA)
    else:
        result = cv2.undistortPoints(src, identity, distortion, criteria=_UNDISTORT_CRITERIA)
    return result.reshape(-1, 2)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of one camera.

    Attributes:
        width, height: image size in pixels.
        camera_matrix: (3, 3) K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
        distortion: (5,) plumb_bob coefficients (k1, k2, p1, p2, k3), or (8,)
            rational_polynomial (k1, k2, p1, p2, k3, k4, k5, k6); none given means (5,) zeros.
        name: camera name (camera_info ``camera_name``).
    """

    width: int
    height: int
    camera_matrix: np.ndarray
    distortion: np.ndarray
    name: str = 'camera'

    def __post_init__(self):
        k = np.asarray(self.camera_matrix, dtype=np.float64)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(
                f'camera {self.name!r}: image size {self.width}x{self.height} must be positive')
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CalibrationError(
                f'camera {self.name!r}: camera_matrix must be a finite 3x3 K with fx, fy > 0')
        if d.size == 0:
            d = np.zeros(5)
        if d.size not in DISTORTION_MODELS.values() or not np.all(np.isfinite(d)):
            raise CalibrationError(
                f'camera {self.name!r}: expected 5 finite distortion coefficients (plumb_bob: '
                f'k1, k2, p1, p2, k3) or 8 (rational_polynomial: k1, k2, p1, p2, k3, k4, k5, '
                f'k6), got {d.size}{"" if np.all(np.isfinite(d)) else " (not all finite)"}')
        k.setflags(write=False)
        d.setflags(write=False)
        object.__setattr__(self, 'camera_matrix', k)
        object.__setattr__(self, 'distortion', d)
        object.__setattr__(self, 'width', int(self.width))
        object.__setattr__(self, 'height', int(self.height))

    @classmethod
    def ideal(cls, width: int = 640, height: int = 480, focal_px: float = 500.0,
              name: str = 'camera') -> 'PinholeCamera':
        """A distortion-free camera with square pixels and the principal point at the centre."""
        k = np.array([[focal_px, 0.0, (width - 1) / 2.0],
                      [0.0, focal_px, (height - 1) / 2.0],
                      [0.0, 0.0, 1.0]])
        return cls(width=width, height=height, camera_matrix=k, distortion=np.zeros(5), name=name)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def distortion_model(self) -> str:
        """``'plumb_bob'`` (5 coefficients) or ``'rational_polynomial'`` (8)."""
        return PLUMB_BOB if self.distortion.size == 5 else RATIONAL_POLYNOMIAL

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return bool(np.any(self.distortion != 0.0))

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply the distortion and K to normalised coordinates.

        Radial factor ``(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)``
        (plumb_bob: k4 = k5 = k6 = 0), then the tangential terms, as OpenCV's
        ``projectPoints``.

        Args:
            xy: (N, 2) ideal normalised image coordinates (x/z, y/z).

        Returns:
            (N, 2) pixel coordinates.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        k1, k2, p1, p2, k3, k4, k5, k6 = np.concatenate([self.distortion, np.zeros(3)])[:8]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        k = self.camera_matrix
        return np.stack([k[0, 0] * xd + k[0, 1] * yd + k[0, 2], k[1, 1] * yd + k[1, 2]], axis=1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project 3D points to distorted pixels.

        Args:
            points: (N, 3) metres in this camera's optical frame.

        Returns:
            (N, 2) pixels; rows for points at or behind the camera (z <= 0) are NaN.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = points[:, 2]
        in_front = z > 1e-9
        xy = np.full((points.shape[0], 2), np.nan)
        xy[in_front] = points[in_front, :2] / z[in_front, None]
        return self.distort_normalized(xy)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Invert distortion and K: pixels to ideal normalised coordinates (x/z, y/z).

        Args:
            pixels: (N, 2) distorted pixel coordinates.

        Returns:
            (N, 2) normalised coordinates; NaN rows stay NaN.
        """
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        out = np.full_like(pixels, np.nan)
        finite = np.all(np.isfinite(pixels), axis=1)
        if not np.any(finite):
            return out
        # Invert K ourselves (skew included, as in distort_normalized): OpenCV's undistortion
        # reads only fx, fy, cx, cy, so a skewed K would not round-trip through it.
        k = self.camera_matrix
        y = (pixels[finite, 1] - k[1, 2]) / k[1, 1]
        x = (pixels[finite, 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
        distorted = np.stack([x, y], axis=1)
        if not self.has_distortion:
            out[finite] = distorted
            return out
        out[finite] = _undistort_normalized(distorted, self.distortion)
        return out

    def pixel_rays(self) -> np.ndarray:
        """Unit viewing rays through every pixel centre.

        Returns:
            (height, width, 3) float64 unit vectors in the optical frame.
        """
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        xy = self.undistort_pixels(np.stack([u.ravel(), v.ravel()], axis=1))
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays.reshape(self.height, self.width, 3)

    def contains(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel lies inside the image, at least ``margin_px`` from its border."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        low = -0.5 + margin_px
        with np.errstate(invalid='ignore'):
            return ((pixels[:, 0] >= low) & (pixels[:, 0] <= self.width - 0.5 - margin_px)
                    & (pixels[:, 1] >= low) & (pixels[:, 1] <= self.height - 0.5 - margin_px))
