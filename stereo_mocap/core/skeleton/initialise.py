"""Start (or restart) tracking from unlabelled blobs: pair, triangulate, label, pose.

1. Every blob of the left view is paired one-to-one with a blob of the right view under the
   epipolar constraint, preferring depths near the candidates' median (the person is compact
   in depth; a wrong pairing of two markers on one image row is not).
2. The pairs are triangulated and labelled against the skeleton in the start pose
   (``core.labelling.label_candidates``: upright, facing the rig, arms away from the torso).
3. The labelled points give a first pose through the joint-angle solver (pelvis and chest as
   rigid bodies, limbs from their bend planes); the tracker then refines it in image space.
"""

from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.joint_angles import JointAngleSolver
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.geometry.epipolar import match_candidates
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.labelling import label_candidates
from stereo_mocap.core.skeleton.fit import BodyPose
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tunables import tunable


@dataclass(frozen=True)
class InitialiseConfig:
    """Tunables of the initialisation.

    Attributes:
        epipolar_tolerance_px: largest symmetric epipolar distance of a pair, pixels.
        max_reprojection_px: largest reprojection error of a triangulated pair, pixels.
        body_depth_m: a pair this far in depth from the median is no candidate, metres.
        min_depth_m, max_depth_m: accepted depth range, metres.
        min_pairs: fewer matched pairs than this is not enough to label.
    """

    epipolar_tolerance_px: float = tunable(
        2.0, 'largest symmetric epipolar distance of a pair', 'px')
    max_reprojection_px: float = tunable(
        2.0, 'largest reprojection error of a triangulated pair', 'px')
    body_depth_m: float = tunable(
        0.8, 'a pair this far in depth from the median is no candidate', 'm')
    min_depth_m: float = tunable(0.5, 'accepted depth range', 'm')
    max_depth_m: float = tunable(15.0, 'accepted depth range', 'm')
    min_pairs: int = tunable(10, 'fewer matched pairs than this is not enough to label')


@dataclass(frozen=True)
class Initialisation:
    """A labelled start.

    Attributes:
        ok: whether labelling succeeded.
        pose: the first pose (None unless ok).
        points: (16, 3) the labelled points, metres, world (NaN where not found).
        left_index, right_index: (16,) the blob (row of the given blob arrays) of each
            labelled joint in each view, -1 where not labelled.
        problems: why not, when not ok.
        skeleton: the skeleton the pose was computed for (the given one, scaled to the
            labelled body's size when asked to fit the scale).
    """

    ok: bool
    pose: BodyPose | None
    points: np.ndarray
    left_index: np.ndarray
    right_index: np.ndarray
    problems: list[str] = field(default_factory=list)
    skeleton: Skeleton | None = None


def one_to_one_pairs(rig: StereoRig, left_blobs: np.ndarray, right_blobs: np.ndarray,
                     config: InitialiseConfig) -> np.ndarray:
    """(K, 2) left/right blob indices paired one-to-one under the epipolar constraint."""
    if left_blobs.shape[0] == 0 or right_blobs.shape[0] == 0:
        return np.zeros((0, 2), dtype=int)
    candidates = match_candidates(rig, left_blobs, right_blobs, config.epipolar_tolerance_px,
                                  config.min_depth_m, config.max_depth_m)
    if len(candidates) == 0:
        return np.zeros((0, 2), dtype=int)
    depth_offset = np.abs(candidates.depth_m - float(np.median(candidates.depth_m)))
    near = depth_offset <= config.body_depth_m
    cost = np.full((left_blobs.shape[0], right_blobs.shape[0]), 1e6)
    pair_cost = candidates.residual_px / config.epipolar_tolerance_px + depth_offset / 0.5
    np.minimum.at(cost, (candidates.left_index[near], candidates.right_index[near]),
                  pair_cost[near])
    rows, cols = linear_sum_assignment(cost)
    keep = cost[rows, cols] < 1e6
    return np.stack([rows[keep], cols[keep]], axis=1)


