"""One stereo frame in, 16 labelled 3D joints out: match, validate, triangulate, predict, label.

``StereoReconstructor`` is the triangulator's brain (the only object that knows both
cameras). Per frame it takes each camera's ``ViewObservation`` and:

1. **Initialises** when it has no labels (first frames, or after tracking was lost
   wholesale): pairs the unlabelled blobs of both views one-to-one under the epipolar
   constraint, triangulates them and labels the 3D candidates against the skeleton
   (``labelling.label_candidates``); the labels go back to the trackers as hints.
2. **Triangulates** joints tracked in both views (optimal correction, then DLT), and accepts a
   pair only if its epipolar residual and reprojection error are within tolerance, its bone
   to an accepted parent has this person's length, and it lies near its prediction (this is
   what rejects left/right swaps).
3. **Completes** a joint seen in one view only: first by searching the other view's
   unclaimed blobs along the epipolar line near the joint's predicted position (a hit is a
   measurement, and the blob is handed to that view's tracker as a label); otherwise by
   placing it on its viewing ray at its bone length from the parent (PREDICTED).
4. **Predicts** the rest (PREDICTED), until a timeout makes them LOST (NaN).
5. **Hints**: projects every joint's predicted position at the next frame into both views,
   so a tracker can re-acquire a marker that reappears near it (the paper's neighbourhood
   search) and adopt labels.

Frames: observations are raw (distorted) pixels; 3D points are metres, given both in the left
optical frame and in the world frame (z up) through ``world_from_left``.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.bone_lengths import BoneLengthEstimator
from stereo_mocap.core.body.rotations import best_fit_rotation
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, PARENTS, SEGMENTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.epipolar import match_candidates, search_along_epipolar_line
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import ray_sphere_point, triangulate
from stereo_mocap.core.labelling import label_candidates
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation
from stereo_mocap.core.tracking.prediction import make_predictor
from stereo_mocap.core.tunables import tunable

PREDICTOR_CHOICES = ('kalman', 'weighted', 'none')
# Within this many seconds of losing track, a re-initialisation may not turn the person by
# more than this from the last tracked heading (after that, they may really have turned).
_MAX_RELABEL_TURN_DEG = 60.0
_RELABEL_MEMORY_S = 1.5
# A view whose marker is this far (pixels) from where the joint is expected is wrong.
_VIEW_DISAGREEMENT_PX = 8.0
# The nearly rigid core of the body, onto which predictions are aligned every frame.
_TORSO = tuple(JOINT_INDEX[name] for name in ('pelvis', 'chest', 'neck', 'head', 'r_shoulder',
                                              'l_shoulder', 'r_hip', 'l_hip'))


@dataclass(frozen=True)
class ReconstructionConfig:
    """Tunables of the reconstruction (validated on construction).

    Attributes:
        epipolar_tolerance_px: largest accepted symmetric epipolar distance, pixels.
        max_reprojection_px: largest accepted mean reprojection error, pixels.
        bone_tolerance: largest accepted relative bone-length deviation of a limb segment
            (0.08 = 8 %).
        torso_bone_tolerance: the same for the torso segments (pelvis-chest-neck-head,
            pelvis-hips, chest-shoulders), which a real spine bends and stretches.
        max_jump_m: largest accepted distance between a measurement and where the joint is
            expected, metres (rejects swaps and wrong pairings).
        reacquire_radius_m: how far from where it is expected a joint that was hidden for
            longer may be measured again, metres.
        predictor: 'kalman', 'weighted' (the paper's) or 'none' (no prediction: a joint
            that is not measured is LOST at once; the baseline).
        max_extrapolation_s: how long a hidden joint keeps moving with its last velocity
            relative to the pelvis before its predicted pose is held, seconds.
        predicted_timeout_s: a prediction older than this becomes LOST, seconds.
        stale_after_s: the re-acquisition radius grows with the time a joint has been
            unmeasured, doubling after this many seconds.
        search_radius_px: how far from its predicted position a joint's partner blob may be
            found along the epipolar line, pixels.
        body_depth_m: how far in depth (along the left optical axis) a marker may lie from
            the body's median depth, metres; wrong left/right pairings land farther.
        min_depth_m, max_depth_m: accepted depth range of triangulated points, metres.
        reinitialise_below: re-initialise when fewer joints than this are TRACKED ...
        reinitialise_after_frames: ... for this many consecutive frames.
        bone_length_frames: frames of measured bones whose median fixes the person's bone
            lengths.
        body_height_m: prior body height for labelling before lengths are measured.
        calibration_warning_factor: warn about calibration or synchronisation when the
            median epipolar residual of tracked pairs exceeds this many tolerances.
    """

    epipolar_tolerance_px: float = tunable(
        2.0, 'largest accepted symmetric epipolar distance', 'px', 1e-06, 1000.0)
    max_reprojection_px: float = tunable(
        2.0, 'largest accepted mean reprojection error', 'px', 1e-06, 1000.0)
    bone_tolerance: float = tunable(
        0.08, 'largest accepted relative bone-length deviation of a limb segment (0.08 = 8 %)',
        '', 1e-06, 10.0)
    torso_bone_tolerance: float = tunable(
        0.2, 'the same for the torso segments (pelvis-chest-neck-head, pelvis-hips, '
        'chest-shoulders), which a real spine bends and stretches', '', 1e-06, 10.0)
    max_jump_m: float = tunable(
        0.3, 'largest accepted distance between a measurement and where the joint is expected, '
        'metres (rejects swaps and wrong pairings)', '', 1e-06, 100.0)
    reacquire_radius_m: float = tunable(
        0.3, 'how far from where it is expected a joint that was hidden for longer may be '
        'measured again', 'm', 1e-06, 100.0)
    predictor: str = tunable(
        'kalman', "'kalman', 'weighted' (the paper's) or 'none' (no prediction: a joint that is "
        'not measured is LOST at once; the baseline)', choices=PREDICTOR_CHOICES)
    max_extrapolation_s: float = tunable(
        0.05, 'how long a hidden joint keeps moving with its last velocity relative to the '
        'pelvis before its predicted pose is held', 's', 1e-06, 100.0)
    predicted_timeout_s: float = tunable(
        1.0, 'a prediction older than this becomes LOST', 's', 1e-06, 3600.0)
    stale_after_s: float = tunable(
        0.3, 'the re-acquisition radius grows with the time a joint has been unmeasured, '
        'doubling after this many seconds', '', 1e-06, 3600.0)
    search_radius_px: float = tunable(
        20.0, "how far from its predicted position a joint's partner blob may be found along the "
        'epipolar line', 'px', 1e-06, 1000.0)
    body_depth_m: float = tunable(
        0.6, "how far in depth (along the left optical axis) a marker may lie from the body's "
        'median depth, metres; wrong left/right pairings land farther', '', 1e-06, 100.0)
    min_depth_m: float = tunable(
        0.5, 'accepted depth range of triangulated points', 'm', 1e-06, 1000.0)
    max_depth_m: float = tunable(
        15.0, 'accepted depth range of triangulated points', 'm', 1e-06, 1000.0)
    reinitialise_below: int = tunable(
        6, 're-initialise when fewer joints than this are TRACKED ...', '', 1, 16)
    reinitialise_after_frames: int = tunable(
        5, '... for this many consecutive frames', '', 1, 1000000)
    bone_length_frames: int = tunable(
        30, "frames of measured bones whose median fixes the person's bone lengths", '', 1, 100000)
    body_height_m: float = tunable(
        1.75, 'prior body height for labelling before lengths are measured', '', 0.3, 3.0)
    calibration_warning_factor: float = tunable(
        4.0, 'warn about calibration or synchronisation when the median epipolar residual of '
        'tracked pairs exceeds this many tolerances', '', 1e-06, 1000.0)

    def __post_init__(self):
        positive = ('epipolar_tolerance_px', 'max_reprojection_px', 'bone_tolerance',
                    'torso_bone_tolerance',
                    'max_jump_m', 'reacquire_radius_m', 'max_extrapolation_s',
                    'predicted_timeout_s', 'stale_after_s', 'search_radius_px', 'body_depth_m',
                    'min_depth_m',
                    'calibration_warning_factor')
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise StereoMocapError(f'reconstruction parameter {name} must be a positive '
                                       f'finite number, got {value!r}')
        if self.max_depth_m <= self.min_depth_m:
            raise StereoMocapError(f'max_depth_m ({self.max_depth_m}) must exceed min_depth_m '
                                   f'({self.min_depth_m})')
        if self.predictor not in PREDICTOR_CHOICES:
            raise StereoMocapError(f'predictor {self.predictor!r} is not one of '
                                   f'{", ".join(PREDICTOR_CHOICES)}')
        if not 1 <= self.reinitialise_below <= NUM_JOINTS or self.reinitialise_after_frames < 1:
            raise StereoMocapError('reinitialise_below must be 1-16 and reinitialise_after_frames'
                                   ' at least 1')
        if self.bone_length_frames < 1:
            raise StereoMocapError('bone_length_frames must be at least 1')


class StereoReconstructor:
    """Stateful per-frame stereo reconstruction of the 16 joints.

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position of the left optical frame in the
            world frame (z up); the labelling needs "up" and the facing direction.
        config: tunables.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray],
                 config: ReconstructionConfig | None = None):
        self.rig = rig
        self.config = config or ReconstructionConfig()
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        if rotation.shape != (3, 3) or position.shape != (3,):
            raise StereoMocapError('world_from_left must be a (3, 3) rotation and a (3,) '
                                   'position in metres')
        self._world_rotation = rotation
        self._world_position = position
        self._prior = Skeleton.from_height(self.config.body_height_m)
        # Relative bone-length tolerance of the segment ending at each joint.
        self._bone_tolerances = np.array([
            self.config.torso_bone_tolerance if j in _TORSO else self.config.bone_tolerance
            for j in range(NUM_JOINTS)])
        self.reset()

    def reset(self) -> None:
        """Forget labels, predictions and measured bone lengths."""
        config = self.config
        # Limbs swing about a smoothly moving body: predict the pelvis on its own and the
        # other joints relative to it, holding a hidden limb's pose after a short
        # extrapolation (a swinging hand does not keep its velocity for long).
        self._predictor = (None if config.predictor == 'none' else make_predictor(
            config.predictor, root_relative=True,
            max_extrapolation_s=config.max_extrapolation_s))
        self._bones = BoneLengthEstimator(num_frames=config.bone_length_frames)
        self._initialised = False
        self._weak_frames = 0
        self._last_stamp = None
        self._frame_interval = None
        self._last_points = np.full((NUM_JOINTS, 3), np.nan)   # world, last measured
        self._previous_estimate = np.full((NUM_JOINTS, 3), np.nan)   # world, last frame
        self._residual_history: list[float] = []
        self._tolerances = self._bone_tolerances
        self._last_tracked_stamp = None

    # -- frames ------------------------------------------------------------------------------

    def to_world(self, points_left: np.ndarray) -> np.ndarray:
        """(N, 3) left optical frame -> world frame, metres."""
        return np.asarray(points_left) @ self._world_rotation.T + self._world_position

    def to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world frame -> left optical frame, metres."""
        return (np.asarray(points_world) - self._world_position) @ self._world_rotation

    @property
    def initialised(self) -> bool:
        """Whether the joints carry labels."""
        return self._initialised

    @property
    def bone_lengths(self) -> np.ndarray:
        """(16,) this person's measured bone lengths, metres (NaN until measured)."""
        return self._bones.lengths

    @property
    def bone_lengths_ready(self) -> bool:
        """Whether the bone lengths are measured (and now held)."""
        return self._bones.is_ready

    def person_skeleton(self, default: Skeleton) -> Skeleton:
        """This person's skeleton: measured lengths along ``default``'s rest directions."""
        return self._bones.skeleton(default)

    # -- the frame update ---------------------------------------------------------------------

    def update(self, stamp_s: float, left: ViewObservation,
               right: ViewObservation) -> ReconstructionResult:
        """Reconstruct one stereo frame.

        Args:
            stamp_s: the capture stamp of the pair, seconds (strictly increasing; a stamp
                that goes back, e.g. a looping bag, resets the reconstruction).
            left: the left tracker's observation of this pair.
            right: the right tracker's observation of this pair.

        Returns:
            The frame's joints, states, diagnostics and the hints for the next frame.
        """
        stamp_s = float(stamp_s)
        warnings: list[str] = []
        if self._last_stamp is not None and stamp_s <= self._last_stamp:
            warnings.append(f'stamp {stamp_s:.6f} s is not after the previous '
                            f'{self._last_stamp:.6f} s: reconstruction reset (a bag loop?)')
            self.reset()
        if self._last_stamp is not None:
            self._frame_interval = stamp_s - self._last_stamp
        left = _sanitised(left, 'left', warnings)
        right = _sanitised(right, 'right', warnings)
        if self._initialised:
            result = self._track(stamp_s, left, right, warnings)
        else:
            result = self._initialise(stamp_s, left, right, warnings)
        self._last_stamp = stamp_s
        return result

    def _initialise(self, stamp_s, left, right, warnings) -> ReconstructionResult:
        config = self.config
        # Every blob counts before labelling: the trackers' own (stale) labels included.
        left_blobs = _all_blobs(left)
        right_blobs = _all_blobs(right)
        pairs = self._one_to_one_pairs(left_blobs, right_blobs)
        points = np.full((NUM_JOINTS, 3), np.nan)
        states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        reprojection = np.full(NUM_JOINTS, np.nan)
        residual = np.full(NUM_JOINTS, np.nan)
        hints_left = hints_right = MarkerHints.none()
        if len(pairs) < 10:
            warnings.append(
                f'cannot initialise: only {len(pairs)} markers were matched between the views '
                f'({left_blobs.shape[0]} blobs left, {right_blobs.shape[0]} right; labelling '
                f'needs at least 10 of the 16): check that the whole person is in both images, '
                f'the marker detection threshold, and the calibration')
        else:
            tri = triangulate(self.rig, left_blobs[pairs[:, 0]], right_blobs[pairs[:, 1]])
            good = tri.valid & (tri.reprojection_error_px <= config.max_reprojection_px)
            candidates = self.to_world(tri.points[good])
            labelling = label_candidates(candidates, self._facing_direction(),
                                         skeleton=self._prior)
            turned = self._heading_change_deg(labelling.heading_rad)
            recently = (self._last_tracked_stamp is not None
                        and stamp_s - self._last_tracked_stamp <= _RELABEL_MEMORY_S)
            if labelling.ok and recently and turned > _MAX_RELABEL_TURN_DEG:
                # A person seen from behind looks like one facing the rig, mirrored: after
                # tracking is lost, a labelling that turns the body around is a mirror image.
                warnings.append(
                    f're-initialisation refused: it would turn the person by {turned:.0f} deg '
                    f'from the last tracked heading (a mirrored labelling); waiting for the '
                    f'person to face the cameras again')
            elif not labelling.ok:
                warnings.append('cannot initialise: ' + '; '.join(labelling.problems))
            else:
                assigned = labelling.candidate_index >= 0
                rows = np.flatnonzero(good)[labelling.candidate_index[assigned]]
                points[assigned] = tri.points[rows]
                states[assigned] = TrackState.TRACKED
                reprojection[assigned] = tri.reprojection_error_px[rows]
                residual[assigned] = tri.epipolar_residual_px[rows]
                label_left = np.full((NUM_JOINTS, 2), np.nan)
                label_right = np.full((NUM_JOINTS, 2), np.nan)
                label_left[assigned] = left_blobs[pairs[rows, 0]]
                label_right[assigned] = right_blobs[pairs[rows, 1]]
                self._initialised = True
                self._weak_frames = 0
                self._update_models(stamp_s, points, states)
                hints_left, hints_right = self._hints(stamp_s, points, states, label_left,
                                                      label_right, assigned, assigned)
        return self._result(stamp_s, points, states, reprojection, residual, hints_left,
                            hints_right, warnings)

    def _track(self, stamp_s, left, right, warnings) -> ReconstructionResult:
        config = self.config
        lengths, self._tolerances = self._lengths_and_tolerances()
        age = (self._predictor.time_since_measured(stamp_s) if self._predictor is not None
               else np.full(NUM_JOINTS, np.inf))

        points = np.full((NUM_JOINTS, 3), np.nan)
        states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        reprojection = np.full(NUM_JOINTS, np.nan)
        residual = np.full(NUM_JOINTS, np.nan)
        label_left = np.zeros(NUM_JOINTS, dtype=bool)
        label_right = np.zeros(NUM_JOINTS, dtype=bool)
        left_pixels = left.positions.copy()
        right_pixels = right.positions.copy()
        seen_left = left.tracked.copy()
        seen_right = right.tracked.copy()

        both = seen_left & seen_right
        if np.any(both):
            tri = triangulate(self.rig, left.positions[both], right.positions[both])
            rows = np.flatnonzero(both)
            residual[rows] = tri.epipolar_residual_px
            self._note_residuals(tri.epipolar_residual_px, warnings)
            ok = (tri.valid & (tri.epipolar_residual_px <= config.epipolar_tolerance_px)
                  & (tri.reprojection_error_px <= config.max_reprojection_px))
            points[rows[ok]] = tri.points[ok]
            reprojection[rows[ok]] = tri.reprojection_error_px[ok]
            states[rows[ok]] = TrackState.TRACKED

        reference = self._reference_positions()
        self._reject_inconsistent_bones(points, states, lengths, reference)
        expected = self._expected_positions(reference, points, states)
        gate = np.full(NUM_JOINTS, config.max_jump_m)
        gate[~np.all(np.isfinite(expected), axis=1)] = np.inf
        expected_px = self.rig.project(expected)
        reappearing = _ReappearingMarkers(self, left.blobs, right.blobs, points)

        # Parents come before children in JOINT_NAMES, so one pass validates the tree.
        for j in range(NUM_JOINTS):
            if states[j] == TrackState.TRACKED and not self._plausible(
                    j, points, states, expected, gate, lengths):
                states[j] = TrackState.LOST
                points[j] = np.nan
                reprojection[j] = np.nan
                # Which view went wrong? One far from where the joint should be (or the
                # farther one): treat it as not seeing the joint, and tell its tracker where
                # to look instead.
                off = np.array([np.linalg.norm(pixels[j] - expected_px[v][j])
                                for v, pixels in enumerate((left.positions, right.positions))])
                if np.all(np.isfinite(off)):
                    wrong = off > _VIEW_DISAGREEMENT_PX
                    if not np.any(wrong):
                        wrong = off == off.max()
                    if wrong[0]:
                        seen_left[j], label_left[j] = False, True
                        left_pixels[j] = expected_px[0][j]
                    if wrong[1]:
                        seen_right[j], label_right[j] = False, True
                        right_pixels[j] = expected_px[1][j]
            if states[j] == TrackState.TRACKED:
                continue
            if seen_left[j] != seen_right[j]:
                # One view only: look for the partner along the epipolar line in the other.
                view = 'left' if seen_left[j] else 'right'
                found = self._epipolar_search(j, view, left, right, expected)
                if found is not None:
                    trial = points.copy()
                    trial[j] = found[0]
                    trial_states = states.copy()
                    trial_states[j] = TrackState.TRACKED
                    if self._plausible(j, trial, trial_states, expected, gate, lengths):
                        points[j], reprojection[j], residual[j], other_px = found
                        states[j] = TrackState.TRACKED
                        if view == 'left':
                            right_pixels[j], label_right[j] = other_px, True
                        else:
                            left_pixels[j], label_left[j] = other_px, True
                        continue
            found = reappearing.claim(j, points, states, expected, lengths, age[j])
            if found is not None:
                points[j], reprojection[j], residual[j], left_px, right_px = found
                states[j] = TrackState.TRACKED
                left_pixels[j], right_pixels[j] = left_px, right_px
                label_left[j] = label_right[j] = True
                continue
            placed = self._complete_from_parent(j, seen_left[j], seen_right[j], left, right,
                                                points, states, expected, lengths)
            if placed is not None:
                points[j] = placed
                states[j] = TrackState.PREDICTED
            elif age[j] <= config.predicted_timeout_s and np.all(np.isfinite(expected[j])):
                points[j] = _on_bone_sphere(j, expected[j], points, lengths)
                states[j] = TrackState.PREDICTED

        tracked_count = int(np.count_nonzero(states == TrackState.TRACKED))
        self._weak_frames = (self._weak_frames + 1
                             if tracked_count < config.reinitialise_below else 0)
        if tracked_count >= config.reinitialise_below:
            self._last_tracked_stamp = stamp_s
        if self._weak_frames >= config.reinitialise_after_frames:
            warnings.append(f'only {tracked_count} joints tracked for {self._weak_frames} '
                            f'frames: re-initialising from the blobs')
            self._initialised = False
            self._weak_frames = 0
        self._update_models(stamp_s, points, states)
        next_expected = np.where(np.all(np.isfinite(points), axis=1)[:, None], points, expected)
        hints_left, hints_right = self._hints(stamp_s, next_expected, states, left_pixels,
                                              right_pixels, label_left, label_right)
        return self._result(stamp_s, points, states, reprojection, residual, hints_left,
                            hints_right, warnings)

    def _reference_positions(self) -> np.ndarray:
        """(16, 3) every joint's last estimate (measured or predicted), left frame; NaN if never.

        This, moved rigidly onto the torso measured in the new frame, is where a joint is
        expected. (Extrapolating each joint's own velocity instead was measured to do worse:
        on the 10 s turn it lost track of twice as many joint-frames, because a limb that
        passes behind the body does not keep its velocity, while it does turn with the body.)
        """
        return self.to_left(self._previous_estimate)

    def _expected_positions(self, reference, points, states) -> np.ndarray:
        """(16, 3) where each joint should be now, left optical frame (NaN if never seen).

        The reference pose (``_reference_positions``) moved rigidly onto the torso joints
        measured in this frame, so expectations follow the body even when an extrapolation
        drifted, and a hidden arm turns with a turning body.
        """
        return _aligned_to_torso(reference, points, states)

    # -- pieces -------------------------------------------------------------------------------

    def _facing_direction(self) -> np.ndarray:
        """Unit horizontal vector in the world from the rig towards the scene."""
        forward = self._world_rotation[:, 2].copy()
        forward[2] = 0.0
        norm = np.linalg.norm(forward)
        if norm < 1e-6:
            raise StereoMocapError('the left camera looks straight up or down: set '
                                   'world_from_left so the rig looks across the room')
        return forward / norm

    def _heading_change_deg(self, heading_rad: float) -> float:
        """Angle (deg) between a heading and the last tracked one (0 before any tracking)."""
        hips = self._last_points[[JOINT_INDEX['l_hip'], JOINT_INDEX['r_hip']]]
        if not np.all(np.isfinite(hips)) or not np.isfinite(heading_rad):
            return 0.0
        left = hips[0] - hips[1]
        forward = np.cross(left, [0.0, 0.0, 1.0])
        last = np.arctan2(forward[1], forward[0])
        return float(np.degrees(abs(np.angle(np.exp(1j * (heading_rad - last))))))

    def _one_to_one_pairs(self, left_blobs: np.ndarray, right_blobs: np.ndarray) -> np.ndarray:
        """(K, 2) left/right blob indices paired one-to-one under the epipolar constraint.

        On a horizontal rig every blob on the same image row is an epipolar candidate, so
        the assignment also prefers depths near the median depth of all candidates: the
        person is compact in depth, wrong pairings are not.
        """
        config = self.config
        if left_blobs.shape[0] == 0 or right_blobs.shape[0] == 0:
            return np.zeros((0, 2), dtype=int)
        candidates = match_candidates(self.rig, left_blobs, right_blobs,
                                      config.epipolar_tolerance_px, config.min_depth_m,
                                      config.max_depth_m)
        if len(candidates) == 0:
            return np.zeros((0, 2), dtype=int)
        median_depth = float(np.median(candidates.depth_m))
        depth_offset = np.abs(candidates.depth_m - median_depth)
        # A wrong pairing of two markers on one image row lands far in front of or behind
        # the person: outside the body's depth it is no candidate at all.
        near = depth_offset <= config.body_depth_m
        cost = np.full((left_blobs.shape[0], right_blobs.shape[0]), 1e6)
        pair_cost = (candidates.residual_px / config.epipolar_tolerance_px
                     + depth_offset / 0.5)
        np.minimum.at(cost, (candidates.left_index[near], candidates.right_index[near]),
                      pair_cost[near])
        rows, cols = linear_sum_assignment(cost)
        keep = cost[rows, cols] < 1e6
        return np.stack([rows[keep], cols[keep]], axis=1)

    def _predict(self, stamp_s: float) -> np.ndarray:
        if self._predictor is None:
            return np.full((NUM_JOINTS, 3), np.nan)
        return self._predictor.predict(stamp_s)

    def _lengths_and_tolerances(self) -> tuple[np.ndarray, np.ndarray]:
        """(16,) bone lengths (m) and relative tolerances to check this frame against.

        Measured lengths where this person's are known; before that, the prior skeleton's,
        with a tolerance three times as wide (capped at 35 %), so a joint that was missing
        at initialisation can still be found at roughly the right distance from its parent.
        """
        measured = self._bones.lengths
        known = np.isfinite(measured)
        if np.all(known[1:]):
            return measured, self._bone_tolerances
        fallback = self._bones.skeleton(self._prior).bone_lengths
        lengths = np.where(known, measured, fallback)
        tolerances = np.where(known, self._bone_tolerances,
                              np.minimum(3.0 * self._bone_tolerances, 0.35))
        return lengths, tolerances

    def _reject_inconsistent_bones(self, points, states, lengths, reference) -> None:
        """Reject measured joints whose bones to measured neighbours have the wrong length.

        A wrong measurement spoils every bone it ends; a right one only the bone shared with a
        wrong neighbour. So, repeatedly, the joint with the most wrong bones (net of right
        ones) is rejected until every bone between measured joints is right; between equals,
        the one farther from where it was expected (a wrong limb chain agrees with itself, not
        with its history). Rejected joints are LOST here and may be measured again later in
        the frame.
        """
        surprise = np.linalg.norm(points - reference, axis=1)
        surprise[~np.isfinite(surprise)] = 0.0
        tolerances = self._tolerances
        while True:
            tracked = states == TrackState.TRACKED
            score = np.zeros(NUM_JOINTS)
            worst_deviation = np.zeros(NUM_JOINTS)
            for parent, child in SEGMENTS:
                if not (tracked[parent] and tracked[child]) or not np.isfinite(lengths[child]):
                    continue
                length = np.linalg.norm(points[child] - points[parent])
                # Deviation in units of the segment's tolerance: above 1 is a wrong bone.
                deviation = abs(length - lengths[child]) / lengths[child] / tolerances[child]
                vote = 1.0 if deviation > 1.0 else -1.0
                for joint in (parent, child):
                    score[joint] += vote
                    worst_deviation[joint] = max(worst_deviation[joint], deviation)
            candidates = np.flatnonzero(tracked & (worst_deviation > 1.0))
            if candidates.size == 0:
                return
            # Most wrong bones first (net of right ones), then the more surprising joint.
            worst = candidates[np.lexsort((-surprise[candidates], -score[candidates]))[0]]
            states[worst] = TrackState.LOST
            points[worst] = np.nan

    def _plausible(self, j, points, states, expected, gate, lengths) -> bool:
        """Whether joint j's point fits its bone to its parent and where it is expected.

        The bone is checked against a measured parent, and, with twice the tolerance,
        against a predicted one (a marker that latched onto a neighbour's blob is usually
        far off its bone length even from an approximate parent).
        """
        parent = PARENTS[j]
        if parent >= 0 and np.isfinite(lengths[j]) and np.all(np.isfinite(points[parent])):
            tolerance = self._tolerances[j]
            if states[parent] != TrackState.TRACKED:
                tolerance *= 2.0
            length = np.linalg.norm(points[j] - points[parent])
            if abs(length - lengths[j]) > tolerance * lengths[j]:
                return False
        return not np.linalg.norm(points[j] - expected[j]) > gate[j]

    def _epipolar_search(self, j, view, left, right, expected):
        """Find joint j's partner among the other view's unclaimed blobs.

        Returns:
            (point_left (3,), reprojection px, residual px, partner pixel (2,)) or None.
        """
        config = self.config
        seen, other = (left, right) if view == 'left' else (right, left)
        if other.blobs.shape[0] == 0:
            return None
        near = None
        if np.all(np.isfinite(expected[j])):
            left_px, right_px = self.rig.project(expected[j][None])
            near = (right_px if view == 'left' else left_px)[0]
            if not np.all(np.isfinite(near)):
                near = None
        if near is None:
            return None   # without a prediction, a blob on the line could be any marker
        match = search_along_epipolar_line(
            self.rig, seen.positions[j], view, other.blobs, config.epipolar_tolerance_px,
            near_px=near, max_distance_px=config.search_radius_px,
            min_depth_m=config.min_depth_m, max_depth_m=config.max_depth_m)
        if match.index < 0:
            return None
        partner = other.blobs[match.index]
        pair = ((seen.positions[j], partner) if view == 'left' else (partner, seen.positions[j]))
        tri = triangulate(self.rig, pair[0][None], pair[1][None])
        if not tri.valid[0] or tri.reprojection_error_px[0] > config.max_reprojection_px:
            return None
        return tri.points[0], tri.reprojection_error_px[0], tri.epipolar_residual_px[0], partner

    def _complete_from_parent(self, j, seen_left, seen_right, left, right, points, states,
                              expected, lengths):
        """Place a joint seen in one view on its ray at its bone length from its parent."""
        parent = PARENTS[j]
        # A predicted parent will do too: the joint stays exact in the view that sees it,
        # and only its depth inherits the parent's error.
        if (parent < 0 or seen_left == seen_right or states[parent] == TrackState.LOST
                or not np.all(np.isfinite(points[parent])) or not np.isfinite(lengths[j])):
            return None
        view, observation = ('left', left) if seen_left else ('right', right)
        prefer = expected[j] if np.all(np.isfinite(expected[j])) else None
        placed = ray_sphere_point(self.rig, view, observation.positions[j], points[parent],
                                  lengths[j], prefer)
        if not placed.on_sphere:
            return None
        return placed.point

    def _update_models(self, stamp_s, points_left, states) -> None:
        tracked = states == TrackState.TRACKED
        world = self.to_world(points_left)
        if self._predictor is not None:
            self._predictor.update(stamp_s, world, tracked)
        self._bones.update(world, tracked)
        self._last_points[tracked] = world[tracked]
        estimated = np.all(np.isfinite(world), axis=1)
        self._previous_estimate = np.where(estimated[:, None], world, self._previous_estimate)

    def _hints(self, stamp_s, expected_left, states, left_pixels, right_pixels, label_left,
               label_right):
        """Hints for the next frame: expected positions, and labels where we assign blobs.

        A joint measured now is expected where the predictor puts it at the next stamp; any
        other joint where this frame expected it (the predictor alone would let it drift).
        """
        interval = self._frame_interval or (1.0 / 30.0)
        tracked = (states == TrackState.TRACKED)[:, None]
        if self._predictor is not None:
            predicted = self.to_left(self._predictor.predict(stamp_s + interval))
            predicted_left = np.where(tracked, predicted, expected_left)
        else:
            # Without a motion model the best guess is where a joint is now.
            predicted_left = expected_left
        projected = self.rig.project(predicted_left)
        hints = []
        for view_pixels, measured_pixels, labels in ((projected[0], left_pixels, label_left),
                                                     (projected[1], right_pixels, label_right)):
            positions = view_pixels.copy()
            hint_states = np.where(np.all(np.isfinite(positions), axis=1),
                                   TrackState.PREDICTED, TrackState.LOST).astype(np.uint8)
            # A label names the blob matched in this frame; where the joint has a prediction
            # the label moves with it, so the tracker finds the blob in its next image.
            use_label = labels & np.all(np.isfinite(measured_pixels), axis=1)
            moved = np.where(np.all(np.isfinite(positions), axis=1)[:, None], positions,
                             measured_pixels)
            positions[use_label] = moved[use_label]
            hint_states[use_label] = TrackState.TRACKED
            hints.append(MarkerHints(positions, hint_states))
        return hints[0], hints[1]

    def _note_residuals(self, residuals: np.ndarray, warnings: list[str]) -> None:
        """Warn when tracked pairs are systematically off their epipolar lines."""
        config = self.config
        finite = residuals[np.isfinite(residuals)]
        self._residual_history = (self._residual_history + finite.tolist())[-240:]
        if len(self._residual_history) >= 40:
            median = float(np.median(self._residual_history))
            if median > config.calibration_warning_factor * config.epipolar_tolerance_px:
                warnings.append(
                    f'median epipolar residual {median:.1f} px is far above the '
                    f'{config.epipolar_tolerance_px:.1f} px tolerance: check the calibration '
                    f'(camera_info matches these cameras, left and right not swapped) and '
                    f'that the two images of a pair are captured at the same time')

    def _result(self, stamp_s, points, states, reprojection, residual, hints_left, hints_right,
                warnings) -> ReconstructionResult:
        points = np.where((states == TrackState.LOST)[:, None], np.nan, points)
        return ReconstructionResult(
            stamp_s=stamp_s, points_left=points, points_world=self.to_world(points),
            states=states, reprojection_error_px=reprojection, epipolar_residual_px=residual,
            hints_left=hints_left, hints_right=hints_right, initialised=self._initialised,
            warnings=tuple(warnings))


