"""A single-frame oracle: what the images of each frame allow, with perfect labels.

The reference row of the accuracy benchmark. Per frame, on the same rendered images the method
sees, it detects the marker blobs with the project's detector (``core/tracking/detection.py``),
gives each joint the blob nearest its true projection (within ``gate_px``, and only in a view
where the ground truth says that marker is visible), and triangulates the joints labelled in
both views with the project's ``core/geometry/triangulation.triangulate``. No tracking, no
prediction, no memory between frames: a joint not labelled in both views of a frame has no
estimate in that frame.

So its coverage is the share of joint-frames the detector can deliver in both views (the
coverage a tracker can hope for without predicting), and its MPJPE is the error of
triangulating the detector's centroids (the floor the labelling and tracking add to).

Frames: points are metres in the world frame (z up), like the pipeline's.
"""

import time

import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.joint_angles import JointAngleSolver
from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.evaluation import (
    FULLY_VISIBLE,
    SequenceRun,
    fully_visible_in_both,
    render_frames,
)
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.scene.synthetic import StereoFrame, SyntheticStereoScene
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.detection import DetectorConfig, detect_markers

# A blob farther than this from a joint's true projection is not that joint's marker, px.
# Fully seen markers' centroids are within ~0.1 px of it (test_scene); a half-hidden one's
# centroid moves by up to a few px and may still be accepted by the detector.
DEFAULT_GATE_PX = 3.0


def label_blobs(centres: np.ndarray, truth_pixels: np.ndarray, visible: np.ndarray,
                gate_px: float = DEFAULT_GATE_PX) -> np.ndarray:
    """Give each visible joint its blob: the nearest one within the gate, one joint per blob.

    Args:
        centres: (M, 2) detected blob centroids, pixels.
        truth_pixels: (16, 2) true projections of the joints, pixels.
        visible: (16,) bool, the marker is visible in this view (ground truth).
        gate_px: largest accepted distance between a blob and a joint's projection, pixels.

    Returns:
        (16, 2) each joint's blob centroid, pixels; NaN for a joint without one.
    """
    labelled = np.full((NUM_JOINTS, 2), np.nan)
    joints = np.flatnonzero(np.asarray(visible, dtype=bool)
                            & np.all(np.isfinite(truth_pixels), axis=1))
    if joints.size == 0 or len(centres) == 0:
        return labelled
    distance = np.linalg.norm(truth_pixels[joints, None, :] - centres[None, :, :], axis=2)
    # Nearest within the gate, but one blob for one joint: two markers a few pixels apart
    # must not both take the same centroid (a one-to-one assignment on the distances).
    rows, cols = linear_sum_assignment(np.where(distance <= gate_px, distance, 1e6))
    keep = distance[rows, cols] <= gate_px
    labelled[joints[rows[keep]]] = centres[cols[keep]]
    return labelled


def oracle_points(scene: SyntheticStereoScene, frame: StereoFrame,
                  detector: DetectorConfig | None = None,
                  gate_px: float = DEFAULT_GATE_PX) -> np.ndarray:
    """One frame's oracle joints.

    Args:
        scene: the scene the frame was rendered from (rig and its pose in the world).
        frame: the stereo pair and its ground truth.
        detector: blob detection settings (default: the trackers' default).
        gate_px: see ``label_blobs``.

    Returns:
        (16, 3) joint positions, metres, world frame; NaN rows where a joint is not labelled
        in both views (or its rays do not meet in front of the cameras).
    """
    truth = frame.truth
    left = label_blobs(detect_markers(frame.left_image, detector).centres, truth.pixels_left,
                       truth.visible_left, gate_px)
    right = label_blobs(detect_markers(frame.right_image, detector).centres,
                        truth.pixels_right, truth.visible_right, gate_px)
    points_left = triangulate(scene.rig, left, right).points
    return points_left @ scene.world_from_left.T + scene.left_position


