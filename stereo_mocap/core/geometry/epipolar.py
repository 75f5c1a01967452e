"""Epipolar geometry on a calibrated stereo rig: lines, residuals and matching.

Method section 4 (the paper's section 1.3): a marker at pixel m in one image has its partner on
the epipolar line l' = F m in the other image. We use that to validate a left/right pair (its
distance to the line, in pixels) and to match the blobs of the two views one-to-one.

Conventions:
    * Inputs are the cameras' raw (distorted) pixels, (u, v) with (0, 0) the centre of the
      top-left pixel, as the trackers report them.
    * The epipolar constraint only holds for undistorted pixels, so every function first maps
      each view through its own camera: ``p = K @ (x/z, y/z, 1)`` ("undistorted pixels").
      Lines and residuals are in those coordinates (pixels of an ideal pinhole camera with the
      same K). They differ from raw pixels by the local distortion only, but that matters for
      tolerances: barrel distortion stretches raw pixel noise near the image border (by ~7 %
      RMS over the image for k1 = -0.25).
    * Missing values are NaN rows (inf is treated the same); they give NaN residuals, NaN
      lines and never match. Malformed input (shape, type, tolerances) raises
      ``StereoMocapError``.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.camera import PinholeCamera
from stereo_mocap.core.geometry.stereo import StereoRig

VIEWS = ('left', 'right')
# Rays closer to parallel than this (sin^2 of their angle) have no usable depth: at the
# paper's 0.3 m baseline it corresponds to a point ~300 km away.
_MIN_SIN2_RAY_ANGLE = 1e-12


def checked_pixels(name: str, pixels) -> np.ndarray:
    """Validate a pixel array and turn non-finite rows into NaN rows.

    Args:
        name: argument name, for the error message.
        pixels: (N, 2) pixels.

    Returns:
        (N, 2) float64 copy; rows with any non-finite value are all-NaN.

    Raises:
        StereoMocapError: not numeric, or the wrong shape.
    """
    try:
        out = np.array(pixels, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise StereoMocapError(f'{name} must be a numeric array of pixels: {err}') from None
    if out.ndim != 2 or out.shape[1] != 2:
        raise StereoMocapError(f'{name} must have shape (N, 2) (u, v pixels), '
                               f'got {out.shape}')
    out[~np.all(np.isfinite(out), axis=1)] = np.nan
    return out


def check_view(view: str) -> str:
    """Return ``view`` if it is 'left' or 'right'; raise ``StereoMocapError`` otherwise."""
    if view not in VIEWS:
        raise StereoMocapError(f"view must be 'left' or 'right', got {view!r}")
    return view


def _positive(name: str, value, allow_inf: bool = False, allow_zero: bool = False) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise StereoMocapError(f'{name} must be a number, got {value!r}') from None
    ok = (np.isfinite(value) or (allow_inf and value == np.inf)) and (
        value > 0.0 or (allow_zero and value == 0.0))
    if not ok:
        kind = 'non-negative' if allow_zero else 'positive'
        limit = 'positive number or inf' if allow_inf else f'finite {kind} number'
        raise StereoMocapError(f'{name} must be a {limit}, got {value!r}')
    return value


def _depth_range(min_depth_m, max_depth_m) -> tuple[float, float]:
    low = _positive('min_depth_m', min_depth_m, allow_zero=True)
    high = _positive('max_depth_m', max_depth_m, allow_inf=True)
    if not high > low:
        raise StereoMocapError(f'max_depth_m ({high} m) must exceed min_depth_m ({low} m)')
    return low, high


def _homogeneous(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)


def undistorted_pixels(camera: PinholeCamera, pixels_px: np.ndarray) -> np.ndarray:
    """Remove a camera's distortion, staying in pixel units.

    Args:
        camera: the camera that saw the pixels.
        pixels_px: (N, 2) raw (distorted) pixels.

    Returns:
        (N, 2) undistorted pixels ``K @ (x/z, y/z, 1)``, the coordinates the fundamental
        matrix relates; NaN rows stay NaN.
    """
    normalised = camera.undistort_pixels(pixels_px)
    return _homogeneous(normalised) @ camera.camera_matrix[:2].T


def _unit_lines(lines: np.ndarray) -> np.ndarray:
    """Scale (N, 3) lines (a, b, c) so that a^2 + b^2 = 1; NaN where a = b = 0."""
    norm = np.hypot(lines[:, 0], lines[:, 1])
    # a = b = 0 only for a point at the epipole, whose "line" is undefined.
    scale = np.divide(1.0, norm, out=np.full_like(norm, np.nan), where=norm > 0.0)
    return lines * scale[:, None]


def symmetric_epipolar_distance(fundamental: np.ndarray, left_undistorted_px: np.ndarray,
                                right_undistorted_px: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance of corresponding undistorted pixels.

    The mean of the right point's distance to the epipolar line ``F p_l`` and the left point's
    distance to ``F^T p_r``; both are ~the perpendicular pixel error of the pair.

    Args:
        fundamental: (3, 3) F with ``p_r^T F p_l = 0``.
        left_undistorted_px: (N, 2) undistorted left pixels.
        right_undistorted_px: (N, 2) undistorted right pixels.

    Returns:
        (N,) distances in pixels; NaN where either row is NaN.
    """
    left_h = _homogeneous(left_undistorted_px)
    right_h = _homogeneous(right_undistorted_px)
    in_right = _unit_lines(left_h @ fundamental.T)
    in_left = _unit_lines(right_h @ fundamental)
    return 0.5 * (np.abs(np.sum(in_right * right_h, axis=1))
                  + np.abs(np.sum(in_left * left_h, axis=1)))


