"""Epipolar matching and stereo triangulation against synthetic truth."""

import contextlib
import time
import warnings

import numpy as np
import pytest

from stereo_mocap.core.body.rotations import axis_rotation
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.epipolar import (
    CandidatePairs,
    epipolar_lines,
    epipolar_residuals,
    match_candidates,
    undistorted_pixels,
)
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import Triangulation, triangulate

FOCAL_PX = 500.0
BASELINE_M = 0.3
SIGMA_PX = 0.5
EXACT_M = 1e-6            # m, noiseless triangulation
EXACT_PX = 1e-6           # px, noiseless reprojection and epipolar residuals


def distorted_rig():
    """Plumb_bob distortion in both cameras (different K and D), a small 3-axis rotation."""
    left = PinholeCamera(640, 480, np.array([[505.0, 0.0, 317.2], [0.0, 503.0, 242.6],
                                             [0.0, 0.0, 1.0]]),
                         np.array([-0.28, 0.09, 8e-4, -6e-4, -0.01]), name='left')
    right = PinholeCamera(640, 480, np.array([[497.0, 0.0, 323.9], [0.0, 498.5, 236.4],
                                              [0.0, 0.0, 1.0]]),
                          np.array([-0.22, 0.06, -5e-4, 9e-4, 0.0]), name='right')
    rotation = (axis_rotation('y', np.radians(4.0)) @ axis_rotation('x', np.radians(-0.8))
                @ axis_rotation('z', np.radians(0.5)))
    centre = np.array([0.3, 0.006, -0.01])     # right optical centre in the left frame, m
    return StereoRig(left, right, rotation, -rotation @ centre)


RIGS = {
    'parallel': lambda: StereoRig.parallel(640, 480, FOCAL_PX, BASELINE_M),
    'converged': lambda: StereoRig.converged(640, 480, FOCAL_PX, BASELINE_M, vergence_deg=10.0),
    'distorted': distorted_rig,
}


def visible_points(rig, rng, count, depth_m):
    """(M, 3) random left-frame points seen inside both images, with their raw pixels."""
    z = rng.uniform(*depth_m, size=(4 * count, 1))
    # The left camera's field of view (+-0.64 x +-0.48); we keep what the right one sees too.
    xy = rng.uniform([-0.6, -0.45], [0.6, 0.45], size=(4 * count, 2)) * z
    points = np.hstack([xy, z])
    left, right = rig.project(points)
    seen = rig.left.contains(left, margin_px=2.0) & rig.right.contains(right, margin_px=2.0)
    assert seen.sum() >= count, 'the sampling box should mostly fall inside both images'
    return points[seen][:count], left[seen][:count], right[seen][:count]


def rows_apart_points(rig):
    """16 points at 2.5-3.5 m whose image rows are >= 20 px apart (a spread-out body)."""
    v = np.linspace(60.0, 420.0, 16)
    u = 320.0 + 120.0 * np.sin(np.arange(16) * 2.3)
    z = 3.0 + 0.5 * np.cos(np.arange(16) * 1.7)
    normalised = rig.left.undistort_pixels(np.stack([u, v], axis=1))
    points = np.hstack([normalised * z[:, None], z[:, None]])
    left, right = rig.project(points)
    assert rig.right.contains(right).all()
    return points, left, right


@contextlib.contextmanager
def no_warnings():
    """A context in which any warning (e.g. numpy's invalid-value) is an error."""
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        yield


# --- noiseless triangulation ----------------------------------------------------------------


@pytest.mark.parametrize('optimal', [True, False], ids=['optimal', 'dlt'])
@pytest.mark.parametrize('rig_name', list(RIGS))
def test_noiseless_triangulation_is_exact(rig_name, optimal):
    rig = RIGS[rig_name]()
    points, left, right = visible_points(rig, np.random.default_rng(10), 300, (2.0, 5.0))
    result = triangulate(rig, left, right, optimal=optimal)
    assert isinstance(result, Triangulation)
    assert result.points.shape == (300, 3)
    np.testing.assert_allclose(result.points, points, rtol=0, atol=EXACT_M)
    assert result.reprojection_error_px.max() < EXACT_PX
    assert result.epipolar_residual_px.max() < EXACT_PX
    assert not result.behind.any() and result.valid.all()