def run_oracle(scene: SyntheticStereoScene, frames: list[StereoFrame] | None = None,
               detector: DetectorConfig | None = None,
               gate_px: float = DEFAULT_GATE_PX) -> SequenceRun:
    """The oracle over a scene (or frames already rendered from it), as a method run.

    The result has the shape of ``evaluation.run_scene``'s, so ``evaluation.score`` scores it
    the same way: points (F, 16, 3) world, NaN where not triangulated; states TRACKED where
    triangulated, else LOST (never PREDICTED). Its rotations and joint angles come from the
    project's ``JointAngleSolver`` on the true skeleton (a lost joint holds its angles, as in
    the pipeline). ``seconds_per_frame`` is detection, labelling, triangulation and the
    solver.

    Args:
        scene: the scene.
        frames: frames rendered from it (default: render them all).
        detector: blob detection settings (default: the trackers' default).
        gate_px: see ``label_blobs``.
    """
    solver = JointAngleSolver(scene.skeleton)
    truth_points, truth_rotations, truth_visible = [], [], []
    points, states, rotations, dofs, seconds = [], [], [], [], []
    for frame in (render_frames(scene) if frames is None else frames):
        started = time.perf_counter()
        estimate = oracle_points(scene, frame, detector, gate_px)
        seen = np.all(np.isfinite(estimate), axis=1)
        state = np.where(seen, TrackState.TRACKED, TrackState.LOST).astype(np.uint8)
        pose = solver.solve(estimate, state)
        seconds.append(time.perf_counter() - started)
        truth_points.append(frame.truth.joints_world)
        truth_rotations.append(frame.truth.local_rotations)
        truth_visible.append(fully_visible_in_both(frame.truth))
        points.append(estimate)
        states.append(state)
        rotations.append(pose.local_rotations)
        dofs.append(pose.dof_positions)
    return SequenceRun(np.stack(truth_points), np.stack(truth_rotations),
                       np.stack(truth_visible), np.stack(points), np.stack(states),
                       np.stack(rotations), np.stack(dofs), np.asarray(seconds), (),
                       scene.skeleton, fps=scene.fps)


def detection_by_depth(frames: list[StereoFrame], depth_edges_m: np.ndarray,
                       detector: DetectorConfig | None = None,
                       gate_px: float = DEFAULT_GATE_PX) -> tuple[np.ndarray, np.ndarray]:
    """How often the detector finds a fully visible marker, by the marker's depth.

    A marker counts in a view where at least ``evaluation.FULLY_VISIBLE`` of its blob is
    seen; it is found when a detected blob lies within ``gate_px`` of its true projection.

    Args:
        frames: rendered frames (both views of each are counted).
        depth_edges_m: (B + 1,) increasing bin edges of the depth along the left optical axis,
            metres (markers outside them are not counted).
        detector: blob detection settings (default: the trackers' default).
        gate_px: see ``label_blobs``.

    Returns:
        markers: (B,) fully visible marker-views per bin.
        found: (B,) how many of them the detector found.
    """
    edges = np.asarray(depth_edges_m, dtype=np.float64)
    markers = np.zeros(edges.size - 1, dtype=int)
    found = np.zeros(edges.size - 1, dtype=int)
    for frame in frames:
        truth = frame.truth
        bins = np.searchsorted(edges, truth.joints_left[:, 2], side='right') - 1
        counted = (bins >= 0) & (bins < edges.size - 1)
        for image, pixels, fraction in ((frame.left_image, truth.pixels_left,
                                         truth.visible_fraction_left),
                                        (frame.right_image, truth.pixels_right,
                                         truth.visible_fraction_right)):
            full = counted & (fraction >= FULLY_VISIBLE)
            centres = detect_markers(image, detector).centres
            near = np.zeros(NUM_JOINTS, dtype=bool)
            if len(centres):
                distance = np.linalg.norm(pixels[:, None, :] - centres[None, :, :], axis=2)
                near = distance.min(axis=1) <= gate_px
            np.add.at(markers, bins[full], 1)
            np.add.at(found, bins[full & near], 1)
    return markers, found