def epipolar_residuals(rig: StereoRig, left_px: np.ndarray, right_px: np.ndarray) -> np.ndarray:
    """How far each left/right pair is from satisfying the epipolar constraint.

    Args:
        rig: the calibrated stereo pair.
        left_px: (N, 2) raw left pixels.
        right_px: (N, 2) raw right pixels, row i paired with ``left_px`` row i.

    Returns:
        (N,) float64 symmetric epipolar distance in (undistorted) pixels; 0 for a perfect
        pair, about the perpendicular pixel noise for a true pair, NaN for missing rows.

    Raises:
        StereoMocapError: wrong shapes or row counts.
    """
    left_px = checked_pixels('left_px', left_px)
    right_px = checked_pixels('right_px', right_px)
    if left_px.shape != right_px.shape:
        raise StereoMocapError(f'left_px {left_px.shape} and right_px {right_px.shape} must '
                               f'have the same number of rows')
    return symmetric_epipolar_distance(rig.fundamental_matrix,
                                       undistorted_pixels(rig.left, left_px),
                                       undistorted_pixels(rig.right, right_px))


def epipolar_lines(rig: StereoRig, pixels_px: np.ndarray, view: str = 'left') -> np.ndarray:
    """Epipolar lines, in the other image, of pixels seen in ``view``.

    Args:
        rig: the calibrated stereo pair.
        pixels_px: (N, 2) raw pixels in ``view``.
        view: 'left' (lines in the right image, ``F p_l``) or 'right' (lines in the left
            image, ``F^T p_r``).

    Returns:
        (N, 3) lines (a, b, c) with a^2 + b^2 = 1 in the other camera's undistorted pixel
        coordinates: ``a u + b v + c`` is the signed distance in pixels of an undistorted
        pixel (u, v) from the line. NaN rows for missing pixels.

    Raises:
        StereoMocapError: wrong shape or unknown view.
    """
    pixels_px = checked_pixels('pixels_px', pixels_px)
    camera = rig.left if check_view(view) == 'left' else rig.right
    points = _homogeneous(undistorted_pixels(camera, pixels_px))
    f = rig.fundamental_matrix
    return _unit_lines(points @ (f.T if view == 'left' else f))


