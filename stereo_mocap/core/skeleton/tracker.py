"""The skeleton tracker: one stereo frame in, the fitted body and its 16 labelled joints out.

Per frame (``SkeletonTracker.update``):

1. **Predict** the pose with constant velocity (``motion``) and project its joints into both
   views.
2. **Assign** each view's blobs to the joints, with an "occluded" option and gates about the
   predictions (``assignment``); a joint assigned in both views must satisfy the epipolar
   constraint.
3. **Fit** the pose to the assigned markers in image space (``fit``: robust Gauss-Newton,
   analytic Jacobian, joint limits, the prediction as prior). A marker far off the fitted
   joint afterwards is an outlier: it is dropped and the pose refitted.
4. **States**: a joint with a marker in at least one view is TRACKED; one hidden in both is
   PREDICTED (placed by the chain and the motion model) until ``predicted_timeout_s``, then
   LOST.
5. **Hints** for the trackers' next images (``hints``), the person model's calibration in the
   first frames (``person``), the motion model's velocity.

Tracking starts (and restarts after it was lost: too few markers assigned for a while) by
labelling the blobs in the start pose (``initialise``).

Frames: observations are raw pixels; the fit works in ideal (undistorted) pixels and the world
frame (z up); results are given in the world and the left optical frame.
"""

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from stereo_mocap.core.body.capsules import hidden_by_body, segment_radii
from stereo_mocap.core.body.joint_angles import DOF_NAMES, JointAngleSolver
from stereo_mocap.core.body.skeleton import JOINT_INDEX, NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.assignment import (
    AssignmentConfig,
    assign_view,
    gate_radii,
    symmetric_epipolar_distance,
)
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose, FitConfig, fit_pose
from stereo_mocap.core.skeleton.hints import view_hints
from stereo_mocap.core.skeleton.hypotheses import HypothesesConfig, LimbSwapMonitor
from stereo_mocap.core.skeleton.initialise import InitialiseConfig, initialise, one_to_one_pairs
from stereo_mocap.core.skeleton.kinematics import DOF_MOVES, PARAM_MOVES_JOINT, BodyKinematics
from stereo_mocap.core.skeleton.labels import (
    ViewCandidates,
    check_epipolar,
    decide_left_right,
    reacquire,
    two_view_markers,
    view_candidates,
)
from stereo_mocap.core.skeleton.motion import MotionConfig, MotionModel
from stereo_mocap.core.skeleton.offsets import MarkerOffsets, OffsetConfig
from stereo_mocap.core.skeleton.person import PersonCalibrationConfig, PersonModel
from stereo_mocap.core.skeleton.reacquire import ReacquireConfig
from stereo_mocap.core.skeleton.rivalry import Rival, Rivalry
from stereo_mocap.core.skeleton.search import SearchConfig, explained_markers, search_pose
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation

# The limbs' joints and angles (shoulders, elbows, hips, knees, and what they move).
_LIMB_JOINTS = np.array([JOINT_INDEX[f'{side}_{name}'] for side in 'rl'
                         for name in ('elbow', 'wrist', 'knee', 'ankle')])
_LIMB_DOFS = np.array([i for i, name in enumerate(DOF_NAMES)
                       if name.split('_')[1] in ('shoulder', 'elbow', 'hip', 'knee')])
# A triangulated seed closer than this to the prediction (every angle) is not worth a fit.
_SEED_MIN_CHANGE_RAD = 0.05


