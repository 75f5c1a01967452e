"""One frame's labels: each view's candidate blobs, and the corrections across both views.

``FrameLabeller`` assigns each view's candidates to the joints (``assignment``) as a (2, 16)
array ``assigned`` (candidate index per view and joint, -1 for none), then corrects it in
place with the functions here, in this order: the epipolar check of each joint's two blobs,
re-acquisition of limbs from the free blobs (``reacquire``), and the left/right decision
(``hypotheses``). Pixels are ideal (undistorted) unless called raw; points are in the world
frame, metres.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.capsules import hidden_by_body
from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.skeleton.assignment import (
    AssignmentConfig,
    assign_view,
    gate_radii,
    symmetric_epipolar_distance,
)
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.hypotheses import (
    FOLDS,
    LimbSwapMonitor,
    exchanged_joints,
    swap_labels,
)
from stereo_mocap.core.skeleton.initialise import InitialiseConfig, one_to_one_pairs
from stereo_mocap.core.skeleton.reacquire import BlobPoints, ReacquireConfig, reacquire_limbs
from stereo_mocap.core.skeleton.visibility import JointVisibility
from stereo_mocap.core.tracking.observation import ViewObservation

VIEW_NAMES = ('left', 'right')


@dataclass(frozen=True)
class ViewCandidates:
    """One view's candidates this frame: the tracker's joints first, then its other blobs.

    Attributes:
        raw: (M, 2) raw pixels.
        ideal: (M, 2) ideal pixels.
        lk_joint: (M,) the joint the view's LK tracker followed onto each, -1 for none.
        lk_tracked: (16,) bool, joints the view's LK tracker holds.
    """

    raw: np.ndarray
    ideal: np.ndarray
    lk_joint: np.ndarray
    lk_tracked: np.ndarray


def view_candidates(cameras: CameraViews, view: int, observation: ViewObservation,
                    warnings: list[str]) -> ViewCandidates:
    """A view's candidates from its tracker's observation; non-finite pixels are dropped."""
    tracked = observation.tracked & np.all(np.isfinite(observation.positions), axis=1)
    if np.any(observation.tracked & ~tracked):
        name = VIEW_NAMES[view]
        warnings.append(f'{name} observation has tracked joints with NaN/inf pixels: ignored '
                        f'(check the {name} tracker)')
    blobs = observation.blobs[np.all(np.isfinite(observation.blobs), axis=1)]
    joints = np.flatnonzero(tracked)
    raw = np.concatenate([observation.positions[joints], blobs])
    lk_joint = np.concatenate([joints, np.full(len(blobs), -1)]).astype(np.intp)
    return ViewCandidates(raw, cameras.ideal_pixels(view, raw), lk_joint, tracked)


def two_view_markers(cameras: CameraViews, data: list[ViewCandidates],
                     assigned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The joints with a marker in both views (K,) and those markers triangulated (K, 3)."""
    both = np.flatnonzero((assigned[0] >= 0) & (assigned[1] >= 0))
    return both, cameras.triangulate(data[0].ideal[assigned[0, both]],
                                     data[1].ideal[assigned[1, both]])


def check_epipolar(fundamental: np.ndarray, data: list[ViewCandidates], assigned: np.ndarray,
                   costs: np.ndarray, tolerance_px: float) -> None:
    """Drop the worse view of a joint whose two blobs are off each other's epipolar lines.

    The worse view is the one with the higher assignment cost (``costs``, (2, 16)); off means
    more than ``tolerance_px`` (``fundamental``: F for ideal pixels).
    """
    both = np.flatnonzero((assigned[0] >= 0) & (assigned[1] >= 0))
    if both.size == 0:
        return
    residual = symmetric_epipolar_distance(fundamental, data[0].ideal[assigned[0, both]],
                                           data[1].ideal[assigned[1, both]])
    for j in both[~(residual <= tolerance_px)]:
        assigned[0 if costs[0, j] >= costs[1, j] else 1, j] = -1


def reacquire(rig: StereoRig, cameras: CameraViews, data: list[ViewCandidates],
              assigned: np.ndarray, root_points: np.ndarray, bone_lengths: np.ndarray,
              pairing: InitialiseConfig, config: ReacquireConfig) -> list[int]:
    """Re-label limbs from blobs no joint took (``reacquire``); returns the changed joints.

    "Free" here means not part of a two-view marker: the blob of a joint seen in one view
    only is offered too (a limb drifting in depth keeps its blob in one view and loses the
    other view's, which the wrong depth projects away from).

    Args:
        rig: the stereo pair (for pairing the free blobs under the epipolar constraint).
        cameras: the same cameras in the world frame.
        data: both views' candidates.
        assigned: (2, 16) the labels, changed in place.
        root_points: (16, 3) where each joint is predicted (limb roots come from here).
        bone_lengths: (16,) the person's segment lengths, metres.
        pairing: the epipolar pairing's tunables.
        config: re-acquisition's tunables.
    """
    both, markers = two_view_markers(cameras, data, assigned)
    free = [np.setdiff1d(np.arange(len(data[v].raw)), assigned[v, both]) for v in range(2)]
    pairs = np.zeros((0, 2), dtype=int)
    if free[0].size and free[1].size:
        pairs = one_to_one_pairs(rig, data[0].raw[free[0]], data[1].raw[free[1]], pairing)
    if len(pairs) == 0:
        return []
    left, right = free[0][pairs[:, 0]], free[1][pairs[:, 1]]
    free_points = BlobPoints(cameras.triangulate(data[0].ideal[left], data[1].ideal[right]),
                             left, right)
    labelled = BlobPoints(markers, assigned[0, both], assigned[1, both])
    current = {int(j): row for row, j in enumerate(both)}
    changes = reacquire_limbs(root_points, current, labelled, free_points, bone_lengths, config)
    for joint in changes:
        assigned[:, joint] = -1
    for joint, row in changes.items():
        if row is None:
            continue
        source, k = (labelled, row) if row < len(both) else (free_points, row - len(both))
        for v, blob in enumerate((source.left[k], source.right[k])):
            assigned[v][assigned[v] == blob] = -1      # a one-view joint gives it up
            assigned[v, joint] = blob
    return sorted(changes)


