"""Renders the marker-suit person into one camera: white marker blobs, darker body capsules.

Each joint carries a white spherical marker (radius ``marker_radius_m``) whose blob size
follows its distance; each body segment is a grey capsule. Visibility is decided per pixel
by ray casting against the capsules and the other markers, so a marker hidden behind a
limb in the image is hidden in the ground truth too. A marker sits inside its own limbs, so
the capsules of the segments that meet at a joint never hide that joint's marker (markers
are stuck on the skin, facing out).

Frames: joint positions come in the camera's optical frame (metres); images are (H, W)
uint8 mono8.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.body.capsules import segment_radii  # noqa: F401 (re-exported)
from stereo_mocap.core.body.skeleton import NUM_JOINTS, SEGMENTS
from stereo_mocap.core.geometry.camera import PinholeCamera

_NO_HIT = np.inf


@dataclass(frozen=True)
class RenderOptions:
    """How the scene looks.

    Attributes:
        marker_radius_m: marker ball radius, metres.
        background: grey level of the empty scene (dark by default).
        body_intensity: grey level of a capsule facing the camera.
        marker_intensity: grey level of a marker.
        noise_sigma: standard deviation of additive Gaussian pixel noise, grey levels.
        blur_sigma_px: Gaussian blur (defocus) standard deviation, pixels; 0 for none.
        body_scale: capsule radii are the defaults (for a 1.75 m person) times this.
    """

    marker_radius_m: float = 0.025
    background: int = 16
    body_intensity: int = 80
    marker_intensity: int = 255
    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    body_scale: float = 1.0


@dataclass(frozen=True)
class ViewRender:
    """One rendered view.

    Attributes:
        image: (H, W) uint8.
        pixels: (16, 2) projected marker centres (distorted pixels); NaN behind the camera.
        visible_fraction: (16,) share of each marker's blob that is seen, in [0, 1].
    """

    image: np.ndarray
    pixels: np.ndarray
    visible_fraction: np.ndarray


def _ray_spheres(rays: np.ndarray, centres: np.ndarray, radii) -> np.ndarray:
    """Distances along unit rays from the origin to spheres' near surfaces; inf for a miss.

    Args:
        rays: (N, 3) unit directions.
        centres: (K, 3) sphere centres.
        radii: (K,) or scalar radii.

    Returns:
        (N, K) distances.
    """
    b = rays @ centres.T
    h = b * b - (np.sum(centres * centres, axis=1) - np.square(radii))
    t = b - np.sqrt(np.maximum(h, 0.0))
    return np.where((h >= 0.0) & (t > 0.0), t, _NO_HIT)


def _ray_capsules(rays: np.ndarray, a: np.ndarray, b: np.ndarray, radii) -> np.ndarray:
    """Distances along unit rays from the origin to capsules a-b; inf for a miss.

    Args:
        rays: (N, 3) unit directions.
        a: (K, 3) one end of each capsule's axis.
        b: (K, 3) the other end.
        radii: (K,) capsule radii.

    Returns:
        (N, K) distances to the nearest surface point (cylinder body or end caps).
    """
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (a.shape[0],))
    axis = b - a
    axis_sq = np.sum(axis * axis, axis=1)
    ray_dot_axis = rays @ axis.T
    origin_a = -a
    axis_dot_oa = np.sum(axis * origin_a, axis=1)
    ray_dot_oa = rays @ origin_a.T
    # Ray against the infinite cylinder, then keep hits between the two end planes.
    qa = axis_sq - ray_dot_axis ** 2
    qb = axis_sq * ray_dot_oa - axis_dot_oa * ray_dot_axis
    qc = axis_sq * np.sum(origin_a * origin_a, axis=1) - axis_dot_oa ** 2 - radii ** 2 * axis_sq
    h = qb * qb - qa * qc
    with np.errstate(divide='ignore', invalid='ignore'):
        t_body = (-qb - np.sqrt(np.maximum(h, 0.0))) / qa
    along = axis_dot_oa + t_body * ray_dot_axis
    body_hit = (h >= 0.0) & (qa > 1e-12) & (along > 0.0) & (along < axis_sq) & (t_body > 0.0)
    t = np.where(body_hit, t_body, _NO_HIT)
    t = np.minimum(t, _ray_spheres(rays, a, radii))
    return np.minimum(t, _ray_spheres(rays, b, radii))


class ViewRenderer:
    """Renders one camera's image of the person; reusable across frames.

    Args:
        camera: the camera's intrinsics (distortion is rendered).
        radii: (15,) capsule radii, metres, in ``SEGMENTS`` order.
        options: appearance.
    """

    def __init__(self, camera: PinholeCamera, radii: np.ndarray, options: RenderOptions):
        self.camera = camera
        self.options = options
        self.radii = np.asarray(radii, dtype=np.float64)
        self._rays = camera.pixel_rays()
        # Segments touching each joint: their capsules never hide that joint's marker.
        self._segment_parents = np.array([parent for parent, _ in SEGMENTS])
        self._segment_children = np.array([child for _, child in SEGMENTS])
        self._occluders = [
            np.flatnonzero((self._segment_parents != j) & (self._segment_children != j))
            for j in range(NUM_JOINTS)]

    def _box(self, points: np.ndarray, radius_m: float, margin_px: float = 2.0):
        """Pixel bounding box (x0, x1, y0, y1) of spheres around points, or None if unseen."""
        depth = points[:, 2]
        if np.any(depth <= 0.05):
            if np.all(depth <= 0.05):
                return None
            return 0, self.camera.width, 0, self.camera.height
        uv = self.camera.project(points)
        f = max(self.camera.camera_matrix[0, 0], self.camera.camera_matrix[1, 1])
        # Distortion can stretch a blob: pad the projected radius by 20 %.
        pad = 1.2 * f * radius_m / depth.min() + margin_px
        x0 = int(np.floor(uv[:, 0].min() - pad))
        x1 = int(np.ceil(uv[:, 0].max() + pad)) + 1
        y0 = int(np.floor(uv[:, 1].min() - pad))
        y1 = int(np.ceil(uv[:, 1].max() + pad)) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.camera.width), min(y1, self.camera.height)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, x1, y0, y1

    def render(self, joints: np.ndarray, rng: np.random.Generator | None = None) -> ViewRender:
        """Render one frame.

        Args:
            joints: (16, 3) joint (marker) centres in this camera's optical frame, metres.
            rng: source of pixel noise (needed only when ``noise_sigma > 0``).

        Returns:
            The image, the projected marker centres and each marker's visible fraction.
        """
        opts = self.options
        h, w = self.camera.height, self.camera.width
        image = np.full((h, w), float(opts.background))
        depth = np.full((h, w), _NO_HIT)
        for s, (parent, child) in enumerate(SEGMENTS):
            a, b, r = joints[parent], joints[child], self.radii[s]
            box = self._box(np.stack([a, b]), r)
            if box is None:
                continue
            x0, x1, y0, y1 = box
            rays = self._rays[y0:y1, x0:x1].reshape(-1, 3)
            t = _ray_capsules(rays, a[None], b[None], r)[:, 0]
            patch_depth = depth[y0:y1, x0:x1].reshape(-1)
            nearer = t < patch_depth
            if not np.any(nearer):
                continue
            # Lambert-like shading from the surface normal, so limbs read as round in the image.
            hits = rays[nearer] * t[nearer, None]
            axis = b - a
            along = np.clip((hits - a) @ axis / (axis @ axis), 0.0, 1.0)
            normals = (hits - (a + along[:, None] * axis)) / r
            facing = np.clip(-np.sum(normals * rays[nearer], axis=1), 0.0, 1.0)
            patch_image = image[y0:y1, x0:x1].reshape(-1)
            patch_image[nearer] = opts.body_intensity * (0.55 + 0.45 * facing)
            patch_depth[nearer] = t[nearer]
            image[y0:y1, x0:x1] = patch_image.reshape(y1 - y0, x1 - x0)
            depth[y0:y1, x0:x1] = patch_depth.reshape(y1 - y0, x1 - x0)

        pixels = self.camera.project(joints)
        starts, ends = joints[self._segment_parents], joints[self._segment_children]
        visible = np.zeros(NUM_JOINTS)
        f = 0.5 * (self.camera.camera_matrix[0, 0] + self.camera.camera_matrix[1, 1])
        for j in range(NUM_JOINTS):
            centre = joints[j]
            distance = np.linalg.norm(centre)
            if centre[2] <= opts.marker_radius_m or not np.all(np.isfinite(pixels[j])):
                continue
            radius_px = f * opts.marker_radius_m / centre[2]
            u, v = pixels[j]
            reach = radius_px + 1.5
            x0, x1 = int(np.floor(u - reach)), int(np.ceil(u + reach)) + 1
            y0, y1 = int(np.floor(v - reach)), int(np.ceil(v + reach)) + 1
            gx, gy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
            # Anti-aliased disc: coverage falls linearly over the one-pixel rim.
            coverage = np.clip(radius_px + 0.5 - np.hypot(gx - u, gy - v), 0.0, 1.0)
            total = coverage.sum()
            inside = (gx >= 0) & (gx < w) & (gy >= 0) & (gy < h) & (coverage > 0.0)
            if total <= 0.0 or not np.any(inside):
                continue
            px, py, cov = gx[inside], gy[inside], coverage[inside]
            rays = self._rays[py, px]
            # Occluders: capsules not attached to this joint, and the other markers.
            others = self._occluders[j]
            occluder = np.minimum(
                _ray_capsules(rays, starts[others], ends[others], self.radii[others]).min(axis=1),
                _ray_spheres(rays, np.delete(joints, j, axis=0), opts.marker_radius_m).min(axis=1))
            seen = cov * (occluder >= distance - opts.marker_radius_m)
            visible[j] = seen.sum() / total
            image[py, px] = image[py, px] * (1.0 - seen) + opts.marker_intensity * seen

        if opts.blur_sigma_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), opts.blur_sigma_px)
        if opts.noise_sigma > 0:
            if rng is None:
                rng = np.random.default_rng(0)
            image = image + rng.normal(0.0, opts.noise_sigma, image.shape)
        return ViewRender(np.clip(np.rint(image), 0, 255).astype(np.uint8), pixels, visible)