def test_triangulation_with_distortion_needs_undistortion():
    # Guard against a silently ignored distortion model: the raw pixels of the distorted rig,
    # read as ideal pixels, are off their epipolar lines by many pixels near the borders.
    rig = distorted_rig()
    _, left, right = visible_points(rig, np.random.default_rng(11), 300, (2.0, 5.0))
    ideal = StereoRig(PinholeCamera(640, 480, rig.left.camera_matrix, np.zeros(5)),
                      PinholeCamera(640, 480, rig.right.camera_matrix, np.zeros(5)),
                      rig.rotation, rig.translation)
    assert epipolar_residuals(rig, left, right).max() < EXACT_PX
    assert np.percentile(epipolar_residuals(ideal, left, right), 90) > 1.0


def test_points_behind_a_camera_or_at_infinity_are_flagged():
    rig = StereoRig.parallel(640, 480, FOCAL_PX, BASELINE_M)
    left = np.array([[300.0, 240.0], [300.0, 240.0], [369.5, 239.5]])
    # Negative disparity (rays meet behind), zero disparity (parallel rays), a good pair.
    right = np.array([[350.0, 240.0], [300.0, 240.0], [319.5, 239.5]])
    result = triangulate(rig, left, right)
    np.testing.assert_array_equal(result.behind, [True, True, False])
    assert np.isnan(result.points[:2]).all() and np.isnan(result.reprojection_error_px[:2]).all()
    np.testing.assert_allclose(result.points[2], [0.3, 0.0, 3.0], rtol=0, atol=EXACT_M)
    # The residual stays available for a rejected pair: these lie on their epipolar lines.
    assert result.epipolar_residual_px.max() < EXACT_PX
    np.testing.assert_array_equal(result.valid, [False, False, True])


def test_result_arrays_are_read_only():
    rig = StereoRig.parallel()
    result = triangulate(rig, [[369.5, 239.5]], [[319.5, 239.5]])
    with pytest.raises(ValueError):
        result.points[0, 0] = 1.0


# --- triangulation under pixel noise --------------------------------------------------------


def first_order_rms_error_m(left, right, sigma_px):
    """Predicted RMS 3D error of optimal triangulation on the ideal parallel rig.

    On a parallel rig F only constrains rows: the optimal correction sets both v to their mean
    and keeps u, so X = B x_l / d, Y = B y / d, Z = f B / d with disparity d = u_l - u_r,
    x = u - cx, y = mean(v) - cy. Linearising in the four pixel errors (each N(0, sigma^2)):
        var Z = 2 f^2 B^2 sigma^2 / d^4                      (the dominant Z^2 sigma_d / (f B))
        var X = B^2 (x_l^2 + x_r^2) sigma^2 / d^4
        var Y = (B^2 / (2 d^2) + 2 B^2 y^2 / d^4) sigma^2
    """
    cx, cy = (640 - 1) / 2.0, (480 - 1) / 2.0
    d = left[:, 0] - right[:, 0]
    x_l, x_r = left[:, 0] - cx, right[:, 0] - cx
    y = 0.5 * (left[:, 1] + right[:, 1]) - cy
    b2 = BASELINE_M ** 2
    var = sigma_px ** 2 * (2.0 * FOCAL_PX ** 2 * b2 / d ** 4 + b2 * (x_l ** 2 + x_r ** 2) / d ** 4
                           + b2 / (2.0 * d ** 2) + 2.0 * b2 * y ** 2 / d ** 4)
    return float(np.sqrt(var.mean()))


