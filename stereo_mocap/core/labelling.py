"""Automatic initialisation: label unlabelled 3D marker candidates with the 16 joints.

No hand-clicking: the unlabelled blobs of both views are matched with the epipolar constraint
and triangulated elsewhere; this module decides which 3D candidate is which joint.

Assumed start pose (what ``label_candidates`` needs; every procedural motion's first frame
except ``walk_across`` satisfies it):

- **Upright**: the trunk within about 15 deg of vertical; pelvis, chest, neck and head stacked
  above each other, the head the top of the trunk.
- **Facing the rig** within +-45 deg: the angle between the body's forward direction and the
  horizontal direction from the person to the rig. Left and right are taken from that
  facing. Beyond ``max_facing_error_deg`` (60 deg by default, a margin for the heading
  estimate) labelling refuses (``ok`` False): side-on, as in ``walk_across``, nothing in the
  marker positions tells the person's left from their right reliably (the knees and elbows
  bend forward only by a few centimetres), so a guess would silently mislabel half the time.
  A person with their back to the rig looks, to the trunk fit, like one facing it, mirrored:
  that is refused when at least two knees or elbows visibly bend "backwards" and none
  forwards; with straight limbs it cannot be detected, hence the assumption.
- **Feet below the hips**: each knee below its hip and each ankle below its knee, the legs
  within about 30 deg of vertical (a walking stride is fine), knees bent less than 90 deg.
- **Arms away from the torso**: each upper arm abducted at least 10 deg from hanging straight
  down (anywhere up to overhead) and swung forward or back by at most 60 deg; each elbow
  bent by less than 90 deg (so the wrist is farther from the shoulder than the elbow); each
  elbow and wrist on its own side of the body's midline.
- Segment proportions near the default ``Skeleton`` ones (within about 10 %), or a prior
  ``Skeleton`` for this person.

The procedural motions start inside it: ``walk`` (heading within 6 deg, arms 12 deg from
hanging, strides of +-25 deg), ``arm_wave`` (right arm -60..+80 deg, left arm swung up to 60
deg), ``turn`` (arms at -45 deg, facing the rig) and ``squat_jump`` (standing, arms 10 deg from
hanging). ``walk_across`` starts side-on (heading +-90 deg): it is refused with a message.
Later frames may leave the assumption: the back-facing half of ``turn`` and the deep squat of
``squat_jump`` are mostly refused, but a few such frames are mislabelled, so use this for
initialisation, not as a per-frame labeller.

Method:

1. Fit the trunk. A template (the skeleton's rest pose, scaled to the body height unless a
   prior is given) is placed by yaw, scale and translation; candidates are matched to its
   pelvis, chest, neck, head, shoulders, hips, knees and ankles with
   ``linear_sum_assignment`` on a normalised squared distance (anisotropic for the legs,
   which may stride forward and back) with a gate, the placement is refitted to the matched
   points, and the two steps iterate (assignment ICP). The starts come from a coarse grid
   of headings, heights and vertical offsets scored all at once.
2. Decide the facing: of the two headings that fit a left-right symmetric trunk equally
   well, keep the one facing the rig; refuse when the person is side-on.
3. Limbs by chain search, legs first, then arms from the candidates left: for each side,
   every middle joint (knee, elbow) at about its segment length from the hip or shoulder and
   every end joint (ankle, wrist) at about its segment length from that, under the start
   pose's constraints (knees below hips, elbows lateral of the shoulders, bends under 90
   deg) with a soft prior for straighter limbs, allowing either joint to be missing; the
   cheapest pair of left and right chains that share no candidate wins.
4. Validate: segment lengths against the expected ones, left/right symmetry, limbs that
   could be folded (a spare candidate between hip and "knee"), backwards bends, enough
   joints. A failed length or symmetry check drops each doubted candidate in turn and
   labels again.

Frames and units: candidates are (M, 3) metres in the world frame (z up); the result's points
are the same candidates, reordered as ``JOINT_NAMES``.
"""

from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.skeleton import (
    DEFAULT_BODY_HEIGHT_M,
    JOINT_INDEX,
    JOINT_NAMES,
    NUM_JOINTS,
    SEGMENTS,
    Skeleton,
)
from stereo_mocap.core.errors import StereoMocapError

J = JOINT_INDEX
# Joints fitted by the template step (1), in this order; the first 8 are the trunk.
_TRUNK_LEGS = tuple(J[n] for n in (
    'pelvis', 'chest', 'neck', 'head', 'r_shoulder', 'l_shoulder', 'r_hip', 'l_hip',
    'r_knee', 'l_knee', 'r_ankle', 'l_ankle'))
_CORE = tuple(J[n] for n in (
    'pelvis', 'chest', 'neck', 'head', 'r_shoulder', 'l_shoulder', 'r_hip', 'l_hip'))
# Mirror image of each joint (l_x <-> r_x).
_MIRROR = tuple(J[n.replace('l_', 'X_').replace('r_', 'l_').replace('X_', 'r_')]
                for n in JOINT_NAMES)

