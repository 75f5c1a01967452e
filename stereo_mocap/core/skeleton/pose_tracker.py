"""One hypothesis of the body, tracked frame to frame.

It starts from a labelling of the start pose, then predicts, labels, fits and publishes each
frame.

``PoseTracker.track`` is the per-frame order of the skeleton tracker:

1. **Predict** the pose with constant velocity (``motion``) and project its joints into both
   views.
2. **Label** (``labels.FrameLabeller``): assign each view's blobs to the joints, with an
   "occluded" option (from the body's capsules) and gates about the predictions
   (``assignment``); check joints assigned in both views against the epipolar constraint,
   re-acquire limbs from blobs no joint took, and weigh the left/right evidence.
3. **Fit** the pose to the labelled markers in image space (``fit``: robust Levenberg-
   Marquardt, analytic Jacobian, joint limits, the prediction as prior), from the prediction
   and, when that leaves a marker off, from the limbs posed on the triangulated joints
   (``seed``); outliers are dropped and the pose refitted.
4. **States** from when each joint was last seen, what hides it (``visibility``) and how well
   the frame fixes it (``uncertainty``).
5. **Publish** the triangulated markers where measured and the model, moved by the markers'
   last offsets, elsewhere (``publish``, ``offsets``); hints for the trackers' next images
   (``hints``); the person model's calibration in the first frames (``person``).

What decides between hypotheses (restarts, searches, rivals) and the world frame's
derivation are the supervisor's (``tracker.SkeletonTracker``), which holds one of these and
copies it for each rival.

Frames: the fit works in ideal (undistorted) pixels and the world frame (z up); results are
given in the world and the left optical frame.
"""

import numpy as np

from stereo_mocap.core.body.capsules import segment_radii
from stereo_mocap.core.body.skeleton import NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.stereo import StereoRig
from stereo_mocap.core.result import ReconstructionResult
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.config import SkeletonTrackerConfig
from stereo_mocap.core.skeleton.fit import BodyPose, fit_labelled
from stereo_mocap.core.skeleton.hints import frame_hints
from stereo_mocap.core.skeleton.hypotheses import LimbSwapMonitor
from stereo_mocap.core.skeleton.initialise import Initialisation
from stereo_mocap.core.skeleton.kinematics import (
    DOF_MOVES,
    PARAM_MOVES_JOINT,
    ROOT_POS,
    ROOT_ROT,
    BodyKinematics,
)
from stereo_mocap.core.skeleton.labels import FrameLabeller, ViewCandidates, two_view_markers
from stereo_mocap.core.skeleton.motion import MotionModel
from stereo_mocap.core.skeleton.offsets import MarkerOffsets
from stereo_mocap.core.skeleton.person import PersonModel
from stereo_mocap.core.skeleton.publish import frame_result, published_positions
from stereo_mocap.core.skeleton.search import explained_markers
from stereo_mocap.core.skeleton.seed import TriangulatedSeed
from stereo_mocap.core.skeleton.uncertainty import joint_sigmas_m
from stereo_mocap.core.skeleton.visibility import JointVisibility