class _ReappearingMarkers:
    """Markers that reappear in both views at once.

    This is the paper's matching of predicted 3D points with newly reconstructed ones. The
    unclaimed blobs of both views are paired under the epipolar constraint and
    triangulated once per frame; a joint that is not tracked claims the candidate that lies
    at its bone length from its parent and nearest where it is expected.
    """

    def __init__(self, reconstructor: 'StereoReconstructor', left_blobs, right_blobs,
                 body_points):
        self._used_left: set[int] = set()
        self._used_right: set[int] = set()
        self._points = np.zeros((0, 3))
        self._config = reconstructor.config
        self._tolerances = reconstructor._tolerances
        if left_blobs.shape[0] == 0 or right_blobs.shape[0] == 0:
            return
        config = reconstructor.config
        pairs = match_candidates(reconstructor.rig, left_blobs, right_blobs,
                                 config.epipolar_tolerance_px, config.min_depth_m,
                                 config.max_depth_m)
        if len(pairs) == 0:
            return
        tri = triangulate(reconstructor.rig, left_blobs[pairs.left_index],
                          right_blobs[pairs.right_index])
        good = tri.valid & (tri.reprojection_error_px <= config.max_reprojection_px)
        body = body_points[np.all(np.isfinite(body_points), axis=1)]
        if body.shape[0]:
            # Wrong pairings of two blobs on one image row land far off the body's depth.
            with np.errstate(invalid='ignore'):
                good &= np.abs(tri.points[:, 2] - np.median(body[:, 2])) <= config.body_depth_m
        self._points = tri.points[good]
        self._errors = tri.reprojection_error_px[good]
        self._residuals = tri.epipolar_residual_px[good]
        self._left_index = pairs.left_index[good]
        self._right_index = pairs.right_index[good]
        self._left_px = left_blobs[self._left_index]
        self._right_px = right_blobs[self._right_index]

    def claim(self, j, points, states, expected, lengths, age_s: float):
        """The best candidate for joint j, or None; a claimed blob pair is not offered again.

        Returns:
            (point (3,), reprojection px, residual px, left pixel (2,), right pixel (2,)).
        """
        if self._points.shape[0] == 0:
            return None
        free = np.array([a not in self._used_left and b not in self._used_right
                         for a, b in zip(self._left_index, self._right_index, strict=True)])
        parent = PARENTS[j]
        has_prediction = bool(np.all(np.isfinite(expected[j])))
        has_bone = (parent >= 0 and states[parent] == TrackState.TRACKED
                    and np.isfinite(lengths[j]))
        if not has_prediction and not has_bone:
            return None
        ok = free.copy()
        cost = np.zeros(self._points.shape[0])
        if has_bone:
            bone = np.linalg.norm(self._points - points[parent], axis=1)
            deviation = np.abs(bone - lengths[j]) / lengths[j]
            ok &= deviation <= self._tolerances[j]
            cost += deviation
        on_bone = ok.copy()
        if has_prediction:
            # The longer a joint is unseen, the farther it may have gone from its
            # expectation (a limb swings on while the prediction holds it).
            radius = self._config.reacquire_radius_m * min(
                1.0 + age_s / self._config.stale_after_s, 2.0)
            distance = np.linalg.norm(self._points - expected[j], axis=1)
            ok &= distance <= radius
            cost += distance / radius
        lost = age_s > self._config.predicted_timeout_s
        if not np.any(ok) and lost and has_bone and np.count_nonzero(on_bone) == 1:
            # A LOST joint's expectation may be far off (a fast limb lost for a while): a
            # single candidate at the right distance from the measured parent is taken all
            # the same. (Not for a joint hidden briefly: there a lone candidate is more
            # likely a wrong left/right pairing of two other blobs on one image row.)
            ok = on_bone
        elif not has_prediction and np.count_nonzero(ok) != 1:
            return None   # on the bone sphere alone, only an unambiguous candidate will do
        if not np.any(ok):
            return None
        best = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
        self._used_left.add(int(self._left_index[best]))
        self._used_right.add(int(self._right_index[best]))
        return (self._points[best], self._errors[best], self._residuals[best],
                self._left_px[best], self._right_px[best])