# How far each joint may be from the template in the assumed start pose, as a fraction of
# body height, along the body's (forward, left, up) axes. The trunk is nearly rigid; knees
# and ankles move mostly forward/back in a stride (a 25 deg stride puts the ankle 0.24 H
# in front of the template and lifts it 0.08 H), so their forward spread is wide.
_SIGMA_CORE = (0.035, 0.035, 0.035)
_SIGMA_KNEE = (0.08, 0.035, 0.04)
_SIGMA_ANKLE = (0.13, 0.04, 0.06)
_SIGMA = np.array([_SIGMA_CORE] * 8 + [_SIGMA_KNEE] * 2 + [_SIGMA_ANKLE] * 2)
# Weights of the matched joints in the placement fit: the trunk defines the placement, the
# legs (pose-dependent) only steady the scale.
_FIT_WEIGHT = np.array([1.0] * 8 + [0.2] * 2 + [0.05] * 2)
# A match is allowed up to GATE standard deviations; a missing joint costs GATE^2, so a
# candidate is left unassigned rather than matched worse than that.
_GATE = 3.0
_MISSING_COST = _GATE ** 2
# Segment length tolerance for the arm chains, fraction of body height (about 2.6 cm at
# 1.75 m: person-to-person proportions; the point noise is added on top).
_SIGMA_LENGTH = 0.015
# Elbows may sit slightly medial of the shoulder (fraction of body height).
_ELBOW_MEDIAL_SLACK = 0.05
# A limb labelled with its end joint but no middle one is less likely than the reverse
# (the end's allowed region is a thick shell, the middle's a thin one): extra cost.
_END_ONLY_PENALTY = 2.0
# Spread of the elbow and knee flexion in the start pose (radians): a soft prior that
# prefers the straighter of two otherwise equal chains.
_FLEXION_SIGMA = {False: np.radians(60.0), True: np.radians(45.0)}
# Uncertainty of a missing shoulder or hip put where the fitted trunk has it, fraction of
# body height.
_PREDICTED_ROOT_SIGMA = 0.02
# Validation: a segment may differ from its expected length by this fraction (trunk
# segments, whose markers sit less predictably, and limb segments), and mirrored segments
# from each other by this fraction of the longer, each plus 3 sigma of point noise.
_LENGTH_TOLERANCE = 0.3
_LIMB_LENGTH_TOLERANCE = 0.2
_LIMB_SEGMENT_ENDS = frozenset(J[f'{p}_{n}'] for p in 'lr'
                               for n in ('elbow', 'wrist', 'knee', 'ankle'))
_SYMMETRY_TOLERANCE = 0.25
# Facing check from anatomy: a knee bends with the knee forward and an elbow bends the
# forearm forward. A bend counts when the joint is this far (metres, at least, and 3 sigma
# of the point noise) off the straight line; two backward bends and no forward one mean
# the person has their back to the rig.
_BEND_MIN_M = 0.02
# How many suspect candidates a failed validation may drop and retry without.
_MAX_RETRIES = 6
# The coarse search that seeds the assignment ICP: headings relative to facing the rig (a
# symmetric trunk fits heading and heading + 180 deg equally, so half a turn is searched),
# scales of the template (without a prior), and vertical shifts; the best few seed the ICP.
_COARSE_HEADINGS_DEG = tuple(np.arange(0.0, 180.0, 22.5))
_COARSE_SCALES = (0.8, 0.9, 1.0, 1.1, 1.2)
_COARSE_LIFTS = tuple(np.arange(-0.4, 0.41, 0.1))    # fraction of body height
_COARSE_SIGMA_FACTOR = 1.5
_COARSE_KEEP = 6
_MAX_ITERATIONS = 15
_BIG = 1e9
_MIN_CORE_JOINTS = 5


@dataclass(frozen=True)
class Labelling:
    """The result of labelling one set of candidates.

    Attributes:
        points: (16, 3) metres, world frame, the candidate labelled as each joint (NaN where
            the joint was not found).
        candidate_index: (16,) int, index of that candidate in the input (-1: unassigned).
        cost: mean normalised squared residual of the assigned joints (about 1 when they sit
            as far from the template as the start pose allows; 0 is a perfect fit). NaN when
            nothing was fitted.
        confidence: 0..1, a heuristic score: the share of the 16 joints found, times
            ``exp(-cost / 4)``; 0 when ``ok`` is False.
        ok: True when the labelling is safe to start tracking from. When a validation check
            failed, the rejected labelling is still in ``points`` / ``candidate_index`` for
            diagnosis; when labelling was refused outright (too few candidates, no trunk,
            side-on, back to the rig) they are empty.
        problems: human-readable reasons when ``ok`` is False, and notes (e.g. joints not
            found) when it is True.
        height_m: estimated (or prior) body height, metres; NaN when unknown.
        heading_rad: yaw of the body's forward direction in the world (atan2 of its y and x
            components), radians; NaN when unknown.
        facing_error_deg: angle between the body's forward direction and the direction to
            the rig, degrees (0 = facing the rig squarely); NaN when unknown.
    """

    points: np.ndarray
    candidate_index: np.ndarray
    cost: float
    confidence: float
    ok: bool
    problems: list[str] = field(default_factory=list)
    height_m: float = float('nan')
    heading_rad: float = float('nan')
    facing_error_deg: float = float('nan')

    @property
    def assigned(self) -> np.ndarray:
        """(16,) bool, joints that were given a candidate."""
        return self.candidate_index >= 0


