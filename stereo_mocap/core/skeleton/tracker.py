"""The skeleton tracker: one stereo frame in, the fitted body and its 16 labelled joints out.

Per frame (``SkeletonTracker.update``):

1. **Predict** the pose with constant velocity (``motion``) and project its joints into both
   views.
2. **Label**: assign each view's blobs to the joints, with an "occluded" option (from the
   body's capsules) and gates about the predictions (``assignment``); check joints assigned
   in both views against the epipolar constraint, re-acquire limbs from blobs no joint took,
   and weigh the left/right evidence (``labels``).
3. **Fit** the pose to the labelled markers in image space (``fit``: robust Levenberg-
   Marquardt, analytic Jacobian, joint limits, the prediction as prior), from the prediction
   and, when that leaves a marker off, from the limbs posed on the triangulated joints
   (``seed``); outliers are dropped and the pose refitted.
4. **States** from when each joint was last seen and what hides it (``visibility``).
5. **Publish** the triangulated markers where measured and the model, moved by the markers'
   last offsets, elsewhere (``offsets``); hints for the trackers' next images (``hints``);
   the person model's calibration in the first frames (``person``).

Tracking starts (and restarts after it was lost) by labelling the blobs in the start pose
(``initialise``). After a gap, or when blobs stay free while tracking, the pose is searched
afresh (``search``) and the best hypotheses are followed as rival trackers (``rivalry``).
The tunables are ``config.SkeletonTrackerConfig``.

Without a given world pose the tracker derives one from the person (``world``): the blobs'
body axis stands in for the vertical to label the first frame, the labelled person gives
the world (up: ankles -> head, origin: the floor under the pelvis, x: the facing
direction), and the median over the start-pose calibration fixes it; each change moves the
tracked pose with the frame (``world_version`` counts them).

Frames: observations are raw pixels; the fit works in ideal (undistorted) pixels and the world
frame (z up); results are given in the world and the left optical frame.
"""

import copy
from dataclasses import replace

import numpy as np

from stereo_mocap.core.body.capsules import segment_radii
from stereo_mocap.core.body.skeleton import NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.skeleton.fit import BodyPose, fit_labelled
from stereo_mocap.core.skeleton.hints import frame_hints
from stereo_mocap.core.skeleton.hypotheses import LimbSwapMonitor
from stereo_mocap.core.skeleton.initialise import initialise, one_to_one_pairs
from stereo_mocap.core.skeleton.kinematics import (
    DOF_MOVES,
    PARAM_MOVES_JOINT,
    ROOT_POS,
    ROOT_ROT,
    BodyKinematics,
)
from stereo_mocap.core.skeleton.labels import (
    FrameLabeller,
    ViewCandidates,
    two_view_markers,
    view_candidates,
)
from stereo_mocap.core.skeleton.motion import MotionModel
from stereo_mocap.core.skeleton.offsets import MarkerOffsets
from stereo_mocap.core.skeleton.person import PersonModel
from stereo_mocap.core.skeleton.publish import frame_result, published_positions
from stereo_mocap.core.skeleton.rivalry import Rival, Rivalry
from stereo_mocap.core.skeleton.search import SearchSchedule, explained_markers, search_pose
from stereo_mocap.core.skeleton.seed import TriangulatedSeed
from stereo_mocap.core.skeleton.visibility import JointVisibility
from stereo_mocap.core.skeleton.world import WorldFromPerson, body_axis_world
from stereo_mocap.core.tracking.observation import ViewObservation


