"""How well the frame's measurements fix each joint: its position's standard deviation.

The fit's Gauss-Newton normal matrix at the solution, ``J^T W J`` over the markers it used
plus the prior's information, is the inverse covariance of the pose parameters (to first
order). Through the kinematics' Jacobian that gives each joint's (3, 3) position covariance;
its largest standard deviation is how far the joint can move at one sigma's cost.

A joint measured in both views is fixed by its markers. One seen in one view is fixed across
that view's ray but only as well as the chain fixes it along the ray: a knee whose hip and
ankle are triangulated sits where its ray meets the circle the thigh and shank allow, while a
knee and ankle both seen in one view can swing in depth about the hip as far as the prior lets
them. A joint seen in no view is held by the prior alone.
"""

import numpy as np

from stereo_mocap.core.skeleton.fit import FitResult
from stereo_mocap.core.skeleton.kinematics import NUM_PARAMS


def joint_sigmas_m(fit: FitResult, pixel_sigma_px: float, prior_sigma: np.ndarray
                   ) -> np.ndarray:
    """(16,) each joint's largest position standard deviation after the fit, metres.

    Args:
        fit: the fit: its Jacobians at the solution, and the markers it used (those with a
            residual).
        pixel_sigma_px: standard deviation of a marker centroid, pixels.
        prior_sigma: (27,) the prior's standard deviation of each parameter.
    """
    rows = fit.pixel_jacobian[np.isfinite(fit.residuals_px)].reshape(-1, NUM_PARAMS)
    information = rows.T @ rows / pixel_sigma_px ** 2
    information[np.diag_indices(NUM_PARAMS)] += 1.0 / np.square(prior_sigma)
    covariance = np.linalg.inv(information)
    jac = fit.joint_jacobian
    joint_cov = np.einsum('jap,pq,jbq->jab', jac, covariance, jac)   # (16, 3, 3)
    return np.sqrt(np.linalg.eigvalsh(joint_cov)[:, -1])