@dataclass
class _Placement:
    """Template placement: world = scale * Rz(heading) @ template + translation."""

    heading: float
    scale: float
    translation: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_world(self, template: np.ndarray) -> np.ndarray:
        """Template points (N, 3), unscaled body frame, to the world (N, 3), metres."""
        return self.scale * template @ self.rotation.T + self.translation

    def to_body(self, world: np.ndarray) -> np.ndarray:
        """World points (N, 3) to template coordinates (unscaled body frame)."""
        return (world - self.translation) @ self.rotation / self.scale


@dataclass(frozen=True)
class _Setup:
    """What every step needs: the candidates, the template and the tolerances."""

    points: np.ndarray          # (M, 3) finite candidates, metres, world
    template: np.ndarray        # (16, 3) rest pose, metres, body frame, floor at z = 0
    unit_m: float               # the template's body height, metres
    lengths: np.ndarray         # (16,) the template's bone lengths, metres
    fit_scale: bool             # scale free (no prior size)
    noise_m: float              # candidate noise per axis, metres
    towards_rig: np.ndarray     # (3,) horizontal unit vector from the person to the rig

    def trunk_sigma(self, scale: float) -> np.ndarray:
        """(12, 3) metres, allowed spread of the trunk/leg joints along (forward, left, up)."""
        return np.hypot(_SIGMA * self.unit_m * scale, self.noise_m)


@dataclass
class _Attempt:
    """One labelling attempt on a set of candidates (indices into ``_Setup.points``)."""

    labels: np.ndarray                  # (16,) candidate index or -1
    residuals: np.ndarray               # (16,) normalised squared residual per joint
    placement: _Placement | None
    fatal: str | None = None            # why nothing can be labelled
    problems: list[str] = field(default_factory=list)   # failed validation checks
    suspects: tuple[int, ...] = ()      # joints whose candidate the checks doubt


def _copy(placement: _Placement) -> _Placement:
    return _Placement(placement.heading, placement.scale, placement.translation.copy())


def _fit_placement(template: np.ndarray, world: np.ndarray, weights: np.ndarray,
                   placement: _Placement, fit_scale: bool) -> _Placement:
    """Weighted least-squares yaw, scale and translation mapping template onto world points."""
    w = weights / weights.sum()
    q_mean, p_mean = w @ template, w @ world
    q, p = template - q_mean, world - p_mean
    # The yaw maximising sum w (Rz q) . p, from the horizontal components.
    sine = np.sum(w * (q[:, 0] * p[:, 1] - q[:, 1] * p[:, 0]))
    cosine = np.sum(w * (q[:, 0] * p[:, 0] + q[:, 1] * p[:, 1]))
    fitted = _Placement(float(np.arctan2(sine, cosine)), placement.scale, np.zeros(3))
    if fit_scale:
        rotated = q @ fitted.rotation.T
        scale = float(np.sum(w * np.sum(rotated * p, axis=1)) / np.sum(w * np.sum(q * q, axis=1)))
        # A collapsed or exploded fit comes from a wrong match: keep the old scale and let
        # the assignment cost judge the placement.
        if 0.6 <= scale <= 1.45:
            fitted.scale = scale
    fitted.translation = p_mean - fitted.scale * fitted.rotation @ q_mean
    return fitted


def _assign_trunk(setup: _Setup, placement: _Placement) -> tuple[np.ndarray, np.ndarray]:
    """Match candidates to the 12 trunk/leg joints: (12,) indices (-1) and (12,) costs."""
    expected = placement.to_world(setup.template[list(_TRUNK_LEGS)])          # (12, 3)
    # Residuals along the body's (forward, left, up) axes, normalised per joint and axis.
    residual = (setup.points[None, :, :] - expected[:, None, :]) @ placement.rotation
    sigma = setup.trunk_sigma(placement.scale)
    cost = np.sum((residual / sigma[:, None, :]) ** 2, axis=2)                 # (12, M)
    cost = np.where(cost <= _GATE ** 2, cost, _BIG)
    n, m = cost.shape
    # One private "missing" column per joint: leaving a joint out costs GATE^2.
    missing = np.full((n, n), _BIG)
    np.fill_diagonal(missing, _MISSING_COST)
    rows, cols = linear_sum_assignment(np.hstack([cost, missing]))
    index = np.full(n, -1)
    costs = np.full(n, _MISSING_COST)
    for row, col in zip(rows, cols, strict=True):
        if col < m and cost[row, col] < _BIG:
            index[row] = col
            costs[row] = cost[row, col]
    return index, costs


def _icp(setup: _Setup, placement: _Placement):
    """Alternate assignment and placement fit until the assignment repeats."""
    index, costs = _assign_trunk(setup, placement)
    for _ in range(_MAX_ITERATIONS):
        matched = index >= 0
        if matched[:len(_CORE)].sum() < 3:
            break
        joints = np.array(_TRUNK_LEGS)[matched]
        refit = _fit_placement(setup.template[joints], setup.points[index[matched]],
                               _FIT_WEIGHT[matched], placement, setup.fit_scale)
        new_index, new_costs = _assign_trunk(setup, refit)
        if new_costs.sum() > costs.sum() + 1e-9:
            break   # the refit made things worse: keep the previous state
        placement = refit
        converged = np.array_equal(new_index, index)
        index, costs = new_index, new_costs
        if converged:
            break
    return placement, index, costs