def noisy(pixels, rng):
    return pixels + rng.normal(0.0, SIGMA_PX, size=pixels.shape)


def test_noise_error_matches_first_order_prediction():
    rig = RIGS['parallel']()
    rng = np.random.default_rng(20)
    points, left, right = visible_points(rig, rng, 2000, (2.8, 3.2))
    left_noisy, right_noisy = noisy(left, rng), noisy(right, rng)
    optimal = triangulate(rig, left_noisy, right_noisy, optimal=True)
    dlt = triangulate(rig, left_noisy, right_noisy, optimal=False)
    error_opt = np.linalg.norm(optimal.points - points, axis=1)
    error_dlt = np.linalg.norm(dlt.points - points, axis=1)
    rms = np.sqrt(np.mean(error_opt ** 2))
    predicted = first_order_rms_error_m(left, right, SIGMA_PX)
    # Z^2 sigma sqrt(2) / (f B) at 3 m: 0.042 m, nearly all of the prediction.
    assert predicted == pytest.approx(3.0 ** 2 * SIGMA_PX * np.sqrt(2) / (FOCAL_PX * BASELINE_M),
                                      rel=0.1)
    assert rms == pytest.approx(predicted, rel=0.2)
    depth_rms = np.sqrt(np.mean((optimal.points[:, 2] - points[:, 2]) ** 2))
    assert depth_rms > 0.9 * rms, 'the depth error should dominate'
    # On a fronto-parallel rig both depths are equal, so DLT's algebraic error is nearly the
    # geometric one and the 3D errors agree to ~1e-4 relative; optimal must not be worse.
    # What the correction does minimise, the image error, it must improve.
    assert error_opt.mean() <= error_dlt.mean() * (1.0 + 1e-3)
    assert optimal.reprojection_error_px.mean() < dlt.reprojection_error_px.mean()
    # Reprojection error of a noisy pair: the correction removes the perpendicular part only.
    assert 0.1 < np.mean(optimal.reprojection_error_px) < SIGMA_PX


@pytest.mark.parametrize('rig_name', list(RIGS))
def test_epipolar_residual_of_noisy_true_pairs_is_about_sigma(rig_name):
    rig = RIGS[rig_name]()
    rng = np.random.default_rng(21)
    _, left, right = visible_points(rig, rng, 2000, (2.5, 3.5))
    residual = epipolar_residuals(rig, noisy(left, rng), noisy(right, rng))
    # Each point's noise perpendicular to its line: two N(0, sigma^2) terms, RMS sqrt(2) sigma.
    # Residuals are in undistorted pixels: barrel distortion stretches the noise towards the
    # image border (measured ~7 % on the distorted rig), hence the one-sided margin there.
    rms = np.sqrt(np.mean(residual ** 2)) / (np.sqrt(2) * SIGMA_PX)
    assert 0.9 < rms < (1.1 if rig_name != 'distorted' else 1.2)


# --- epipolar residuals, lines and matching -------------------------------------------------


@pytest.mark.parametrize('rig_name', list(RIGS))
def test_epipolar_residual_separates_true_from_shuffled_pairs(rig_name):
    rig = RIGS[rig_name]()
    _, left, right = visible_points(rig, np.random.default_rng(30), 500, (2.5, 3.5))
    assert epipolar_residuals(rig, left, right).max() < EXACT_PX
    wrong = epipolar_residuals(rig, left, np.roll(right, 1, axis=0))
    assert np.mean(wrong > 5.0) > 0.9