@dataclass(frozen=True)
class SkeletonTrackerConfig:
    """Tunables of the skeleton tracker.

    Attributes:
        fit, motion, assignment, initialise, person, reacquire, hypotheses, offsets, search:
            the parts' tunables.
        body_height_m: prior body height before labelling measures the person, metres.
        max_residual_px: a marker farther than this from its fitted joint is an outlier.
        seed_below_px: the fit from the triangulated seed is tried only when the fit from
            the prediction leaves a marker farther than this from its joint, pixels.
        predicted_timeout_s: a joint the body hides in both views is LOST after this long.
        unexplained_timeout_s: a joint unseen in both views that the body does not hide
            (the model lost its marker) is LOST after this long (0: at once).
        lost_min_joints: tracking is lost when fewer joints than this have a marker ...
        lost_after_frames: ... for this many consecutive frames (then re-initialise).
        restart_gap_s: a pair this long after the previous one starts afresh (labelling,
            or the last pose without velocity when the pose cannot be labelled), seconds.
        start_prior_factor: the prior's sigmas are this much wider on the first frame.
    """

    fit: FitConfig = field(default_factory=FitConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    assignment: AssignmentConfig = field(default_factory=AssignmentConfig)
    initialise: InitialiseConfig = field(default_factory=InitialiseConfig)
    person: PersonCalibrationConfig = field(default_factory=PersonCalibrationConfig)
    reacquire: ReacquireConfig = field(default_factory=ReacquireConfig)
    hypotheses: HypothesesConfig = field(default_factory=HypothesesConfig)
    offsets: OffsetConfig = field(default_factory=OffsetConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    body_height_m: float = 1.75
    max_residual_px: float = 8.0
    seed_below_px: float = 1.0
    predicted_timeout_s: float = 1.0
    unexplained_timeout_s: float = 0.0
    lost_min_joints: int = 5
    lost_after_frames: int = 8
    restart_gap_s: float = 0.3
    start_prior_factor: float = 4.0

    def __post_init__(self):
        if not self.max_residual_px > 0 or not self.predicted_timeout_s > 0:
            raise StereoMocapError('max_residual_px and predicted_timeout_s must be positive')
        if not self.unexplained_timeout_s >= 0:
            raise StereoMocapError('unexplained_timeout_s must be >= 0')
        if not 1 <= self.lost_min_joints <= NUM_JOINTS or self.lost_after_frames < 1:
            raise StereoMocapError('lost_min_joints must be 1-16, lost_after_frames >= 1')


class SkeletonTracker:
    """Stateful per-frame skeleton tracking of one person seen by a stereo rig.

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world frame (z up).
        config: tunables.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray],
                 config: SkeletonTrackerConfig | None = None):
        self.rig = rig
        self.config = config or SkeletonTrackerConfig()
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        if rotation.shape != (3, 3) or position.shape != (3,):
            raise StereoMocapError('world_from_left must be a (3, 3) rotation and a (3,) '
                                   'position in metres')
        self._world = (rotation, position)
        self.views = CameraViews.from_stereo(rig, self._world)
        # F for ideal pixels of both views (the cameras' own K, distortion removed).
        self._fundamental = rig.fundamental_matrix
        self.person = PersonModel(Skeleton.from_height(self.config.body_height_m),
                                  self.config.person)
        self.motion = MotionModel(self.config.motion)
        self._swaps = LimbSwapMonitor(self.config.hypotheses)
        self._offsets = MarkerOffsets(self.config.offsets)
        self.reset()

    def reset(self) -> None:
        """Forget the person, the pose and the labels."""
        self.person.reset()
        self.motion.reset()
        self._swaps.reset()
        self._offsets.reset()
        self._kinematics = BodyKinematics(self.person.skeleton)
        self._kinematics_version = -1
        self.pose: BodyPose | None = None
        self._fitted_pixels = None            # (2, 16, 2) ideal pixels of the last fit
        self._last_stamp: float | None = None
        self._last_seen = np.full((2, NUM_JOINTS), -np.inf)   # per view, stamp
        self._last_fitted_stamp = -np.inf
        self._behind_body = np.zeros(NUM_JOINTS, dtype=bool)   # in both views, this frame
        self._last_any = np.full(NUM_JOINTS, -np.inf)
        self._weak_frames = 0
        self._explained = 0           # marker-views the last fit explained (``search``)
        self._rivalry: Rivalry | None = None    # poses the last search found, followed
        self._free_frames = 0         # consecutive frames with blobs no joint explains
        self._last_search = -np.inf   # stamp of the last search

    @property
    def initialised(self) -> bool:
        """Whether a pose is being tracked."""
        return self.pose is not None

    @property
    def explained(self) -> int:
        """Marker-views the last frame's fit explained (``search.explained_markers``)."""
        return self._explained

    @property
    def skeleton(self) -> Skeleton:
        """The person's skeleton as fitted now (the prior until calibrated)."""
        return self._kinematics.skeleton

    def to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world frame -> left optical frame, metres."""
        rotation, position = self._world
        return (np.asarray(points_world) - position) @ rotation

    # -- the frame update ---------------------------------------------------------------------

    def update(self, stamp_s: float, left: ViewObservation,
               right: ViewObservation) -> ReconstructionResult:
        """Track one stereo frame.

        After a gap the pose is searched afresh (``search``) and the best headings are
        followed as rival trackers for ``search.rival_frames`` frames beside this one; the
        one whose fits explained the most markers over them is kept. Meanwhile this
        tracker's own result is published.

        Args:
            stamp_s: the pair's capture stamp, seconds (a stamp that is not after the
                previous one resets the tracker: a bag loop).
            left: the left tracker's observation of this pair.
            right: the right tracker's observation of this pair.

        Returns:
            The frame's joints, states, diagnostics and the hints for the next frame.
        """
        rivalry = self._rivalry
        result = self._update_one(float(stamp_s), left, right)
        if rivalry is not None and self._rivalry is rivalry:
            # (Rivals started by this frame's search, or dropped by a reset, are not run.)
            rivalry.follow(stamp_s, left, right)
        if self._rivalry is None:
            return result
        self._rivalry.count(self._explained)
        if not self._rivalry.decided:
            return result
        rivalry, self._rivalry = self._rivalry, None
        winner = rivalry.winner()
        if winner is None:
            return result
        self.__dict__.update(winner.tracker.__dict__)   # its whole state: pose, motion, labels
        return replace(winner.result,
                       warnings=winner.result.warnings + (rivalry.verdict(winner),))

    def _update_one(self, stamp_s: float, left: ViewObservation,
                    right: ViewObservation) -> ReconstructionResult:
        warnings: list[str] = []
        if self._last_stamp is not None and stamp_s <= self._last_stamp:
            warnings.append(f'stamp {stamp_s:.6f} s is not after the previous '
                            f'{self._last_stamp:.6f} s: tracker reset (a bag loop?)')
            self.reset()
        dt = (stamp_s - self._last_stamp) if self._last_stamp is not None else 1.0 / 30.0
        self._last_stamp = stamp_s
        data = [view_candidates(self.views, v, obs, warnings)
                for v, obs in enumerate((left, right))]
        if self.pose is not None and dt > self.config.restart_gap_s:
            # A gap (a camera or its tracker restarted, frames dropped): the velocity says
            # nothing about where the person went. Label afresh if the pose allows it, else
            # go on from where the person was, standing still, with gates grown by the gap.
            self.motion.reset()
            restarted = self._start(stamp_s, data, [])
            if restarted.initialised:
                warnings.append(f'{dt:.2f} s without a pair: labelled afresh')
                return replace(restarted, warnings=tuple(warnings) + restarted.warnings)
            self._start_rivals(stamp_s, dt, data, np.pi, 0.0)
            warnings.append(f'{dt:.2f} s without a pair: tracking on from the last pose, '
                            f'{len(self._rivalry.rivals)} other headings followed beside it')
        if self.pose is None:
            return self._start(stamp_s, data, warnings)
        result = self._track(stamp_s, dt, data, warnings)
        search = self.config.search
        if (self.pose is not None and self._rivalry is None
                and self._free_frames >= search.free_frames
                and stamp_s - self._last_search >= search.cooldown_s):
            # Blobs no joint explains, frame after frame: labels may have gone wrong
            # (a limb folded onto the wrong markers, a body turned under the model) where
            # tracking near the prediction cannot undo them.
            frames = self._free_frames
            self._start_rivals(stamp_s, dt, data, np.radians(search.tracked_turn_deg),
                               search.min_gain)
            if self._rivalry.rivals:
                result = replace(result, warnings=result.warnings + (
                    f'{frames} frames with markers the pose does not explain: '
                    f'{len(self._rivalry.rivals)} other poses followed beside it',))
            else:
                self._rivalry = None
        return result

    def _start_rivals(self, stamp_s: float, dt: float, data: list[ViewCandidates],
                      max_turn_rad: float, margin_per_frame: float) -> None:
        """Search the pose afresh about the current one; follow the best found as rivals."""
        config = self.config.search
        pairs = one_to_one_pairs(self.rig, data[0].raw, data[1].raw, self.config.initialise)
        markers = self.views.triangulate(data[0].ideal[pairs[:, 0]], data[1].ideal[pairs[:, 1]])
        found = search_pose(self._kinematics, self.views, [d.ideal for d in data],
                            [d.lk_joint for d in data], markers, self.pose, self.motion.limits,
                            self.config.fit, self.config.assignment, config, max_turn_rad)
        self._free_frames, self._last_search, self._rivalry = 0, stamp_s, None
        rivals = []
        for hypothesis in found[:config.rivals]:
            twin = copy.copy(self)
            twin.__dict__ = copy.deepcopy(self.__dict__)
            twin.motion.reset()
            twin.pose, twin._fitted_pixels = hypothesis.fit.pose, hypothesis.fit.pixels
            rivals.append(Rival(twin, hypothesis.yaw_rad, twin._track(stamp_s, dt, data, [])))
        self._rivalry = Rivalry(rivals, config, margin_per_frame)

    def _start(self, stamp_s: float, data: list[ViewCandidates],
               warnings: list[str]) -> ReconstructionResult:
        config = self.config
        start = initialise(self.rig, self._world, data[0].raw, data[1].raw,
                           self.person.skeleton, not self.person.calibrated, config.initialise)
        if not start.ok:
            warnings.append('cannot initialise: ' + '; '.join(start.problems))
            return ReconstructionResult.lost(stamp_s, tuple(warnings))
        if not self.person.calibrated and start.skeleton is not None:
            # The labelled frame is the calibration's first sample.
            self.person.prior = start.skeleton
            self.person.reset()
            _, frames = BodyKinematics(start.skeleton).forward(
                start.pose.root_position, start.pose.root_rotation, start.pose.dofs)
            labelled = np.all(np.isfinite(start.points), axis=1)
            self.person.add_frame(start.points, labelled, frames)
        self._refresh_kinematics()
        assigned = np.stack([start.left_index, start.right_index])
        sigma = self.motion.prior_sigma(1.0 / 30.0) * config.start_prior_factor
        self.motion.reset()
        result = self._fit_and_publish(stamp_s, 1.0 / 30.0, data, assigned, start.pose,
                                       start.pose, sigma, warnings, first=True)
        self._weak_frames = 0
        return result

    def _track(self, stamp_s: float, dt: float, data: list[ViewCandidates],
               warnings: list[str]) -> ReconstructionResult:
        config = self.config
        self._refresh_kinematics()
        predicted = self.motion.predict(self.pose, dt)
        positions, _ = self._kinematics.forward(predicted.root_position,
                                                predicted.root_rotation, predicted.dofs)
        pixels, depth = self.views.project(positions)
        assigned = np.full((2, NUM_JOINTS), -1, dtype=np.intp)
        costs = np.full((2, NUM_JOINTS), np.inf)
        self._behind_body = np.ones(NUM_JOINTS, dtype=bool)
        for v in range(2):
            motion = np.linalg.norm(pixels[v] - self._fitted_pixels[v], axis=1)
            gates = gate_radii(motion, stamp_s - self._last_seen[v], config.assignment)
            usable = depth[v] > config.fit.min_depth_m
            # Predicted occlusion only keeps a joint that is already hidden in this view
            # from taking a blob; one seen in the last frame is not dropped on a prediction.
            behind = hidden_by_body(self.views.centres[v], positions, self._radii)
            self._behind_body &= behind
            occluded = behind & (self._last_seen[v] < self._last_fitted_stamp)
            result = assign_view(pixels[v], gates, data[v].ideal, data[v].lk_joint, usable,
                                 occluded, config.assignment)
            assigned[v], costs[v] = result.candidate, result.cost
        check_epipolar(self._fundamental, data, assigned, costs,
                       config.assignment.epipolar_tolerance_px)
        sigma = self.motion.prior_sigma(dt)
        lengths = self.skeleton.bone_lengths
        changed = reacquire(self.rig, self.views, data, assigned, positions, lengths,
                            config.initialise, config.reacquire)
        changed += decide_left_right(self._swaps, self.views, data, assigned, positions,
                                     lengths, warnings)
        if changed:
            # A re-acquired limb may be far from its prediction: the angles that move it
            # (DOF_MOVES) get a wide prior, so its markers can move it.
            sigma = sigma.copy()
            sigma[6:][np.any(DOF_MOVES[:, changed], axis=1)] *= 5.0
        return self._fit_and_publish(
            stamp_s, dt, data, assigned, predicted, predicted, sigma, warnings,
            seed=lambda: self._triangulated_seed(data, assigned, predicted, positions))

    def _triangulated_seed(self, data, assigned, predicted: BodyPose,
                           predicted_positions: np.ndarray) -> BodyPose | None:
        """A second start for the fit: the limbs posed on the joints seen in both views.

        A limb swinging towards or away from the cameras moves its markers mostly in depth,
        where the forward and the backward swing look alike in each image and the fit from
        the prediction may settle on the mirror one; the triangulated points tell them apart.
        Root and chest stay predicted; the limbs' angles come from the joint-angle solver on
        the triangulated joints (the predicted angles held where a limb has none).
        """
        both, markers = two_view_markers(self.views, data, assigned)
        if both.size == 0:
            return None
        points = predicted_positions.copy()
        states = np.full(NUM_JOINTS, TrackState.PREDICTED, dtype=np.uint8)
        points[both] = markers
        states[both] = TrackState.TRACKED
        limbs_seen = np.isin(both, _LIMB_JOINTS)
        if not np.any(limbs_seen):
            return None
        if self._seed_solver is None:
            self._seed_solver = JointAngleSolver(self.person.skeleton)
        self._seed_solver.hold(predicted.dofs)
        pose = self._seed_solver.solve(points, states)
        dofs = predicted.dofs.copy()
        dofs[_LIMB_DOFS] = np.asarray(pose.dof_positions)[_LIMB_DOFS]
        dofs = np.clip(dofs, self.motion.limits[:, 0], self.motion.limits[:, 1])
        if np.max(np.abs(dofs - predicted.dofs)) < _SEED_MIN_CHANGE_RAD:
            return None
        return BodyPose(predicted.root_position, predicted.root_rotation, dofs)

    def _fit_and_publish(self, stamp_s, dt, data, assigned, start, prior, sigma, warnings,
                         first: bool = False, seed=None) -> ReconstructionResult:
        config = self.config
        measured = np.full((2, NUM_JOINTS, 2), np.nan)
        for v in range(2):
            rows = assigned[v] >= 0
            measured[v, rows] = data[v].ideal[assigned[v, rows]]
        weights = (assigned >= 0).astype(np.float64)
        limits = self.motion.limits
        fit = fit_pose(self._kinematics, self.views, measured, weights, start, prior, sigma,
                       limits, config.fit)
        # The second start (``seed``: a function, it costs a joint-angle solve) only when
        # the fit from the prediction left a marker off its joint.
        second = (seed() if seed is not None
                  and np.nanmax(fit.residuals_px, initial=0.0) > config.seed_below_px else None)
        if second is not None:
            other = fit_pose(self._kinematics, self.views, measured, weights, second, prior,
                             sigma, limits, config.fit)
            if other.cost < fit.cost:
                fit = other
        outliers = fit.residuals_px > config.max_residual_px
        if np.any(outliers):
            assigned = np.where(outliers, -1, assigned)
            weights = np.where(outliers, 0.0, weights)
            fit = fit_pose(self._kinematics, self.views, measured, weights, fit.pose, prior,
                           sigma, limits, config.fit)
        self._explained = explained_markers(fit, config.search)
        free = sum(len(data[v].ideal) - np.count_nonzero(assigned[v] >= 0) for v in range(2))
        self._free_frames = self._free_frames + 1 if free >= config.search.free_blobs else 0
        seen = assigned >= 0
        self._last_seen[seen] = stamp_s
        self._last_fitted_stamp = stamp_s
        any_view = np.any(seen, axis=0)
        self._last_any[any_view] = stamp_s

        # TRACKED: measured, i.e. triangulated from both views. A joint seen in one view is
        # placed on its ray (depth from the model and the offsets): an estimate, PREDICTED
        # like a hidden one.
        # A joint hidden in both views is PREDICTED while the body explains it (its capsules
        # lie across both lines of sight) for up to predicted_timeout_s; a joint whose
        # marker the model simply failed to find is LOST at once by default: measured on the
        # CMU sessions such predictions were 9-25 cm off (mean) even in their first two
        # frames, so LOST is the honest state for them.
        states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        hidden_for = stamp_s - self._last_any
        timeout = np.where(self._behind_body, config.predicted_timeout_s,
                           config.unexplained_timeout_s)
        states[any_view | (hidden_for <= timeout)] = TrackState.PREDICTED
        # A joint whose segment was never measured sits at the prior's length: no estimate.
        states[~self.person.measured] = TrackState.LOST
        states[np.all(seen, axis=0)] = TrackState.TRACKED

        # Velocity from the fitted poses; parameters no marker moved decay.
        if not first:
            observed = np.any(PARAM_MOVES_JOINT[any_view], axis=0)
            self.motion.update(self.pose, fit.pose, dt, observed)
        # The markers measured in both views feed the person model's calibration (with the
        # fitted frames: rotations only, the same whatever lengths it gives this frame).
        both, markers = two_view_markers(self.views, data, assigned)
        measured = np.full((NUM_JOINTS, 3), np.nan)
        measured[both] = markers
        is_measured = np.all(np.isfinite(measured), axis=1)
        if not self.person.calibrated and np.count_nonzero(is_measured) >= 4:
            self.person.add_frame(measured, is_measured, fit.frames)
        self._refresh_kinematics()      # ``skeleton`` is the person's from this frame on
        self.pose = fit.pose
        self._fitted_pixels = fit.pixels

        count = int(np.count_nonzero(any_view))
        self._weak_frames = self._weak_frames + 1 if count < config.lost_min_joints else 0
        lost = self._weak_frames >= config.lost_after_frames
        if lost:
            warnings.append(f'only {count} joints had a marker for {self._weak_frames} '
                            f'frames: tracking lost, re-initialising from the blobs')
        hints = self._hints(stamp_s, dt, data, assigned, fit.pixels)
        positions = self._published_positions(fit, measured, is_measured, data, assigned)
        result = self._result(stamp_s, positions, states, fit.residuals_px, data, assigned,
                              both, hints, warnings)
        if lost:
            self.pose = None
            self.motion.reset()
            self._weak_frames = 0
        return result

    def _published_positions(self, fit, measured, is_measured, data, assigned) -> np.ndarray:
        """(16, 3) the published joints: the markers where measured, the model elsewhere.

        A joint with a marker in both views is its triangulated marker: two views fix its
        depth to a few millimetres, while the body fit's depth is only as good as the model
        matches this person (a spine that bends where the model has two rigid bodies shifts
        the fit in depth at little pixel cost). Any other joint is the model's, moved by the
        offset its marker had from the model when last measured (``offsets``); one seen in
        one view is then moved onto that view's ray (exact in the image, depth from the
        chain).
        """
        out = self._offsets.place(np.asarray(fit.positions), fit.frames, measured, is_measured)
        for v in range(2):
            one = np.flatnonzero((assigned[v] >= 0) & (assigned[1 - v] < 0))
            if one.size:
                out[one] = self.views.onto_rays(v, data[v].ideal[assigned[v, one]], out[one])
        return out

    def _refresh_kinematics(self) -> None:
        if self._kinematics_version != self.person.version:
            self._kinematics = BodyKinematics(self.person.skeleton)
            self._seed_solver = None    # built when first needed (it costs ~1 ms)
            self._radii = segment_radii(self.person.skeleton)
            self._kinematics_version = self.person.version

    def _hints(self, stamp_s, dt, data, assigned, fitted_pixels
               ) -> tuple[MarkerHints, MarkerHints]:
        upcoming = self.motion.predict(self.pose, dt)
        positions, _ = self._kinematics.forward(upcoming.root_position,
                                                upcoming.root_rotation, upcoming.dofs)
        next_ideal, _ = self.views.project(positions)
        out = []
        for v in range(2):
            out.append(view_hints(stamp_s, dt, self.views.raw_pixels(v, next_ideal[v]),
                                  self.views.raw_pixels(v, fitted_pixels[v]), data[v].raw,
                                  assigned[v], data[v].lk_joint, data[v].lk_tracked))
        return out[0], out[1]

    def _result(self, stamp_s, positions, states, residuals, data, assigned, both, hints,
                warnings) -> ReconstructionResult:
        points_world = np.where((states == TrackState.LOST)[:, None], np.nan, positions)
        used = np.isfinite(residuals)
        with np.errstate(invalid='ignore'):
            reprojection = (np.where(used, residuals, 0.0).sum(axis=0)
                            / np.where(used.any(axis=0), used.sum(axis=0), np.nan))
        epipolar = np.full(NUM_JOINTS, np.nan)
        if both.size:
            epipolar[both] = symmetric_epipolar_distance(
                self._fundamental, data[0].ideal[assigned[0, both]],
                data[1].ideal[assigned[1, both]])
        return ReconstructionResult(
            stamp_s=stamp_s, points_left=self.to_left(points_world), points_world=points_world,
            states=states, reprojection_error_px=reprojection, epipolar_residual_px=epipolar,
            hints_left=hints[0], hints_right=hints[1], initialised=self.pose is not None,
            warnings=tuple(warnings))