def _coarse_placements(setup: _Setup, rig_heading: float) -> list[_Placement]:
    """The most promising starting placements, from a grid scored by nearest candidates.

    Each placement on a grid of headings, scales and heights (horizontally over the
    candidates' median) is scored by the sum over the 12 trunk/leg joints of the normalised
    squared distance to the nearest candidate, gated: a one-to-many score that needs no
    assignment, so the whole grid is scored at once. A heading turns only x and y, so the
    horizontal and vertical terms are computed on their own grids and added.
    """
    median = np.median(setup.points, axis=0)
    d = setup.points - median                                                  # (M, 3)
    headings = rig_heading + np.radians(np.array(_COARSE_HEADINGS_DEG))        # (A,)
    scales = np.array(_COARSE_SCALES if setup.fit_scale else (1.0,))           # (S,)
    lifts = np.array(_COARSE_LIFTS) * setup.unit_m                             # (L,)
    joints = setup.template[list(_TRUNK_LEGS)] - setup.template[J['pelvis']]   # (12, 3)
    sigma = _COARSE_SIGMA_FACTOR * np.hypot(
        _SIGMA[None] * setup.unit_m * scales[:, None, None], setup.noise_m)    # (S, 12, 3)
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    forward = c * d[None, :, 0] + s * d[None, :, 1]                            # (A, M)
    left = -s * d[None, :, 0] + c * d[None, :, 1]
    sj = scales[:, None, None] * joints[None, :, :]                            # (S, 12, 3)
    horizontal = (((forward[:, None, None, :] - sj[None, :, :, 0, None])
                   / sigma[None, :, :, 0, None]) ** 2
                  + ((left[:, None, None, :] - sj[None, :, :, 1, None])
                     / sigma[None, :, :, 1, None]) ** 2)                       # (A, S, 12, M)
    vertical = ((d[None, None, None, :, 2] - sj[:, None, :, 2, None] - lifts[None, :, None, None])
                / sigma[:, None, :, 2, None]) ** 2                              # (S, L, 12, M)
    cost = (horizontal[:, :, None] + vertical[None]).min(axis=-1)             # (A, S, L, 12)
    score = np.minimum(cost, _MISSING_COST).sum(axis=-1)                       # (A, S, L)
    # The best grid point of each height: the usual wrong answer is the trunk shifted up or
    # down by one joint, so starts at several heights keep the ICP out of that trap.
    placements = []
    per_lift = score.transpose(2, 0, 1).reshape(len(lifts), -1)
    best_of_lift = per_lift.argmin(axis=1)
    for lift in np.argsort(per_lift.min(axis=1))[:_COARSE_KEEP]:
        a, k = np.unravel_index(best_of_lift[lift], score.shape[:2])
        placement = _Placement(float(headings[a]), float(scales[k]), np.zeros(3))
        centre = median + np.array([0.0, 0.0, lifts[lift]])
        placement.translation = centre - placement.scale * (
            placement.rotation @ setup.template[J['pelvis']])
        placements.append(placement)
    return placements


@dataclass(frozen=True)
class _Limb:
    """One three-joint chain labelled by search: root (measured or predicted), mid, end."""

    side: int                   # +1 the body's left, -1 its right
    root: int
    mid: int
    end: int
    is_leg: bool


_LIMBS = tuple(_Limb(side, J[f'{p}_{a}'], J[f'{p}_{b}'], J[f'{p}_{c}'], leg)
               for leg, (a, b, c) in ((True, ('hip', 'knee', 'ankle')),
                                      (False, ('shoulder', 'elbow', 'wrist')))
               for side, p in ((+1, 'l'), (-1, 'r')))
# Legs point down: the knee is at least this fraction of the thigh below the hip, the
# ankle this fraction of the shank below the knee (cos 60 deg), and an ankle without a knee
# half of this fraction of the whole leg below the hip.
_LEG_DROP_FRACTION = 0.5
# Weight of the knee's and ankle's template distance in a leg chain's cost: the segment
# lengths and the drop below the hip say most; the template pins the leg's side.
_LEG_PRIOR_WEIGHT = 0.5
# Rows of _SIGMA for the knee and the ankle (position prior of the leg chains).
_SIGMA_ROW = {joint: _TRUNK_LEGS.index(joint) for joint in _TRUNK_LEGS[len(_CORE):]}