def _aligned_to_torso(reference: np.ndarray, points: np.ndarray,
                      states: np.ndarray) -> np.ndarray:
    """Move a reference pose rigidly onto the torso joints measured now.

    Args:
        reference: (16, 3) a pose (metres), NaN rows allowed.
        points: (16, 3) this frame's measured points.
        states: (16,) their states.

    Returns:
        (16, 3) the reference after the best rigid fit of its torso joints onto the measured
        ones (a fit is retried without anchors that disagree by more than 5 cm); translated
        only with fewer than three anchors; unchanged with none.
    """
    usable = (states == TrackState.TRACKED) & np.all(np.isfinite(reference), axis=1)
    anchors = np.array([j for j in _TORSO if usable[j]], dtype=int)

    for _ in range(2):
        if anchors.size >= 3:
            source, target = reference[anchors], points[anchors]
            source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
            rotation = best_fit_rotation(source - source_mean, target - target_mean)
            moved = (reference - source_mean) @ rotation.T + target_mean
            misfit = np.linalg.norm(moved[anchors] - target, axis=1)
            if np.all(misfit <= 0.05) or np.count_nonzero(misfit <= 0.05) < 3:
                return moved
            anchors = anchors[misfit <= 0.05]
    if anchors.size:
        return reference + np.median(points[anchors] - reference[anchors], axis=0)
    return reference


