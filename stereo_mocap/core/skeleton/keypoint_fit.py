"""Fit the 16-joint body to labelled 2D keypoints with confidences from N calibrated views.

The skeleton tracker's fit (``fit.fit_pose``) takes labelled 2D measurements, so detector
keypoints (OpenPose, ``core/io``) can drive it directly. ``KeypointSequenceFitter`` does, for
one person over a sequence:

1. **Skeleton calibration** (``keypoint_skeleton.calibrate_skeleton``) from the keypoints
   triangulated over the sequence.
2. **Per frame**, a robust fit of the pose to the keypoints of all views (``fit_pose``), each
   keypoint weighted by its confidence (dropped below ``min_confidence``), from two starts,
   the previous frame's pose and the joint-angle solver's pose of this frame's triangulated
   keypoints, keeping the lower cost. The prior is the previous frame's pose (``prior_sigma``
   below): a temporal smoothness prior. ``KeypointFit.positions`` are the model's joints.
3. **Refinement** (``refine_joints``): each joint's MAP point given its keypoints' rays, with
   the model's joint as a Gaussian prior of ``refine_sigma_m``. Detector keypoints are not a
   rigid skeleton (upper neck, shoulders and hips move against each other, bone lengths
   jitter by 1-4 cm between frames), so the model's joints keep that misfit; the refined
   points follow the keypoints where the views determine them and keep the model's depth
   where they do not (a joint one view sees, a keypoint the robust loss rejects). The prior
   is 4 cm wide: about the keypoint skeleton's departure from a rigid one (the spread of its
   bone lengths).

Prior sigmas (per frame, ``position_sigma_m``, ``rotation_sigma_rad``, ``angle_sigma_rad``).
The keypoints' error is not frame-to-frame jitter but slowly varying (per view and joint
biases: on the Pose2Sim demo, smoothing a two-view triangulation over time does not bring
it closer to the four-view one), so the prior is not there to smooth: it holds what the
keypoints do not fix (the twist of a straight limb, joints one view sees) and breaks ties
between the two starts. It is a few times wider than the fastest motion per frame at 60 Hz
(a swinging arm or leg, about 5 rad/s: 0.08 rad a frame; the root well under 1 m/s), so it
barely pulls observed motion: 5 cm, 0.2 rad and 0.3 rad. On the demo (all six camera
pairs, ``make bench-pose2sim``), three times tighter is worse on 5 of 6 pairs; three times
wider moves no pair's median by more than 0.2 cm; a refinement prior of 3 or 6 cm instead of
4 cm, by no more than 0.07 cm.
"""

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from stereo_mocap.core.body.joint_angles import JointAngleSolver
from stereo_mocap.core.body.skeleton import NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.geometry.views import CalibratedView
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose, FitConfig, fit_pose
from stereo_mocap.core.skeleton.keypoint_skeleton import (
    CHEST,
    PELVIS,
    UNMEASURED,
    J,
    calibrate_skeleton,
    torso_placement,
    triangulate_keypoints,
)
from stereo_mocap.core.skeleton.kinematics import (
    DOFS,
    NUM_PARAMS,
    ROOT_POS,
    ROOT_ROT,
    BodyKinematics,
)
from stereo_mocap.core.skeleton.motion import default_joint_limits
from stereo_mocap.core.states import TrackState


def _default_fit() -> FitConfig:
    # OpenPose keypoints on 1920-px images scatter about 8 px (the Pose2Sim demo's reference
    # reprojects onto them at 7.5-8.3 px median in its better views), and a typical keypoint
    # should keep its full weight in the worst view (20 px median), a swapped or misplaced one
    # (50 px and more) should not: Cauchy scale 20 px.
    return FitConfig(pixel_sigma_px=8.0, robust_scale_px=20.0)