def _ray_depths(rig: StereoRig, left_normalised: np.ndarray,
                right_normalised: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths along each optical axis of the closest approach of paired rays (midpoint method).

    Args:
        rig: the stereo pair.
        left_normalised: (N, 2) or broadcastable, undistorted normalised left coordinates.
        right_normalised: (N, 2) the same for the right view.

    Returns:
        (N,) left depths and (N,) right depths, metres; NaN for (near-)parallel rays.
    """
    # Minimise |z_l a + T - z_r b| with a = R y_l, b = y_r (right frame, y = (x/z, y/z, 1)).
    a = _homogeneous(left_normalised) @ rig.rotation.T
    b = _homogeneous(right_normalised)
    t = rig.translation
    aa, bb, ab = np.sum(a * a, axis=1), np.sum(b * b, axis=1), np.sum(a * b, axis=1)
    at, bt = a @ t, b @ t
    det = ab * ab - aa * bb
    usable = (-det > _MIN_SIN2_RAY_ANGLE * aa * bb)
    det = np.where(usable, det, np.nan)
    return (bb * at - ab * bt) / det, (ab * at - aa * bt) / det


def _depth_ok(depths: tuple[np.ndarray, np.ndarray], low: float, high: float) -> np.ndarray:
    left, right = depths
    with np.errstate(invalid='ignore'):
        return (left >= low) & (left <= high) & (right >= low) & (right <= high)


@dataclass(frozen=True)
class CandidatePairs:
    """Left/right pixel pairs that pass the epipolar and depth tests, best first.

    Attributes:
        left_index: (K,) int64 rows of the left pixels.
        right_index: (K,) int64 rows of the right pixels.
        residual_px: (K,) float64 symmetric epipolar distance, pixels, ascending.
        depth_m: (K,) float64 depth of the triangulated point along the left optical axis,
            metres (midpoint of the two rays).
    """

    left_index: np.ndarray
    right_index: np.ndarray
    residual_px: np.ndarray
    depth_m: np.ndarray

    def __len__(self) -> int:
        return int(self.left_index.shape[0])

    def __iter__(self):
        """Yield (i, j, residual_px) tuples, best first."""
        return zip(self.left_index.tolist(), self.right_index.tolist(),
                   self.residual_px.tolist(), strict=True)


def match_candidates(rig: StereoRig, left_px: np.ndarray, right_px: np.ndarray,
                     max_residual_px: float, min_depth_m: float = 0.3,
                     max_depth_m: float = 20.0) -> CandidatePairs:
    """Every plausible left/right pairing of two sets of markers.

    A pair is kept when its symmetric epipolar distance is at most ``max_residual_px`` and its
    triangulated point lies between ``min_depth_m`` and ``max_depth_m`` along BOTH optical
    axes. The depth test matters on a horizontal rig, where an epipolar line is a whole image
    row: a marker pairs with every marker on its row, and most wrong pairings land behind the
    cameras or very far away. No one-to-one assignment is made; a left or right index may
    appear several times.

    Args:
        rig: the calibrated stereo pair.
        left_px: (N, 2) raw left pixels (NaN rows never match).
        right_px: (M, 2) raw right pixels (NaN rows never match).
        max_residual_px: tolerance on the symmetric epipolar distance, pixels (> 0).
        min_depth_m: nearest accepted depth, metres (>= 0).
        max_depth_m: farthest accepted depth, metres (> min_depth_m; inf allowed).

    Returns:
        The accepted pairs sorted by residual (ties by left, then right index).

    Raises:
        StereoMocapError: wrong shapes, or a tolerance or depth limit out of range.
    """
    left_px = checked_pixels('left_px', left_px)
    right_px = checked_pixels('right_px', right_px)
    tolerance = _positive('max_residual_px', max_residual_px)
    low, high = _depth_range(min_depth_m, max_depth_m)
    left_ideal = _homogeneous(undistorted_pixels(rig.left, left_px))
    right_ideal = _homogeneous(undistorted_pixels(rig.right, right_px))
    f = rig.fundamental_matrix
    # (N, M) distances: right points to left points' lines, and left points to right lines.
    to_right_lines = np.abs(_unit_lines(left_ideal @ f.T) @ right_ideal.T)
    to_left_lines = np.abs(left_ideal @ _unit_lines(right_ideal @ f).T)
    residual = 0.5 * (to_right_lines + to_left_lines)
    with np.errstate(invalid='ignore'):
        i, j = np.nonzero(residual <= tolerance)
    left_norm = rig.left.undistort_pixels(left_px[i])
    right_norm = rig.right.undistort_pixels(right_px[j])
    depths = _ray_depths(rig, left_norm, right_norm)
    keep = _depth_ok(depths, low, high)
    i, j, res, depth = i[keep], j[keep], residual[i[keep], j[keep]], depths[0][keep]
    order = np.lexsort((j, i, res))
    return CandidatePairs(i[order].astype(np.int64), j[order].astype(np.int64), res[order],
                          depth[order])