def _on_bone_sphere(j, predicted, points, lengths):
    """Move a predicted joint onto the sphere of its bone length around its parent."""
    parent = PARENTS[j]
    if parent < 0 or not np.isfinite(lengths[j]) or not np.all(np.isfinite(points[parent])):
        return predicted
    direction = predicted - points[parent]
    norm = np.linalg.norm(direction)
    if norm < 1e-9:
        return predicted
    return points[parent] + direction * (lengths[j] / norm)


def _all_blobs(observation: ViewObservation) -> np.ndarray:
    """(M, 2) every blob of a view: the unclaimed ones and the positions of tracked joints."""
    return np.concatenate([observation.blobs, observation.positions[observation.tracked]])


def _sanitised(observation: ViewObservation, view: str, warnings: list[str]) -> ViewObservation:
    """Drop non-finite positions flagged TRACKED (and non-finite blobs), with a warning."""
    tracked = observation.tracked
    bad = tracked & ~np.all(np.isfinite(observation.positions), axis=1)
    bad_blobs = ~np.all(np.isfinite(observation.blobs), axis=1)
    if not np.any(bad) and not np.any(bad_blobs):
        return observation
    warnings.append(f'{view} observation has {int(bad.sum())} tracked joints and '
                    f'{int(bad_blobs.sum())} blobs with NaN/inf pixels: ignored (check the '
                    f'{view} tracker)')
    states = observation.states.copy()
    states[bad] = TrackState.LOST
    positions = observation.positions.copy()
    positions[bad] = np.nan
    return ViewObservation(positions, states, observation.errors,
                           observation.blobs[~bad_blobs])
