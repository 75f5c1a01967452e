"""Re-acquisition of a limb from blobs nobody took, checked by its bone lengths.

This is the paper's "match predicted and newly reconstructed points", done with the skeleton.
Gating only finds a marker near where the model expects it. When a limb went wrong (a fast
swing the prediction missed, a forearm folded the mirror way in depth, a wrist that took its
elbow's blob), its markers sit outside the gates, unclaimed in both views. So, each frame, the
blobs no joint took are paired between the views under the epipolar constraint and
triangulated; then for every limb (shoulder or hip, elbow or knee, wrist or ankle) whose
middle or end joint lacks a two-view marker, every way of giving the middle and end joints
either their current two-view marker or one of these free points is scored by the limb's bone
lengths from its root. The best choice that explains more of the limb than the current labels,
within ``bone_tolerance``, replaces them.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_INDEX
from stereo_mocap.core.tunables import tunable

J = JOINT_INDEX
# (root, middle, end) of each limb.
LIMBS = tuple((J[f'{s}_{a}'], J[f'{s}_{b}'], J[f'{s}_{c}'])
              for s in 'rl' for a, b, c in (('shoulder', 'elbow', 'wrist'),
                                            ('hip', 'knee', 'ankle')))


@dataclass(frozen=True)
class ReacquireConfig:
    """Tunables of re-acquisition.

    Attributes:
        bone_tolerance: largest relative bone-length error of an accepted choice.
        max_root_distance_m: free points farther than this from every limb root are no
            candidates (ghosts, another person), metres.
        prediction_scale_m: distance from the prediction that costs as much as a bone off
            by the whole tolerance, metres.
    """

    bone_tolerance: float = tunable(
        0.1, 'largest relative bone-length error of an accepted choice')
    max_root_distance_m: float = tunable(
        1.2, 'free points farther than this from every limb root are no candidates (ghosts, '
        'another person)', 'm')
    prediction_scale_m: float = tunable(
        0.3, 'distance from the prediction that costs as much as a bone off by the whole '
        'tolerance', 'm')


@dataclass(frozen=True)
class BlobPoints:
    """Triangulated pairs of blobs (one blob of each view).

    Attributes:
        points: (K, 3) metres, world frame.
        left, right: (K,) candidate index of each point's blob in each view.
    """

    points: np.ndarray
    left: np.ndarray
    right: np.ndarray


def _limb_error(origin, mid, tip, lengths) -> tuple[int, float]:
    """(joints explained, worst relative bone error) of a limb's middle and end points."""
    errors = []
    if mid is not None:
        errors.append(abs(np.linalg.norm(mid - origin) - lengths[0]) / lengths[0])
        if tip is not None:
            errors.append(abs(np.linalg.norm(tip - mid) - lengths[1]) / lengths[1])
    return len(errors), (max(errors) if errors else 0.0)


def reacquire_limbs(predicted: np.ndarray, current: dict[int, int], labelled: BlobPoints,
                    free: BlobPoints, bone_lengths: np.ndarray,
                    config: ReacquireConfig) -> dict[int, int | None]:
    """Choose two-view markers for the limbs' middle and end joints.

    Args:
        predicted: (16, 3) where each joint is predicted, metres, world (the limb roots are
            taken from here).
        current: joint -> row of ``labelled``, the joints that have a two-view marker now.
        labelled: the two-view markers of the labelled joints, triangulated.
        free: the free blob pairs, triangulated.
        bone_lengths: (16,) the person's segment lengths, metres (entry j: parent to j).
        config: tunables.

    Returns:
        joint -> row of ``free`` (offset by ``len(labelled.points)``) or of ``labelled``, or
        None (the joint gives up its marker), for every joint whose labels change.
    """
    changes: dict[int, int | None] = {}
    pool = np.concatenate([labelled.points, free.points])
    offset = labelled.points.shape[0]
    used = set()
    for root, middle, end in LIMBS:
        origin = predicted[root]
        if not np.all(np.isfinite(origin)):
            continue
        lengths = (bone_lengths[middle], bone_lengths[end])
        mine = [current[j] for j in (middle, end) if j in current]
        now_mid, now_end = current.get(middle), current.get(end)
        checked, now_error = _limb_error(
            origin, None if now_mid is None else pool[now_mid],
            None if now_end is None or now_mid is None else pool[now_end], lengths)
        wrong_now = checked > 0 and now_error > config.bone_tolerance
        if len(mine) == 2 and not wrong_now:
            continue      # the limb is whole and right
        near = np.linalg.norm(free.points - origin, axis=1) <= config.max_root_distance_m
        options = mine + [offset + k for k in np.flatnonzero(near) if offset + k not in used]
        best = None
        for a in options:
            for b in [None] + options:
                if b == a:
                    continue
                count = 1 + (b is not None)
                # More of the limb labelled, or as much but with the right bone lengths.
                if count < len(mine) or (count == len(mine) and not wrong_now):
                    continue
                _, error = _limb_error(origin, pool[a], None if b is None else pool[b],
                                       lengths)
                if error > config.bone_tolerance:
                    continue
                # Between equally complete choices: the right bone lengths and nearness to
                # the prediction (a folded arm with elbow and wrist exchanged has its bones
                # too, but not where the arm was going).
                surprise = np.linalg.norm(pool[a] - predicted[middle])
                if b is not None:
                    surprise += np.linalg.norm(pool[b] - predicted[end])
                score = (count, -(error / config.bone_tolerance
                                  + surprise / config.prediction_scale_m))
                if best is None or score > best[0]:
                    best = (score, a, b)
        if best is None:
            continue
        _, a, b = best
        for joint, row in ((middle, a), (end, b)):
            if current.get(joint) != row:
                changes[joint] = row
            if row is not None:
                used.add(row)
    return changes