def _limb_options(setup: _Setup, limb: _Limb, pool: np.ndarray, root: np.ndarray,
                  root_sigma: float, placement: _Placement) -> list[tuple]:
    """Every plausible (cost, mid, end) labelling of one limb, cheapest first.

    Costs are normalised squared residuals: each segment length against its expected
    length, the flexion prior, for legs the knee's and ankle's distance from the template,
    and GATE^2 per missing joint (plus a penalty for an end without its middle). -1 marks a
    missing joint; indices are into ``setup.points``.

    Args:
        setup: the candidates and tolerances.
        limb: which chain.
        pool: (F,) indices of the candidates still free.
        root: (3,) metres, world, the shoulder or hip (measured, or where the trunk puts it).
        root_sigma: metres, uncertainty of ``root`` (0 when measured).
        placement: the fitted trunk placement.
    """
    scale = placement.scale if setup.fit_scale else 1.0
    first, second = setup.lengths[limb.mid] * scale, setup.lengths[limb.end] * scale
    base = (_SIGMA_LENGTH * setup.unit_m * placement.scale) ** 2 + 2 * setup.noise_m ** 2
    sigma_mid, sigma_end = np.sqrt(base + root_sigma ** 2), np.sqrt(base)
    points = setup.points[pool]
    body = placement.to_body(points)                       # template units, body axes
    root_body = placement.to_body(root[None])[0]
    d_root = np.linalg.norm(points - root, axis=1)
    mid_cost = ((d_root - first) / sigma_mid) ** 2
    # A flexion under 90 deg puts the end between sqrt(a^2 + b^2) and a + b from the root.
    below = np.clip(np.hypot(first, second) - d_root, 0.0, None)
    above = np.clip(d_root - (first + second), 0.0, None)
    reach_cost = ((below + above) / sigma_mid) ** 2
    # Without the middle joint, its flexion follows from the root-to-end distance (law of
    # cosines), and the same flexion prior applies as for a full chain.
    implied = np.arccos(np.clip((d_root ** 2 - first ** 2 - second ** 2) / (2 * first * second),
                                -1.0, 1.0))
    implied_cost = (implied / _FLEXION_SIGMA[limb.is_leg]) ** 2
    if limb.is_leg:
        drop = (root_body[2] - body[:, 2]) * placement.scale          # metres below the hip
        mid_ok = drop >= _LEG_DROP_FRACTION * first
        end_ok = drop >= _LEG_DROP_FRACTION * (first + second) * 0.5
        # The template's knee and ankle positions, as in the trunk fit.
        sigma = setup.trunk_sigma(placement.scale)
        for joint, name in ((limb.mid, 'mid'), (limb.end, 'end')):
            expected = placement.to_world(setup.template[joint][None])[0]
            residual = (points - expected) @ placement.rotation
            prior = _LEG_PRIOR_WEIGHT * np.sum((residual / sigma[_SIGMA_ROW[joint]]) ** 2,
                                               axis=1)
            if name == 'mid':
                mid_cost = mid_cost + prior
                mid_ok &= prior <= _GATE ** 2
            else:
                end_prior = prior
                end_ok &= prior <= _GATE ** 2
    else:
        lateral = limb.side * body[:, 1]                    # + = this arm's side
        mid_ok = lateral >= limb.side * root_body[1] - _ELBOW_MEDIAL_SLACK * setup.unit_m
        end_ok = lateral > 0.0
        end_prior = np.zeros(len(pool))
    mid_ok &= mid_cost <= _GATE ** 2
    end_ok &= reach_cost <= _GATE ** 2
    options = [(2 * _MISSING_COST, -1, -1)]
    for a in np.flatnonzero(mid_ok):
        options.append((mid_cost[a] + _MISSING_COST, pool[a], -1))
    for b in np.flatnonzero(end_ok):
        options.append((_MISSING_COST + _END_ONLY_PENALTY + reach_cost[b] + implied_cost[b]
                        + end_prior[b], -1, pool[b]))
    for a in np.flatnonzero(mid_ok):
        if limb.is_leg:
            # The ankle is below the knee.
            below_mid = (body[a, 2] - body[:, 2]) * placement.scale >= (
                _LEG_DROP_FRACTION * second)
        else:
            below_mid = np.ones(len(pool), dtype=bool)
        segment = points - points[a]
        end_cost = ((np.linalg.norm(segment, axis=1) - second) / sigma_end) ** 2
        # Flexion prior: in the start pose the limb is closer to straight than to bent.
        along = points[a] - root
        cosine = segment @ along / np.maximum(
            np.linalg.norm(segment, axis=1) * np.linalg.norm(along), 1e-12)
        flexion = np.arccos(np.clip(cosine, -1.0, 1.0))
        end_cost = end_cost + (flexion / _FLEXION_SIGMA[limb.is_leg]) ** 2
        valid = end_ok & below_mid & (end_cost <= _GATE ** 2) & (d_root > d_root[a])
        valid[a] = False
        for b in np.flatnonzero(valid):
            options.append((mid_cost[a] + end_cost[b] + reach_cost[b] + end_prior[b], pool[a],
                            pool[b]))
    options.sort(key=lambda option: option[0])
    return options


def _best_pair(left: list[tuple], right: list[tuple]) -> tuple[tuple, tuple]:
    """The cheapest left and right options that share no candidate (both lists sorted)."""
    best = None
    for one in left:
        if best is not None and one[0] + right[0][0] >= best[0]:
            break
        used = {i for i in one[1:] if i >= 0}
        for other in right:
            if best is not None and one[0] + other[0] >= best[0]:
                break
            if used.isdisjoint(i for i in other[1:] if i >= 0):
                best = (one[0] + other[0], one, other)
                break
    return best[1], best[2]