def decide_left_right(monitor: LimbSwapMonitor, cameras: CameraViews,
                      data: list[ViewCandidates], assigned: np.ndarray,
                      predicted_positions: np.ndarray, bone_lengths: np.ndarray,
                      warnings: list[str]) -> list[int]:
    """Exchange labels (in place) where the evidence says so (``hypotheses``).

    A left/right pair's chains, or a folded limb's middle and end. Returns the joints whose
    labels moved.
    """
    measured = np.full((NUM_JOINTS, 3), np.nan)
    both, markers = two_view_markers(cameras, data, assigned)
    measured[both] = markers
    roots = np.where(np.isfinite(measured), measured, predicted_positions)
    changed = []
    for name in monitor.update(roots, measured, bone_lengths):
        swap_labels(assigned, name)
        changed += exchanged_joints(name)
        warnings.append(f'the {name} was labelled folded: its middle and end labels exchanged'
                        if name in FOLDS else
                        f'left and right {name} were labelled the wrong way round: labels '
                        f'swapped')
    return changed


class FrameLabeller:
    """Labels a tracked frame's candidates from the predicted pose, in both views.

    Args:
        rig: the stereo pair (epipolar pairing of free blobs).
        assignment, pairing, reacquisition: the tunables of each step.
        monitor: the left/right evidence, kept across frames.
        min_depth_m: a joint closer to a camera than this takes no blob in that view, metres.
    """

    def __init__(self, rig: StereoRig, assignment: AssignmentConfig, pairing: InitialiseConfig,
                 reacquisition: ReacquireConfig, monitor: LimbSwapMonitor, min_depth_m: float):
        self.rig, self.monitor = rig, monitor
        self._configs = (assignment, pairing, reacquisition)
        self._min_depth_m = min_depth_m
        self.fundamental = rig.fundamental_matrix    # (3, 3) for ideal pixels of both views

    def label(self, stamp_s: float, cameras: CameraViews, data: list[ViewCandidates],
              positions: np.ndarray, fitted_pixels: np.ndarray, visibility: JointVisibility,
              radii: np.ndarray, bone_lengths: np.ndarray,
              warnings: list[str]) -> tuple[np.ndarray, list[int]]:
        """Assign and correct one frame's labels.

        Args:
            stamp_s: the pair's stamp, seconds.
            cameras: the rig's cameras in the world frame (the frame ``positions`` is in).
            data: both views' candidates.
            positions: (16, 3) the predicted joints, metres, world frame.
            fitted_pixels: (2, 16, 2) the last fit's joints, ideal pixels (gates grow with
                the predicted image motion from there).
            visibility: when each joint was last seen; records what the body hides.
            radii: (16,) the body capsules' radii, metres (predicted self-occlusion).
            bone_lengths: (16,) the person's segment lengths, metres.
            warnings: the frame's warnings, appended to.

        Returns:
            (2, 16) ``assigned``, and the joints whose labels re-acquisition or the
            left/right decision moved away from the prediction.
        """
        assignment, pairing, reacquisition = self._configs
        pixels, depth = cameras.project(positions)
        assigned = np.full((2, NUM_JOINTS), -1, dtype=np.intp)
        costs = np.full((2, NUM_JOINTS), np.inf)
        visibility.start_frame()
        for v in range(2):
            motion = np.linalg.norm(pixels[v] - fitted_pixels[v], axis=1)
            gates = gate_radii(motion, stamp_s - visibility.last_seen[v], assignment)
            occluded = visibility.hidden_in_view(
                v, hidden_by_body(cameras.centres[v], positions, radii))
            result = assign_view(pixels[v], gates, data[v].ideal, data[v].lk_joint,
                                 depth[v] > self._min_depth_m, occluded, assignment)
            assigned[v], costs[v] = result.candidate, result.cost
        check_epipolar(self.fundamental, data, assigned, costs,
                       assignment.epipolar_tolerance_px)
        changed = reacquire(self.rig, cameras, data, assigned, positions, bone_lengths,
                            pairing, reacquisition)
        changed += decide_left_right(self.monitor, cameras, data, assigned, positions,
                                     bone_lengths, warnings)
        return assigned, changed