class SkeletonTracker:
    """Stateful per-frame skeleton tracking of one person seen by a stereo rig.

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world frame (z up); None: derived from the person (``world``).
        config: tunables.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray] | None,
                 config: SkeletonTrackerConfig | None = None):
        self.rig = rig
        self.config = config or SkeletonTrackerConfig()
        #: The world derived from the person; None when the world pose was given.
        self.derived_world = None if world_from_left is not None else WorldFromPerson()
        given = world_from_left if world_from_left is not None else self.derived_world.pose
        rotation, position = (np.asarray(a, dtype=np.float64) for a in given)
        if rotation.shape != (3, 3) or position.shape != (3,):
            raise StereoMocapError('world_from_left must be a (3, 3) rotation and a (3,) '
                                   'position in metres')
        self._world = (rotation, position)
        self.views = CameraViews.from_stereo(rig, self._world)
        #: Increments whenever the world frame changes (a derived world: found, settled).
        self.world_version = 0
        self.person = PersonModel(Skeleton.from_height(self.config.body_height_m),
                                  self.config.person)
        self.motion = MotionModel(self.config.motion)
        config = self.config
        self._labeller = FrameLabeller(rig, self.views, config.assignment, config.initialise,
                                       config.reacquire, LimbSwapMonitor(config.hypotheses),
                                       config.fit.min_depth_m)
        self._offsets = MarkerOffsets(self.config.offsets)
        self._visibility = JointVisibility(self.config.predicted_timeout_s,
                                           self.config.unexplained_timeout_s)
        self._seed = TriangulatedSeed()
        self.reset()

    def reset(self) -> None:
        """Forget the person, the pose and the labels (a derived world, once settled, stays)."""
        if self.derived_world is not None:
            self.derived_world.restart()
        self.person.reset()
        self.motion.reset()
        self._labeller.monitor.reset()
        self._offsets.reset()
        self._visibility.reset()
        self._kinematics = BodyKinematics(self.person.skeleton)
        self._kinematics_version = -1
        self.pose: BodyPose | None = None
        self._fitted_pixels = None            # (2, 16, 2) ideal pixels of the last fit
        self._last_stamp: float | None = None
        self._weak_frames = 0
        self._explained = 0           # marker-views the last fit explained (``search``)
        self._rivalry: Rivalry | None = None    # poses the last search found, followed
        self._schedule = SearchSchedule(self.config.search)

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

    @property
    def world_from_left(self) -> tuple[np.ndarray, np.ndarray]:
        """(3, 3) rotation and (3,) position (m) of the left optical frame in the world now."""
        return self._world

    def to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world frame -> left optical frame, metres."""
        rotation, position = self._world
        return (np.asarray(points_world) - position) @ rotation

    def to_world(self, points_left: np.ndarray) -> np.ndarray:
        """(N, 3) left optical frame -> world frame, metres."""
        rotation, position = self._world
        return np.asarray(points_left) @ rotation.T + position

    def _move_world(self, world_from_left: tuple[np.ndarray, np.ndarray]) -> None:
        """Work in another world frame from now on; the tracked pose and velocity move along.

        Everything else the tracker holds is frame-free: pixels, the person's offsets and
        lengths (in the segments' own frames), the markers' offsets (in the joints' frames),
        the angles. Rivals of a running search are dropped (they hold the old frame).
        """
        old_rotation, old_position = self._world
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        turn = rotation @ old_rotation.T            # new world from old world
        shift = position - turn @ old_position
        self._world = (rotation, position)
        self.views = CameraViews.from_stereo(self.rig, self._world)
        self._labeller.cameras = self.views
        if self.pose is not None:
            self.pose = BodyPose(turn @ self.pose.root_position + shift,
                                 turn @ self.pose.root_rotation, self.pose.dofs)
        velocity = self.motion.velocity.copy()
        velocity[ROOT_POS] = turn @ velocity[ROOT_POS]
        velocity[ROOT_ROT] = turn @ velocity[ROOT_ROT]   # rotation rates about world axes
        self.motion.velocity = velocity
        self._rivalry = None
        self.world_version += 1

    # -- the frame update ---------------------------------------------------------------------

    def update(self, stamp_s: float, left: ViewObservation,
               right: ViewObservation) -> ReconstructionResult:
        """Track one stereo frame.

        After a search (a gap, or blobs left free while tracking) the best hypotheses are
        followed as rival trackers for ``search.rival_frames`` frames beside this one, and
        the evidence decides whether one replaces it (``rivalry``). Meanwhile this
        tracker's own result is published.

        Args:
            stamp_s: the pair's capture stamp, seconds (a stamp that is not after the
                previous one resets the tracker: a bag loop).
            left: the left tracker's observation of this pair.
            right: the right tracker's observation of this pair.

        Returns:
            The frame's joints, states, diagnostics and the hints for the next frame.
        """
        result = self._update_followed(float(stamp_s), left, right)
        derived = self.derived_world
        if derived is not None and not derived.settled and self.person.calibrated:
            # The start-pose calibration is done: fix the world from its frames.
            derived.settle(self.person.skeleton)
            self._move_world(derived.pose)
            result = replace(result, points_world=self.to_world(result.points_left))
        return result

    def _update_followed(self, stamp_s: float, left: ViewObservation,
                         right: ViewObservation) -> ReconstructionResult:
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
            self._schedule.found_nothing()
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
        return self._search_if_unexplained(stamp_s, dt, data, result)

    def _search_if_unexplained(self, stamp_s: float, dt: float, data: list[ViewCandidates],
                               result: ReconstructionResult) -> ReconstructionResult:
        """Search the pose while tracking when blobs stay free (``search.SearchSchedule``).

        Headings near the tracked one first, every heading after a search that found nothing.
        """
        search = self.config.search
        if self.pose is None or self._rivalry is not None or not self._schedule.due(stamp_s):
            return result
        frames, wide = self._schedule.free_frames, self._schedule.wide
        self._start_rivals(stamp_s, dt, data,
                           np.pi if wide else np.radians(search.tracked_turn_deg),
                           search.min_gain)
        if not self._rivalry.rivals:
            self._rivalry = None
            self._schedule.found_nothing()
            return result
        headings = 'over every heading' if wide else f'within {search.tracked_turn_deg:g} deg'
        return replace(result, warnings=result.warnings + (
            f'{frames} frames with markers the pose does not explain: '
            f'{len(self._rivalry.rivals)} other poses ({headings}) followed beside it',))

    def _start_rivals(self, stamp_s: float, dt: float, data: list[ViewCandidates],
                      max_turn_rad: float, margin_per_frame: float) -> None:
        """Search the pose afresh about the current one; follow the best found as rivals."""
        config = self.config.search
        pairs = one_to_one_pairs(self.rig, data[0].raw, data[1].raw, self.config.initialise)
        markers = self.views.triangulate(data[0].ideal[pairs[:, 0]], data[1].ideal[pairs[:, 1]])
        found = search_pose(self._kinematics, self.views, [d.ideal for d in data],
                            [d.lk_joint for d in data], markers, self.pose, self.motion.limits,
                            self.config.fit, self.config.assignment, config, max_turn_rad)
        self._schedule.started(stamp_s)
        self._rivalry = None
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
        start = self._initialise(data)
        if not start.ok:
            warnings.append('cannot initialise: ' + '; '.join(start.problems))
            return ReconstructionResult.lost(stamp_s, tuple(warnings))
        if not self.person.calibrated and start.skeleton is not None:
            # The labelled frame is the calibration's first sample.
            _, frames = BodyKinematics(start.skeleton).forward(
                start.pose.root_position, start.pose.root_rotation, start.pose.dofs)
            self.person.start_from(start.skeleton, start.points, frames)
            self._add_world_sample(start.points)
        self._refresh_kinematics()
        assigned = np.stack([start.left_index, start.right_index])
        sigma = self.motion.prior_sigma(1.0 / 30.0) * config.start_prior_factor
        self.motion.reset()
        result = self._fit_and_publish(stamp_s, 1.0 / 30.0, data, assigned, start.pose,
                                       start.pose, sigma, warnings, first=True)
        self._weak_frames = 0
        return result

    def _initialise(self, data: list[ViewCandidates]):
        """Label the blobs in the start pose (``initialise``) in the world frame.

        Before a derived world is known the person is found in the rig's frame first: the
        labelling runs in the frame of the blobs' body axis (``world.body_axis_world``), the
        labelled person gives the world, and the labelling runs again in it.
        """
        def label():
            return initialise(self.rig, self._world, data[0].raw, data[1].raw,
                              self.person.skeleton, not self.person.calibrated,
                              self.config.initialise)

        derived = self.derived_world
        if derived is None or derived.known:
            return label()
        pairs = one_to_one_pairs(self.rig, data[0].raw, data[1].raw, self.config.initialise)
        if len(pairs) < self.config.initialise.min_pairs:
            return label()      # too few markers: it says so
        candidates = triangulate(self.rig, data[0].raw[pairs[:, 0]], data[1].raw[pairs[:, 1]])
        self._move_world(body_axis_world(candidates.points[candidates.valid]))
        start = label()
        if not start.ok:
            return start
        derived.first(self.to_left(start.points), start.skeleton or self.person.skeleton,
                      self._world)
        self._move_world(derived.pose)
        return label()

    def _add_world_sample(self, points_world: np.ndarray) -> None:
        """One calibration frame's two-view joints (16, 3, world) for a derived world."""
        if self.derived_world is not None and not self.derived_world.settled:
            self.derived_world.add(self.to_left(points_world))

    def _track(self, stamp_s: float, dt: float, data: list[ViewCandidates],
               warnings: list[str]) -> ReconstructionResult:
        self._refresh_kinematics()
        predicted = self.motion.predict(self.pose, dt)
        positions, _ = self._kinematics.forward(predicted.root_position,
                                                predicted.root_rotation, predicted.dofs)
        assigned, changed = self._labeller.label(
            stamp_s, data, positions, self._fitted_pixels, self._visibility, self._radii,
            self.skeleton.bone_lengths, warnings)
        sigma = self.motion.prior_sigma(dt)
        if changed:
            # A re-acquired limb may be far from its prediction: the angles that move it
            # (DOF_MOVES) get a wide prior, so its markers can move it.
            sigma = sigma.copy()
            sigma[6:][np.any(DOF_MOVES[:, changed], axis=1)] *= 5.0
        return self._fit_and_publish(
            stamp_s, dt, data, assigned, predicted, predicted, sigma, warnings,
            seed=lambda: self._seed(self.person.skeleton,
                                    *two_view_markers(self.views, data, assigned),
                                    predicted, positions, self.motion.limits))

    def _fit_and_publish(self, stamp_s, dt, data, assigned, start, prior, sigma, warnings,
                         first: bool = False, seed=None) -> ReconstructionResult:
        config = self.config
        measured = np.full((2, NUM_JOINTS, 2), np.nan)
        for v in range(2):
            rows = assigned[v] >= 0
            measured[v, rows] = data[v].ideal[assigned[v, rows]]
        fit, outliers = fit_labelled(self._kinematics, self.views, measured, start, prior, sigma,
                                     self.motion.limits, config.fit, config.max_residual_px,
                                     seed, config.seed_below_px)
        assigned = np.where(outliers, -1, assigned)
        self._explained = explained_markers(fit, config.search)
        self._schedule.count(sum(len(data[v].ideal) - np.count_nonzero(assigned[v] >= 0)
                                 for v in range(2)))
        seen = assigned >= 0
        any_view = np.any(seen, axis=0)
        states = self._visibility.states(stamp_s, seen, self.person.measured)

        # Velocity from the fitted poses; parameters no marker moved decay.
        if not first:
            observed = np.any(PARAM_MOVES_JOINT[any_view], axis=0)
            self.motion.update(self.pose, fit.pose, dt, observed)
        # The markers measured in both views feed the person model's calibration (with the
        # fitted frames: rotations only, the same whatever lengths it gives this frame).
        both, markers = two_view_markers(self.views, data, assigned)
        measured = np.full((NUM_JOINTS, 3), np.nan)
        measured[both] = markers
        if not self.person.calibrated and both.size >= 4:
            self.person.add_frame(measured, np.all(np.isfinite(measured), axis=1), fit.frames)
            self._add_world_sample(measured)
        self._refresh_kinematics()      # ``skeleton`` is the person's from this frame on
        self.pose = fit.pose
        self._fitted_pixels = fit.pixels

        count = int(np.count_nonzero(any_view))
        self._weak_frames = self._weak_frames + 1 if count < config.lost_min_joints else 0
        lost = self._weak_frames >= config.lost_after_frames
        if lost:
            warnings.append(f'only {count} joints had a marker for {self._weak_frames} '
                            f'frames: tracking lost, re-initialising from the blobs')
        hints = frame_hints(self._kinematics, self.views, self.motion, self.pose, stamp_s, dt,
                            data, assigned, fit.pixels)
        positions = published_positions(self._offsets, self.views, fit, measured, data,
                                        assigned)
        result = frame_result(stamp_s, self.to_left, self._labeller.fundamental, positions,
                              states, fit.residuals_px, data, assigned, both, hints, warnings)
        if lost:
            self.pose = None
            self.motion.reset()
            self._weak_frames = 0
        return result

    def _refresh_kinematics(self) -> None:
        if self._kinematics_version != self.person.version:
            self._kinematics = BodyKinematics(self.person.skeleton)
            self._radii = segment_radii(self.person.skeleton)
            self._kinematics_version = self.person.version