def _limb_bends(labelled: np.ndarray, forward: np.ndarray, noise_m: float) -> tuple:
    """Which limbs visibly bend forward, and which backward, for this forward direction.

    Args:
        labelled: (16, 3) metres, NaN where unassigned.
        forward: (3,) the body's forward unit vector, world.
        noise_m: metres, candidate noise per axis.

    Returns:
        (forward names, backward names): the mid joints (knees, elbows) bending each way.
    """
    threshold = max(_BEND_MIN_M, 3.0 * 2.0 * noise_m)
    ahead, behind = [], []
    for limb in _LIMBS:
        root, mid, end = labelled[limb.root], labelled[limb.mid], labelled[limb.end]
        if not np.all(np.isfinite([root, mid, end])):
            continue
        if limb.is_leg:
            # The knee's offset from the hip-ankle line.
            axis = (end - root) / np.linalg.norm(end - root)
            offset = (mid - root) - ((mid - root) @ axis) * axis
        else:
            # The wrist's offset from the upper arm's line, extended.
            axis = (mid - root) / np.linalg.norm(mid - root)
            offset = (end - mid) - ((end - mid) @ axis) * axis
        bend = float(offset @ forward)
        if bend > threshold:
            ahead.append(JOINT_NAMES[limb.mid])
        elif bend < -threshold:
            behind.append(JOINT_NAMES[limb.mid])
    return ahead, behind


def _validate(setup: _Setup, labelled: np.ndarray, expected: np.ndarray, used: np.ndarray,
              base_sigma_m: float):
    """Bone-length, left/right symmetry and limb ambiguity checks.

    Args:
        setup: the candidates and the point noise.
        labelled: (16, 3) metres, NaN where unassigned.
        expected: (16,) metres, the expected length of the segment ending at each joint.
        used: (k,) indices of the candidates labelled.
        base_sigma_m: metres, the segment length tolerance before noise.

    Returns:
        (problems, suspects): messages, and the joints whose candidates they doubt.
    """
    problems, suspects = [], []
    noise = 3.0 * np.sqrt(2.0) * setup.noise_m        # 3 sigma of a length from two points
    measured = np.full(NUM_JOINTS, np.nan)
    for parent, child in SEGMENTS:
        length = float(np.linalg.norm(labelled[child] - labelled[parent]))
        if not np.isfinite(length):
            continue
        measured[child] = length
        tolerance = (_LIMB_LENGTH_TOLERANCE if child in _LIMB_SEGMENT_ENDS
                     else _LENGTH_TOLERANCE)
        if abs(length - expected[child]) > tolerance * expected[child] + noise:
            problems.append(
                f'segment {JOINT_NAMES[parent]}-{JOINT_NAMES[child]} is {length:.3f} m, '
                f'expected {expected[child]:.3f} m +-{100 * tolerance:.0f} %: '
                f'a wrong candidate was picked')
            suspects += [child, parent]
    for j, name in enumerate(JOINT_NAMES):
        left, right = measured[j], measured[_MIRROR[j]]
        if name.startswith('l_') and np.isfinite(left) and np.isfinite(right):
            if abs(left - right) > _SYMMETRY_TOLERANCE * max(left, right) + 2 * noise:
                problems.append(
                    f'mirrored segments ending at {name} and {JOINT_NAMES[_MIRROR[j]]} differ: '
                    f'{left:.3f} m vs {right:.3f} m')
                suspects += [j, _MIRROR[j]]
    # A limb whose end is missing while a spare candidate fits between its root and middle
    # joint: the "middle" may really be the end, with the limb bent beyond 90 deg (a deep
    # squat). Too ambiguous to label.
    spare = setup.points[np.setdiff1d(np.arange(len(setup.points)), used)]
    sigma = np.sqrt(base_sigma_m ** 2 + 2 * setup.noise_m ** 2)
    for limb in _LIMBS:
        root, mid = labelled[limb.root], labelled[limb.mid]
        if np.isfinite(labelled[limb.end, 0]) or not np.all(np.isfinite([root, mid])):
            continue
        fits = ((np.abs(np.linalg.norm(spare - root, axis=1) - expected[limb.mid]) < 3 * sigma)
                & (np.abs(np.linalg.norm(mid - spare, axis=1) - expected[limb.end]) < 3 * sigma))
        if fits.any():
            problems.append(
                f'{JOINT_NAMES[limb.mid]} is ambiguous: a spare candidate fits between '
                f'{JOINT_NAMES[limb.root]} and it, so it may be the {JOINT_NAMES[limb.end]} '
                f'of a limb bent beyond 90 deg')
            # Not a suspect: dropping either candidate would only hide the ambiguity.
    return problems, tuple(dict.fromkeys(suspects))


