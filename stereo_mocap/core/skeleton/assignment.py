"""Gating and assignment: which blob of a view is which joint, or none (occluded).

The model owns the labels. Each frame the predicted joints are projected into a view and every
blob that view detected (the ones its LK tracker follows and the unclaimed ones alike) is a
candidate. A joint may take a blob inside its gate, a circle about its prediction whose radius
grows with the joint's image speed and the time since it was last seen; the joint-to-blob
costs are the squared distances in gate radii, and each joint also has a null column, the
"occluded" option, at cost ``null_cost``: a blob at the edge of the gate is worth no more
than declaring the marker hidden. A blob the view's LK tracker followed as that joint is
strong evidence (pyramidal LK follows a fast limb that a constant-velocity prediction misses,
and its forward-backward check refuses slides): it may lie up to ``lk_gate_px`` from the
prediction and costs a fraction of a gate-edge blob, so a fast wrist keeps its own blob rather
than taking its elbow's. A wrong LK track is caught after the fit, as an outlier. The
minimum-cost assignment (Hungarian, ``core.assignment``) then labels the view.

Across the two views, a joint assigned in both must satisfy the epipolar constraint; when it
does not, the view whose blob is farther from the prediction (in gate radii) gives it up.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import tunable

_BIG = 1e6


@dataclass(frozen=True)
class AssignmentConfig:
    """Tunables of gating and assignment (pixels are ideal, undistorted pixels).

    Attributes:
        min_gate_px: gate radius of a joint seen in the last frame and not moving, pixels.
        max_gate_px: largest gate radius, pixels.
        speed_gate_factor: the gate grows by this share of the joint's predicted image
            motion over the frame (the prediction's error grows with speed).
        unseen_gate_px_per_s: the gate grows this much per second the joint went unseen.
        lk_cost_factor: cost of a blob the view's LK tracker followed as the joint, at the
            edge of the joint's normal gate (in units of a gate-edge blob's cost).
        lk_gate_px: such a blob may lie this far from the prediction, pixels.
        null_cost: cost of declaring a joint's marker hidden in a view (1 = a blob on the
            gate's edge).
        occluded_null_cost: the same for a joint the body's capsules are predicted to hide
            in that view: a hidden joint's prediction often lies on a visible marker in
            front of it (an arm behind the body), which it must not take.
        epipolar_tolerance_px: largest symmetric epipolar distance of a joint's two blobs.
    """

    min_gate_px: float = tunable(
        10.0, 'gate radius of a joint seen in the last frame and not moving', 'px')
    max_gate_px: float = tunable(60.0, 'largest gate radius', 'px')
    speed_gate_factor: float = tunable(
        0.5, "the gate grows by this share of the joint's predicted image motion over the frame "
        "(the prediction's error grows with speed)")
    unseen_gate_px_per_s: float = tunable(
        60.0, 'the gate grows this much per second the joint went unseen')
    lk_cost_factor: float = tunable(
        0.2, "cost of a blob the view's LK tracker followed as the joint, at the edge of the "
        "joint's normal gate (in units of a gate-edge blob's cost)")
    lk_gate_px: float = tunable(80.0, 'such a blob may lie this far from the prediction', 'px')
    null_cost: float = tunable(
        1.0, "cost of declaring a joint's marker hidden in a view (1 = a blob on the gate's edge)")
    occluded_null_cost: float = tunable(
        0.05, "the same for a joint the body's capsules are predicted to hide in that view: a "
        "hidden joint's prediction often lies on a visible marker in front of it (an arm behind "
        'the body), which it must not take')
    epipolar_tolerance_px: float = tunable(
        3.0, "largest symmetric epipolar distance of a joint's two blobs")

    def __post_init__(self):
        for name in ('min_gate_px', 'max_gate_px', 'lk_cost_factor', 'lk_gate_px',
                     'null_cost', 'epipolar_tolerance_px'):
            if not getattr(self, name) > 0:
                raise StereoMocapError(f'assignment parameter {name} must be positive')
        if self.max_gate_px < self.min_gate_px:
            raise StereoMocapError('max_gate_px must be at least min_gate_px')


def gate_radii(image_motion_px: np.ndarray, unseen_s: np.ndarray,
               config: AssignmentConfig) -> np.ndarray:
    """(16,) gate radius of each joint, pixels.

    Args:
        image_motion_px: (16,) predicted image motion of each joint over this frame, pixels.
        unseen_s: (16,) time since the joint was last assigned in this view, seconds.
        config: tunables.
    """
    radius = (config.min_gate_px + config.speed_gate_factor * np.nan_to_num(image_motion_px)
              + config.unseen_gate_px_per_s * np.minimum(unseen_s, 10.0))
    return np.clip(radius, config.min_gate_px, config.max_gate_px)


@dataclass(frozen=True)
class ViewAssignment:
    """One view's labels.

    Attributes:
        candidate: (16,) index into the view's candidates, -1 where the joint is hidden.
        cost: (16,) the assignment cost of each joint (``null_cost`` where hidden).
    """

    candidate: np.ndarray
    cost: np.ndarray


def assign_view(predicted: np.ndarray, gates: np.ndarray, candidates: np.ndarray,
                lk_joint: np.ndarray, usable: np.ndarray, occluded: np.ndarray,
                config: AssignmentConfig) -> ViewAssignment:
    """Label one view's candidates with the joints, or declare joints hidden.

    Args:
        predicted: (16, 2) predicted joint pixels (NaN: the joint cannot be seen).
        gates: (16,) gate radii, pixels.
        candidates: (M, 2) the view's blobs, pixels.
        lk_joint: (M,) the joint the view's LK tracker followed onto each blob, -1 for none.
        usable: (16,) bool, joints that may be assigned at all.
        occluded: (16,) bool, joints the body is predicted to hide in this view.
        config: tunables.
    """
    m = candidates.shape[0]
    candidate = np.full(NUM_JOINTS, -1, dtype=np.intp)
    cost_out = np.full(NUM_JOINTS, config.null_cost)
    rows = np.flatnonzero(usable & np.all(np.isfinite(predicted), axis=1))
    if m == 0 or rows.size == 0:
        return ViewAssignment(candidate, cost_out)
    distance = np.linalg.norm(predicted[rows, None, :] - candidates[None, :, :], axis=2)
    normalised = np.square(distance / gates[rows, None])
    by_lk = lk_joint[None, :] == rows[:, None]
    inside = np.where(by_lk, distance <= config.lk_gate_px, normalised <= 1.0)
    lk_cost = config.lk_cost_factor * np.minimum(normalised, 1.0 / config.lk_cost_factor)
    cost = np.where(inside, np.where(by_lk, lk_cost, normalised), _BIG)
    # Null columns: joint r may take "hidden" (its own column) at null_cost.
    null = np.full((rows.size, rows.size), _BIG)
    null[np.diag_indices(rows.size)] = np.where(occluded[rows], config.occluded_null_cost,
                                                config.null_cost)
    full = np.concatenate([cost, null], axis=1)
    r, c = linear_sum_assignment(full)
    for row, col in zip(r, c, strict=True):
        if col < m and full[row, col] < _BIG:
            candidate[rows[row]] = col
        cost_out[rows[row]] = min(full[row, col], config.null_cost)
    return ViewAssignment(candidate, cost_out)


def symmetric_epipolar_distance(fundamental: np.ndarray, left: np.ndarray,
                                right: np.ndarray) -> np.ndarray:
    """(N,) mean distance (pixels) of each pair's points to the other's epipolar line.

    Args:
        fundamental: (3, 3) F with ``p_r^T F p_l = 0`` for ideal pixels.
        left: (N, 2) left ideal pixels.
        right: (N, 2) right ideal pixels, row i paired with ``left`` row i.
    """
    ones = np.ones((left.shape[0], 1))
    pl = np.concatenate([left, ones], axis=1)
    pr = np.concatenate([right, ones], axis=1)
    lines_r = pl @ fundamental.T           # lines in the right image
    lines_l = pr @ fundamental             # lines in the left image
    algebraic = np.abs(np.sum(pr * lines_r, axis=1))
    with np.errstate(divide='ignore', invalid='ignore'):
        d_r = algebraic / np.linalg.norm(lines_r[:, :2], axis=1)
        d_l = algebraic / np.linalg.norm(lines_l[:, :2], axis=1)
    return 0.5 * (d_r + d_l)