def test_parallel_rig_residual_is_the_row_difference():
    rig = RIGS['parallel']()
    left = np.array([[300.0, 100.0], [200.0, 300.0], [400.0, 250.0]])
    right = np.array([[250.0, 112.0], [150.0, 300.0], [390.0, 243.5]])
    np.testing.assert_allclose(epipolar_residuals(rig, left, right), [12.0, 0.0, 6.5],
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize('rig_name', list(RIGS))
def test_epipolar_lines_pass_through_partners_in_both_directions(rig_name):
    rig = RIGS[rig_name]()
    _, left, right = visible_points(rig, np.random.default_rng(31), 200, (2.0, 5.0))
    for view, seen, other, camera in [('left', left, right, rig.right),
                                      ('right', right, left, rig.left)]:
        lines = epipolar_lines(rig, seen, view=view)
        assert lines.shape == (200, 3)
        np.testing.assert_allclose(np.hypot(lines[:, 0], lines[:, 1]), 1.0, rtol=0, atol=1e-12)
        partner = undistorted_pixels(camera, other)
        signed = np.sum(lines[:, :2] * partner, axis=1) + lines[:, 2]
        assert np.abs(signed).max() < EXACT_PX
    # Parallel rig: a line is the image row v = v_l, i.e. (0, +-1, -+v_l).
    if rig_name == 'parallel':
        lines = epipolar_lines(rig, left)
        np.testing.assert_allclose(np.abs(lines[:, 1]), 1.0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(-lines[:, 2] / lines[:, 1], left[:, 1], rtol=0, atol=1e-9)


@pytest.mark.parametrize('rig_name', list(RIGS))
def test_match_candidates_returns_the_true_pairs(rig_name):
    rig = RIGS[rig_name]()
    _, left, right = rows_apart_points(rig)
    # Different rows: off the line by >= 5 px for any wrong pairing (the parallel rig's
    # residual is exactly the row difference).
    wrong_rows = epipolar_residuals(rig, np.repeat(left, 16, axis=0), np.tile(right, (16, 1)))
    wrong_rows = wrong_rows.reshape(16, 16)[~np.eye(16, dtype=bool)]
    assert np.mean(wrong_rows > 5.0) > 0.9
    order = np.random.default_rng(32).permutation(16)    # shuffle the right blobs
    pairs = match_candidates(rig, left, right[order], max_residual_px=2.0)
    assert isinstance(pairs, CandidatePairs)
    truth = {(int(np.flatnonzero(order == k)[0]), k) for k in range(16)}
    assert {(j, i) for i, j, _ in pairs} == truth
    assert len(pairs) == 16
    assert np.all(np.diff(pairs.residual_px) >= 0.0) and pairs.residual_px.max() < EXACT_PX
    assert np.all((pairs.depth_m > 2.4) & (pairs.depth_m < 3.6))


def test_match_candidates_rejects_pairs_behind_or_far_away():
    rig = RIGS['parallel']()
    # One marker at 3 m (disparity 50 px); two right blobs on the same row: disparity 5 px
    # (30 m away) and -40 px (behind the rig). All three have zero epipolar residual.
    left = np.array([[369.5, 200.0]])
    right = np.array([[364.5, 200.0], [409.5, 200.0], [319.5, 200.0]])
    assert epipolar_residuals(rig, np.repeat(left, 3, axis=0), right).max() < EXACT_PX
    pairs = match_candidates(rig, left, right, max_residual_px=2.0)
    assert [(i, j) for i, j, _ in pairs] == [(0, 2)]
    np.testing.assert_allclose(pairs.depth_m, [3.0], rtol=0, atol=EXACT_M)
    # Without the far limit the 30 m pairing is back; the one behind never is.
    unlimited = match_candidates(rig, left, right, 2.0, max_depth_m=np.inf)
    assert sorted(j for _, j, _ in unlimited) == [0, 2]
    np.testing.assert_allclose(sorted(unlimited.depth_m), [3.0, 30.0], rtol=1e-9)
    # A person at 2.5-3.5 m: a near limit removes a same-row pairing at 1 m.
    near = match_candidates(rig, np.array([[369.5, 200.0], [469.5, 200.0]]),
                            np.array([[319.5, 200.0], [419.5, 200.0]]), 2.0, min_depth_m=1.5,
                            max_depth_m=6.0)
    assert sorted((i, j) for i, j, _ in near) == [(0, 0), (1, 1)]


def test_match_candidates_handles_empty_and_missing_rows():
    rig = RIGS['converged']()
    _, left, right = rows_apart_points(rig)
    left[3] = np.nan
    right[5, 0] = np.inf
    with no_warnings():
        pairs = match_candidates(rig, left, right, 2.0)
    assert {(i, j) for i, j, _ in pairs} == {(k, k) for k in range(16) if k not in (3, 5)}
    assert len(match_candidates(rig, np.zeros((0, 2)), right, 2.0)) == 0
    empty = match_candidates(rig, left, np.zeros((0, 2)), 2.0)
    assert empty.left_index.shape == (0,) and empty.left_index.dtype == np.int64


def test_match_candidates_timing_for_a_body():
    rig = RIGS['distorted']()
    _, left, right = rows_apart_points(rig)
    start = time.perf_counter()
    for _ in range(50):
        match_candidates(rig, left, right, 2.0)
        triangulate(rig, left, right)
    per_frame = (time.perf_counter() - start) / 50
    assert per_frame < 0.01, f'{per_frame * 1e3:.2f} ms for 16 markers'


# --- missing values and malformed input -----------------------------------------------------


def test_nan_and_inf_rows_give_nan_rows_without_warnings():
    rig = RIGS['distorted']()
    points, left, right = visible_points(rig, np.random.default_rng(60), 8, (2.0, 5.0))
    left[1] = [np.nan, 100.0]
    right[2] = [np.inf, 100.0]
    left[3] = [-np.inf, np.nan]
    right[3] = [np.nan, np.nan]
    bad = [1, 2, 3]
    good = [0, 4, 5, 6, 7]
    with no_warnings():
        for optimal in (True, False):
            result = triangulate(rig, left, right, optimal=optimal)
            assert np.isnan(result.points[bad]).all()
            assert np.isnan(result.reprojection_error_px[bad]).all()
            assert np.isnan(result.epipolar_residual_px[bad]).all()
            assert not result.behind.any()
            np.testing.assert_allclose(result.points[good], points[good], rtol=0, atol=EXACT_M)
        assert np.isnan(epipolar_residuals(rig, left, right)[bad]).all()
        assert np.isnan(epipolar_lines(rig, left)[[1, 3]]).all()
        all_nan = triangulate(rig, np.full((3, 2), np.nan), np.full((3, 2), np.nan))
        assert np.isnan(all_nan.points).all()
        assert triangulate(rig, np.zeros((0, 2)), np.zeros((0, 2))).points.shape == (0, 3)


@pytest.mark.parametrize('call', [
    lambda rig: triangulate(rig, np.zeros((4, 3)), np.zeros((4, 3))),
    lambda rig: triangulate(rig, np.zeros((4, 2)), np.zeros((3, 2))),
    lambda rig: triangulate(rig, np.zeros(2), np.zeros(2)),
    lambda rig: triangulate(rig, [['a', 'b']], [[1.0, 2.0]]),
    lambda rig: epipolar_residuals(rig, np.zeros((2, 2)), np.zeros((2, 2, 1))),
    lambda rig: epipolar_lines(rig, np.zeros((2, 2)), view='top'),
    lambda rig: epipolar_lines(rig, np.zeros((2, 4))),
    lambda rig: match_candidates(rig, np.zeros((2, 2)), np.zeros((2, 3)), 2.0),
    lambda rig: match_candidates(rig, np.zeros((2, 2)), np.zeros((2, 2)), -1.0),
    lambda rig: match_candidates(rig, np.zeros((2, 2)), np.zeros((2, 2)), np.nan),
    lambda rig: match_candidates(rig, np.zeros((2, 2)), np.zeros((2, 2)), 2.0, 5.0, 1.0),
])
def test_malformed_input_raises(call):
    with pytest.raises(StereoMocapError) as info:
        call(RIGS['parallel']())
    assert str(info.value)
