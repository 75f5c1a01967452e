"""Accuracy metrics against ground truth.

Joint position error, joint-angle error, tracking states, coverage, left/right swaps,
re-acquisition latency and the longest stretch of frames with everything lost.

Arrays follow ``JOINT_NAMES`` order; F is the number of frames.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, SEGMENTS, Skeleton
from stereo_mocap.core.states import TrackState

# Joints whose rotation moves a child: the ones a joint angle is defined for.
NON_LEAF_JOINTS = tuple(sorted({p for p in PARENTS if p >= 0}))
# (left, right) index pairs of mirrored joints.
MIRROR_PAIRS = tuple((JOINT_INDEX[name], JOINT_INDEX['r_' + name[2:]])
                     for name in JOINT_NAMES if name.startswith('l_'))


def position_errors_mm(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(F, 16) Euclidean joint position errors in millimetres (NaN where the estimate is NaN).

    Args:
        estimated: (F, 16, 3) metres.
        truth: (F, 16, 3) metres, same frame as ``estimated``.
    """
    return 1000.0 * np.linalg.norm(np.asarray(estimated) - np.asarray(truth), axis=-1)


def rotation_angle_errors_deg(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(F, 16) geodesic angle between estimated and true rotations, degrees.

    Args:
        estimated: (F, 16, 3, 3) rotation matrices.
        truth: (F, 16, 3, 3) rotation matrices.
    """
    relative = np.swapaxes(np.asarray(truth), -1, -2) @ np.asarray(estimated)
    cosine = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def swing_angle_errors_deg(estimated: np.ndarray, truth: np.ndarray,
                           directions: np.ndarray) -> np.ndarray:
    """(F, 16) angle between where estimated and true rotations send a direction, degrees.

    This is the error of a rotation without its twist about ``directions``: what markers can
    observe of a joint whose only child lies on that axis (a straight limb, the neck).

    Args:
        estimated: (F, 16, 3, 3) rotation matrices.
        truth: (F, 16, 3, 3) rotation matrices.
        directions: (16, 3) unit vectors in each joint's own frame (e.g. its child's rest
            direction).
    """
    a = np.einsum('fjik,jk->fji', np.asarray(estimated), directions)
    b = np.einsum('fjik,jk->fji', np.asarray(truth), directions)
    cosine = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def observable_rotation_errors_deg(estimated: np.ndarray, truth: np.ndarray,
                                   skeleton: Skeleton,
                                   min_bend_rad: float = np.radians(10.0)) -> np.ndarray:
    """(F, 16) local rotation errors, degrees, counting only what the markers can observe.

    A single-child joint's twist about its child segment is invisible to point markers
    unless the next segment bends out of line: then the full (geodesic) error counts.
    Otherwise, for the neck always (the head is one marker) and for a shoulder or hip whose
    true elbow or knee bend is below ``min_bend_rad``, only the swing of the child segment
    counts. Multi-child joints (pelvis, chest) and hinges count in full.

    Args:
        estimated: (F, 16, 3, 3) estimated local rotations.
        truth: (F, 16, 3, 3) true local rotations.
        skeleton: the true skeleton (its rest offsets give each joint's child direction).
        min_bend_rad: the bend below which a limb counts as straight.
    """
    errors = rotation_angle_errors_deg(estimated, truth)
    children = {parent: [c for p, c in SEGMENTS if p == parent] for parent, _ in SEGMENTS}
    directions = np.zeros((len(JOINT_NAMES), 3))
    for joint, kids in children.items():
        if len(kids) == 1:
            offset = skeleton.offsets[kids[0]]
            directions[joint] = offset / np.linalg.norm(offset)
    swing = swing_angle_errors_deg(estimated, truth, np.where(
        np.linalg.norm(directions, axis=1, keepdims=True) > 0, directions, [[1.0, 0, 0]]))
    neck = JOINT_INDEX['neck']
    errors[:, neck] = swing[:, neck]
    for limb_root, hinge in (('r_shoulder', 'r_elbow'), ('l_shoulder', 'l_elbow'),
                             ('r_hip', 'r_knee'), ('l_hip', 'l_knee')):
        root = JOINT_INDEX[limb_root]
        hinge_trace = np.trace(truth[:, JOINT_INDEX[hinge]], axis1=-2, axis2=-1)
        straight = np.arccos(np.clip((hinge_trace - 1.0) / 2.0, -1.0, 1.0)) < min_bend_rad
        errors[straight, root] = swing[straight, root]
    return errors


def count_swaps(estimated: np.ndarray, truth: np.ndarray) -> int:
    """Number of left/right swap events.

    A pair (l_x, r_x) is swapped in a frame when the estimates are nearer to each other's
    true positions than to their own; each run of swapped frames counts once.

    Args:
        estimated: (F, 16, 3) metres (NaN rows are never swapped).
        truth: (F, 16, 3) metres.
    """
    estimated, truth = np.asarray(estimated), np.asarray(truth)
    events = 0
    for left, right in MIRROR_PAIRS:
        own = (np.linalg.norm(estimated[:, left] - truth[:, left], axis=-1)
               + np.linalg.norm(estimated[:, right] - truth[:, right], axis=-1))
        crossed = (np.linalg.norm(estimated[:, left] - truth[:, right], axis=-1)
                   + np.linalg.norm(estimated[:, right] - truth[:, left], axis=-1))
        with np.errstate(invalid='ignore'):
            swapped = crossed < own
        if swapped.size:
            events += int(swapped[0]) + int(np.count_nonzero(swapped[1:] & ~swapped[:-1]))
    return events


def reacquisition_delays(visible: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Frames from a marker's reappearance to its state being TRACKED again.

    A reappearance is a frame where the marker is visible after at least one hidden frame.
    The delay is counted from that frame (0 = TRACKED in the very frame it reappears); a
    marker that hides again before being re-acquired counts its delay up to that point.

    Args:
        visible: (F, 16) bool ground-truth visibility (e.g. seen in both views).
        states: (F, 16) ``TrackState`` values of the estimate.

    Returns:
        (K,) int delays, one per reappearance event.
    """
    visible = np.asarray(visible, dtype=bool)
    tracked = np.asarray(states) == TrackState.TRACKED
    delays = []
    for j in range(visible.shape[1]):
        for t in np.flatnonzero(visible[1:, j] & ~visible[:-1, j]) + 1:
            delay = 0
            while t + delay < visible.shape[0] and visible[t + delay, j] \
                    and not tracked[t + delay, j]:
                delay += 1
            delays.append(delay)
    return np.asarray(delays, dtype=int)


@dataclass(frozen=True)
class StateShares:
    """Percent of joint-frames in each tracking state."""

    tracked: float
    predicted: float
    lost: float


def state_shares(states: np.ndarray) -> StateShares:
    """Shares (percent) of TRACKED / PREDICTED / LOST over an (F, 16) array of states."""
    states = np.asarray(states)
    total = max(states.size, 1)
    return StateShares(
        tracked=100.0 * np.count_nonzero(states == TrackState.TRACKED) / total,
        predicted=100.0 * np.count_nonzero(states == TrackState.PREDICTED) / total,
        lost=100.0 * np.count_nonzero(states == TrackState.LOST) / total)



def coverage_pct(points: np.ndarray, states: np.ndarray) -> float:
    """Share of joint-frames with an estimate (TRACKED or PREDICTED, finite), percent.

    Args:
        points: (F, 16, 3) estimated joint positions, metres (NaN where there is none).
        states: (F, 16) ``TrackState`` values.
    """
    states = np.asarray(states)
    estimated = (states != TrackState.LOST) & np.all(np.isfinite(points), axis=-1)
    return 100.0 * np.count_nonzero(estimated) / max(states.size, 1)


def mean_error_mm(errors_mm: np.ndarray, states: np.ndarray, state: TrackState) -> float:
    """Mean of the finite joint position errors of the joint-frames in one state, mm.

    Args:
        errors_mm: (F, 16) position errors, millimetres (``position_errors_mm``).
        states: (F, 16) ``TrackState`` values.
        state: which joint-frames to average (e.g. TRACKED or PREDICTED).

    Returns:
        The mean, or NaN when no joint-frame is in that state with a finite error.
    """
    errors_mm = np.asarray(errors_mm)
    chosen = errors_mm[(np.asarray(states) == state) & np.isfinite(errors_mm)]
    return float(chosen.mean()) if chosen.size else float('nan')


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of consecutive True values in a (F,) bool array."""
    flags = np.asarray(flags, dtype=bool)
    if not flags.any():
        return 0
    # Run boundaries from the differences of the padded 0/1 sequence.
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return int(np.max(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)))


def longest_all_lost_run(states: np.ndarray) -> int:
    """Longest run of frames in which all 16 joints are LOST, frames.

    Args:
        states: (F, 16) ``TrackState`` values.
    """
    states = np.asarray(states)
    return longest_run(np.all(states == TrackState.LOST, axis=1)) if states.size else 0