def _attempt(setup: _Setup, excluded: frozenset, seeds: tuple = ()) -> _Attempt:
    """Label the candidates not in ``excluded`` (indices into ``setup.points``).

    ``seeds`` are extra starting placements for the ICP (from an earlier attempt).
    """
    keep = np.array([i for i in range(len(setup.points)) if i not in excluded])
    sub = _Setup(setup.points[keep], setup.template, setup.unit_m, setup.lengths,
                 setup.fit_scale, setup.noise_m, setup.towards_rig)
    rig_heading = float(np.arctan2(setup.towards_rig[1], setup.towards_rig[0]))
    best = None
    for start in list(_coarse_placements(sub, rig_heading)) + [_copy(seed) for seed in seeds]:
        placement, index, costs = _icp(sub, start)
        if best is None or costs.sum() < best[0]:
            best = (costs.sum(), placement, index, costs)
    _, placement, index, costs = best
    empty = np.full(NUM_JOINTS, -1)
    core_found = int(np.sum(index[:len(_CORE)] >= 0))
    if core_found < _MIN_CORE_JOINTS:
        return _Attempt(empty, np.zeros(NUM_JOINTS), placement, fatal=(
            f'found only {core_found} of the 8 trunk joints (pelvis, chest, neck, head, '
            f'shoulders, hips) where an upright person has them: is the person upright and '
            f'fully in view of both cameras?'))
    # Facing: the symmetric trunk fits heading and heading + pi alike; keep the one facing
    # the rig (which swaps left and right when it flips).
    if placement.rotation[:, 0] @ setup.towards_rig < 0.0:
        placement.heading += np.pi
        placement, index, costs = _icp(sub, placement)
    labels = np.full(NUM_JOINTS, -1)
    residuals = np.zeros(NUM_JOINTS)
    labels[list(_TRUNK_LEGS)] = index
    residuals[list(_TRUNK_LEGS)] = costs
    # Limbs by chain search from their shoulder or hip (measured or, when missing, where the
    # trunk puts it): legs first (tightly constrained), then arms from what is left.
    labels[[limb.mid for limb in _LIMBS] + [limb.end for limb in _LIMBS]] = -1
    taken = set(labels[labels >= 0].tolist())
    for limbs in (_LIMBS[:2], _LIMBS[2:]):
        pool = np.array(sorted(set(range(len(keep))) - taken), dtype=int)
        options = []
        for limb in limbs:
            if labels[limb.root] >= 0:
                root, root_sigma = sub.points[labels[limb.root]], 0.0
            else:
                root = placement.to_world(sub.template[limb.root][None])[0]
                root_sigma = _PREDICTED_ROOT_SIGMA * sub.unit_m * placement.scale
            options.append(_limb_options(sub, limb, pool, root, root_sigma, placement))
        for limb, (cost, mid, end) in zip(limbs, _best_pair(*options), strict=True):
            labels[limb.mid], labels[limb.end] = mid, end
            taken |= {i for i in (mid, end) if i >= 0}
            found = int(mid >= 0) + int(end >= 0)
            if found:
                residuals[[limb.mid, limb.end]] = (cost - (2 - found) * _MISSING_COST) / found
    labelled = np.full((NUM_JOINTS, 3), np.nan)
    assigned = labels >= 0
    labelled[assigned] = sub.points[labels[assigned]]
    expected = sub.lengths * (placement.scale if sub.fit_scale else 1.0)
    problems, suspects = _validate(sub, labelled, expected, labels[assigned],
                                   _SIGMA_LENGTH * sub.unit_m * placement.scale)
    labels = np.where(assigned, keep[np.maximum(labels, 0)], -1)   # back to setup indices
    residuals[~assigned] = _MISSING_COST
    return _Attempt(labels, residuals, placement, problems=problems, suspects=suspects)


def label_candidates(candidates: np.ndarray, view_direction: np.ndarray,
                     skeleton: Skeleton | None = None, body_height_m: float | None = None,
                     *, point_noise_m: float = 0.01, min_candidates: int = 10,
                     max_facing_error_deg: float = 60.0) -> Labelling:
    """Label unlabelled 3D marker candidates with the 16 joints, from the assumed start pose.

    See the module docstring for the start pose and the method. When a validation check
    fails, the candidates it doubts are dropped one at a time and labelling is retried
    (a spurious point that took a missing joint's place); if no retry passes, ``ok`` is
    False and the first attempt is returned with its problems.

    Args:
        candidates: (M, 3) metres, world frame (z up): triangulated unlabelled markers. May
            hold a few spurious points and miss a few joints; non-finite rows are ignored.
        view_direction: (3,) world frame, from the rig towards the person (e.g. the left
            camera's optical axis, ``world_from_left[:, 2]``); only its horizontal part is
            used, which must not vanish.
        skeleton: the person's skeleton, if known: its rest pose is the template and its
            bone lengths the priors, at fixed scale.
        body_height_m: the person's height in metres, if known and ``skeleton`` is not given
            (default proportions at that height, fixed scale). With neither, the height is
            estimated from the candidates.
        point_noise_m: metres, standard deviation per axis of the candidate positions
            (widens every tolerance).
        min_candidates: fewer finite candidates, or fewer labelled joints, than this are
            refused.
        max_facing_error_deg: refuse when the body faces further from the rig than this.

    Returns:
        The labelling; check ``ok`` before using it, and ``problems`` for why not.

    Raises:
        StereoMocapError: malformed arguments (shapes, a vertical view direction, both a
            skeleton and a height, a negative noise).
    """
    candidates = np.asarray(candidates, dtype=np.float64)
    if candidates.ndim != 2 or candidates.shape[1] != 3:
        raise StereoMocapError(f'candidates must be (M, 3) metres, got {candidates.shape}')
    view = np.asarray(view_direction, dtype=np.float64).reshape(-1)
    if view.shape != (3,) or not np.all(np.isfinite(view)):
        raise StereoMocapError(f'view_direction must be a finite 3-vector, got {view_direction!r}')
    horizontal = np.array([view[0], view[1], 0.0])
    if np.linalg.norm(horizontal) < 0.1 * max(np.linalg.norm(view), 1e-12):
        raise StereoMocapError(
            f'view_direction {view.tolist()} is (nearly) vertical or zero: give the '
            f'horizontal direction from the rig towards the person')
    if skeleton is not None and body_height_m is not None:
        raise StereoMocapError('give either a prior skeleton or a body height, not both')
    if not (np.isfinite(point_noise_m) and point_noise_m >= 0):
        raise StereoMocapError(f'point_noise_m must be >= 0 metres, got {point_noise_m!r}')

    finite_rows = np.flatnonzero(np.all(np.isfinite(candidates), axis=1))
    points = candidates[finite_rows]
    notes = []
    if len(finite_rows) < len(candidates):
        notes.append(f'{len(candidates) - len(finite_rows)} non-finite candidate rows ignored')
    if len(points) < min_candidates:
        return _failed(notes + [
            f'only {len(points)} candidate points (need at least {min_candidates} of the 16 '
            f'joints to label): check that the whole person is inside both views, the marker '
            f'detection threshold, and the epipolar matching tolerance'])

    fit_scale = skeleton is None and body_height_m is None
    if skeleton is None:
        skeleton = Skeleton.from_height(
            DEFAULT_BODY_HEIGHT_M if body_height_m is None else body_height_m)
    template = skeleton.rest_positions()
    # The template's height equivalent: its vertical extent over the default ankle-to-head
    # fraction of body height (exact for default proportions).
    extent_fraction = np.ptp(Skeleton.from_height(1.0).rest_positions()[:, 2])
    unit_m = float(np.ptp(template[:, 2]) / extent_fraction)
    setup = _Setup(points, template, unit_m, skeleton.bone_lengths, fit_scale,
                   float(point_noise_m), -horizontal / np.linalg.norm(horizontal))

    first = _attempt(setup, frozenset())
    chosen = first
    if first.fatal is None and first.problems:
        # Retry without each doubted candidate in turn; keep the cheapest that passes.
        retries = []
        for joint in first.suspects[:_MAX_RETRIES]:
            if first.labels[joint] < 0:
                continue
            retry = _attempt(setup, frozenset({int(first.labels[joint])}))
            if retry.fatal is None and not retry.problems:
                retries.append(retry)
        if retries:
            chosen = min(retries, key=lambda r: r.residuals.sum())
            # The retry's placement may be the right one that the first search missed (it
            # shifted the trunk by a joint): label all candidates again from it.
            again = _attempt(setup, frozenset(), seeds=(chosen.placement,))
            if again.fatal is None and not again.problems:
                chosen = again
            else:
                notes.append('a candidate that failed the bone-length checks was dropped')
    return _result(setup, chosen, finite_rows, notes, min_candidates, max_facing_error_deg)


