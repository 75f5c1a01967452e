"""Calibrated cameras in the world frame, as the skeleton tracker and the fit use them.

Everything here works in ideal (undistorted) pixels: ``ideal_pixels`` removes each camera's
distortion once per frame, so projection, triangulation and rays are those of a plain pinhole
(K [R | t]). The world frame is the tracker's (z up); camera frames are optical.
"""

import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.stereo import StereoRig


class CameraViews:
    """V calibrated cameras in the world frame, for projecting the model and its Jacobian.

    Measurements are compared in ideal (undistorted) pixels: ``ideal_pixels`` removes each
    camera's distortion once per frame, so the fit's projection is a plain pinhole.

    Args:
        cameras: V cameras (intrinsics and distortion).
        rotations: (V, 3, 3) camera-from-world rotations (``x_cam = R x_world + t``).
        translations: (V, 3) metres.
    """

    def __init__(self, cameras: list[PinholeCamera], rotations: np.ndarray,
                 translations: np.ndarray):
        self.cameras = tuple(cameras)
        self.rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
        self.translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
        if not len(self.cameras) == len(self.rotations) == len(self.translations) >= 1:
            raise StereoMocapError('CameraViews needs one rotation and translation per camera')
        k = np.array([c.camera_matrix for c in self.cameras])
        self.focal = np.stack([k[:, 0, 0], k[:, 1, 1]], axis=1)      # (V, 2)
        self.centre = np.stack([k[:, 0, 2], k[:, 1, 2]], axis=1)     # (V, 2)
        # (V, 3, 4) K [R | t], for linear triangulation of ideal pixels.
        self._projections = k @ np.concatenate([self.rotations, self.translations[:, :, None]],
                                               axis=2)
        self.skew = k[:, 0, 1]

    @classmethod
    def from_stereo(cls, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray]
                    ) -> 'CameraViews':
        """The two cameras of a rig whose left optical frame sits at ``world_from_left``."""
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        left_r = rotation.T
        left_t = -left_r @ position
        right_r = rig.rotation @ left_r
        right_t = rig.rotation @ left_t + rig.translation
        return cls([rig.left, rig.right], np.stack([left_r, right_r]),
                   np.stack([left_t, right_t]))

    @property
    def num_views(self) -> int:
        """Number of cameras."""
        return len(self.cameras)

    def ideal_pixels(self, view: int, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) raw (distorted) pixels of one view -> ideal pinhole pixels (NaN stays NaN)."""
        camera = self.cameras[view]
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not camera.has_distortion or pixels.shape[0] == 0:
            return pixels.copy()
        out = np.full_like(pixels, np.nan)
        finite = np.all(np.isfinite(pixels), axis=1)
        if np.any(finite):
            normalised = camera.undistort_pixels(pixels[finite])
            out[finite] = self._from_normalised(view, normalised)
        return out

    def raw_pixels(self, view: int, ideal: np.ndarray) -> np.ndarray:
        """(N, 2) ideal pinhole pixels -> the camera's raw (distorted) pixels."""
        camera = self.cameras[view]
        ideal = np.asarray(ideal, dtype=np.float64).reshape(-1, 2)
        if not camera.has_distortion:
            return ideal.copy()
        y = (ideal[:, 1] - self.centre[view, 1]) / self.focal[view, 1]
        x = (ideal[:, 0] - self.centre[view, 0] - self.skew[view] * y) / self.focal[view, 0]
        return camera.distort_normalized(np.stack([x, y], axis=1))

    def _from_normalised(self, view: int, xy: np.ndarray) -> np.ndarray:
        return np.stack([self.focal[view, 0] * xy[:, 0] + self.skew[view] * xy[:, 1]
                         + self.centre[view, 0],
                         self.focal[view, 1] * xy[:, 1] + self.centre[view, 1]], axis=1)

    def to_cameras(self, points_world: np.ndarray) -> np.ndarray:
        """(V, N, 3) points (N, 3, world, metres) in every camera's optical frame."""
        return (np.einsum('vij,nj->vni', self.rotations, points_world)
                + self.translations[:, None, :])

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal pixels (V, N, 2) and depths (V, N) of world points (N, 3)."""
        cam = self.to_cameras(points_world)
        z = cam[..., 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            x, y = cam[..., 0] / z, cam[..., 1] / z
        u = self.focal[:, None, 0] * x + self.skew[:, None] * y + self.centre[:, None, 0]
        v = self.focal[:, None, 1] * y + self.centre[:, None, 1]
        pixels = np.stack([u, v], axis=-1)
        pixels[z <= 1e-9] = np.nan
        return pixels, z

    def project_with_jacobian(self, points_world: np.ndarray, point_jacobian: np.ndarray):
        """Ideal pixels (V, N, 2), depths (V, N) and d pixels / d params (V, N, 2, P).

        Args:
            points_world: (N, 3) metres.
            point_jacobian: (N, 3, P) d points / d params.
        """
        cam = self.to_cameras(points_world)
        z = cam[..., 2]
        safe_z = np.where(z > 1e-9, z, 1e-9)
        x, y = cam[..., 0] / safe_z, cam[..., 1] / safe_z
        fx, fy = self.focal[:, None, 0], self.focal[:, None, 1]
        s = self.skew[:, None]
        pixels = np.stack([fx * x + s * y + self.centre[:, None, 0],
                           fy * y + self.centre[:, None, 1]], axis=-1)
        # d(u, v) / d(camera point): (V, N, 2, 3).
        d = np.zeros(z.shape + (2, 3))
        d[..., 0, 0] = fx / safe_z
        d[..., 0, 1] = s / safe_z
        d[..., 0, 2] = -(fx * x + s * y) / safe_z
        d[..., 1, 1] = fy / safe_z
        d[..., 1, 2] = -fy * y / safe_z
        d_world = d @ self.rotations[:, None, :, :]                         # (V, N, 2, 3)
        jac = np.einsum('vnab,nbp->vnap', d_world, point_jacobian)
        return pixels, z, jac

    @property
    def centres(self) -> np.ndarray:
        """(V, 3) every camera's optical centre, metres, world frame."""
        return -np.einsum('vji,vj->vi', self.rotations, self.translations)

    def triangulate(self, first: np.ndarray, second: np.ndarray,
                    views: tuple[int, int] = (0, 1)) -> np.ndarray:
        """(N, 3) world points, metres, from ideal pixel pairs of two views (linear DLT).

        Args:
            first: (N, 2) ideal pixels in ``views[0]``.
            second: (N, 2) ideal pixels in ``views[1]``, row i paired with row i of ``first``.
            views: the two views' indices.
        """
        first = np.asarray(first, dtype=np.float64).reshape(-1, 2)
        second = np.asarray(second, dtype=np.float64).reshape(-1, 2)
        if first.shape[0] == 0:
            return np.zeros((0, 3))
        rows = []
        for v, pixels in zip(views, (first, second), strict=True):
            p = self._projections[v]
            rows.append(pixels[:, 0, None] * p[2] - p[0])
            rows.append(pixels[:, 1, None] * p[2] - p[1])
        _, _, vt = np.linalg.svd(np.stack(rows, axis=1))       # (N, 4, 4)
        return vt[:, -1, :3] / vt[:, -1, 3:]

    def onto_rays(self, view: int, ideal: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) each point moved to the nearest point of its pixel's line of sight.

        Args:
            view: the camera.
            ideal: (N, 2) ideal pixels in that view.
            points_world: (N, 3) metres, world frame; the depth along the ray is kept.
        """
        ideal = np.asarray(ideal, dtype=np.float64).reshape(-1, 2)
        k_inv = np.linalg.inv(self.cameras[view].camera_matrix)
        rays = np.concatenate([ideal, np.ones((len(ideal), 1))], axis=1) @ k_inv.T
        rays = rays @ self.rotations[view]                       # R^T d, row-wise
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        centre = self.centres[view]
        along = np.sum((np.asarray(points_world) - centre) * rays, axis=1)
        return centre + along[:, None] * rays
