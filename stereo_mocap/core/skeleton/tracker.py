"""The skeleton tracker: one stereo frame in, the fitted body and its 16 labelled joints out.

The per-frame tracking of one pose hypothesis (predict, label, fit, states, publish) is
``pose_tracker.PoseTracker``. This module is its supervisor (``SkeletonTracker.update``):

- **Starts and restarts**: tracking starts (and restarts after it was lost) by labelling the
  blobs in the start pose (``initialise``); a stamp that is not after the previous one (a
  bag loop) resets everything.
- **Gaps and searches**: after a gap, or when blobs stay free while tracking
  (``search.SearchSchedule``), the pose is searched afresh (``search``) and the best
  hypotheses are followed as rival copies of the tracker (``rivalry``); one replaces the
  own pose when the evidence says so.
- **The world frame**: without a given world pose it is derived from the person
  (``world``): the blobs' body axis stands in for the vertical to label the first frame,
  the labelled person gives the world (up: ankles -> head, origin: the floor under the
  pelvis, x: the facing direction), and the median over the start-pose calibration fixes
  it; each change moves the tracked pose with the frame (``world_version`` counts them).

The tunables are ``config.SkeletonTrackerConfig``. Frames: observations are raw pixels;
results are given in the world (z up) and the left optical frame.
"""

import copy
from dataclasses import replace

import numpy as np

