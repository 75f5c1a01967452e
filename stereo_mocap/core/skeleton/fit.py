"""Fit the body pose to labelled 2D markers in every view: robust Gauss-Newton in image space.

Cost, for pose x (root pose + 21 angles; ``kinematics`` module):

    sum_v sum_j  w_vj * rho(|pi_v(p_j(x)) - m_vj|)  +  |x - x_prior|^2_Sigma

- ``m_vj`` the marker of joint j measured in view v (ideal, undistorted pixels), ``w_vj`` its
  weight (0 when unassigned: a marker seen in one view only still gives two equations);
- ``rho`` the Cauchy loss of scale ``robust_scale_px`` (a wrong blob pulls little), solved by
  iteratively reweighted least squares;
- the prior is the motion model's prediction with per-parameter standard deviations: it keeps
  unobserved angles (a twist about a straight limb, a limb hidden in both views) where the
  motion model puts them;
- joint limits are a box on the angles (hinges bend one way), enforced by projection after
  each step.

Each step solves the 27 x 27 normal equations (Levenberg-Marquardt damping); the Jacobian is
analytic (``BodyKinematics.forward``), the pinhole projection's derivative closed-form.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.kinematics import (
    DOFS,
    NUM_PARAMS,
    ROOT_POS,
    ROOT_ROT,
    BodyKinematics,
    rotation_from_vector,
    rotation_vector,
)
from stereo_mocap.core.tunables import tunable


@dataclass(frozen=True)
class FitConfig:
    """Tunables of the pose fit.

    Attributes:
        pixel_sigma_px: standard deviation of a marker centroid, pixels.
        robust_scale_px: Cauchy scale: a residual this large gets half the weight, pixels.
        iterations: most accepted Levenberg-Marquardt steps per fit.
        tolerance: the fit stops when a step lowers the cost by less than this share.
        damping: initial Levenberg-Marquardt damping, relative to the normal matrix's
            diagonal.
        min_depth_m: a joint closer to a camera than this is not used in that view, metres.
    """

    pixel_sigma_px: float = tunable(1.0, 'standard deviation of a marker centroid', 'px')
    robust_scale_px: float = tunable(
        4.0, 'Cauchy scale: a residual this large gets half the weight', 'px')
    iterations: int = tunable(10, 'most accepted Levenberg-Marquardt steps per fit')
    tolerance: float = tunable(
        1e-3, 'the fit stops when a step lowers the cost by less than this share')
    damping: float = tunable(
        1e-3, "initial Levenberg-Marquardt damping, relative to the normal matrix's diagonal")
    min_depth_m: float = tunable(
        0.2, 'a joint closer to a camera than this is not used in that view', 'm')

    def __post_init__(self):
        for name in ('pixel_sigma_px', 'robust_scale_px', 'min_depth_m'):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise StereoMocapError(f'fit parameter {name} must be positive, got {value!r}')
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise StereoMocapError(f'fit iterations must be a positive integer, got '
                                   f'{self.iterations!r}')


@dataclass(frozen=True)
class BodyPose:
    """A pose of the body.

    Attributes:
        root_position: (3,) metres, world frame.
        root_rotation: (3, 3) the pelvis frame in the world.
        dofs: (21,) radians, ``DOF_NAMES`` order.
    """

    root_position: np.ndarray
    root_rotation: np.ndarray
    dofs: np.ndarray

    def moved(self, delta: np.ndarray) -> 'BodyPose':
        """This pose changed by a (27,) parameter step (``kinematics`` layout)."""
        return BodyPose(self.root_position + delta[ROOT_POS],
                        rotation_from_vector(delta[ROOT_ROT]) @ self.root_rotation,
                        self.dofs + delta[DOFS])

    def difference(self, other: 'BodyPose') -> np.ndarray:
        """(27,) the step that takes ``other`` to this pose (to first order)."""
        out = np.empty(NUM_PARAMS)
        out[ROOT_POS] = self.root_position - other.root_position
        out[ROOT_ROT] = rotation_vector(self.root_rotation @ other.root_rotation.T)
        out[DOFS] = self.dofs - other.dofs
        return out


@dataclass(frozen=True)
class FitResult:
    """The fitted pose of one frame.

    Attributes:
        pose: the fitted pose.
        positions: (16, 3) the fitted joints, metres, world frame.
        frames: (16, 3, 3) the fitted joints' frames in the world.
        residuals_px: (V, 16) distance of each used marker from the fitted joint's
            projection, ideal pixels (NaN where the joint had no marker in that view).
        pixels: (V, 16, 2) the fitted joints' projections, ideal pixels.
        cost: the final robust cost (data + prior), in units of pixel_sigma^2.
        joint_jacobian: (16, 3, 27) d positions / d parameters at the solution.
        pixel_jacobian: (V, 16, 2, 27) d pixels / d parameters at the solution.
    """

    pose: BodyPose
    positions: np.ndarray
    frames: np.ndarray
    residuals_px: np.ndarray
    pixels: np.ndarray
    cost: float
    joint_jacobian: np.ndarray
    pixel_jacobian: np.ndarray


def fit_pose(kinematics: BodyKinematics, views: CameraViews, measured: np.ndarray,
             weights: np.ndarray, start: BodyPose, prior: BodyPose, prior_sigma: np.ndarray,
             limits: np.ndarray, config: FitConfig) -> FitResult:
    """Robust Levenberg-Marquardt fit of the pose to labelled markers (module docstring).

    A step that does not lower the cost is refused and the damping raised; the fit stops
    after ``config.iterations`` accepted steps, a tiny step, or damping out of range. Depth is
    weak in two nearly parallel views (at 3 m a 0.3 m baseline turns 30 cm of depth into
    about 3 px per view), so the fit runs to convergence rather than a fixed step count.

    Args:
        kinematics: the person's forward kinematics.
        views: the cameras.
        measured: (V, 16, 2) ideal pixels of each joint's marker per view (NaN: none).
        weights: (V, 16) >= 0, confidence of each marker (0: not used).
        start: the first linearisation point (usually the prediction).
        prior: the prior mean (the motion model's prediction).
        prior_sigma: (27,) standard deviation of each parameter about the prior.
        limits: (21, 2) lower and upper bound of each joint angle, radians.
        config: tunables.
    """
    usable = (weights > 0) & np.all(np.isfinite(measured), axis=-1)
    base_weight = np.where(usable, weights, 0.0) / config.pixel_sigma_px ** 2
    measured = np.where(usable[..., None], measured, 0.0)
    prior_info = 1.0 / np.square(prior_sigma)
    c2 = config.robust_scale_px ** 2

    def evaluate(pose: BodyPose):
        positions, frames, jac = kinematics.forward(pose.root_position, pose.root_rotation,
                                                    pose.dofs, jacobian=True)
        pixels, depth, pix_jac = views.project_with_jacobian(positions, jac)
        residual = pixels - measured                                     # (V, 16, 2)
        squared = np.sum(residual ** 2, axis=-1)
        w = np.where(depth > config.min_depth_m, base_weight, 0.0)
        prior_residual = pose.difference(prior)
        cost = (float(np.sum(w * c2 * np.log1p(squared / c2)))
                + float(prior_residual ** 2 @ prior_info))
        return cost, (positions, frames, jac, pixels, pix_jac, residual, squared, w,
                      prior_residual)

    pose = start
    cost, state = evaluate(pose)
    damping = config.damping
    accepted = 0
    for _ in range(4 * config.iterations):
        _, _, _, pixels, pix_jac, residual, squared, w, prior_residual = state
        # Cauchy IRLS weights at the current point.
        w_robust = np.repeat((w / (1.0 + squared / c2)).reshape(-1), 2)
        flat_jac = pix_jac.reshape(-1, NUM_PARAMS)
        weighted = flat_jac * w_robust[:, None]
        normal = flat_jac.T @ weighted
        gradient = weighted.T @ residual.reshape(-1)
        normal[np.diag_indices(NUM_PARAMS)] += prior_info
        gradient += prior_info * prior_residual
        # An angle at its limit that the step would push further is held (projected
        # Gauss-Newton): a clipped step is no descent step, and the damping would climb.
        dofs = pose.dofs
        held = np.zeros(NUM_PARAMS, dtype=bool)
        held[DOFS] = (((dofs <= limits[:, 0] + 1e-9) & (gradient[DOFS] > 0))
                      | ((dofs >= limits[:, 1] - 1e-9) & (gradient[DOFS] < 0)))
        if np.any(held):
            normal[held, :] = 0.0
            normal[:, held] = 0.0
            normal[held, held] = 1.0
            gradient[held] = 0.0
        diagonal = np.diag(normal).copy()
        normal[np.diag_indices(NUM_PARAMS)] += damping * diagonal + 1e-9
        step = np.linalg.solve(normal, -gradient)
        trial = pose.moved(step)
        trial = BodyPose(trial.root_position, trial.root_rotation,
                         np.clip(trial.dofs, limits[:, 0], limits[:, 1]))
        trial_cost, trial_state = evaluate(trial)
        if trial_cost < cost:
            converged = cost - trial_cost <= config.tolerance * cost + 1e-9
            pose, cost, state = trial, trial_cost, trial_state
            damping = max(damping / 10.0, 1e-7)
            accepted += 1
            if accepted >= config.iterations or converged:
                break
        else:
            damping *= 10.0
            if damping > 1e3:
                break
    positions, frames, jac, pixels, pix_jac, _, squared, w, _ = state
    residual_px = np.where(usable & (w > 0), np.sqrt(squared), np.nan)
    return FitResult(pose, positions, frames, residual_px, pixels, cost, jac, pix_jac)


def fit_labelled(kinematics: BodyKinematics, views: CameraViews, measured: np.ndarray,
                 start: BodyPose, prior: BodyPose, sigma: np.ndarray, limits: np.ndarray,
                 config: FitConfig, max_residual_px: float, seed=None,
                 seed_below_px: float = np.inf) -> tuple[FitResult, np.ndarray]:
    """Fit a frame's labelled markers: a second start if needed, then without the outliers.

    Args:
        kinematics: the person's forward kinematics.
        views: the cameras.
        measured: (V, 16, 2) ideal pixels of the labelled markers, NaN where unlabelled.
        start: the first linearisation point (usually the prediction).
        prior: the prior mean (the motion model's prediction).
        sigma: (27,) standard deviation of each parameter about the prior.
        limits: (21, 2) lower and upper bound of each joint angle, radians.
        config: the fit's tunables.
        max_residual_px: a marker farther than this from its fitted joint is an outlier:
            it is dropped and the pose refitted.
        seed: a function giving a second start (a ``BodyPose`` or None), called only when
            the fit from ``start`` leaves a marker farther than ``seed_below_px`` from its
            joint (a seed costs a joint-angle solve); the lower-cost fit is kept.
        seed_below_px: see ``seed``, pixels.

    Returns:
        The fit, and (V, 16) bool: the labels it rejected as outliers.
    """
    weights = np.isfinite(measured[..., 0]).astype(np.float64)
    fit = fit_pose(kinematics, views, measured, weights, start, prior, sigma, limits, config)
    second = (seed() if seed is not None
              and np.nanmax(fit.residuals_px, initial=0.0) > seed_below_px else None)
    if second is not None:
        other = fit_pose(kinematics, views, measured, weights, second, prior, sigma, limits,
                         config)
        if other.cost < fit.cost:
            fit = other
    outliers = fit.residuals_px > max_residual_px
    if np.any(outliers):
        fit = fit_pose(kinematics, views, measured, np.where(outliers, 0.0, weights), fit.pose,
                       prior, sigma, limits, config)
    return fit, outliers