@dataclass(frozen=True)
class KeypointFitConfig:
    """Tunables of the keypoint fit (module docstring).

    Attributes:
        min_confidence: keypoints below this confidence are not used by the fit.
        calibration_confidence: a keypoint is triangulated (for the skeleton calibration and
            the joint-angle start) above this confidence, in at least two views.
        trim: share of the calibration samples cut at each end before averaging.
        pelvis_above_hips: pelvis height above the hip midpoint, share of the trunk length.
        chest_along_trunk: chest height above the pelvis, share of the trunk length.
        position_sigma_m: prior standard deviation of the root position per frame, metres.
        rotation_sigma_rad: the same for the root orientation, radians.
        angle_sigma_rad: the same for every joint angle, radians.
        first_prior_factor: the first frame's prior (its own start) is this much wider.
        refine_sigma_m: prior standard deviation of a refined joint about the model's, m.
        fit: the per-frame fit's tunables (keypoint sigma and Cauchy scale, pixels).
    """

    min_confidence: float = 0.3
    calibration_confidence: float = 0.5
    trim: float = 0.2
    pelvis_above_hips: float = 0.17
    chest_along_trunk: float = 0.49
    position_sigma_m: float = 0.05
    rotation_sigma_rad: float = 0.2
    angle_sigma_rad: float = 0.3
    first_prior_factor: float = 10.0
    refine_sigma_m: float = 0.04
    fit: FitConfig = field(default_factory=_default_fit)

    def __post_init__(self):
        if not 0.0 <= self.min_confidence <= self.calibration_confidence < 1.0:
            raise StereoMocapError('need 0 <= min_confidence <= calibration_confidence < 1')
        if not 0.0 <= self.trim < 0.5:
            raise StereoMocapError(f'trim must be in [0, 0.5), got {self.trim!r}')
        for name in ('pelvis_above_hips', 'chest_along_trunk', 'position_sigma_m',
                     'rotation_sigma_rad', 'angle_sigma_rad', 'first_prior_factor',
                     'refine_sigma_m'):
            if not getattr(self, name) > 0:
                raise StereoMocapError(f'keypoint fit parameter {name} must be positive')

    def prior_sigma(self) -> np.ndarray:
        """(27,) standard deviation of each parameter about the previous frame's pose."""
        sigma = np.empty(NUM_PARAMS)
        sigma[ROOT_POS] = self.position_sigma_m
        sigma[ROOT_ROT] = self.rotation_sigma_rad
        sigma[DOFS] = self.angle_sigma_rad
        return sigma


def refine_joints(views: CameraViews, measured: np.ndarray, weights: np.ndarray,
                  model: np.ndarray, sigma_m: float, config: FitConfig,
                  iterations: int = 5) -> np.ndarray:
    """Each joint's MAP point: its keypoints' rays with the model's joint as a Gaussian prior.

    Minimises, per joint, ``sum_v w_v rho(|pi_v(X) - m_v|) / sigma_px^2 + |X - model|^2 /
    sigma_m^2`` (Cauchy ``rho`` as in the fit) by Gauss-Newton from the model's joint: where
    the views determine the point it follows the keypoints, along the depth the pair leaves
    open (and for a joint seen in one view) it stays with the model.

    Args:
        views: the cameras.
        measured: (V, 16, 2) ideal pixels (NaN: none).
        weights: (V, 16) keypoint weights (0: unused).
        model: (16, 3) the fitted model's joints, metres.
        sigma_m: standard deviation of the prior about the model's joint, metres.
        config: ``pixel_sigma_px`` and ``robust_scale_px``.
        iterations: Gauss-Newton steps.

    Returns:
        (16, 3) metres: the refined joints, the model's where no keypoint is used.
    """
    usable = (weights > 0) & np.all(np.isfinite(measured), axis=-1)
    w = np.where(usable, weights, 0.0) / config.pixel_sigma_px ** 2
    target = np.where(usable[..., None], measured, 0.0)
    c2 = config.robust_scale_px ** 2
    prior_info = np.eye(3) / sigma_m ** 2
    identity = np.broadcast_to(np.eye(3), model.shape[:1] + (3, 3))
    points = model.copy()
    for _ in range(iterations):
        pixels, depth, jac = views.project_with_jacobian(points, identity)
        residual = np.where(usable[..., None], pixels - target, 0.0)
        robust = np.where(depth > config.min_depth_m, w, 0.0) / (
            1.0 + np.sum(residual ** 2, axis=-1) / c2)
        normal = np.einsum('vn,vnai,vnaj->nij', robust, jac, jac) + prior_info
        gradient = (np.einsum('vn,vnai,vna->ni', robust, jac, residual)
                    + (points - model) @ prior_info)
        points = points - np.linalg.solve(normal, gradient[..., None])[..., 0]
    return points


