"""CalibratedView (world-placed camera) and the pair -> StereoRig + world_from_left helper."""

import cv2
import numpy as np
import pytest

from stereo_mocap.core.errors import CalibrationError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.geometry.views import CalibratedView, stereo_rig


def _look_at(name: str, centre, target, distortion=None) -> CalibratedView:
    """A camera at ``centre`` (world, Z up) looking at ``target``, image x to the right."""
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])          # rows: camera axes in the world
    k = np.array([[800.0, 0.0, 320.0], [0.0, 810.0, 240.0], [0.0, 0.0, 1.0]])
    d = np.zeros(5) if distortion is None else np.asarray(distortion, float)
    camera = PinholeCamera(640, 480, k, d, name=name)
    return CalibratedView(name, camera, rotation, -rotation @ centre)


@pytest.fixture
def two_views():
    return (_look_at('a', [3.0, -1.0, 1.5], [0.0, 0.0, 1.0], [-0.1, 0.02, 1e-3, -1e-3, 0.0]),
            _look_at('b', [-1.0, -3.0, 1.8], [0.0, 0.0, 1.0], [0.05, 0.0, 0.0, 0.0, 0.0]))


def test_centre_projection_and_rays(two_views):
    view = two_views[0]
    np.testing.assert_allclose(view.centre, [3.0, -1.0, 1.5], atol=1e-12)
    points = np.array([[0.0, 0.0, 1.0], [0.2, -0.1, 1.4], [6.0, -2.0, 2.0]])  # last: behind
    pixels = view.project(points)
    np.testing.assert_allclose(pixels[0], [320.0, 240.0], atol=1e-9)   # the target is centred
    assert np.all(np.isnan(pixels[2]))
    expected, _ = cv2.projectPoints(points[:2], cv2.Rodrigues(view.rotation)[0],
                                    view.translation, view.camera.camera_matrix,
                                    view.camera.distortion)
    np.testing.assert_allclose(pixels[:2], expected.reshape(-1, 2), atol=1e-6)
    rays = view.rays_world(pixels[:2])
    direction = points[:2] - view.centre
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, direction, atol=1e-9)
    homogeneous = np.hstack([points[:1], [[1.0]]]) @ view.projection_matrix.T
    np.testing.assert_allclose(homogeneous[0, :2] / homogeneous[0, 2], [320.0, 240.0])


def test_view_is_frozen_and_validated(two_views):
    view = two_views[0]
    with pytest.raises(ValueError):
        view.rotation[0, 0] = 2.0
    with pytest.raises(CalibrationError, match="view 'bad': rotation is not a proper"):
        CalibratedView('bad', view.camera, np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(CalibrationError, match='translation must be a finite 3-vector'):
        CalibratedView('bad', view.camera, np.eye(3), [0.0, np.nan, 1.0])
    with pytest.raises(CalibrationError, match='3x3'):
        CalibratedView('bad', view.camera, np.eye(2), np.zeros(3))


def test_stereo_rig_matches_the_views(two_views):
    left, right = two_views
    placed = stereo_rig(left, right)
    rotation, position = placed.world_from_left
    np.testing.assert_allclose(position, left.centre)
    rng = np.random.default_rng(3)
    world = rng.normal([0.0, 0.0, 1.0], 0.3, size=(20, 3))
    in_left = (world - position) @ rotation            # R^T (x - p), row-wise
    np.testing.assert_allclose(placed.left_to_world(in_left), world, atol=1e-12)
    left_px, right_px = placed.rig.project(in_left)
    np.testing.assert_allclose(left_px, left.project(world), atol=1e-9)
    np.testing.assert_allclose(right_px, right.project(world), atol=1e-9)
    np.testing.assert_allclose(placed.rig.right_centre, (right.centre - position) @ rotation,
                               atol=1e-12)
    result = triangulate(placed.rig, left_px, right_px)
    np.testing.assert_allclose(placed.left_to_world(result.points), world, atol=1e-6)


def test_stereo_rig_needs_a_baseline(two_views):
    with pytest.raises(CalibrationError, match="'a' and 'a' share their optical centre"):
        stereo_rig(two_views[0], two_views[0])