def initialise(rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray],
               left_blobs: np.ndarray, right_blobs: np.ndarray, skeleton: Skeleton,
               fit_scale: bool, config: InitialiseConfig) -> Initialisation:
    """Label the blobs of one stereo pair and pose the skeleton on them.

    Args:
        rig: the stereo pair.
        world_from_left: rotation (3, 3) and position (3,) of the left optical frame in the
            world (z up).
        left_blobs: (N, 2) every blob of the left view, raw pixels.
        right_blobs: (M, 2) every blob of the right view, raw pixels.
        skeleton: the person (or the prior) to label against.
        fit_scale: let the labelling estimate the body's size (no calibration yet).
        config: tunables.
    """
    rotation, position = world_from_left
    none = np.full(NUM_JOINTS, -1, dtype=np.intp)
    empty = np.full((NUM_JOINTS, 3), np.nan)
    pairs = one_to_one_pairs(rig, left_blobs, right_blobs, config)
    if len(pairs) < config.min_pairs:
        return Initialisation(False, None, empty, none, none, [
            f'only {len(pairs)} markers were matched between the views ({len(left_blobs)} '
            f'blobs left, {len(right_blobs)} right; labelling needs at least '
            f'{config.min_pairs}): check that the whole person is in both images, the marker '
            f'detection threshold, and the calibration'])
    tri = triangulate(rig, left_blobs[pairs[:, 0]], right_blobs[pairs[:, 1]])
    good = tri.valid & (tri.reprojection_error_px <= config.max_reprojection_px)
    rows = np.flatnonzero(good)
    world = tri.points[rows] @ rotation.T + position
    view = rotation[:, 2]
    labelling = (label_candidates(world, view, body_height_m=None) if fit_scale
                 else label_candidates(world, view, skeleton=skeleton))
    if not labelling.ok:
        return Initialisation(False, None, empty, none, none, list(labelling.problems))
    labels = _completed(labelling.candidate_index, world)
    assigned = labels >= 0
    chosen = rows[labels[assigned]]
    points = empty.copy()
    points[assigned] = world[labels[assigned]]
    left_index, right_index = none.copy(), none.copy()
    left_index[assigned] = pairs[chosen, 0]
    right_index[assigned] = pairs[chosen, 1]
    states = np.where(assigned, TrackState.TRACKED, TrackState.LOST).astype(np.uint8)
    scale = (labelling.height_m / _default_height(skeleton)
             if fit_scale and np.isfinite(labelling.height_m) else 1.0)
    scaled = _scaled(skeleton, scale)
    pose = JointAngleSolver(scaled).solve(points, states)
    return Initialisation(True, BodyPose(np.array(pose.root_position),
                                         np.array(pose.local_rotations[0]),
                                         np.array(pose.dof_positions)),
                          points, left_index, right_index, list(labelling.problems), scaled)


def _completed(labels: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Labels with joints the labelling left out taken from the spare candidates.

    The labelling's template is built for our marker convention and refuses what does not
    fit it; real marker sets differ: a head marker anywhere from the base of the skull (the
    CMU skeletons' Head joint, 9 cm above their neck) to the crown, a pelvis marker up to
    20 cm above the hip line (the CMU Hips joint of a small subject). In the start pose each
    of these joints has a place a spare candidate can be checked against: the head above the
    neck, the pelvis above the middle of the hips, an ankle below its knee. A joint is taken
    only when exactly one spare candidate fits.
    """
    out = labels.copy()
    for joint, anchor, rule in _COMPLETIONS:
        anchors = [JOINT_INDEX[a] for a in anchor]
        if out[JOINT_INDEX[joint]] >= 0 or np.any(out[anchors] < 0):
            continue
        spare = np.setdiff1d(np.arange(len(world)), out[out >= 0])
        if spare.size == 0:
            continue
        offset = world[spare] - world[out[anchors]].mean(axis=0)
        low, high, sideways = rule
        fits = ((offset[:, 2] >= low) & (offset[:, 2] <= high)
                & (np.linalg.norm(offset[:, :2], axis=1) <= sideways))
        if np.count_nonzero(fits) == 1:
            out[JOINT_INDEX[joint]] = spare[fits][0]
    return out


# (joint, the labelled joints it is placed from, (lowest, highest height above their
# centre, largest horizontal offset from it), metres) for the start pose.
_COMPLETIONS = (
    ('head', ('neck',), (0.04, 0.3, 0.15)),
    ('pelvis', ('r_hip', 'l_hip'), (0.0, 0.3, 0.12)),
    ('r_ankle', ('r_knee',), (-0.6, -0.25, 0.3)),
    ('l_ankle', ('l_knee',), (-0.6, -0.25, 0.3)),
)


def _default_height(skeleton: Skeleton) -> float:
    """The body height whose default proportions have this skeleton's leg length."""
    unit = Skeleton.from_height(1.0)
    return float(skeleton.pelvis_height / unit.pelvis_height)


def _scaled(skeleton: Skeleton, scale: float) -> Skeleton:
    return Skeleton(offsets=np.asarray(skeleton.offsets) * scale,
                    pelvis_height=skeleton.pelvis_height * scale)