class PoseTracker:
    """The pose of one person, its motion, labels and person model, in one world frame.

    Args:
        rig: the calibrated stereo pair.
        world_from_left: (3, 3) rotation and (3,) position (m) of the left optical frame in
            the world frame (z up).
        config: tunables.
    """

    def __init__(self, rig: StereoRig, world_from_left: tuple[np.ndarray, np.ndarray],
                 config: SkeletonTrackerConfig):
        self.config = config
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        if rotation.shape != (3, 3) or position.shape != (3,):
            raise StereoMocapError('world_from_left must be a (3, 3) rotation and a (3,) '
                                   'position in metres')
        self.world_from_left = (rotation, position)
        self._rig = rig
        self.views = CameraViews.from_stereo(rig, self.world_from_left)
        self.person = PersonModel(Skeleton.from_height(config.body_height_m), config.person)
        self.motion = MotionModel(config.motion)
        self._labeller = FrameLabeller(rig, config.assignment, config.initialise,
                                       config.reacquire, LimbSwapMonitor(config.hypotheses),
                                       config.fit.min_depth_m)
        self._offsets = MarkerOffsets(config.offsets)
        self._visibility = JointVisibility(config.predicted_timeout_s,
                                           config.unexplained_timeout_s,
                                           config.max_predicted_sigma_m)
        self._seed = TriangulatedSeed()
        self.reset()

    def reset(self) -> None:
        """Forget the person, the pose and the labels."""
        self.person.reset()
        self.motion.reset()
        self._labeller.monitor.reset()
        self._offsets.reset()
        self._visibility.reset()
        self.kinematics = BodyKinematics(self.person.skeleton)
        self._kinematics_version = -1
        self.pose: BodyPose | None = None
        self.fitted_pixels = None     # (2, 16, 2) ideal pixels of the last fit
        self._weak_frames = 0
        self.explained = 0            # marker-views the last fit explained (``search``)
        self.free_blobs = 0           # blobs (both views) the last fit left to no joint
        self.calibration_samples: list[np.ndarray] = []   # (16, 3) world, for the caller

    def to_left(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world frame -> left optical frame, metres."""
        rotation, position = self.world_from_left
        return (np.asarray(points_world) - position) @ rotation

    def move_world(self, world_from_left: tuple[np.ndarray, np.ndarray]) -> None:
        """Work in another world frame from now on; the pose and its velocity move along.

        Everything else held here is frame-free: pixels, the person's offsets and lengths
        (in the segments' own frames), the markers' offsets (in the joints' frames), the
        angles.
        """
        old_rotation, old_position = self.world_from_left
        rotation, position = (np.asarray(a, dtype=np.float64) for a in world_from_left)
        turn = rotation @ old_rotation.T            # new world from old world
        shift = position - turn @ old_position
        self.world_from_left = (rotation, position)
        self.views = CameraViews.from_stereo(self._rig, self.world_from_left)
        if self.pose is not None:
            self.pose = BodyPose(turn @ self.pose.root_position + shift,
                                 turn @ self.pose.root_rotation, self.pose.dofs)
        velocity = self.motion.velocity.copy()
        velocity[ROOT_POS] = turn @ velocity[ROOT_POS]
        velocity[ROOT_ROT] = turn @ velocity[ROOT_ROT]   # rotation rates about world axes
        self.motion.velocity = velocity

    def start(self, stamp_s: float, data: list[ViewCandidates], start: Initialisation,
              warnings: list[str]) -> ReconstructionResult:
        """Track from a labelling of the start pose (``initialise``; ``start.ok``)."""
        config = self.config
        if not self.person.calibrated and start.skeleton is not None:
            # The labelled frame is the calibration's first sample.
            _, frames = BodyKinematics(start.skeleton).forward(
                start.pose.root_position, start.pose.root_rotation, start.pose.dofs)
            self.person.start_from(start.skeleton, start.points, frames)
            self.calibration_samples.append(start.points)
        self._refresh_kinematics()
        assigned = np.stack([start.left_index, start.right_index])
        sigma = self.motion.prior_sigma(1.0 / 30.0) * config.start_prior_factor
        self.motion.reset()
        result = self._fit_and_publish(stamp_s, 1.0 / 30.0, data, assigned, start.pose,
                                       start.pose, sigma, warnings, first=True)
        self._weak_frames = 0
        return result

    def track(self, stamp_s: float, dt: float, data: list[ViewCandidates],
              warnings: list[str]) -> ReconstructionResult:
        """Track one frame on from the last pose, ``dt`` seconds later."""
        self._refresh_kinematics()
        predicted = self.motion.predict(self.pose, dt)
        positions, _ = self.kinematics.forward(predicted.root_position,
                                               predicted.root_rotation, predicted.dofs)
        assigned, changed = self._labeller.label(
            stamp_s, self.views, data, positions, self.fitted_pixels, self._visibility,
            self._radii, self.kinematics.skeleton.bone_lengths, warnings)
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
        fit, outliers = fit_labelled(self.kinematics, self.views, measured, start, prior, sigma,
                                     self.motion.limits, config.fit, config.max_residual_px,
                                     seed, config.seed_below_px)
        assigned = np.where(outliers, -1, assigned)
        self.explained = explained_markers(fit, config.search)
        self.free_blobs = sum(len(data[v].ideal) - np.count_nonzero(assigned[v] >= 0)
                              for v in range(2))
        seen = assigned >= 0
        any_view = np.any(seen, axis=0)
        # With a camera silent (no blob at all in its view) every joint's depth rests on the
        # body's size in one image, 3-12 cm off: they stay PREDICTED, the degraded output
        # the triangulator names the camera for, rather than all LOST.
        sigma_m = (joint_sigmas_m(fit, config.fit.pixel_sigma_px, sigma)
                   if all(len(view.ideal) for view in data) else np.zeros(NUM_JOINTS))
        states = self._visibility.states(stamp_s, seen, self.person.measured, sigma_m)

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
            self.calibration_samples.append(measured)
        self._refresh_kinematics()      # the person's skeleton from this frame on
        self.pose = fit.pose
        self.fitted_pixels = fit.pixels

        count = int(np.count_nonzero(any_view))
        self._weak_frames = self._weak_frames + 1 if count < config.lost_min_joints else 0
        lost = self._weak_frames >= config.lost_after_frames
        if lost:
            warnings.append(f'only {count} joints had a marker for {self._weak_frames} '
                            f'frames: tracking lost, re-initialising from the blobs')
        hints = frame_hints(self.kinematics, self.views, self.motion, self.pose, stamp_s, dt,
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
            self.kinematics = BodyKinematics(self.person.skeleton)
            self._radii = segment_radii(self.person.skeleton)
            self._kinematics_version = self.person.version