def _result(setup: _Setup, attempt: _Attempt, finite_rows: np.ndarray, notes: list[str],
            min_candidates: int, max_facing_error_deg: float) -> Labelling:
    """Turn an attempt into the public result (indices back to the caller's rows)."""
    placement = attempt.placement
    height_m = setup.unit_m * placement.scale
    if attempt.fatal is not None:
        return _failed(notes + [attempt.fatal], height_m=height_m)
    forward = placement.rotation[:, 0]
    facing_error = float(np.degrees(np.arccos(np.clip(forward @ setup.towards_rig, -1, 1))))
    extra = dict(height_m=height_m, heading_rad=float(np.arctan2(forward[1], forward[0])),
                 facing_error_deg=facing_error)
    if facing_error > max_facing_error_deg:
        return _failed(notes + [
            f'the person faces {facing_error:.0f} deg away from the rig (side-on; the limit '
            f'is {max_facing_error_deg:.0f} deg): left and right cannot be told apart from '
            f'the side. Start with the person facing the cameras (within 45 deg).'], **extra)
    labels = attempt.labels
    assigned = labels >= 0
    labelled = np.full((NUM_JOINTS, 3), np.nan)
    labelled[assigned] = setup.points[labels[assigned]]
    ahead, behind = _limb_bends(labelled, forward, setup.noise_m)
    if len(behind) >= 2 and not ahead:
        return _failed(notes + [
            f'{" and ".join(behind)} bend backwards if the person faced the rig: they '
            f'probably have their back to it. Start with the person facing the cameras.'],
            **extra)
    problems = list(attempt.problems)
    if assigned.sum() < min_candidates:
        problems.append(f'only {int(assigned.sum())} joints labelled (need {min_candidates})')
    ok = not problems
    if not assigned.all():
        problems.append('not found (left unassigned): '
                        + ', '.join(JOINT_NAMES[j] for j in np.flatnonzero(~assigned)))
    unused = len(setup.points) - int(assigned.sum())
    if unused:
        notes.append(f'{unused} candidate points not used (spurious?)')
    cost = float(np.mean(attempt.residuals[assigned])) if assigned.any() else float('nan')
    confidence = float(assigned.sum() / NUM_JOINTS * np.exp(-cost / 4.0)) if ok else 0.0
    return Labelling(points=labelled,
                     candidate_index=np.where(assigned, finite_rows[np.maximum(labels, 0)], -1),
                     cost=cost, confidence=confidence, ok=ok, problems=notes + problems,
                     **extra)


def _failed(problems: list[str], **extra) -> Labelling:
    return Labelling(points=np.full((NUM_JOINTS, 3), np.nan),
                     candidate_index=np.full(NUM_JOINTS, -1), cost=float('nan'),
                     confidence=0.0, ok=False, problems=problems, **extra)