from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.skeleton.initialise import initialise, one_to_one_pairs
from stereo_mocap.core.skeleton.labels import ViewCandidates, view_candidates
from stereo_mocap.core.skeleton.person import PersonModel
from stereo_mocap.core.skeleton.pose_tracker import PoseTracker
from stereo_mocap.core.skeleton.rivalry import Rival, Rivalry
from stereo_mocap.core.skeleton.search import SearchSchedule, search_pose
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
        self._pose = PoseTracker(rig, given, self.config)
        #: Increments whenever the world frame changes (a derived world: found, settled).
        self.world_version = 0
        self.reset()

    def reset(self) -> None:
        """Forget the person, the pose and the labels (a derived world, once settled, stays)."""
        if self.derived_world is not None:
            self.derived_world.restart()
        self._pose.reset()
        self._last_stamp: float | None = None
        self._rivalry: Rivalry | None = None    # poses the last search found, followed
        self._schedule = SearchSchedule(self.config.search)

    @property
    def initialised(self) -> bool:
        """Whether a pose is being tracked."""
        return self._pose.pose is not None

    @property
    def explained(self) -> int:
        """Marker-views the last frame's fit explained (``search.explained_markers``)."""
        return self._pose.explained

    @property
    def person(self) -> PersonModel:
        """The person model (the skeleton's calibration)."""
        return self._pose.person

    @property
    def skeleton(self) -> Skeleton:
        """The person's skeleton as fitted now (the prior until calibrated)."""
        return self._pose.kinematics.skeleton

    @property
    def world_from_left(self) -> tuple[np.ndarray, np.ndarray]:
        """(3, 3) rotation and (3,) position (m) of the left optical frame in the world now."""
        return self._pose.world_from_left

    def to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world frame -> left optical frame, metres."""
        return self._pose.to_left(points_world)

    def to_world(self, points_left: np.ndarray) -> np.ndarray:
        """(N, 3) left optical frame -> world frame, metres."""
        rotation, position = self.world_from_left
        return np.asarray(points_left) @ rotation.T + position

    def _move_world(self, world_from_left: tuple[np.ndarray, np.ndarray]) -> None:
        """Work in another world frame from now on (``PoseTracker.move_world``).

        Rivals of a running search are dropped (they hold the old frame).
        """
        self._pose.move_world(world_from_left)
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
        self._rivalry.count(self._pose.explained)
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
        data = [view_candidates(self._pose.views, v, obs, warnings)
                for v, obs in enumerate((left, right))]
        if self.initialised and dt > self.config.restart_gap_s:
            # A gap (a camera or its tracker restarted, frames dropped): the velocity says
            # nothing about where the person went. Label afresh if the pose allows it, else
            # go on from where the person was, standing still, with gates grown by the gap.
            self._pose.motion.reset()
            restarted = self._start(stamp_s, data, [])
            if restarted.initialised:
                warnings.append(f'{dt:.2f} s without a pair: labelled afresh')
                return replace(restarted, warnings=tuple(warnings) + restarted.warnings)
            self._start_rivals(stamp_s, dt, data, np.pi, 0.0)
            warnings.append(f'{dt:.2f} s without a pair: tracking on from the last pose, '
                            f'{len(self._rivalry.rivals)} other headings followed beside it')
        if not self.initialised:
            return self._start(stamp_s, data, warnings)
        result = self._track(stamp_s, dt, data, warnings)
        return self._search_if_unexplained(stamp_s, dt, data, result)

    def _search_if_unexplained(self, stamp_s: float, dt: float, data: list[ViewCandidates],
                               result: ReconstructionResult) -> ReconstructionResult:
        """Search the pose while tracking when blobs stay free (``search.SearchSchedule``).

        Headings near the tracked one first, every heading after a search that found nothing.
        """
        search = self.config.search
        if not self.initialised or self._rivalry is not None or not self._schedule.due(stamp_s):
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
        config, own = self.config.search, self._pose
        pairs = one_to_one_pairs(self.rig, data[0].raw, data[1].raw, self.config.initialise)
        markers = own.views.triangulate(data[0].ideal[pairs[:, 0]], data[1].ideal[pairs[:, 1]])
        found = search_pose(own.kinematics, own.views, [d.ideal for d in data],
                            [d.lk_joint for d in data], markers, own.pose, own.motion.limits,
                            self.config.fit, self.config.assignment, config, max_turn_rad)
        self._schedule.started(stamp_s)
        self._rivalry = None
        rivals = []
        for hypothesis in found[:config.rivals]:
            twin = copy.copy(self)
            twin.__dict__ = copy.deepcopy(self.__dict__)
            twin._pose.motion.reset()
            twin._pose.pose, twin._pose.fitted_pixels = hypothesis.fit.pose, hypothesis.fit.pixels
            rivals.append(Rival(twin, hypothesis.yaw_rad, twin._track(stamp_s, dt, data, [])))
        self._rivalry = Rivalry(rivals, config, margin_per_frame)

    def _start(self, stamp_s: float, data: list[ViewCandidates],
               warnings: list[str]) -> ReconstructionResult:
        start = self._initialise(data)
        if not start.ok:
            warnings.append('cannot initialise: ' + '; '.join(start.problems))
            return ReconstructionResult.lost(stamp_s, tuple(warnings))
        return self._fitted(self._pose.start(stamp_s, data, start, warnings))

    def _track(self, stamp_s: float, dt: float, data: list[ViewCandidates],
               warnings: list[str]) -> ReconstructionResult:
        return self._fitted(self._pose.track(stamp_s, dt, data, warnings))

    def _fitted(self, result: ReconstructionResult) -> ReconstructionResult:
        """After a fit: count its free blobs for the search; a derived world's samples."""
        self._schedule.count(self._pose.free_blobs)
        samples, self._pose.calibration_samples = self._pose.calibration_samples, []
        if self.derived_world is not None and not self.derived_world.settled:
            for points_world in samples:        # (16, 3) two-view joints, world
                self.derived_world.add(self.to_left(points_world))
        return result

    def _initialise(self, data: list[ViewCandidates]):
        """Label the blobs in the start pose (``initialise``) in the world frame.

        Before a derived world is known the person is found in the rig's frame first: the
        labelling runs in the frame of the blobs' body axis (``world.body_axis_world``), the
        labelled person gives the world, and the labelling runs again in it.
        """
        def label():
            return initialise(self.rig, self.world_from_left, data[0].raw, data[1].raw,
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
                      self.world_from_left)
        self._move_world(derived.pose)
        return label()