@dataclass(frozen=True)
class KeypointFit:
    """The fitted sequence.

    Attributes:
        positions: (F, 16, 3) the model's joints (the fitted pose's forward kinematics),
            metres, world frame, pelvis and chest included; NaN for a frame not fitted (no
            keypoint, or no start yet).
        refined: (F, 16, 3) each joint's MAP point (``refine_joints``): the keypoints' rays
            with the model's joint as prior; the model's joint where no keypoint is used.
        keypoint_seen: (F, 16) bool, the joint had a keypoint >= ``min_confidence`` in some
            view (always False for pelvis and chest).
        costs: (F,) final robust cost of each frame's fit (NaN: not fitted).
        residuals_px: (V, F, 16) keypoint distance from the model joint's projection, ideal
            pixels (NaN where not used).
        skeleton: the calibrated skeleton.
        seconds_per_frame: mean time per fitted frame (both starts and the refinement), s.
    """

    positions: np.ndarray
    refined: np.ndarray
    keypoint_seen: np.ndarray
    costs: np.ndarray
    residuals_px: np.ndarray
    skeleton: Skeleton
    seconds_per_frame: float

    def measured_joints(self, refined: bool = False) -> np.ndarray:
        """(F, 16, 3) the joints that had a keypoint (NaN elsewhere: pelvis, chest).

        Args:
            refined: the refined points instead of the model's joints.
        """
        points = self.refined if refined else self.positions
        return np.where(self.keypoint_seen[..., None], points, np.nan)


