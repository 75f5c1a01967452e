"""The person's skeleton from keypoints triangulated over a sequence: the keypoint fit's start.

``keypoint_fit.KeypointSequenceFitter`` first triangulates every joint-frame whose keypoint
has confidence >= ``calibration_confidence`` in at least two views (linear DLT,
``triangulate_keypoints``). The person's skeleton is the trimmed mean (``trim`` cut at each
end, as ``person.PersonModel`` does) over the sequence of: the full offset vector of each
torso segment in its parent's frame (hips in the pelvis frame; neck and shoulders in the
chest frame), and the length of the head and limb segments.

Keypoints against our joints. The model's joints are placed where the keypoints are, not at
our marker convention (``core/body/skeleton.py``): ``neck`` is OpenPose's upper neck and
``head`` its head top (the neck -> head segment is upper neck -> vertex, pointing up at rest);
``pelvis`` and ``chest`` have no keypoint and are never measured: the model places them.
Their rest geometry, chosen so that every rest direction is that of our T-pose:

- the pelvis frame is y from the right to the left hip, z along the trunk (hip midpoint to
  shoulder midpoint, made orthogonal to y), x = y x z (forward). The pelvis sits on the trunk
  axis ``pelvis_above_hips`` of the trunk length above the hip midpoint (0.17: our marker
  convention, 0.05 H of a 0.29 H trunk), so the pelvis -> hip offsets point down and sideways
  as in our skeleton, and pelvis, chest and hips are a proper rigid body for the joint-angle
  solver;
- the chest sits ``chest_along_trunk`` of the trunk length above the pelvis on the pelvis's z
  axis (0.49: our skeleton's chest, 0.14 H above the pelvis); its frame is y from the right to
  the left shoulder, z towards the shoulder midpoint, so at rest (all angles 0) the chest frame
  is the pelvis frame and the trunk is straight;
- arms point along -+y and legs along -z at rest, the head along +z: a T-pose.
"""

from collections.abc import Sequence

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, PARENTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.views import CalibratedView
from stereo_mocap.core.skeleton.person import trimmed_mean

J = JOINT_INDEX
PELVIS, CHEST = J['pelvis'], J['chest']
# Joints no keypoint marks: the model places them.
UNMEASURED = (PELVIS, CHEST)
# Torso segments calibrated as offset vectors in the parent's frame; the rest by length.
_TORSO = (J['r_hip'], J['l_hip'], J['neck'], J['r_shoulder'], J['l_shoulder'])
# Rest direction of each length-calibrated segment (T-pose, parent's frame).
_REST_DIRECTION = {
    J['head']: (0.0, 0.0, 1.0),
    J['r_elbow']: (0.0, -1.0, 0.0), J['r_wrist']: (0.0, -1.0, 0.0),
    J['l_elbow']: (0.0, 1.0, 0.0), J['l_wrist']: (0.0, 1.0, 0.0),
    J['r_knee']: (0.0, 0.0, -1.0), J['r_ankle']: (0.0, 0.0, -1.0),
    J['l_knee']: (0.0, 0.0, -1.0), J['l_ankle']: (0.0, 0.0, -1.0),
}