class KeypointSequenceFitter:
    """One person's body fitted to a sequence of keypoints from calibrated views.

    Args:
        views: V >= 2 calibrated views (two for the skeleton calibration; a frame that has
            keypoints in one view only is still fitted).
        config: tunables.
    """

    def __init__(self, views: Sequence[CalibratedView], config: KeypointFitConfig | None = None):
        self.views = tuple(views)
        self.config = config or KeypointFitConfig()
        self.camera_views = CameraViews([v.camera for v in self.views],
                                        np.stack([v.rotation for v in self.views]),
                                        np.stack([v.translation for v in self.views]))
        self.limits = default_joint_limits()

    def fit(self, pixels: np.ndarray, confidences: np.ndarray) -> KeypointFit:
        """Calibrate the skeleton on the sequence, then fit every frame in order.

        Args:
            pixels: (V, F, 16, 2) raw pixels of each joint's keypoint (NaN: none).
            confidences: (V, F, 16) in [0, 1], 0 where no keypoint.

        Raises:
            StereoMocapError: shapes disagree, or too little to calibrate the skeleton.
        """
        config = self.config
        pixels = np.asarray(pixels, dtype=np.float64)
        confidences = np.nan_to_num(np.asarray(confidences, dtype=np.float64))
        num_views = len(self.views)
        if (pixels.ndim != 4 or pixels.shape[:1] + pixels.shape[2:] != (num_views, NUM_JOINTS, 2)
                or confidences.shape != pixels.shape[:-1]):
            raise StereoMocapError(f'keypoints must be ({num_views}, F, {NUM_JOINTS}, 2) '
                                   f'pixels and ({num_views}, F, {NUM_JOINTS}) confidences, '
                                   f'got {pixels.shape} and {confidences.shape}')
        finite = np.all(np.isfinite(pixels), axis=-1)
        points = triangulate_keypoints(
            self.views, pixels, finite & (confidences >= config.calibration_confidence))
        points[:, list(UNMEASURED)] = np.nan
        skeleton = calibrate_skeleton(points, config.trim, config.pelvis_above_hips,
                                      config.chest_along_trunk)
        kinematics = BodyKinematics(skeleton)
        # The calibrated placement: hips sit (0, -+w/2, -d) below the pelvis, the chest
        # (0, 0, c) above it.
        pelvis, _, chest, _ = torso_placement(points, -float(skeleton.offsets[J['r_hip'], 2]),
                                              float(skeleton.offsets[CHEST, 2]))
        points[:, PELVIS], points[:, CHEST] = pelvis, chest

        weights = np.where(finite & (confidences >= config.min_confidence), confidences, 0.0)
        weights[:, :, list(UNMEASURED)] = 0.0
        num_frames = pixels.shape[1]
        positions = np.full((num_frames, NUM_JOINTS, 3), np.nan)
        refined = positions.copy()
        costs = np.full(num_frames, np.nan)
        residuals = np.full((num_views, num_frames, NUM_JOINTS), np.nan)
        solver = JointAngleSolver(skeleton)
        previous = None
        elapsed, fitted = 0.0, 0
        for f in range(num_frames):
            started = time.perf_counter()
            seed = self._solver_pose(solver, points[f])
            starts = [pose for pose in (previous, seed) if pose is not None]
            if not starts or not np.any(weights[:, f] > 0):
                continue
            measured = np.stack([self.camera_views.ideal_pixels(v, pixels[v, f])
                                 for v in range(num_views)])
            prior, sigma = ((previous, config.prior_sigma()) if previous is not None
                            else (seed, config.prior_sigma() * config.first_prior_factor))
            best = min((fit_pose(kinematics, self.camera_views, measured, weights[:, f], start,
                                 prior, sigma, self.limits, config.fit) for start in starts),
                       key=lambda result: result.cost)
            previous = best.pose
            positions[f], costs[f], residuals[:, f] = (best.positions, best.cost,
                                                       best.residuals_px)
            refined[f] = refine_joints(self.camera_views, measured, weights[:, f],
                                       best.positions, config.refine_sigma_m, config.fit)
            elapsed += time.perf_counter() - started
            fitted += 1
        return KeypointFit(positions, refined, np.any(weights > 0, axis=0), costs, residuals,
                           skeleton, elapsed / fitted if fitted else math.nan)

    def _solver_pose(self, solver: JointAngleSolver, points: np.ndarray) -> BodyPose | None:
        """The joint-angle solver's pose of one frame's triangulated joints, if it has a root."""
        available = np.all(np.isfinite(points), axis=1)
        if not available[PELVIS]:
            return None
        states = np.where(available, TrackState.TRACKED, TrackState.LOST).astype(np.uint8)
        pose = solver.solve(points, states)
        return BodyPose(np.array(pose.root_position), np.array(pose.local_rotations[0]),
                        np.clip(pose.dof_positions, self.limits[:, 0], self.limits[:, 1]))


def fit_keypoints(views: Sequence[CalibratedView], pixels: np.ndarray,
                  confidences: np.ndarray, config: KeypointFitConfig | None = None,
                  refined: bool = False) -> np.ndarray:
    """The fitted joints that had a keypoint, for a benchmark (``KeypointSequenceFitter``).

    Args:
        views: V calibrated views.
        pixels: (V, F, 16, 2) raw pixels (NaN: no keypoint).
        confidences: (V, F, 16) in [0, 1].
        config: tunables (default ``KeypointFitConfig()``).
        refined: the refined points (``KeypointFit.refined``) instead of the model's joints.

    Returns:
        (F, 16, 3) metres, world frame; NaN for pelvis and chest (no keypoint), for joints
        without a keypoint >= ``min_confidence`` in any view, and for frames not fitted.
    """
    fitted = KeypointSequenceFitter(views, config).fit(pixels, confidences)
    return fitted.measured_joints(refined)