def triangulate_keypoints(views: Sequence[CalibratedView], pixels: np.ndarray,
                          use: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Linear (DLT) triangulation of keypoints from any number of views.

    Each view's raw pixels are undistorted to normalised coordinates, so its projection
    matrix is ``[R | t]``; the point is the null vector of the stacked equations, each
    view's two rows scaled by its weight (Pose2Sim weights them by confidence).

    Args:
        views: V calibrated views.
        pixels: (V, ..., 2) raw pixels.
        use: (V, ...) bool, which view's keypoint enters each point.
        weights: (V, ...) row weights (default 1).

    Returns:
        (..., 3) world points, metres; NaN where fewer than two views are used.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    shape = pixels.shape[1:-1]
    flat_use = np.asarray(use, dtype=bool).reshape(len(views), -1)
    flat_use &= np.all(np.isfinite(pixels.reshape(len(views), -1, 2)), axis=-1)
    flat_weights = (np.ones(flat_use.shape) if weights is None
                    else np.asarray(weights, dtype=np.float64).reshape(flat_use.shape))
    rows = []
    for v, view in enumerate(views):
        xy = np.zeros((flat_use.shape[1], 2))
        if np.any(flat_use[v]):
            xy[flat_use[v]] = view.camera.undistort_pixels(pixels[v].reshape(-1, 2)[flat_use[v]])
        projection = np.hstack([view.rotation, view.translation[:, None]])
        weight = np.where(flat_use[v], flat_weights[v], 0.0)[:, None]
        rows.append(weight * (xy[:, :1] * projection[2] - projection[0]))
        rows.append(weight * (xy[:, 1:] * projection[2] - projection[1]))
    out = np.full((flat_use.shape[1], 3), np.nan)
    enough = np.sum(flat_use, axis=0) >= 2
    if np.any(enough):
        system = np.stack(rows, axis=1)[enough]                       # (N, 2V, 4)
        homogeneous = np.linalg.svd(system)[2][:, -1]
        with np.errstate(divide='ignore', invalid='ignore'):
            out[enough] = homogeneous[:, :3] / homogeneous[:, 3:]
    return out.reshape(shape + (3,))


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _frames(side: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(..., 3, 3) frames, columns x = y x z, y along ``side``, z = ``up`` made orthogonal."""
    y = _unit(side)
    z = _unit(up - np.sum(up * y, axis=-1, keepdims=True) * y)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def torso_placement(points: np.ndarray, pelvis_above_hips_m: float,
                    chest_above_pelvis_m: float) -> tuple[np.ndarray, ...]:
    """Where the model's unmeasured pelvis and chest sit, from measured hips and shoulders.

    Args:
        points: (..., 16, 3) joints, metres (hips and shoulders used; NaN where missing).
        pelvis_above_hips_m: pelvis height above the hip midpoint along the trunk axis.
        chest_above_pelvis_m: chest height above the pelvis along the same axis.

    Returns:
        pelvis (..., 3), pelvis frame (..., 3, 3), chest (..., 3), chest frame (..., 3, 3);
        NaN where a hip or shoulder is missing (module docstring: the frames' axes).
    """
    hips = 0.5 * (points[..., J['r_hip'], :] + points[..., J['l_hip'], :])
    shoulders = 0.5 * (points[..., J['r_shoulder'], :] + points[..., J['l_shoulder'], :])
    with np.errstate(divide='ignore', invalid='ignore'):
        pelvis_frame = _frames(points[..., J['l_hip'], :] - points[..., J['r_hip'], :],
                               shoulders - hips)
        up = pelvis_frame[..., :, 2]
        pelvis = hips + pelvis_above_hips_m * up
        chest = pelvis + chest_above_pelvis_m * up
        chest_frame = _frames(points[..., J['l_shoulder'], :] - points[..., J['r_shoulder'], :],
                              shoulders - chest)
    return pelvis, pelvis_frame, chest, chest_frame


def calibrate_skeleton(points: np.ndarray, trim: float, pelvis_above_hips: float,
                       chest_along_trunk: float) -> Skeleton:
    """The person's skeleton from a sequence of triangulated keypoints (module docstring).

    Args:
        points: (F, 16, 3) metres, NaN where not triangulated.
        trim: share of the samples cut at each end before averaging.
        pelvis_above_hips: pelvis height above the hip midpoint, share of the trunk length.
        chest_along_trunk: chest height above the pelvis, share of the trunk length.

    Raises:
        StereoMocapError: a segment has no sample in the whole sequence.
    """
    points = np.asarray(points, dtype=np.float64)
    hips = 0.5 * (points[:, J['r_hip']] + points[:, J['l_hip']])
    shoulders = 0.5 * (points[:, J['r_shoulder']] + points[:, J['l_shoulder']])
    trunk = np.linalg.norm(shoulders - hips, axis=-1)
    trunk = trunk[np.isfinite(trunk)]
    if trunk.size == 0:
        raise StereoMocapError('no frame with both hips and both shoulders triangulated: '
                               'cannot calibrate the torso')
    trunk_m = float(trimmed_mean(trunk, trim))
    pelvis_above, chest_above = pelvis_above_hips * trunk_m, chest_along_trunk * trunk_m
    pelvis, pelvis_frame, chest, chest_frame = torso_placement(points, pelvis_above,
                                                               chest_above)
    placed = points.copy()
    placed[:, PELVIS], placed[:, CHEST] = pelvis, chest
    offsets = np.zeros((NUM_JOINTS, 3))
    offsets[CHEST] = (0.0, 0.0, chest_above)
    for j in range(1, NUM_JOINTS):
        if j == CHEST:
            continue
        parent = PARENTS[j]
        vector = placed[:, j] - placed[:, parent]
        if j in _TORSO:
            frame = pelvis_frame if parent == PELVIS else chest_frame
            samples = np.einsum('fij,fi->fj', frame, vector)
        else:
            samples = np.linalg.norm(vector, axis=-1)[:, None]
        samples = samples[np.all(np.isfinite(samples), axis=1)]
        if samples.shape[0] == 0:
            raise StereoMocapError(f'segment ending at joint {j} has no triangulated sample')
        value = trimmed_mean(samples, trim)
        offsets[j] = value if j in _TORSO else value[0] * np.array(_REST_DIRECTION[j])
    legs = float(np.linalg.norm(offsets[J['r_knee']]) + np.linalg.norm(offsets[J['r_ankle']]))
    return Skeleton(offsets=offsets, pelvis_height=pelvis_above + legs)
